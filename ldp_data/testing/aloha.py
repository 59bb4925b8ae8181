"""Small ACT/ALOHA-format episode files for tests and benchmarks (sim raw and real compressed).

The frames are smooth synthetic scenes (a shaded background with a moving bright square), so
JPEG sizes and resize results resemble camera images rather than noise. The real-robot layout
follows the act-plus-plus recorder: each frame is JPEG-encoded (quality 50) the way
``cv2.imencode`` does it — the array's channels are taken as BGR — the encoded rows are
zero-padded to a common length, and ``/compress_len`` holds the true lengths, one row per camera
in *recording* order (which need not be the alphabetical order HDF5 lists the cameras in).
"""

from __future__ import annotations

import io
from collections.abc import Sequence
from pathlib import Path

import h5py
import numpy as np
from PIL import Image


def synthetic_frames(t: int, h: int, w: int, seed: int = 0) -> np.ndarray:
    """``(t, h, w, 3)`` uint8 frames: a colour gradient with a square moving across it."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    base = np.stack([xx / max(w - 1, 1), yy / max(h - 1, 1), 0.5 + 0.0 * xx], axis=-1)
    tint = rng.uniform(0.3, 0.9, size=3).astype(np.float32)
    out = np.empty((t, h, w, 3), np.uint8)
    side = max(2, min(h, w) // 5)
    for i in range(t):
        f = base * tint
        cx = int((w - side) * (0.5 + 0.45 * np.sin(0.2 * i + seed)))
        cy = int((h - side) * (0.5 + 0.45 * np.cos(0.15 * i + seed)))
        f[cy : cy + side, cx : cx + side] = (1.0, 0.2, 0.1)
        out[i] = np.clip(f * 255.0, 0, 255).astype(np.uint8)
    return out


def jpeg_encode_like_cv2(frame: np.ndarray, quality: int = 50) -> bytes:
    """JPEG bytes as ``cv2.imencode('.jpg', frame)`` makes them (channels read as BGR)."""
    try:
        import cv2

        ok, buf = cv2.imencode(".jpg", frame, [int(cv2.IMWRITE_JPEG_QUALITY), quality])
        if not ok:
            raise RuntimeError("cv2.imencode failed")
        return buf.tobytes()
    except ImportError:
        bio = io.BytesIO()
        Image.fromarray(np.ascontiguousarray(frame[..., ::-1])).save(bio, format="JPEG", quality=quality)
        return bio.getvalue()


def write_act_episode_file(
    path: str | Path,
    *,
    length: int = 12,
    cameras: Sequence[str] = ("top",),
    size: tuple[int, int] = (48, 64),
    compress: bool = False,
    effort: bool = False,
    sim: bool = True,
    seed: int = 0,
    success: bool | None = None,
) -> dict[str, object]:
    """Write one ACT episode file; return what was written (``qpos``, ``qvel``, ``action``,
    ``effort``, ``frames`` per camera, ``jpeg`` rows per camera when compressed)."""
    rng = np.random.default_rng(seed)
    t = length
    qpos = rng.normal(0, 0.5, size=(t, 14)).astype(np.float32)
    qpos[:, [6, 13]] = rng.uniform(0, 1, size=(t, 2))
    qvel = rng.normal(0, 0.1, size=(t, 14)).astype(np.float32)
    action = (qpos + rng.normal(0, 0.01, size=(t, 14))).astype(np.float32)
    eff = rng.normal(0, 1.0, size=(t, 14)).astype(np.float32)
    frames = {c: synthetic_frames(t, size[0], size[1], seed=seed * 31 + k) for k, c in enumerate(cameras)}
    written: dict[str, object] = {"qpos": qpos, "qvel": qvel, "action": action, "frames": frames}
    with h5py.File(path, "w") as f:
        f.attrs["sim"] = sim
        if compress:
            f.attrs["compress"] = True
        if success is not None:
            f.attrs["success"] = success
        obs = f.create_group("observations")
        img = obs.create_group("images")
        if compress:
            rows = {c: [jpeg_encode_like_cv2(fr) for fr in frames[c]] for c in cameras}
            width = max(len(b) for c in cameras for b in rows[c])
            lens = np.zeros((len(cameras), t), np.int64)
            for k, c in enumerate(cameras):
                arr = np.zeros((t, width), np.uint8)
                for i, b in enumerate(rows[c]):
                    arr[i, : len(b)] = np.frombuffer(b, np.uint8)
                    lens[k, i] = len(b)
                img.create_dataset(c, data=arr, chunks=(1, width))
            f.create_dataset("compress_len", data=lens)
            written["jpeg"] = rows
        else:
            for c in cameras:
                img.create_dataset(c, data=frames[c], chunks=(1, *size, 3))
        obs.create_dataset("qpos", data=qpos)
        obs.create_dataset("qvel", data=qvel)
        if effort:
            obs.create_dataset("effort", data=eff)
            written["effort"] = eff
        f.create_dataset("action", data=action)
    return written
