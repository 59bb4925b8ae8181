"""Recipes and samplers: each model gets exactly its data."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

from ldp_data.curation import LabelChange, label, split_paper
from ldp_data.episode import Episode
from ldp_data.errors import ConfigError
from ldp_data.recipes import Recipe, resolve
from ldp_data.samplers import FrameSampler, ObsLayout, TransitionSampler, WindowSampler, compute_stats
from ldp_data.store import Store

LATENT = "latent/agentview"


def _episode(eid: int, n: int, optimal: bool, rng: np.random.Generator) -> Episode:
    # obs/pos encodes (episode, step) so a sample can be traced back to where it came from
    t = np.arange(n, dtype=np.float32)
    pos = np.stack([np.full(n, eid, np.float32), t, np.zeros(n, np.float32)], axis=1)
    action = np.stack([np.full(n, eid, np.float32), t], axis=1) / 100.0
    action[-1] = np.nan  # a final observation without an action
    return Episode(
        streams={"obs/agentview_image": rng.integers(0, 256, (n, 8, 8, 3), dtype=np.uint8), "obs/pos": pos,
                 "action": action},
        source_kind="test", source_uri="t", source_key=f"ep{eid}", optimal=optimal, terminal_obs=True)


@pytest.fixture
def store(store_path: Path) -> Store:
    """ids 0-9 optimal (lengths 12..21), 10-19 failures (lengths 8..17); latents = 1000*id + t."""
    rng = np.random.default_rng(0)
    with Store.create(store_path) as st, st.operation("test"):
        for i in range(10):
            st.append_episode(_episode(i, 12 + i, True, rng))
        for i in range(10, 20):
            st.append_episode(_episode(i, 8 + i - 10, False, rng))
        split_paper(st, "paper", expert=4, action_free=4, suboptimal=8, val=2, seed=0)
        label(st, "split:paper=action_free", LabelChange(strip_actions=True))
        blocks = []
        for rec in st.episodes():
            z = (1000 * rec.id + np.arange(rec.length, dtype=np.float32))[:, None].repeat(4, axis=1)
            blocks.append((rec.start, z))
        st.write_derived_stream(LATENT, [4], "float32", {"vae_checkpoint": "test"}, blocks)
    return Store.open(store_path)


def recipe(store_path: Path, **kw: object) -> Recipe:
    base: dict = {"name": "t", "store": str(store_path), "split": "paper",
                  "data": {"image_key": "obs/agentview_image", "proprio_keys": ["obs/pos"], "image_size": 8},
                  "planner": {"parts": ["expert", "action_free"]},
                  "idm": {"parts": ["expert", "suboptimal"]}}
    for k, v in kw.items():
        base[k] = v
    return Recipe.model_validate(base)


LAYOUT = ObsLayout(latent_key=LATENT, proprio_keys=["obs/pos"])


def test_resolve_roles(store: Store, store_path: Path) -> None:
    r = resolve(recipe(store_path), store)
    split = {rec.id: rec.splits.get("paper") for rec in store.episodes()}
    assert {split[i] for i in r.planner} == {"expert", "action_free"}
    assert all(store.episode(i).optimal for i in r.planner)
    assert {split[i] for i in r.idm_optimal} == {"expert"} and {split[i] for i in r.idm_suboptimal} == {"suboptimal"}
    assert all(store.episode(i).has_actions for i in r.idm_optimal + r.idm_suboptimal)
    assert {split[i] for i in r.val} == {"val"} and not set(r.val) & set(r.vae)
    assert len(r.vae) == 16  # every part but val, expert + action-free + suboptimal images


def test_planner_never_gets_suboptimal_unless_asked(store: Store, store_path: Path) -> None:
    with pytest.raises(ConfigError, match="planner.where selects 8 non-optimal"):
        resolve(recipe(store_path, planner={"where": "", "parts": ["expert", "suboptimal"]}), store)
    r = resolve(recipe(store_path, planner={"parts": ["expert", "suboptimal"], "include_suboptimal": True}), store)
    assert any(store.episode(i).optimal is False for i in r.planner)


def test_idm_exact_ratio_never_action_free(store: Store, store_path: Path) -> None:
    r = resolve(recipe(store_path), store)
    stats = compute_stats(store, LAYOUT, r.planner, r.idm_optimal, widen=0.0)
    s = TransitionSampler(str(store_path), r.idm_optimal, r.idm_suboptimal, LAYOUT, stats, batch_size=37,
                          optimal_fraction=0.5, seed=1)
    allowed = set(r.idm_optimal) | set(r.idm_suboptimal)
    it = iter(s)
    for _ in range(50):
        b = next(it)
        assert int(b["optimal"].sum()) == 18  # round(37 * 0.5), in every batch
        raw_s = b["s"].numpy() * 0 + b["s"].numpy()
        # undo the normalisation of the proprio dims to recover (episode, step)
        lo, hi = stats.obs_min[4:], stats.obs_max[4:]
        pos = (raw_s[:, 4:] + 1) / 2 * (hi - lo) + lo
        nxt = (b["s_next"].numpy()[:, 4:] + 1) / 2 * (hi - lo) + lo
        eps = np.rint(pos[:, 0]).astype(int)
        assert set(eps) <= allowed
        np.testing.assert_allclose(nxt[:, 1] - pos[:, 1], 1.0, atol=1e-3)  # s_next is the next step
        lengths = {i: store.episode(i).length for i in allowed}
        assert all(pos[k, 1] < lengths[e] - 1.5 for k, e in enumerate(eps))  # never the final obs
        opt_mask = b["optimal"].numpy()
        assert all(store.episode(e).optimal for e in eps[opt_mask])
        assert not any(store.episode(e).optimal for e in eps[~opt_mask])


def test_idm_bernoulli_mix_is_only_right_on_average(store: Store, store_path: Path) -> None:
    r = resolve(recipe(store_path), store)
    stats = compute_stats(store, LAYOUT, r.planner, r.idm_optimal)
    s = TransitionSampler(str(store_path), r.idm_optimal, r.idm_suboptimal, LAYOUT, stats, batch_size=64,
                          mix="bernoulli", seed=2)
    it = iter(s)
    counts = [int(next(it)["optimal"].sum()) for _ in range(200)]
    assert len(set(counts)) > 3 and abs(np.mean(counts) - 32) < 2


def test_windows_pad_at_the_end(store: Store, store_path: Path) -> None:
    r = resolve(recipe(store_path), store)
    stats = compute_stats(store, LAYOUT, r.planner, r.idm_optimal, widen=0.0, latent_bound=100000.0)
    w = WindowSampler(str(store_path), r.planner, LAYOUT, stats, horizon=9, batch_size=256, seed=0)
    b = w.sample(np.random.default_rng(0))
    assert b["obs"].shape == (256, 7) and b["future"].shape == (256, 8, 7) and b["pad_mask"].shape == (256, 8)
    lat = lambda x: (x[..., 0].numpy() + 1) / 2 * 200000 - 100000  # noqa: E731
    cur, fut = lat(b["obs"]), lat(b["future"])
    for k in range(256):
        ep = int(b["episode"][k])
        t = round(cur[k] - 1000 * ep)
        n = store.episode(ep).length
        want = np.minimum(t + np.arange(1, 9), n - 1) + 1000 * ep
        np.testing.assert_allclose(fut[k], want, atol=0.05)
        assert b["pad_mask"][k].tolist() == (t + np.arange(1, 9) > n - 1).tolist()
    assert bool(b["pad_mask"].any()) and not bool(b["pad_mask"].all())


def test_normalisation_ignores_validation_episodes(store: Store, store_path: Path) -> None:
    r = resolve(recipe(store_path), store)
    stats = compute_stats(store, LAYOUT, r.planner, r.idm_optimal, widen=0.0)
    seen = {int(i) for i in r.planner}
    assert not seen & set(r.val)
    # dim 4 of the vector is the episode number: its max is the largest *training* planner episode
    assert stats.obs_max[4] == max(seen) and stats.obs_min[4] == min(seen)
    with_val = compute_stats(store, LAYOUT, list(seen | set(r.val)), r.idm_optimal, widen=0.0)
    assert with_val.obs_max[4] == max(seen | set(r.val))
    widened = compute_stats(store, LAYOUT, r.planner, r.idm_optimal, widen=0.1)
    assert widened.obs_max[5] == pytest.approx(stats.obs_max[5] * 1.1)


def test_frame_sampler_in_a_dataloader_worker(store: Store, store_path: Path) -> None:
    r = resolve(recipe(store_path), store)
    fs = FrameSampler(str(store_path), r.vae, "obs/agentview_image", batch_size=5, seed=0)
    loader = torch.utils.data.DataLoader(fs, batch_size=None, num_workers=1)
    b = next(iter(loader))["image"]
    assert b.shape == (5, 3, 8, 8) and b.dtype == torch.float32
    assert float(b.min()) >= -1 and float(b.max()) <= 1 and float(b.std()) > 0.1


@pytest.mark.parametrize(
    "change,field",
    [
        ({"colour": "red"}, "colour"),
        ({"planner": {"where": "tag:nothing"}}, "planner: the selection is empty"),
        ({"data": {"image_key": "obs/wrist_image", "proprio_keys": ["obs/pos"], "image_size": 8}}, "data.image_key"),
        ({"data": {"image_key": "obs/agentview_image", "proprio_keys": ["obs/joint"], "image_size": 8}}, "data.proprio_keys"),
        ({"data": {"image_key": "obs/agentview_image", "proprio_keys": ["obs/pos"], "image_size": 64}}, "data.image_size"),
        ({"horizons": {"window": 25, "action": 4}}, "horizons.window: 25 is longer than every planner episode"),
        ({"horizons": {"window": 8, "action": 4}}, "divisible by 4"),
        ({"split": "nosuch"}, "split"),
        ({"idm": {"parts": ["expert"], "optimal_fraction": 0.5}}, "idm.optimal_fraction"),
    ],
)
def test_bad_recipes_fail_before_training(store: Store, store_path: Path, tmp_path: Path, change: dict,
                                          field: str) -> None:
    base = recipe(store_path).model_dump(mode="json")
    base.update(change)
    path = tmp_path / "r.yaml"
    path.write_text(yaml.safe_dump(base))
    with pytest.raises(ConfigError, match=field.replace("(", r"\(")) as err:
        resolve(Recipe.load(path), store)
    assert "\n" not in str(err.value)
