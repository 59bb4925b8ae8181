"""The rollout HDF5 file (robomimic layout) with many failures: a dozen episodes of different
lengths, most of them failures, read back in order and bit for bit (``demo_10`` after
``demo_9``, every failure flagged)."""

from __future__ import annotations

from pathlib import Path

import h5py
import numpy as np

from ldp_data.episode import Episode
from ldp_data.sources.robomimic import RobomimicOptions, RobomimicSource
from ldp_data.sources.robomimic_write import RobomimicWriter


def _rollout(k: int, success: bool) -> Episode:
    rng = np.random.default_rng(k)
    n = 5 + (7 * k) % 11  # 5..15 steps, all different lengths in a row
    action = rng.uniform(-1, 1, (n, 7)).astype(np.float32)
    action[-1] = np.nan  # the terminal observation has no action
    return Episode(
        streams={"obs/agentview_image": rng.integers(0, 256, (n, 8, 8, 3), dtype=np.uint8),
                 "obs/robot0_eef_pos": rng.standard_normal((n, 3)).astype(np.float32),
                 "obs/object": np.full((n, 2), k, np.float32),  # the episode's number, to trace order
                 "action": action},
        source_kind="rollout", source_uri="sim", source_key=f"rollout/{k}", success=success,
        optimal=success, terminal_obs=True)


def test_many_failures_round_trip(tmp_path: Path) -> None:
    successes = [k in (3, 7, 11) for k in range(12)]  # 9 failures, 3 successes
    eps = [_rollout(k, s) for k, s in enumerate(successes)]
    out = tmp_path / "rollouts.hdf5"
    w = RobomimicWriter(out, {"env_name": "Lift"})
    for e in eps:
        w.add(e)
    w.close()
    with h5py.File(out, "r") as f:
        assert f["data"].attrs["total"] == sum(e.length - 1 for e in eps)
        assert sorted(f["data"].keys(), key=lambda s: int(s.split("_")[1])) == [f"demo_{k}" for k in range(12)]
    with RobomimicSource(out, RobomimicOptions(optimality="from-success")) as src:
        src.validate()
        back = list(src.iter_episodes())
    assert len(back) == 12
    assert [b.success for b in back] == successes and [b.optimal for b in back] == successes
    assert [b.source_key for b in back] == [f"data/demo_{k}" for k in range(12)]
    for k, (e, b) in enumerate(zip(eps, back, strict=True)):
        assert b.length == e.length and b.terminal_obs
        np.testing.assert_array_equal(b.streams["obs/object"][:, 0], np.full(e.length, float(k)))
        for name in ("obs/agentview_image", "obs/robot0_eef_pos"):
            np.testing.assert_array_equal(b.streams[name], e.streams[name], err_msg=name)
        np.testing.assert_array_equal(b.streams["action"][:-1], e.streams["action"][:-1])
        assert np.isnan(b.streams["action"][-1]).all()
