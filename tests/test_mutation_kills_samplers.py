"""Normalisation and sampler checks the mutation run (docs/results/mutation-testing.md) found
unchecked in ``ldp_data/samplers.py``. Each test names the mutants it kills."""

from __future__ import annotations

import pickle
from pathlib import Path

import numpy as np
import pytest

from ldp_data.episode import Episode
from ldp_data.errors import ConfigError
from ldp_data.samplers import (
    ChunkSampler,
    FrameSampler,
    ObsLayout,
    Stats,
    TransitionSampler,
    WindowSampler,
    _to_unit,
    _widen,
    compute_stats,
)
from ldp_data.store import Store

POS = ObsLayout(latent_key=None, proprio_keys=["obs/pos"])


def _ep(i: int, n: int, optimal: bool, actions: bool = True) -> Episode:
    t = np.arange(n, dtype=np.float32)
    streams = {"obs/pos": np.stack([np.full(n, i, np.float32), t - 2.0], axis=1),
               "obs/agentview_image": np.full((n, 4, 4, 3), 10 * i, np.uint8)}
    if actions:
        a = np.stack([np.full(n, i, np.float32), -t], axis=1) / 10.0
        a[-1] = np.nan
        streams["action"] = a
    return Episode(streams=streams, source_kind="test", source_uri="t", source_key=f"e{i}", optimal=optimal,
                   terminal_obs=True)


@pytest.fixture
def small(store_path: Path) -> Store:
    """0, 1 optimal (lengths 5, 6), 2 failure (length 4), 3 optimal without actions (length 5)."""
    with Store.create(store_path) as st, st.operation("test"):
        st.append_episode(_ep(0, 5, True))
        st.append_episode(_ep(1, 6, True))
        st.append_episode(_ep(2, 4, False))
        st.append_episode(_ep(3, 5, True, actions=False))
    return Store.open(store_path)


def test_widen_and_unit_mapping_exact_values() -> None:
    """Kills mutants of ``_widen`` (each sign branch, 1 +/- frac) and of ``_to_unit`` (the span
    guard for constant dims, the affine map)."""
    lo, hi = _widen(np.array([-2.0, 4.0]), np.array([-1.0, 8.0]), 0.5)
    np.testing.assert_allclose(lo, [-3.0, 2.0])  # negative min grows, positive min shrinks
    np.testing.assert_allclose(hi, [-0.5, 12.0])  # negative max shrinks toward 0, positive max grows
    x = _to_unit(np.array([[0.0, 5.0], [10.0, 5.0], [5.0, 5.0]]), np.array([0.0, 5.0]), np.array([10.0, 5.0]))
    np.testing.assert_allclose(x, [[-1.0, -1.0], [1.0, -1.0], [0.0, -1.0]])  # a constant dim maps to -1
    assert x.dtype == np.float32


def test_stats_round_trip_and_action_clip() -> None:
    """Kills mutants of ``Stats.to_json`` / ``from_json`` and of ``norm_action``'s clip."""
    s = Stats(np.array([0.0], np.float32), np.array([2.0], np.float32), np.array([-1.0], np.float32),
              np.array([1.0], np.float32))
    d = s.to_json()
    assert d == {"obs_min": [0.0], "obs_max": [2.0], "action_min": [-1.0], "action_max": [1.0]}
    back = Stats.from_json(d)
    assert back.obs_max.dtype == np.float32 and back.obs_max.tolist() == [2.0]
    np.testing.assert_allclose(s.norm_action(np.array([[3.0], [-3.0], [0.5]])), [[1.0], [-1.0], [0.5]])
    np.testing.assert_allclose(s.norm_obs(np.array([[1.0], [4.0]])), [[0.0], [3.0]])  # obs are not clipped


def test_minmax_action_stats_and_latent_bound(small: Store) -> None:
    """Kills mutants of ``compute_stats``'s ``minmax`` branch (valid actions only, from the given
    episodes only) and of the clip default; and of the error without training episodes."""
    clip = compute_stats(small, POS, [0, 1], [0, 1], widen=0.0)
    assert clip.action_min.tolist() == [-1.0, -1.0] and clip.action_max.tolist() == [1.0, 1.0]
    mm = compute_stats(small, POS, [0, 1], [0], widen=0.0, action_mode="minmax")
    np.testing.assert_allclose(mm.action_min, [0.0, -0.3], atol=1e-6)  # episode 0, steps 0..3 (the last is NaN)
    np.testing.assert_allclose(mm.action_max, [0.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(clip.obs_min, [0.0, -2.0])
    np.testing.assert_allclose(clip.obs_max, [1.0, 3.0])
    with pytest.raises(ConfigError, match="no valid actions"):
        compute_stats(small, POS, [0], [3], action_mode="minmax")
    with pytest.raises(ConfigError, match="no training episodes"):
        compute_stats(small, POS, [], [0])
    with pytest.raises(ConfigError, match="no stream 'obs/none'"):
        compute_stats(small, ObsLayout(None, ["obs/none"]), [0], [0])


def test_latent_dims_share_one_bound(small: Store, store_path: Path) -> None:
    """Kills mutants of the latent bound: every latent dim gets +/- max|latent| (or the fixed bound)."""
    small.close()
    with Store.open(store_path, mode="a") as st:
        blocks = [(rec.start, np.stack([np.full(rec.length, rec.id + 1.0), -np.arange(rec.length, dtype=float)],
                                       axis=1).astype(np.float32)) for rec in st.episodes()]
        st.write_derived_stream("latent/x", [2], "float32", {"vae_checkpoint": "t"}, blocks)
    st = Store.open(store_path)
    lay = ObsLayout("latent/x", ["obs/pos"])
    s = compute_stats(st, lay, [0, 1], [0], widen=0.0)
    np.testing.assert_allclose(s.obs_min[:2], [-5.0, -5.0])
    np.testing.assert_allclose(s.obs_max[:2], [5.0, 5.0])
    np.testing.assert_allclose(s.obs_min[2:], [0.0, -2.0])  # proprio keeps its own min/max
    fixed = compute_stats(st, lay, [0, 1], [0], widen=0.0, latent_bound=7.0)
    assert fixed.obs_min[:2].tolist() == [-7.0, -7.0] and fixed.obs_max[:2].tolist() == [7.0, 7.0]


def test_constructor_checks(small: Store, store_path: Path) -> None:
    """Kills mutants of the samplers' argument checks (batch size, horizon, mix, fraction, pools)."""
    stats = compute_stats(small, POS, [0, 1], [0, 1])
    with pytest.raises(ConfigError, match="batch_size must be >= 1, got 0"):
        FrameSampler(str(store_path), [0], "obs/agentview_image", batch_size=0)
    FrameSampler(str(store_path), [0], "obs/agentview_image", batch_size=1)
    with pytest.raises(ConfigError, match="no episodes selected"):
        FrameSampler(str(store_path), [], "obs/agentview_image", batch_size=1)
    with pytest.raises(ConfigError, match="horizon must be >= 2"):
        WindowSampler(str(store_path), [0], POS, stats, horizon=1, batch_size=2)
    WindowSampler(str(store_path), [0], POS, stats, horizon=2, batch_size=2)
    with pytest.raises(ConfigError, match="mix must be exact or bernoulli, got 'half'"):
        TransitionSampler(str(store_path), [0], [2], POS, stats, batch_size=4, mix="half")
    for bad in (-0.1, 1.1):
        with pytest.raises(ConfigError, match="optimal_fraction must be in"):
            TransitionSampler(str(store_path), [0], [2], POS, stats, batch_size=4, optimal_fraction=bad)
    with pytest.raises(ConfigError, match="the suboptimal pool has no action-labelled"):
        TransitionSampler(str(store_path), [0], [3], POS, stats, batch_size=4, optimal_fraction=0.5)
    with pytest.raises(ConfigError, match="the optimal pool has no"):
        TransitionSampler(str(store_path), [3], [2], POS, stats, batch_size=4, optimal_fraction=0.5)
    with pytest.raises(ConfigError, match="must not include a latent stream"):
        ChunkSampler(str(store_path), [0], None, ObsLayout("obs/pos", []), stats, horizon=2, batch_size=2)


def test_transition_pools_and_pure_mixes(small: Store, store_path: Path) -> None:
    """Kills mutants of the pools (n - 1 valid steps per episode) and of fractions 0 and 1 (one
    pool only, the other may be empty)."""
    stats = compute_stats(small, POS, [0, 1], [0, 1])
    t = TransitionSampler(str(store_path), [0, 1], [2], POS, stats, batch_size=6, optimal_fraction=0.5)
    assert t.counts() == {"optimal": 4 + 5, "suboptimal": 3}
    only_opt = TransitionSampler(str(store_path), [0, 1], [], POS, stats, batch_size=6, optimal_fraction=1.0)
    b = only_opt.sample(np.random.default_rng(0))
    assert b["optimal"].all() and b["s"].shape == (6, 2) and b["action"].shape == (6, 2)
    only_sub = TransitionSampler(str(store_path), [], [2], POS, stats, batch_size=5, optimal_fraction=0.0)
    b = only_sub.sample(np.random.default_rng(0))
    assert not b["optimal"].any() and b["s"].shape == (5, 2)
    # s and s_next are consecutive steps of one episode (obs/pos dim 1 is the step, scaled)
    step = (b["s_next"][:, 1] - b["s"][:, 1]).numpy()
    np.testing.assert_allclose(step, step[0], rtol=1e-5)
    np.testing.assert_array_less(0, step)


def test_frame_sampler_scales_to_unit_range_and_pickles(small: Store, store_path: Path) -> None:
    """Kills mutants of the frame scaling (x / 127.5 - 1), the channel order, and of
    ``__getstate__`` (a pickled sampler must not carry the open store)."""
    fs = FrameSampler(str(store_path), [2], "obs/agentview_image", batch_size=3)
    assert len(fs) == 4
    x = fs.sample(np.random.default_rng(0))["image"]
    assert x.shape == (3, 3, 4, 4)
    np.testing.assert_allclose(x.numpy(), 20 / 127.5 - 1, rtol=1e-6)
    clone = pickle.loads(pickle.dumps(fs))
    assert clone._store is None and fs._store is not None
    np.testing.assert_allclose(clone.sample(np.random.default_rng(0))["image"].numpy(), x.numpy())
    it = iter(fs)
    assert next(it)["image"].shape == (3, 3, 4, 4)


def test_window_and_chunk_iterators_yield_batches(small: Store, store_path: Path) -> None:
    """Kills mutants of the ``__iter__`` loops and of the state-space chunk (no image)."""
    stats = compute_stats(small, POS, [0, 1], [0, 1])
    w = next(iter(WindowSampler(str(store_path), [0, 1], POS, stats, horizon=3, batch_size=4, seed=1)))
    assert w["future"].shape == (4, 2, 2) and w["episode"].tolist() and set(w["episode"].tolist()) <= {0, 1}
    c = next(iter(ChunkSampler(str(store_path), [0, 2], None, POS, stats, horizon=3, batch_size=4, seed=1)))
    assert "image" not in c and c["action"].shape == (4, 3, 2) and c["proprio"].shape == (4, 2)
    tr = next(iter(TransitionSampler(str(store_path), [0, 1], [2], POS, stats, batch_size=4, seed=1)))
    assert int(tr["optimal"].sum()) == 2


def test_each_rank_gets_its_own_stride_of_the_items(monkeypatch: pytest.MonkeyPatch) -> None:
    """Kills ``x__shard__mutmut_4`` (a rank's share replaced): under DDP rank r of w samples only
    items r, r + w, ...; a rank left without items is a one-line error."""
    import ldp_data.samplers as S

    items = np.arange(10)
    monkeypatch.setattr(S, "_rank_world", lambda: (1, 3))
    np.testing.assert_array_equal(S._shard(items), [1, 4, 7])
    monkeypatch.setattr(S, "_rank_world", lambda: (0, 1))
    assert S._shard(items) is items
    monkeypatch.setattr(S, "_rank_world", lambda: (2, 3))
    with pytest.raises(ConfigError, match=r"rank 2: no data \(only 2 items for 3 ranks\)"):
        S._shard(np.arange(2))


def test_chunk_sampler_errors_name_the_sampler(small: Store, store_path: Path) -> None:
    """Kills ``ChunkSampler.__init__`` mutants 11, 75, 76 (the error texts): each says which sampler
    refused and why, in these words."""
    stats = compute_stats(small, POS, [0, 1], [0, 1])
    with pytest.raises(ConfigError, match=r"^ChunkSampler: the proprio layout must not include a latent stream$"):
        ChunkSampler(str(store_path), [0], None, ObsLayout("obs/pos", []), stats, horizon=2, batch_size=2)
    with pytest.raises(ConfigError, match=r"^ChunkSampler: the selected episodes have no valid actions$"):
        ChunkSampler(str(store_path), [3], None, POS, stats, horizon=2, batch_size=2)
