"""Export to Diffusion Policy's zarr replay buffer (``formats.md`` §6).

DP's ``ReplayBuffer`` is written against the zarr 2 API and opens ``data/<key>`` (every array
time-major, episodes concatenated) plus ``meta/episode_ends`` (int64, exclusive ends). This
module writes exactly that, as **zarr format 2** (with zarr 3's API), so DP's pinned zarr 2.x
opens it; zarr 3 opens it too. Keys follow DP's robomimic converter: ``obs/<key>`` → ``data/<key>``
(``agentview_image``, ``robot0_eef_pos``), ``action`` → ``data/action``; other streams keep their
name with ``/`` → ``_``.

Every row is a (observation, action) pair DP's sampler may draw, so ``data/action`` holds no NaN:
an episode's final observation (no action after it) is left out — DP's ``SequenceSampler`` pads
windows past an episode's end by repeating its last row — and a row without an action inside an
episode (a teleop dropout) holds the previous valid action with ``data/action_valid`` false
(:func:`~ldp_data.interop.common.train_rows`). ``meta/final_obs_dropped`` says which episodes
had their final observation left out.

Storage: images uint8 ``(N, H, W, C)`` channel-last in chunks of one frame, Blosc-lz4 (lossless,
readable with plain numcodecs — no ``register_codecs()`` needed); low-dim arrays time-chunked at
about 2 MB, Blosc-lz4. Extra facts go where DP ignores them: ``data/action_valid`` (bool per
step) and flat per-episode arrays under ``meta/`` (``is_optimal`` and ``success`` int8 with −1 =
unknown, ``has_actions``, ``source``, ``source_key``, ``quality``, ``task``, ``tags`` (JSON),
``split_<name>``), plus a root attribute ``ldp_data`` (format version, key → stream map, codecs).
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import zarr
from numcodecs import Blosc

from ldp_data.errors import ConfigError
from ldp_data.interop.common import (
    FORMAT_VERSION,
    TRISTATE_CODE,
    ExportResult,
    output_dir,
    read_export_steps,
    select_for_export,
    train_rows,
)
from ldp_data.interop.models import DPZarrAttrs
from ldp_data.models import StreamSpec
from ldp_data.store import Store

TARGET_CHUNK_BYTES = 2_000_000


def dp_key(stream: str) -> str:
    """``obs/agentview_image`` → ``agentview_image``; ``latent/vae`` → ``latent_vae``."""
    return (stream[4:] if stream.startswith("obs/") else stream).replace("/", "_")


def _compressor() -> Blosc:
    return Blosc(cname="lz4", clevel=5, shuffle=Blosc.NOSHUFFLE)


def _time_chunks(shape: tuple[int, ...], dtype: np.dtype) -> tuple[int, ...]:
    row = int(np.prod(shape[1:], dtype=np.int64)) * dtype.itemsize if len(shape) > 1 else dtype.itemsize
    rows = max(1, min(shape[0] or 1, TARGET_CHUNK_BYTES // max(row, 1)))
    return (rows, *shape[1:])


def export_dp_zarr(
    store: Store,
    out: str | Path,
    *,
    where: str | None = None,
    split: str | None = None,
    overwrite: bool = False,
    drop_action_free: bool = False,
    on_total: Callable[[int], None] | None = None,
    on_episode: Callable[[int], None] | None = None,
) -> ExportResult:
    """Write the selected episodes as a DP replay buffer (a zarr v2 folder) at ``out``."""
    t0 = time.perf_counter()
    sel = select_for_export(store, where, split, fmt="dp-zarr", requires_actions=True, drop_action_free=drop_action_free)
    keys: dict[str, str] = {}
    for name in sel.streams:
        k = dp_key(name)
        if k in keys or k == "action_valid":
            raise ConfigError(f"{store.path}: streams '{keys.get(k, k)}' and '{name}' both map to DP key data/{k}")
        keys[k] = name
    kept = [r.length - 1 if (r.terminal_obs and r.length > 1) else r.length for r in sel.records]  # upper bound
    n_total = sum(kept)
    n_eps = len(sel.records)
    if on_total:
        on_total(n_eps)
    with output_dir(out, overwrite=overwrite, store_path=store.path) as tmp:
        root = zarr.open_group(str(tmp), mode="w", zarr_format=2)
        data = root.create_group("data")
        meta = root.create_group("meta")
        arrays: dict[str, Any] = {}
        for k, name in keys.items():
            spec: StreamSpec = sel.specs[name]
            dtype = np.dtype(spec.dtype)
            shape = (n_total, *spec.shape)
            chunks = (1, *spec.shape) if spec.kind == "image" else _time_chunks(shape, dtype)
            arrays[k] = data.create_array(k, shape=shape, dtype=dtype, chunks=chunks, compressors=_compressor(),
                                          fill_value=np.nan if dtype.kind == "f" else 0)
        valid_arr = data.create_array("action_valid", shape=(n_total,), dtype=bool,
                                      chunks=_time_chunks((n_total,), np.dtype(bool)), compressors=_compressor(),
                                      fill_value=False)
        writers: dict[str, _FrameWriter | _RowBuffer] = {
            k: (_FrameWriter(tmp / "data" / k, sel.specs[keys[k]].shape) if sel.specs[keys[k]].kind == "image"
                else _RowBuffer(arrays[k]))
            for k in keys
        }
        writers["action_valid"] = _RowBuffer(valid_arr)
        ends = np.zeros(n_eps, np.int64)
        dropped_final = np.zeros(n_eps, bool)
        row = held = 0
        for e, rec in enumerate(sel.records):
            steps = read_export_steps(store, rec, sel.streams)
            tr = train_rows(rec, steps, where=str(store.path))
            m = tr.kept
            if row + m > n_total:
                raise ConfigError(f"{store.path}: episode {rec.id}: more rows than its record says")
            steps["action"] = tr.action
            for k, name in keys.items():
                writers[k].write(row, steps[name][:m])
            writers["action_valid"].write(row, tr.valid)
            row += m
            ends[e] = row
            dropped_final[e] = m < rec.length
            held += tr.held
            if on_episode:
                on_episode(rec.length)
        for w in writers.values():
            w.close()
        if row < n_total:  # a terminal_obs episode whose last row had an action: fewer rows left out
            for arr in [*arrays.values(), valid_arr]:
                arr.resize((row, *arr.shape[1:]))
        meta.create_array("episode_ends", data=ends, chunks=(max(n_eps, 1),), compressors=None)
        recs = sel.records
        split_names = sorted({k for r in recs for k in r.splits})
        per_episode: dict[str, np.ndarray] = {
            "episode_id": np.array([r.id for r in recs], np.int64),
            "is_optimal": np.array([TRISTATE_CODE[r.optimal] for r in recs], np.int8),
            "has_actions": np.array([r.has_actions for r in recs], bool),
            "success": np.array([TRISTATE_CODE[r.success] for r in recs], np.int8),
            "final_obs_dropped": dropped_final,
        }
        for col, arr in per_episode.items():
            meta.create_array(col, data=arr, chunks=(max(n_eps, 1),), compressors=None)
        strings: dict[str, list[str]] = {
            "source": [r.source_kind for r in recs], "source_uri": [r.source_uri for r in recs],
            "source_key": [r.source_key for r in recs], "quality": [r.quality or "" for r in recs],
            "task": [r.task for r in recs], "tags": [json.dumps(sorted(r.tags)) for r in recs],
        }
        for s in split_names:
            strings[f"split_{s}"] = [r.splits.get(s, "") for r in recs]
        for col, vals in strings.items():
            arr = meta.create_array(col, shape=(n_eps,), dtype=str, chunks=(max(n_eps, 1),), fill_value="")
            arr[:] = np.array(vals, dtype=object)
        root.attrs["ldp_data"] = DPZarrAttrs(
            version=FORMAT_VERSION, key_to_stream=keys,
            codecs={"images": "blosc lz4 (lossless, numcodecs)", "lowdim": "blosc lz4"},
            streams=sel.specs, per_episode=sorted([*per_episode, *strings]),
            tristate={"1": True, "0": False, "-1": None}, env_args=_env_args(store, recs[0].id),
        ).model_dump(mode="json")
    return ExportResult(format="dp-zarr", out=str(out), episodes=n_eps, frames=row, streams=sel.streams,
                        dropped_action_free=len(sel.dropped_action_free), seconds=time.perf_counter() - t0,
                        extra={"keys": sorted(keys), "final_obs_dropped": int(dropped_final.sum()),
                               "held_actions": held})


class _RowBuffer:
    """Collects rows and writes whole time-chunks, so no chunk is rewritten episode after episode."""

    def __init__(self, arr: Any) -> None:
        self.arr = arr
        self.rows = arr.chunks[0]
        self.start = 0
        self.parts: list[np.ndarray] = []
        self.n = 0

    def write(self, row: int, values: np.ndarray) -> None:
        self.parts.append(np.asarray(values, dtype=self.arr.dtype))
        self.n += len(values)
        if self.n >= self.rows:
            block = np.concatenate(self.parts)
            full = (len(block) // self.rows) * self.rows
            self.arr[self.start:self.start + full] = block[:full]
            self.start += full
            self.parts = [block[full:]] if full < len(block) else []
            self.n = len(block) - full

    def close(self) -> None:
        if self.n:
            block = np.concatenate(self.parts)
            self.arr[self.start:self.start + len(block)] = block
            self.start += len(block)
            self.parts, self.n = [], 0


class _FrameWriter:
    """Writes one-frame chunks of a zarr v2 image array straight to their files
    (``<i>.0.0.0``, Blosc-compressed C-order bytes — what zarr itself would write), in threads."""

    def __init__(self, path: Path, shape: list[int]) -> None:
        self.path = path
        self.suffix = "".join(".0" for _ in shape)
        self.codec = _compressor()
        self.pending: list[Any] = []

    def _one(self, i: int, frame: np.ndarray) -> None:
        (self.path / f"{i}{self.suffix}").write_bytes(self.codec.encode(np.ascontiguousarray(frame)))

    def write(self, row: int, frames: np.ndarray) -> None:
        from ldp_data.interop._arrow import _pool

        for f in self.pending:
            f.result()
        pool = _pool()
        self.pending = [pool.submit(self._one, row + j, frames[j]) for j in range(len(frames))]

    def close(self) -> None:
        for f in self.pending:
            f.result()
        self.pending = []


def _env_args(store: Store, ep_id: int) -> Any:
    """robomimic's ``env_args`` of the first episode's file, when the store kept it."""
    attrs = store.episode_attrs(ep_id)
    file = attrs.get("file") if isinstance(attrs, dict) else None
    if isinstance(file, dict) and "env_args" in file:
        return file["env_args"]
    return None
