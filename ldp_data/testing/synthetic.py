"""Smooth synthetic tabletop scenes and robomimic-format files built from them.

The frames look like low-resolution renders — a shaded table, a lit background, a gripper that
moves smoothly toward a cube and lifts it — so compression and access figures resemble real
image datasets (consecutive frames alike, most pixels smooth), unlike random noise or constants.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path

import h5py
import numpy as np

LIFT_ENV_ARGS = {
    "env_name": "Lift",
    "type": 1,
    "env_version": "1.5.1",
    "env_kwargs": {"robots": ["Panda"], "control_freq": 20, "camera_names": ["agentview", "robot0_eye_in_hand"]},
}


def _trajectory(t: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """A reach-grasp-lift trajectory of ``t`` steps: eef and cube positions, gripper opening."""
    cube0 = np.array([rng.uniform(-0.08, 0.08), rng.uniform(-0.08, 0.08), 0.82])
    eef0 = np.array([rng.uniform(-0.15, 0.15), rng.uniform(-0.15, 0.15), 1.0])
    s = np.linspace(0.0, 1.0, t)
    reach = np.clip(s / 0.45, 0, 1)[:, None]
    smooth = reach * reach * (3 - 2 * reach)
    eef = eef0 + smooth * (cube0 + [0, 0, 0.02] - eef0)
    lift = np.clip((s - 0.6) / 0.4, 0, 1)[:, None]
    eef = eef + lift * np.array([0, 0, 0.15])
    cube = np.repeat(cube0[None], t, axis=0)
    cube[:, 2] += (lift[:, 0] * 0.15)
    grip = np.where(s < 0.5, 0.04, 0.01)
    grip = np.stack([grip, -grip], axis=1)
    return {"eef": eef, "cube": cube, "grip": grip}


def render_frames(traj: dict[str, np.ndarray], size: int, view: str, seed: int = 0) -> np.ndarray:
    """Render ``(T, size, size, 3)`` uint8 frames of the scene from ``view`` ('agent' or 'wrist')."""
    t = traj["eef"].shape[0]
    yy, xx = np.mgrid[0:size, 0:size].astype(np.float32) / size
    rng = np.random.default_rng(seed)
    tint = rng.uniform(0.9, 1.1, size=3).astype(np.float32)
    frames = np.empty((t, size, size, 3), dtype=np.uint8)
    base = np.empty((size, size, 3), dtype=np.float32)
    horizon = 0.42 if view == "agent" else 0.15
    table = yy > horizon
    base[..., 0] = np.where(table, 150 + 60 * yy, 90 + 80 * (1 - yy))
    base[..., 1] = np.where(table, 110 + 50 * yy, 100 + 70 * (1 - yy))
    base[..., 2] = np.where(table, 70 + 30 * yy, 140 + 60 * (1 - yy))
    base += 6 * np.sin(xx * 23.0)[..., None] * table[..., None]
    base *= tint
    for i in range(t):
        img = base.copy()
        if view == "agent":
            cx, cy = 0.5 + 2.2 * traj["cube"][i, 0], 0.75 - 1.6 * (traj["cube"][i, 2] - 0.82) + 1.0 * traj["cube"][i, 1]
            ex, ey = 0.5 + 2.2 * traj["eef"][i, 0], 0.75 - 1.6 * (traj["eef"][i, 2] - 0.82) + 1.0 * traj["eef"][i, 1]
            half = 0.05
        else:
            rel = traj["cube"][i] - traj["eef"][i]
            cx, cy = 0.5 + 2.5 * rel[0], 0.55 + 2.5 * rel[1]
            ex, ey = 0.5, -0.2
            half = float(np.clip(0.04 / max(abs(rel[2]) + 0.05, 0.05), 0.03, 0.4))
        # shadow, then the cube (red, shaded), then the gripper (grey, with fingers)
        shadow = np.exp(-(((xx - cx) ** 2 + (yy - cy - half) ** 2) / (2 * (1.4 * half) ** 2)))
        img *= (1 - 0.35 * shadow)[..., None]
        cube = (np.abs(xx - cx) < half) & (np.abs(yy - cy) < half)
        shade = 0.75 + 0.25 * (1 - (yy - cy + half) / (2 * half))
        img[cube] = np.stack([200 * shade, 40 * shade, 35 * shade], axis=-1)[cube]
        arm = (np.abs(xx - ex) < 0.03) & (yy < ey)
        img[arm] = (175, 178, 182)
        w = 0.04 + 0.6 * abs(float(traj["grip"][i, 0]))
        fingers = ((np.abs(xx - (ex - w)) < 0.012) | (np.abs(xx - (ex + w)) < 0.012)) & (yy < ey + 0.06) & (yy > ey - 0.02)
        img[fingers] = (120, 122, 128)
        frames[i] = np.clip(img, 0, 255).astype(np.uint8)
    return frames


def write_robomimic(
    path: str | Path,
    *,
    n_demos: int = 4,
    length: int | Sequence[int] = 20,
    image_size: int = 84,
    cameras: Sequence[str] = ("agentview", "robot0_eye_in_hand"),
    first_index: int = 0,
    skip: Sequence[int] = (),
    masks: dict[str, Sequence[int]] | None = None,
    seed: int = 0,
    with_next_obs: bool = True,
    success: Sequence[bool] | None = None,
) -> Path:
    """Write a robomimic-format HDF5 file with image and low-dim obs; returns the path.

    Demo numbers run from ``first_index`` (0 or 1), leaving out the numbers in ``skip``
    (gaps). ``masks`` maps a filter key to demo *numbers*. ``success`` writes a per-demo
    ``success`` attribute (as rollout collectors do).
    """
    path = Path(path)
    rng = np.random.default_rng(seed)
    numbers = [k for k in range(first_index, first_index + n_demos + len(skip)) if k not in set(skip)][:n_demos]
    lengths = [length] * n_demos if isinstance(length, int) else list(length)
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        data.attrs["env_args"] = json.dumps(LIFT_ENV_ARGS)
        total = 0
        for j, k in enumerate(numbers):
            t = lengths[j]
            traj = _trajectory(t + 1, rng)
            g = data.create_group(f"demo_{k}")
            g.attrs["num_samples"] = t
            g.attrs["model_file"] = "<mujoco model='synthetic'/>"
            if success is not None:
                g.attrs["success"] = bool(success[j])
            obs = {
                "robot0_eef_pos": traj["eef"].astype(np.float64),
                "robot0_eef_quat": np.tile([0.0, 1.0, 0.0, 0.0], (t + 1, 1)),
                "robot0_gripper_qpos": traj["grip"].astype(np.float64),
                "object": np.concatenate([traj["cube"], np.tile([0, 0, 0, 1.0], (t + 1, 1)),
                                          traj["cube"] - traj["eef"]], axis=1),
            }
            for cam in cameras:
                obs[f"{cam}_image"] = render_frames(traj, image_size, "wrist" if "hand" in cam else "agent", seed=k)
            for key, arr in obs.items():
                g.create_dataset(f"obs/{key}", data=arr[:t])
                if with_next_obs:
                    g.create_dataset(f"next_obs/{key}", data=arr[1 : t + 1])
            vel = np.diff(traj["eef"], axis=0) * 20
            actions = np.concatenate([np.clip(vel / 0.5, -1, 1), np.zeros((t, 3)),
                                      np.where(traj["grip"][:t, :1] > 0.02, -1.0, 1.0)], axis=1)
            g.create_dataset("actions", data=actions)
            g.create_dataset("rewards", data=np.r_[np.zeros(t - 1), 1.0])
            g.create_dataset("dones", data=np.r_[np.zeros(t - 1, dtype=np.int64), 1])
            g.create_dataset("states", data=rng.standard_normal((t, 32)))
            total += t
        data.attrs["total"] = total
        if masks:
            for key, members in masks.items():
                f.create_dataset(f"mask/{key}", data=np.array([f"demo_{m}" for m in members], dtype="S"))
    return path
