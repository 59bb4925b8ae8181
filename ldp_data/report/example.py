"""A synthetic store with the three LDP roles, for the report's example, tests and benchmark.

Expert demos reach cubes placed in the middle of the table and lift them; action-free demos
(optimal, actions hidden) also reach cubes placed further left; suboptimal episodes wander to
the right and fail. Each episode has an end-effector position, an object pose, 7 joint
positions, 7-D actions in [-1, 1], a camera and optionally a small latent stream.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np

from ldp_data.episode import Episode, StreamInfo
from ldp_data.store import Store
from ldp_data.testing.synthetic import render_frames

JOINTS = [f"panda_joint{i}" for i in range(1, 8)]


def example_episode(kind: str, idx: int, length: int, image_size: int, rng: np.random.Generator,
                    latent_dim: int = 0) -> Episode:
    """One synthetic episode of role ``kind`` (``expert``, ``action-free`` or ``suboptimal``)."""
    t = length
    s = np.linspace(0.0, 1.0, t)
    if kind == "action-free":
        cube0 = np.array([rng.uniform(-0.16, -0.06), rng.uniform(-0.06, 0.06), 0.82])
    else:
        cube0 = np.array([rng.uniform(-0.05, 0.05), rng.uniform(-0.05, 0.05), 0.82])
    eef0 = np.array([rng.uniform(-0.1, 0.1), rng.uniform(-0.1, 0.1), 1.0])
    reach = np.clip(s / 0.45, 0, 1)[:, None]
    smooth = reach * reach * (3 - 2 * reach)
    target = cube0 + [0, 0, 0.02]
    if kind == "suboptimal":  # misses: heads right of the cube, never lifts it
        target = target + [rng.uniform(0.08, 0.16), rng.uniform(-0.05, 0.05), rng.uniform(0.0, 0.05)]
    eef = eef0 + smooth * (target - eef0)
    lift = np.clip((s - 0.6) / 0.4, 0, 1)[:, None]
    cube = np.repeat(cube0[None], t, axis=0)
    if kind != "suboptimal":
        eef = eef + lift * np.array([0, 0, 0.15])
        cube[:, 2] += lift[:, 0] * 0.15
    eef = eef + rng.normal(0, 2e-4, eef.shape)  # sensor noise: no two steps identical
    grip = np.where(s < 0.5, 0.04, 0.01)
    grip = np.stack([grip, -grip], axis=1)
    joints = np.concatenate([eef * [2.0, 2.0, 1.5], np.sin(eef[:, :2] * 5), eef[:, 2:] - 1.0,
                             grip[:, :1] * 10], axis=1) + rng.normal(0, 1e-3, (t, 7))
    vel = np.diff(eef, axis=0, append=eef[-1:]) * 20
    action = np.clip(np.concatenate([vel * 4, np.zeros((t, 3)), np.where(s < 0.5, -1.0, 1.0)[:, None]], axis=1), -1, 1)
    traj = {"eef": eef, "cube": cube, "grip": grip}
    streams: dict[str, np.ndarray] = {
        "obs/robot0_eef_pos": eef.astype(np.float32),
        "obs/object": np.concatenate([cube, np.tile([0, 0, 0, 1.0], (t, 1)), cube - eef], axis=1).astype(np.float32),
        "obs/robot0_joint_pos": joints.astype(np.float32),
        "action": action.astype(np.float32),
    }
    if image_size:
        streams["obs/agentview_image"] = render_frames(traj, image_size, "agent", seed=idx)
    if latent_dim:
        basis = np.random.default_rng(99).normal(size=(6, latent_dim))
        feat = np.concatenate([eef, cube - eef], axis=1) * 10
        streams["latent/vae"] = (feat @ basis + rng.normal(0, 0.05, (t, latent_dim))).astype(np.float32)
    success = kind != "suboptimal"
    return Episode(streams=streams, source_kind="synthetic", source_uri="example", source_key=f"{kind}/{idx}",
                   task="Lift", optimal=success, success=success, tags=[kind],
                   actions_hidden=kind == "action-free",
                   stream_info={"obs/robot0_joint_pos": StreamInfo(names=JOINTS, units="rad"),
                                "action": StreamInfo(names=["dx", "dy", "dz", "droll", "dpitch", "dyaw", "grip"])})


def write_example_store(path: str | Path, *, expert: int = 6, action_free: int = 10, suboptimal: int = 10,
                        length: int = 40, image_size: int = 32, latent_dim: int = 8, seed: int = 0,
                        plant_outliers: bool = False, on_episode: Callable[[int], None] | None = None) -> Path:
    """Write a store at ``path`` with ``expert`` + ``action_free`` + ``suboptimal`` episodes.

    ``plant_outliers`` spoils a few: a one-frame glitch (the first expert), a NaN (the first action-free
    episode), a stalled camera and out-of-range actions (the first two suboptimal ones) and a
    very long episode (the last one)."""
    rng = np.random.default_rng(seed)
    kinds = ["expert"] * expert + ["action-free"] * action_free + ["suboptimal"] * suboptimal
    spoil = {0: "jump", expert: "nan", expert + action_free: "frozen", expert + action_free + 1: "range",
             len(kinds) - 1: "long"} if plant_outliers else {}
    with Store.create(path) as st, st.operation("example", args={"episodes": len(kinds)}):
        for i, kind in enumerate(kinds):
            n = int(length + rng.integers(-length // 8, length // 8 + 1)) if length >= 16 else length
            n = n * 6 if spoil.get(i) == "long" else n
            ep = example_episode(kind, i, n, image_size, rng, latent_dim)
            what = spoil.get(i)
            if what == "jump":
                ep.streams["obs/robot0_eef_pos"][n // 3, 1] += 0.3  # a one-frame tracking glitch
            elif what == "nan":
                ep.streams["obs/robot0_joint_pos"][n // 2, 0] = np.nan
            elif what == "frozen" and "obs/agentview_image" in ep.streams:
                ep.streams["obs/agentview_image"][2 : n // 2] = ep.streams["obs/agentview_image"][2]
            elif what == "range":
                ep.streams["action"][3:6, 2] = 1.8
            st.append_episode(ep)
            if on_episode:
                on_episode(i)
    return Path(path)


if __name__ == "__main__":
    import sys

    if len(sys.argv) != 2:
        sys.exit("usage: python -m ldp_data.report.example STORE   (writes the example store, outliers planted)")
    write_example_store(sys.argv[1], expert=8, action_free=16, suboptimal=16, length=60, image_size=48,
                        plant_outliers=True)
