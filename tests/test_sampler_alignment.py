"""Every sample traced back to the store: IDM transitions carry the action of their own
(s, s') pair, action-free episodes are refused, and Diffusion Policy chunks line up image,
proprio and actions at t and pad past the last valid action.

The fixture store (from ``test_samplers``) encodes (episode, step) in ``obs/pos`` and in the
action, so a sample can be checked against where it came from.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from ldp_data.errors import ConfigError
from ldp_data.recipes import resolve
from ldp_data.samplers import ChunkSampler, ObsLayout, TransitionSampler, compute_stats
from ldp_data.store import Store

from .test_samplers import LAYOUT, recipe, store  # noqa: F401 - the fixture

POS = ObsLayout(latent_key=None, proprio_keys=["obs/pos"])


def _unnorm(x: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    return (x + 1) / 2 * (hi - lo) + lo


def test_idm_action_belongs_to_its_pair(store: Store, store_path: Path) -> None:  # noqa: F811
    r = resolve(recipe(store_path), store)
    stats = compute_stats(store, LAYOUT, r.planner, r.idm_optimal, widen=0.0)
    s = TransitionSampler(str(store_path), r.idm_optimal, r.idm_suboptimal, LAYOUT, stats, batch_size=64, seed=3)
    lo, hi = stats.obs_min[4:], stats.obs_max[4:]
    a_lo, a_hi = stats.action_min, stats.action_max
    rng = np.random.default_rng(0)
    for _ in range(20):
        b = s.sample(rng)
        pos = _unnorm(b["s"].numpy()[:, 4:], lo, hi)
        nxt = _unnorm(b["s_next"].numpy()[:, 4:], lo, hi)
        act = _unnorm(b["action"].numpy(), a_lo, a_hi) * 100  # the action of step t is (episode, t) / 100
        np.testing.assert_allclose(act[:, 0], pos[:, 0], atol=1e-3)  # the same episode as s ...
        np.testing.assert_allclose(act[:, 1], pos[:, 1], atol=1e-3)  # ... and the step of s, not of s'
        np.testing.assert_allclose(nxt[:, :2], pos[:, :2] + [0, 1], atol=1e-3)  # s' is step t + 1 of it
        lat = b["s"].numpy()[:, 0]  # the latent (1000 * id + t) agrees with obs/pos too
        np.testing.assert_allclose(_unnorm(lat, stats.obs_min[0], stats.obs_max[0]),
                                   1000 * pos[:, 0] + pos[:, 1], atol=0.5)


def test_idm_refuses_action_free_episodes(store: Store, store_path: Path) -> None:  # noqa: F811
    r = resolve(recipe(store_path), store)
    stats = compute_stats(store, LAYOUT, r.planner, r.idm_optimal, widen=0.0)
    action_free = [rec.id for rec in store.episodes("split:paper=action_free")]
    assert action_free and all(not store.episode(i).has_actions for i in action_free)
    with pytest.raises(ConfigError, match="optimal pool has no action-labelled transitions"):
        TransitionSampler(str(store_path), action_free, r.idm_suboptimal, LAYOUT, stats, batch_size=8)
    # mixed in with labelled episodes, they are never drawn
    s = TransitionSampler(str(store_path), action_free + r.idm_optimal, r.idm_suboptimal, LAYOUT, stats,
                          batch_size=256, seed=0)
    assert s.counts()["optimal"] == sum(store.episode(i).length - 1 for i in r.idm_optimal)
    lo, hi = stats.obs_min[4:], stats.obs_max[4:]
    b = s.sample(np.random.default_rng(1))
    eps = np.rint(_unnorm(b["s"].numpy()[:, 4], lo[0], hi[0])).astype(int)
    assert not set(eps.tolist()) & set(action_free)


def test_dp_chunks_line_up_and_pad_at_the_end(store: Store, store_path: Path) -> None:  # noqa: F811
    r = resolve(recipe(store_path), store)
    episodes = r.idm_optimal + r.idm_suboptimal
    stats = compute_stats(store, POS, episodes, episodes, widen=0.0)
    horizon = 6
    cs = ChunkSampler(str(store_path), episodes, "obs/agentview_image", POS, stats, horizon=horizon,
                      batch_size=128, seed=0)
    b = cs.sample(np.random.default_rng(0))
    assert b["image"].shape == (128, 3, 8, 8) and b["action"].shape == (128, horizon, 2)
    pos = np.rint(_unnorm(b["proprio"].numpy(), stats.obs_min, stats.obs_max)).astype(int)
    act = _unnorm(b["action"].numpy(), stats.action_min, stats.action_max) * 100
    pad = b["pad_mask"].numpy()
    for k in range(128):
        ep, t = int(pos[k, 0]), int(pos[k, 1])
        rec = store.episode(ep)
        assert ep in episodes and rec.has_actions
        last = rec.length - 2  # the final observation of each fixture episode has no action
        assert t <= last  # a chunk starts at a valid action only
        frame = store.read_frame("obs/agentview_image", rec.start + t)  # the image of step t, in [-1, 1]
        np.testing.assert_allclose((b["image"][k].permute(1, 2, 0).numpy() + 1) * 127.5, frame, atol=1e-3)
        want_steps = np.minimum(t + np.arange(horizon), last)
        np.testing.assert_allclose(act[k, :, 0], ep, atol=1e-3)
        np.testing.assert_allclose(act[k, :, 1], want_steps, atol=1e-3)  # a_t .. a_{t+h-1}, last one repeated
        assert pad[k].tolist() == (t + np.arange(horizon) > last).tolist()
    assert pad.any() and not pad.all() and not pad[:, 0].any()


def test_dp_chunks_refuse_action_free_episodes(store: Store, store_path: Path) -> None:  # noqa: F811
    action_free = [rec.id for rec in store.episodes("split:paper=action_free")]
    stats = compute_stats(store, POS, action_free, [], widen=0.0)
    with pytest.raises(ConfigError, match="no valid actions"):
        ChunkSampler(str(store_path), action_free, "obs/agentview_image", POS, stats, horizon=4, batch_size=4)
