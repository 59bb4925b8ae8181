"""ACT / ALOHA HDF5 episodes (``episode_<N>.hdf5``, one episode per file), sim and real.

Layout read (``shared/reference/formats.md`` §2)::

    attrs: sim (bool), [compress (bool)], ...
    /observations/qpos          (T, 14)  float32/64
    /observations/qvel          (T, 14)
    /observations/effort        (T, 14)  optional (real robot)
    /observations/images/<cam>  (T, H, W, 3) uint8          raw frames, or
                                (T, L) uint8                 JPEG bytes padded with zeros
    /compress_len               (n_cams, T)                  true JPEG lengths (compressed files)
    /action                     (T, 14)

Cameras are any names under ``images/`` (``top``, ``angle``, ``cam_high``, ``cam_left_wrist``
…); ``*_depth`` cameras are skipped. Compression is detected per camera from the dataset's
shape (2-D = JPEG rows), not from the directory name; ``attrs['compress']`` is recorded. A JPEG
row is cut at its ``compress_len`` entry: the row of ``compress_len`` belonging to a camera is
the one whose lengths end every row of that camera on the JPEG end marker (files do not
record the camera order). Rows are decoded with Pillow; by default the decoded channels are
reversed, which returns the array the recorder passed to ``cv2.imencode`` (what ACT's own
loader, ``cv2.imdecode``, yields) — ``jpeg_channels="rgb"`` keeps Pillow's RGB instead.

Images are resized with :func:`~ldp_data.sources.base.resize_images` (area filter when
shrinking, bicubic when enlarging; the aspect ratio is not kept, nothing is cropped).

ACT files record no success; the files ``ldp-data generate aloha-transfer-cube`` writes add
root attributes ``success``/``max_reward`` and a ``/reward`` dataset, which are read when there.
"""

from __future__ import annotations

import io
import json
import re
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import h5py
import numpy as np
from PIL import Image

from ldp_data.episode import Episode, StreamInfo
from ldp_data.errors import ConfigError, SourceError, SourceFieldError
from ldp_data.sources.base import (
    EpisodeSource,
    open_hdf5,
    resize_filter_name,
    resize_images,
    stored_fraction_problem,
)

RATE_HZ = 50.0
JOINT_NAMES = [
    "left_waist", "left_shoulder", "left_elbow", "left_forearm_roll", "left_wrist_angle",
    "left_wrist_rotate", "left_gripper",
    "right_waist", "right_shoulder", "right_elbow", "right_forearm_roll", "right_wrist_angle",
    "right_wrist_rotate", "right_gripper",
]  # fmt: skip
"""The 14 entries of ALOHA ``qpos`` / ``qvel`` / ``effort`` / ``action``, in file order."""

UNITS = {
    "obs/qpos": "rad (arms); grippers normalised 0 closed - 1 open",
    "obs/qvel": "rad/s (arms); grippers normalised per s",
    "obs/effort": "as recorded (motor effort)",
    "action": "rad (arms); grippers normalised 0 closed - 1 open",
}
Optimality = Literal["auto", "optimal", "suboptimal", "unknown", "from-success"]
_NUM_RE = re.compile(r"(\d+)(?!.*\d)")
_OBJ_REPR = re.compile(r"\s*<[^<>]* object at 0x[0-9a-fA-F]+>")
RAW_BLOCK = 50  # raw frames read (and resized) at a time


@dataclass
class AlohaOptions:
    cameras: Sequence[str] | None = None  # None: every RGB camera in the file
    image_size: tuple[int, int] | None = None  # (H, W); None keeps the stored size
    optimality: Optimality = "auto"  # auto: from the recorded success when there is one, else unknown
    no_actions: bool = False  # keep actions but flag the episode action-free (reversible)
    task: str | None = None  # default: the file's 'task' attribute, else ""
    jpeg_channels: Literal["as-recorded", "rgb"] = "as-recorded"
    source_kind: str = "aloha"
    extra_tags: Sequence[str] = field(default_factory=tuple)

    def __post_init__(self) -> None:
        if self.optimality not in ("auto", "optimal", "suboptimal", "unknown", "from-success"):
            raise ConfigError(
                f"optimality must be auto, optimal, suboptimal, unknown or from-success, got '{self.optimality}'"
            )
        if self.jpeg_channels not in ("as-recorded", "rgb"):
            raise ConfigError(f"jpeg_channels must be as-recorded or rgb, got '{self.jpeg_channels}'")
        if self.cameras is not None and not list(self.cameras):
            raise ConfigError("cameras: give at least one camera name (or none to take all)")


def episode_files(paths: Iterable[str | Path]) -> list[str]:
    """Expand directories to their ``*.hdf5`` / ``*.h5`` files, sorted by the number in the name
    (``episode_2`` before ``episode_10``); files are taken as given, in the order given."""
    out: list[str] = []
    for p in paths:
        p = Path(p)
        if p.is_dir():
            found = [f for f in p.iterdir() if f.suffix in (".hdf5", ".h5") and f.is_file()]
            if not found:
                raise SourceError(str(p), "directory has no .hdf5 / .h5 files")

            def key(f: Path) -> tuple[int, str]:
                m = _NUM_RE.search(f.stem)
                return (int(m.group(1)) if m else -1, f.name)

            out.extend(str(f) for f in sorted(found, key=key))
        elif p.exists():
            out.append(str(p))
        else:
            raise SourceError(str(p), "no such file or directory")
    return out


def _jsonable(v: Any) -> Any:
    if isinstance(v, bytes):
        return v.decode("utf-8", "replace")
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, str) and v[:1] in "[{":
        try:
            return json.loads(v)
        except ValueError:
            return v
    return v


@dataclass
class _Camera:
    name: str
    path: str
    jpeg: bool
    lens: np.ndarray | None = None  # (T,) byte lengths for JPEG rows
    len_row: int | None = None  # which row of /compress_len


class AlohaSource(EpisodeSource):
    """One ACT/ALOHA episode file."""

    kind = "aloha"

    def __init__(self, path: str | Path, options: AlohaOptions | None = None) -> None:
        self.path = str(path)
        self.opts = options or AlohaOptions()
        self.key = Path(self.path).stem
        self._f = open_hdf5(self.path, "an ALOHA HDF5 episode")
        self._cams: list[_Camera] | None = None
        self._n = 0

    def close(self) -> None:
        f = getattr(self, "_f", None)
        if f is not None and f.id.valid:
            f.close()

    def episode_keys(self) -> list[str]:
        return [self.key]

    def _err(self, fieldname: str, message: str) -> SourceFieldError:
        return SourceFieldError(self.path, self.key, fieldname, message)

    # -- validation ----------------------------------------------------------------------
    def validate(self) -> None:
        try:
            self._validate()
        except SourceError:
            raise
        except (OSError, KeyError, RuntimeError, ValueError) as exc:
            raise SourceError(self.path, f"HDF5 structure cannot be read (truncated or corrupt?): {exc}") from None

    def _dataset(self, name: str, required: bool) -> h5py.Dataset | None:
        if name not in self._f:
            if required:
                hint = " (not an ACT/ALOHA episode file?)" if "observations" not in self._f else ""
                raise self._err(name, f"missing{hint}")
            return None
        ds = self._f[name]
        if not isinstance(ds, h5py.Dataset):
            raise self._err(name, "is a group, expected a dataset")
        problem = stored_fraction_problem(ds)  # before any read: a header may declare 10^12 rows
        if problem:
            raise self._err(name, problem)
        return ds

    def _validate(self) -> None:
        f = self._f
        if "observations" not in f or not isinstance(f["observations"], h5py.Group):
            raise self._err("/observations", "missing (not an ACT/ALOHA episode file?)")
        action = self._dataset("/action", required=True)
        assert action is not None
        if action.ndim != 2 or not np.issubdtype(action.dtype, np.number):
            raise self._err("/action", f"expected numbers (T, A), got {action.dtype} {action.shape}")
        n = int(action.shape[0])
        if n == 0:
            raise self._err("/action", "zero steps")
        a = action[()]
        bad = ~np.isfinite(a).all(axis=1)
        if bad.any():
            raise self._err("/action", f"NaN/inf at step {int(np.flatnonzero(bad)[0])} ({int(bad.sum())} steps)")
        for name, required in (
            ("/observations/qpos", True),
            ("/observations/qvel", True),
            ("/observations/effort", False),
        ):
            ds = self._dataset(name, required)
            if ds is None:
                continue
            if ds.ndim != 2 or not np.issubdtype(ds.dtype, np.number):
                raise self._err(name, f"expected numbers (T, D), got {ds.dtype} {ds.shape}")
            if ds.shape[0] != n:
                raise self._err(name, f"has {ds.shape[0]} steps but /action has {n}")
            if not np.isfinite(ds[()]).all():
                raise self._err(name, "contains NaN/inf")
        if "/reward" in f and f["/reward"].shape[:1] != (n,):
            raise self._err("/reward", f"has shape {f['/reward'].shape}, expected ({n},)")
        self._n = n
        self._cams = self._validate_cameras(n)
        if self.opts.optimality == "from-success" and self._success() is None:
            raise self._err(
                "success",
                "--optimality from-success, but this file records no success "
                "(ACT files never do; use --optimal or --suboptimal)",
            )

    def _validate_cameras(self, n: int) -> list[_Camera]:
        f = self._f
        group = f["observations"].get("images")
        if not isinstance(group, h5py.Group):
            raise self._err("/observations/images", "missing: the file has no cameras")
        present = [k for k in group.keys() if isinstance(group[k], h5py.Dataset)]
        rgb = [k for k in present if not k.endswith("_depth")]
        if not rgb:
            raise self._err(
                "/observations/images", "has no cameras" + (f" (only depth: {', '.join(present)})" if present else "")
            )
        if self.opts.cameras is None:
            chosen = rgb
        else:
            chosen = list(self.opts.cameras)
            for c in chosen:
                if c not in rgb:
                    raise self._err(f"/observations/images/{c}", f"no such camera; the file has {', '.join(rgb)}")
        cams: list[_Camera] = []
        for c in chosen:
            path = f"/observations/images/{c}"
            ds = group[c]
            if ds.dtype != np.uint8:
                raise self._err(path, f"images must be uint8, got {ds.dtype}")
            if ds.shape[0] != n:
                raise self._err(path, f"has {ds.shape[0]} frames but /action has {n} steps")
            problem = stored_fraction_problem(ds)
            if problem:
                raise self._err(path, problem)
            if ds.ndim == 4 and ds.shape[-1] in (1, 3, 4):
                cams.append(_Camera(c, path, jpeg=False))
            elif ds.ndim == 2:
                cams.append(_Camera(c, path, jpeg=True))
            else:
                raise self._err(path, f"expected (T, H, W, 3) frames or (T, L) JPEG rows, got {ds.shape}")
        jpeg = [c for c in cams if c.jpeg]
        if jpeg:
            lens = None
            if "compress_len" in f:
                lens = np.asarray(f["compress_len"][()])
                if lens.ndim != 2 or lens.shape[1] != n:
                    raise self._err("/compress_len", f"expected (n_cameras, {n}), got {lens.shape}")
            for cam in jpeg:
                self._jpeg_lengths(cam, group[cam.name][()], lens, rgb.index(cam.name))
        return cams

    def _jpeg_lengths(self, cam: _Camera, rows: np.ndarray, lens: np.ndarray | None, order: int) -> None:
        width = rows.shape[1]
        starts = rows[:, :2]
        bad = ~((starts[:, 0] == 0xFF) & (starts[:, 1] == 0xD8))
        if bad.any():
            t = int(np.flatnonzero(bad)[0])
            raise self._err(cam.path, f"row {t} is not JPEG data (no start-of-image marker)")
        if lens is not None:
            candidates = [order] + [r for r in range(lens.shape[0]) if r != order]
            for r in candidates:
                if r >= lens.shape[0]:
                    continue
                ln = lens[r].astype(np.int64)
                if (ln < 4).any() or (ln > width).any():
                    continue
                idx = np.arange(rows.shape[0])
                if (rows[idx, ln - 2] == 0xFF).all() and (rows[idx, ln - 1] == 0xD9).all():
                    cam.lens, cam.len_row = ln, r
                    return
            raise self._err("/compress_len", f"no row gives lengths that end every JPEG row of camera '{cam.name}'")
        # No compress_len: the padding after the end marker is zeros, and the marker ends in 0xD9.
        nz = rows != 0
        last = width - np.argmax(nz[:, ::-1], axis=1)
        cam.lens = last.astype(np.int64)

    # -- reading -------------------------------------------------------------------------
    def _success(self) -> bool | None:
        if "success" in self._f.attrs:
            return bool(np.asarray(self._f.attrs["success"]).item())
        return None

    def iter_episodes(self) -> Iterator[Episode]:
        if self._cams is None:
            self.validate()
        try:
            yield self._read()
        except SourceError:
            raise
        except (OSError, KeyError, RuntimeError) as exc:
            raise SourceError(self.path, f"cannot be read (truncated or corrupt?): {exc}") from None

    def _decode(
        self, cam: _Camera, rows: np.ndarray, size: tuple[int, int] | None
    ) -> tuple[np.ndarray, tuple[int, int]]:
        """Decode every JPEG row, resizing block by block; returns the frames and the native size."""
        assert cam.lens is not None
        n = rows.shape[0]
        out: np.ndarray | None = None
        native: tuple[int, int] | None = None
        block: list[np.ndarray] = []
        done = 0

        def flush() -> None:
            nonlocal done
            if block:
                assert out is not None
                out[done : done + len(block)] = resize_images(np.stack(block), size)
                done += len(block)
                block.clear()

        for t in range(n):
            buf = rows[t, : cam.lens[t]].tobytes()
            try:
                with Image.open(io.BytesIO(buf)) as im:
                    if im.format != "JPEG":
                        raise OSError(f"{im.format} data, not JPEG")
                    arr = np.asarray(im.convert("RGB"))
            except Exception as exc:  # Pillow raises OSError, SyntaxError, ValueError ...
                msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
                msg = _OBJ_REPR.sub("", msg).strip()  # Pillow names the BytesIO object
                raise self._err(cam.path, f"row {t}: cannot decode JPEG ({msg})") from None
            if native is None:
                native = (arr.shape[0], arr.shape[1])
                h, w = size or native
                out = np.empty((n, h, w, 3), np.uint8)
            elif arr.shape[:2] != native:
                raise self._err(cam.path, f"row {t}: decodes to {arr.shape[:2]}, row 0 to {native}")
            block.append(arr[..., ::-1] if self.opts.jpeg_channels == "as-recorded" else arr)
            if len(block) == RAW_BLOCK:
                flush()
        flush()
        assert out is not None and native is not None
        return out, native

    @staticmethod
    def _read_raw(ds: h5py.Dataset, size: tuple[int, int] | None) -> np.ndarray:
        """Raw frames, resized block by block so memory stays near one block of full-size frames."""
        if size is None or tuple(ds.shape[1:3]) == tuple(size):
            return ds[()]
        out = np.empty((ds.shape[0], size[0], size[1], ds.shape[3]), np.uint8)
        for lo in range(0, ds.shape[0], RAW_BLOCK):
            hi = min(lo + RAW_BLOCK, ds.shape[0])
            out[lo:hi] = resize_images(np.ascontiguousarray(ds[lo:hi]), size)
        return out

    def _read(self) -> Episode:
        f = self._f
        opts = self.opts
        assert self._cams is not None
        streams: dict[str, np.ndarray] = {}
        info: dict[str, StreamInfo] = {}
        for cam in self._cams:
            ds = f[cam.path]
            if cam.jpeg:
                frames, native = self._decode(cam, ds[()], opts.image_size)
            else:
                native = ds.shape[1:3]
                frames = self._read_raw(ds, opts.image_size)
            resize = None
            if opts.image_size and tuple(native) != tuple(opts.image_size):
                resize = (
                    f"{resize_filter_name(native, opts.image_size)} "
                    f"{native[0]}x{native[1]}->{frames.shape[1]}x{frames.shape[2]}"
                )
            extra: dict[str, Any] = {"jpeg": cam.jpeg}
            if cam.jpeg:
                extra["jpeg_channels"] = opts.jpeg_channels
                extra["compress_len_row"] = cam.len_row
            name = f"obs/{cam.name}_image"
            streams[name] = frames
            info[name] = StreamInfo(rate_hz=RATE_HZ, source=cam.path, resize=resize, extra=extra)
        for src, dst in (
            ("/observations/qpos", "obs/qpos"),
            ("/observations/qvel", "obs/qvel"),
            ("/observations/effort", "obs/effort"),
            ("/action", "action"),
        ):
            if src not in f:
                continue
            arr = np.asarray(f[src][()], dtype=np.float32)
            streams[dst] = arr
            info[dst] = StreamInfo(
                names=list(JOINT_NAMES) if arr.shape[1] == len(JOINT_NAMES) else None,
                units=UNITS[dst] if arr.shape[1] == len(JOINT_NAMES) else None,
                rate_hz=RATE_HZ,
                source=src,
            )
        if "/reward" in f:
            streams["reward"] = np.asarray(f["/reward"][()], dtype=np.float32).reshape(self._n)
            info["reward"] = StreamInfo(rate_hz=RATE_HZ, source="/reward")

        success = self._success()
        if opts.optimality == "optimal":
            optimal: bool | None = True
        elif opts.optimality == "suboptimal":
            optimal = False
        elif opts.optimality == "unknown":
            optimal = None
        else:  # auto / from-success
            optimal = success
        attrs = {k: _jsonable(v) for k, v in f.attrs.items()}
        attrs["compressed"] = any(c.jpeg for c in self._cams)
        task = opts.task or str(attrs.get("task", "") or "")
        tags = set(opts.extra_tags)
        tags.add("sim" if bool(attrs.get("sim", False)) else "real")
        return Episode(
            streams=streams,
            source_kind=opts.source_kind,
            source_uri=self.path,
            source_key=self.key,
            task=task,
            optimal=optimal,
            success=success,
            tags=sorted(tags),
            attrs=attrs,
            stream_info=info,
            actions_hidden=opts.no_actions,
        )
