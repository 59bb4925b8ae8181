"""LeRobot datasets: export to the v3.0 layout, import v3.0 and v2.1 local folders.

Export layout (``formats.md`` §5.1)::

    meta/info.json                              codebase_version v3.0, fps, features, totals, templates
    meta/stats.json                             per-feature min/max/mean/std/count/q01..q99
    meta/tasks.parquet                          task (index) -> task_index
    meta/episodes/chunk-000/file-000.parquet    one row per episode (ranges, file indices, stats/*)
    meta/ldp_episodes.parquet                   ldp-data's episode facts keyed by episode_index
    meta/ldp_data.json                          feature -> stream map and the store's stream specs
    data/chunk-000/file-000.parquet             frames, one row group per episode
    videos/<key>/chunk-000/file-000.mp4         only with ``video=True`` (needs PyAV)

Made to train as is with LeRobot's policies:

* ``observation.state`` (float32) is the proprio streams concatenated in a recorded order (every
  low-dim ``obs/*`` stream by default, or ``state_keys``), its ``names`` the elements' names; the
  streams also stay as their own ``observation.<key>`` features.
* ``action`` never holds NaN: an episode's final observation (no action after it) is **left out
  of the frame table** — LeRobot's own padding covers windows past the end (it clamps to the
  episode and sets ``action_is_pad``) — and kept in ``meta/ldp_final_obs.parquet`` (same columns,
  one row per episode that has one) so ``ingest lerobot`` restores it. Other rows without an
  action (teleop dropouts) hold the previous valid action, with ``is_action_valid`` false.
* Flag columns are named so that LeRobot, which picks features by prefix (``observation*`` are
  inputs, ``action*`` outputs), takes none of them for a model feature.

Flags LeRobot has no field for travel twice: as episode metadata (``meta/ldp_episodes.parquet``:
``is_optimal``, ``has_actions``, ``success``, ``quality``, ``tags``, ``splits``, source) and as
per-frame columns (``is_action_valid``, ``episode_is_optimal``, ``episode_has_actions``,
``episode_success``; tristates as int8 1 / 0 / −1 = unknown) that any LeRobot loader returns.
Exports written before the final row moved out (``action_is_valid``, NaN final actions) still import.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from pydantic import ValidationError

from ldp_data.episode import Episode, StreamInfo
from ldp_data.errors import ConfigError, MissingDependencyError, SourceError, SourceFieldError
from ldp_data.interop import _arrow
from ldp_data.interop.common import (
    FORMAT_VERSION,
    TRISTATE_CODE,
    ExportResult,
    dumps,
    episode_meta,
    output_dir,
    read_export_steps,
    select_for_export,
    train_rows,
    tri,
)
from ldp_data.interop.models import LeRobotSidecar
from ldp_data.models import StreamSpec
from ldp_data.sources.base import EpisodeSource
from ldp_data.store import Store

CODEBASE_VERSION = "v3.0"
CHUNKS_SIZE = 1000
DATA_FILE_MB = 100
VIDEO_FILE_MB = 200
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
AUTO_FEATURES = ("timestamp", "frame_index", "episode_index", "index", "task_index")
VALID_FEATURE = "is_action_valid"
LEGACY_VALID_FEATURE = "action_is_valid"  # older exports; LeRobot took it for an action output
FLAG_FEATURES = (VALID_FEATURE, "episode_is_optimal", "episode_has_actions", "episode_success", LEGACY_VALID_FEATURE)
STATE_FEATURE = "observation.state"
FINAL_OBS_PATH = "meta/ldp_final_obs.parquet"
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
STAT_NAMES = ("min", "max", "mean", "std", "count", "q01", "q10", "q50", "q90", "q99")
NEXT_STREAMS = {"reward": "next.reward", "done": "next.done", "success": "next.success"}
NO_TASK = "unspecified"
AV_HINT = "pip install av"


# -- names -------------------------------------------------------------------------------------
def feature_name(stream: str, spec: StreamSpec) -> str:
    """The LeRobot key of a store stream: ``obs/agentview_image`` → ``observation.images.agentview``."""
    if stream == "action":
        return "action"
    if stream in NEXT_STREAMS:
        return NEXT_STREAMS[stream]
    if stream.startswith("obs/"):
        key = stream[4:]
        if spec.kind == "image":
            return "observation.images." + (key[: -len("_image")] if key.endswith("_image") else key)
        return "observation." + key.replace("/", ".")
    return stream.replace("/", ".")


def stream_name(feature: str, dtype: str) -> str:
    """The store name of a foreign LeRobot feature (inverse of :func:`feature_name`)."""
    if feature == "action":
        return "action"
    for s, f in NEXT_STREAMS.items():
        if feature == f:
            return s
    if feature.startswith("observation.images.") or (feature.startswith("observation.") and dtype in ("image", "video")):
        cam = feature.split(".", 2)[-1].replace(".", "_")
        return f"obs/{cam}_image"
    if feature.startswith("observation."):
        return "obs/" + feature[len("observation."):].replace(".", "_")
    return feature.replace(".", "_")


def _require_av(what: str) -> Any:
    try:
        import av  # noqa: F401
    except ImportError:
        raise MissingDependencyError(f"{what} needs PyAV (FFmpeg bindings): {AV_HINT}") from None
    return av


# -- stats -------------------------------------------------------------------------------------
def _stats(x: np.ndarray, image: bool) -> dict[str, np.ndarray]:
    """Per-feature stats of one episode: ``x`` is ``(T, D)`` (NaN rows ignored) or images."""
    if image:
        t = x.shape[0]
        k = max(100, min(int(t ** 0.75), 10000))
        idx = np.round(np.linspace(0, t - 1, min(k, t))).astype(int) if t > k else np.arange(t)
        frames = x[idx]
        step = max(1, int(np.ceil(max(frames.shape[1], frames.shape[2]) / 150)))
        frames = frames[:, ::step, ::step, :]
        s = _uint8_stats(frames.reshape(-1, frames.shape[-1]))
        s["count"] = np.array([len(idx)])
        return {k: (val.reshape(-1, 1, 1) if k != "count" else val) for k, val in s.items()}
    return _vector_stats(x.reshape(x.shape[0], -1).astype(np.float64))


def _uint8_stats(v: np.ndarray) -> dict[str, np.ndarray]:
    """Exact stats of ``(pixels, C)`` uint8 values scaled to [0, 1], from per-channel histograms
    (quantiles as numpy's default linear interpolation)."""
    levels = np.arange(256, dtype=np.float64)
    out: dict[str, list[float]] = {k: [] for k in STAT_NAMES if k != "count"}
    n = v.shape[0]
    for c in range(v.shape[1]):
        h = np.bincount(v[:, c], minlength=256).astype(np.float64)
        mean = (h * levels).sum() / n
        cdf = np.cumsum(h)
        nz = np.flatnonzero(h)
        out["min"].append(nz[0] / 255)
        out["max"].append(nz[-1] / 255)
        out["mean"].append(mean / 255)
        out["std"].append(np.sqrt(max((h * (levels - mean) ** 2).sum() / n, 0.0)) / 255)
        for name, q in zip(("q01", "q10", "q50", "q90", "q99"), QUANTILES, strict=True):
            pos = q * (n - 1)  # index into the sorted values
            lo, hi = int(np.floor(pos)), int(np.ceil(pos))
            vlo = np.searchsorted(cdf, lo + 1)
            vhi = np.searchsorted(cdf, hi + 1)
            out[name].append((vlo + (vhi - vlo) * (pos - lo)) / 255)
    return {k: np.asarray(val) for k, val in out.items()}


def _vector_stats(v: np.ndarray) -> dict[str, np.ndarray]:
    rows = np.isfinite(v).all(axis=1)
    v = v[rows]
    if len(v) == 0:
        nan = np.full(v.shape[1], np.nan)
        out = {k: nan for k in STAT_NAMES if k != "count"}
        out["count"] = np.array([0])
        return out
    q = np.quantile(v, QUANTILES, axis=0)
    return {"min": v.min(0), "max": v.max(0), "mean": v.mean(0), "std": v.std(0), "count": np.array([len(v)]),
            "q01": q[0], "q10": q[1], "q50": q[2], "q90": q[3], "q99": q[4]}


def aggregate_stats(per_episode: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """Count-weighted mean, parallel-variance std, min/max envelope; quantiles as LeRobot
    aggregates them (min over episodes for q ≤ 50, max above)."""
    eps = [s for s in per_episode if int(s["count"][0]) > 0]
    if not eps:
        return per_episode[0]
    c = np.array([float(s["count"][0]) for s in eps])
    shape = eps[0]["mean"].shape
    w = (c / c.sum()).reshape(-1, *([1] * len(shape)))
    means = np.stack([s["mean"] for s in eps])
    mean = (w * means).sum(0)
    var = (w * (np.stack([s["std"] for s in eps]) ** 2 + (means - mean) ** 2)).sum(0)
    out = {"min": np.min([s["min"] for s in eps], axis=0), "max": np.max([s["max"] for s in eps], axis=0),
           "mean": mean, "std": np.sqrt(var), "count": np.array([int(c.sum())])}
    for name in ("q01", "q10", "q50"):
        out[name] = np.min([s[name] for s in eps], axis=0)
    for name in ("q90", "q99"):
        out[name] = np.max([s[name] for s in eps], axis=0)
    return out


def _jsonable(stats: dict[str, np.ndarray]) -> dict[str, Any]:
    return {k: np.asarray(v).tolist() for k, v in stats.items()}


# -- export ------------------------------------------------------------------------------------
def _hf_features(features: dict[str, dict[str, Any]]) -> Any:
    """LeRobot's mapping of feature entries to ``datasets`` features (video keys are not columns)."""
    import datasets

    out: dict[str, Any] = {}
    for key, ft in features.items():
        if ft["dtype"] == "video":
            continue
        if ft["dtype"] == "image":
            out[key] = datasets.Image()
        elif ft["dtype"] == "string":
            out[key] = datasets.Value("string")
        elif list(ft["shape"]) == [1]:
            out[key] = datasets.Value(ft["dtype"])
        elif len(ft["shape"]) == 1:
            out[key] = datasets.Sequence(datasets.Value(ft["dtype"]), length=int(ft["shape"][0]))
        else:
            raise ConfigError(f"feature {key}: LeRobot export flattens vectors; shape {ft['shape']} is unexpected")
    return datasets.Features(out)


def export_lerobot(
    store: Store,
    out: str | Path,
    *,
    where: str | None = None,
    split: str | None = None,
    overwrite: bool = False,
    drop_action_free: bool = False,
    fps: float | None = None,
    video: bool = False,
    video_codec: str = "libsvtav1",
    robot_type: str | None = None,
    state_keys: Sequence[str] | None = None,
    on_total: Callable[[int], None] | None = None,
    on_episode: Callable[[int], None] | None = None,
) -> ExportResult:
    """Write the selected episodes as a LeRobot v3.0 dataset folder at ``out``.

    LeRobot has no per-episode action availability (every frame carries every feature), so
    action-free episodes are refused unless ``drop_action_free``. A final observation is moved to
    ``meta/ldp_final_obs.parquet``; other rows without an action hold the previous one with
    ``is_action_valid`` false (:func:`~ldp_data.interop.common.train_rows`). ``state_keys``: the
    store streams concatenated into ``observation.state``, in that order (``obs/`` may be left
    off; default every low-dim ``obs/*`` stream in name order; empty: no state feature).
    """
    t0 = time.perf_counter()
    if video:
        av = _require_av("LeRobot video export")
        if video_codec not in av.codecs_available:
            raise MissingDependencyError(f"the installed PyAV has no '{video_codec}' encoder; pick another with "
                                         f"--video-codec (e.g. libx264) or install a PyAV build with it")
    sel = select_for_export(store, where, split, fmt="lerobot", requires_actions=True,
                            drop_action_free=drop_action_free, skip_streams=())
    specs = sel.specs
    rate = fps or next((s.rate_hz for s in specs.values() if s.rate_hz), None) or 20.0
    if int(round(rate)) != rate:
        raise ConfigError(f"--fps: LeRobot needs an integer fps, got {rate}")
    fps_i = int(round(rate))
    fmap: dict[str, str] = {}
    features: dict[str, dict[str, Any]] = {}
    for name, spec in specs.items():
        key = feature_name(name, spec)
        if key in features or key in AUTO_FEATURES or key in FLAG_FEATURES:
            raise ConfigError(f"{store.path}: streams '{fmap.get(key, key)}' and '{name}' both map to LeRobot key '{key}'")
        fmap[key] = name
        if spec.kind == "image" and video:
            h, w, c = spec.shape
            if c != 3 or h % 2 or w % 2:
                raise ConfigError(f"{name}: video export needs RGB frames of even height and width, got {spec.shape}")
            features[key] = {"dtype": "video", "shape": list(spec.shape), "names": ["height", "width", "channels"],
                             "info": {"video.height": h, "video.width": w, "video.codec": _codec_label(video_codec),
                                      "video.pix_fmt": "yuv420p", "video.is_depth_map": False, "video.fps": fps_i,
                                      "video.channels": c, "has_audio": False}}
        elif spec.kind == "image":
            features[key] = {"dtype": "image", "shape": list(spec.shape), "names": ["height", "width", "channels"]}
        else:
            size = int(np.prod(spec.shape)) if spec.shape else 1
            names = spec.names if spec.names and len(spec.shape) == 1 and len(spec.names) == size else None
            features[key] = {"dtype": np.dtype(spec.dtype).name, "shape": [size], "names": names}
    state = _state_layout(store, specs, state_keys, fmap)
    if state:
        features[STATE_FEATURE] = {"dtype": "float32", "shape": [sum(len(nm) for _, nm in state)],
                                   "names": [x for _, nm in state for x in nm]}
    features[VALID_FEATURE] = {"dtype": "bool", "shape": [1], "names": None}
    features["episode_is_optimal"] = {"dtype": "int8", "shape": [1], "names": None}
    features["episode_has_actions"] = {"dtype": "bool", "shape": [1], "names": None}
    features["episode_success"] = {"dtype": "int8", "shape": [1], "names": None}
    features["timestamp"] = {"dtype": "float32", "shape": [1], "names": None}
    for k in AUTO_FEATURES[1:]:
        features[k] = {"dtype": "int64", "shape": [1], "names": None}
    hf = _hf_features(features)
    schema = hf.arrow_schema

    tasks: dict[str, int] = {}
    for rec in sel.records:
        tasks.setdefault(rec.task or NO_TASK, len(tasks))
    if on_total:
        on_total(len(sel.records))

    ep_rows: list[dict[str, Any]] = []
    ldp_rows: list[dict[str, Any]] = []
    ep_stats: dict[str, list[dict[str, np.ndarray]]] = {k: [] for k in features if features[k]["dtype"] != "string"}
    with output_dir(out, overwrite=overwrite, store_path=store.path) as tmp:
        encoders = {k: _VideoWriter(tmp, k, fps_i, video_codec) for k, ft in features.items() if ft["dtype"] == "video"}
        finals: list[pa.Table] = []
        held = 0
        writer: pq.ParquetWriter | None = None
        chunk_i = file_i = 0
        path = None
        row = 0
        for e, rec in enumerate(sel.records):
            if writer is not None and path is not None and path.stat().st_size > DATA_FILE_MB * 1024 * 1024:
                writer.close()
                writer = None
                file_i += 1
                if file_i >= CHUNKS_SIZE:
                    chunk_i, file_i = chunk_i + 1, 0
            if writer is None:
                path = tmp / DATA_PATH.format(chunk_index=chunk_i, file_index=file_i)
                path.parent.mkdir(parents=True, exist_ok=True)
                writer = pq.ParquetWriter(str(path), schema, compression="snappy")
            data = read_export_steps(store, rec, sel.streams)
            n = rec.length
            tr = train_rows(rec, data, where=str(store.path))
            m = tr.kept  # rows in the frame table; row m (if m < n) is the final observation
            held += tr.held
            data["action"] = np.concatenate([tr.action, data["action"][m:]]).astype(data["action"].dtype, copy=False)
            valid = np.concatenate([tr.valid, np.zeros(n - m, bool)])
            cols: dict[str, pa.Array] = {}
            frame_values: dict[str, np.ndarray] = {}
            video_cols: dict[str, Any] = {}
            for key, name in fmap.items():
                spec = specs[name]
                arr = data[name]
                if key in encoders:
                    video_cols.update(encoders[key].add(arr[:m]))
                    frame_values[key] = arr
                elif spec.kind == "image":
                    cols[key] = _arrow.image_array(arr)
                    frame_values[key] = arr
                else:
                    flat = arr.astype(spec.dtype, copy=False).reshape(n, -1)
                    cols[key] = pa.array(flat[:, 0]) if features[key]["shape"] == [1] else _arrow.vector_array(flat)
                    frame_values[key] = flat
            if "action" in frame_values:  # stats count real actions only
                frame_values["action"] = np.where(valid[:, None], frame_values["action"], np.nan)
            if state:
                sv = np.concatenate([data[name].reshape(n, -1).astype(np.float32) for name, _ in state], axis=1)
                cols[STATE_FEATURE] = _arrow.vector_array(sv)
                frame_values[STATE_FEATURE] = sv
            flags = {
                VALID_FEATURE: valid.astype(bool),
                "episode_is_optimal": np.full(n, TRISTATE_CODE[rec.optimal], np.int8),
                "episode_has_actions": np.full(n, rec.has_actions, bool),
                "episode_success": np.full(n, TRISTATE_CODE[rec.success], np.int8),
                "timestamp": (np.arange(n) / fps_i).astype(np.float32),
                "frame_index": np.arange(n, dtype=np.int64),
                "episode_index": np.full(n, e, np.int64),
                "index": np.concatenate([np.arange(row, row + m), np.full(n - m, -1)]).astype(np.int64),
                "task_index": np.full(n, tasks[rec.task or NO_TASK], np.int64),
            }
            for k, v in flags.items():
                cols[k] = pa.array(v)
                frame_values[k] = v.reshape(n, 1)
            table = pa.Table.from_arrays([cols[f.name] for f in schema], schema=schema)
            writer.write_table(table.slice(0, m), row_group_size=max(m, 1))
            if m < n:
                fin = table.slice(m, n - m)
                for key in encoders:  # a video holds the frame table's rows only: the final frame as PNG
                    fin = fin.append_column(key, _arrow.image_array(data[fmap[key]][m:]))
                finals.append(fin)
            er: dict[str, Any] = {
                "episode_index": e, "tasks": [rec.task or NO_TASK], "length": m,
                "data/chunk_index": chunk_i, "data/file_index": file_i,
                "dataset_from_index": row, "dataset_to_index": row + m,
            }
            er.update(video_cols)
            for k, v in frame_values.items():
                v = v[:m]
                if features[k]["dtype"] == "bool":
                    v = v.astype(np.float64)
                s = _stats(v, features[k]["dtype"] in ("image", "video"))
                ep_stats[k].append(s)
                for sn in STAT_NAMES:
                    er[f"stats/{k}/{sn}"] = np.asarray(s[sn]).tolist()
            er["meta/episodes/chunk_index"] = 0
            er["meta/episodes/file_index"] = 0
            ep_rows.append(er)
            em = episode_meta(store, rec)
            ldp_rows.append({
                "episode_index": e, "store_id": em["id"], "is_optimal": TRISTATE_CODE[rec.optimal],
                "has_actions": rec.has_actions, "success": TRISTATE_CODE[rec.success],
                "quality": rec.quality or "", "tags": sorted(rec.tags), "splits": dumps(rec.splits),
                "task": rec.task, "source_kind": rec.source_kind, "source_uri": rec.source_uri,
                "source_key": rec.source_key, "content_hash": rec.content_hash,
                "terminal_obs": rec.terminal_obs, "actions_stripped": rec.actions_stripped,
                "streams": list(rec.streams), "attrs": dumps(em["attrs"]), "report": dumps(em["report"]),
            })
            row += m
            if on_episode:
                on_episode(n)
        if writer is not None:
            writer.close()
        if finals:
            (tmp / FINAL_OBS_PATH).parent.mkdir(parents=True, exist_ok=True)
            pq.write_table(pa.concat_tables(finals), str(tmp / FINAL_OBS_PATH), compression="snappy")
        for enc in encoders.values():
            enc.close()
        meta = tmp / "meta"
        (meta / "episodes" / "chunk-000").mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.Table.from_pylist(ep_rows), str(tmp / EPISODES_PATH.format(chunk_index=0, file_index=0)))
        ldp_table = pa.Table.from_pylist(ldp_rows, schema=pa.schema([
            ("episode_index", pa.int64()), ("store_id", pa.int64()), ("is_optimal", pa.int8()),
            ("has_actions", pa.bool_()), ("success", pa.int8()), ("quality", pa.string()),
            ("tags", pa.list_(pa.string())), ("splits", pa.string()), ("task", pa.string()),
            ("source_kind", pa.string()), ("source_uri", pa.string()), ("source_key", pa.string()),
            ("content_hash", pa.string()), ("terminal_obs", pa.bool_()), ("actions_stripped", pa.bool_()),
            ("streams", pa.list_(pa.string())), ("attrs", pa.string()), ("report", pa.string()),
        ]))
        pq.write_table(ldp_table, str(meta / "ldp_episodes.parquet"))
        import pandas as pd

        tdf = pd.DataFrame({"task_index": np.arange(len(tasks), dtype=np.int64)}, index=pd.Index(list(tasks), name="task"))
        tdf.to_parquet(meta / "tasks.parquet")
        stats = {k: _jsonable(aggregate_stats(v)) for k, v in ep_stats.items() if v}
        (meta / "stats.json").write_text(json.dumps(stats, indent=1))
        info = {
            "codebase_version": CODEBASE_VERSION, "robot_type": robot_type,
            "total_episodes": len(sel.records), "total_frames": row, "total_tasks": len(tasks),
            "chunks_size": CHUNKS_SIZE, "data_files_size_in_mb": DATA_FILE_MB,
            "video_files_size_in_mb": VIDEO_FILE_MB, "fps": fps_i, "splits": {"train": f"0:{len(sel.records)}"},
            "data_path": DATA_PATH, "video_path": VIDEO_PATH if encoders else None, "features": features,
        }
        (meta / "info.json").write_text(json.dumps(info, indent=4))
        (meta / "ldp_data.json").write_text(
            LeRobotSidecar(version=FORMAT_VERSION, feature_to_stream=fmap, streams=specs,
                           state_streams=[name for name, _ in state], valid_feature=VALID_FEATURE,
                           final_obs=FINAL_OBS_PATH if finals else None).model_dump_json(indent=1))
    return ExportResult(format="lerobot", out=str(out), episodes=len(sel.records), frames=row, streams=sel.streams,
                        dropped_action_free=len(sel.dropped_action_free), seconds=time.perf_counter() - t0,
                        extra={"fps": fps_i, "tasks": len(tasks), "video": sorted(encoders),
                               "state": [name for name, _ in state], "final_obs_moved": len(finals),
                               "held_actions": held})


def _state_layout(store: Store, specs: dict[str, StreamSpec], state_keys: Sequence[str] | None,
                  fmap: dict[str, str]) -> list[tuple[str, list[str]]]:
    """The streams of ``observation.state`` in order, each with its element names."""
    if STATE_FEATURE in fmap:  # the store already has a stream that is LeRobot's state
        if state_keys:
            raise ConfigError(f"{store.path}: stream '{fmap[STATE_FEATURE]}' already maps to {STATE_FEATURE}; "
                              f"drop --state-keys or rename that stream")
        return []
    if state_keys is None:
        names = [n for n, sp in specs.items() if n.startswith("obs/") and sp.kind in ("lowdim", "scalar")
                 and np.dtype(sp.dtype).kind in "fiub"]
    else:
        names = []
        for k in state_keys:
            k = k.strip()
            name = k if k in specs else f"obs/{k}"
            if name not in specs:
                have = ", ".join(n for n, sp in specs.items() if sp.kind != "image") or "none"
                raise ConfigError(f"{store.path}: --state-keys: no stream '{k}' in the selection (low-dim streams: {have})")
            if specs[name].kind == "image" or np.dtype(specs[name].dtype).kind not in "fiub":
                raise ConfigError(f"{store.path}: --state-keys: '{name}' is not a numeric low-dim stream")
            if name in names:
                raise ConfigError(f"{store.path}: --state-keys: '{name}' is listed twice")
            names.append(name)
    out = []
    for name in names:
        sp = specs[name]
        size = int(np.prod(sp.shape)) if sp.shape else 1
        short = name[4:] if name.startswith("obs/") else name
        if sp.names and len(sp.names) == size:
            el = [f"{short}.{x}" for x in sp.names]
        else:
            el = [f"{short}.{i}" for i in range(size)]
        out.append((name, el))
    return out


def _codec_label(codec: str) -> str:
    return {"libsvtav1": "av1", "libaom-av1": "av1", "libx264": "h264", "h264": "h264", "mpeg4": "mpeg4"}.get(codec, codec)


class _VideoWriter:
    """One camera's mp4 files: episodes concatenated, a new file past ``VIDEO_FILE_MB``."""

    def __init__(self, root: Path, key: str, fps: int, codec: str) -> None:
        self.root, self.key, self.fps, self.codec = root, key, fps, codec
        self.chunk = self.file = 0
        self.frames_in_file = 0
        self.container: Any = None
        self.stream: Any = None
        self.path: Path | None = None

    def _open(self, h: int, w: int) -> None:
        import os

        import av

        os.environ.setdefault("SVT_LOG", "1")  # SVT-AV1 prints its banner at every open otherwise

        self.path = self.root / VIDEO_PATH.format(video_key=self.key, chunk_index=self.chunk, file_index=self.file)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.container = av.open(str(self.path), mode="w")
        opts = {"g": "2", "crf": "30"} if "av1" in self.codec else {"g": "2", "crf": "18"}
        self.stream = self.container.add_stream(self.codec, rate=self.fps, options=opts)
        self.stream.width, self.stream.height, self.stream.pix_fmt = w, h, "yuv420p"
        self.frames_in_file = 0

    def add(self, frames: np.ndarray) -> dict[str, Any]:
        import av

        if self.container is not None and self.path is not None and self.path.exists() \
                and self.path.stat().st_size > VIDEO_FILE_MB * 1024 * 1024:
            self.close()
            self.file += 1
            if self.file >= CHUNKS_SIZE:
                self.chunk, self.file = self.chunk + 1, 0
        if self.container is None:
            self._open(frames.shape[1], frames.shape[2])
        start = self.frames_in_file
        for f in frames:
            vf = av.VideoFrame.from_ndarray(np.ascontiguousarray(f), format="rgb24")
            vf.pts = self.frames_in_file
            for packet in self.stream.encode(vf):
                self.container.mux(packet)
            self.frames_in_file += 1
        k = f"videos/{self.key}"
        return {f"{k}/chunk_index": self.chunk, f"{k}/file_index": self.file,
                f"{k}/from_timestamp": start / self.fps, f"{k}/to_timestamp": self.frames_in_file / self.fps}

    def close(self) -> None:
        if self.container is not None:
            for packet in self.stream.encode():
                self.container.mux(packet)
            self.container.close()
            self.container = None


# -- import ------------------------------------------------------------------------------------
class LeRobotSource(EpisodeSource):
    """A local LeRobot dataset folder (``meta/info.json`` + parquet), format v3.0 or v2.1."""

    kind = "lerobot"

    def __init__(self, path: str | Path, splits_of: dict[int, dict[str, str]] | None = None) -> None:
        self.root = Path(path)
        self.uri = str(path)
        self.splits_of = splits_of if splits_of is not None else {}
        self.info: dict[str, Any] = {}
        self.version = ""
        self.episodes: list[dict[str, Any]] = []
        self.tasks: dict[int, str] = {}
        self.ldp: dict[int, dict[str, Any]] = {}
        self.fmap: dict[str, str] = {}  # feature -> stream
        self.specs: dict[str, StreamSpec] = {}
        self._loaded = False
        self._file_cache: tuple[Path, pa.Table] | None = None
        self.valid_feature = VALID_FEATURE
        self.finals: dict[int, pa.Table] = {}  # episode_index -> its final observation (ldp-data exports)

    def _load(self) -> None:
        if self._loaded:
            return
        info_path = self.root / "meta" / "info.json"
        if not info_path.exists():
            raise SourceError(self.uri, "no meta/info.json: not a LeRobot dataset folder")
        try:
            self.info = json.loads(info_path.read_text())
        except json.JSONDecodeError as exc:
            raise SourceError(str(info_path), f"not valid JSON: {exc}") from None
        self.version = str(self.info.get("codebase_version", ""))
        if self.version not in ("v3.0", "v2.1", "v2.0"):
            raise SourceError(str(info_path), f"codebase_version '{self.version}' is not supported (v3.0, v2.1, v2.0)")
        for key in ("features", "fps", "data_path"):
            if key not in self.info:
                raise SourceFieldError(str(info_path), "info", key, "missing")
        feats = self.info["features"]
        if self.version == "v3.0":
            self._load_v3()
        else:
            self._load_v2()
        side = self.root / "meta" / "ldp_data.json"
        if side.exists():
            try:
                doc = LeRobotSidecar.model_validate_json(side.read_text())
            except ValidationError as exc:
                err = exc.errors()[0]
                raise SourceError(str(side), f"{'.'.join(str(x) for x in err['loc'])}: {err['msg']}") from None
            if doc.version != FORMAT_VERSION:
                raise SourceError(str(side), f"version {doc.version} is not the supported {FORMAT_VERSION}")
            self.fmap = dict(doc.feature_to_stream)
            self.specs = dict(doc.streams)
            self.valid_feature = doc.valid_feature
            if doc.final_obs:
                fp = self.root / doc.final_obs
                if not fp.exists():
                    raise SourceError(str(side), f"names {doc.final_obs}, which is missing")
                ft = pq.read_table(fp)
                if "episode_index" not in ft.column_names:
                    raise SourceFieldError(str(fp), "final_obs", "episode_index", "column missing")
                idx = _arrow.to_numpy(ft.column("episode_index"), "int64")
                for i, e in enumerate(idx.tolist()):
                    if e in self.finals:
                        raise SourceFieldError(str(fp), f"episode_{e:06d}", "episode_index", "two final observations")
                    self.finals[e] = ft.slice(i, 1)
        else:
            for key, ft in feats.items():
                if key in AUTO_FEATURES or key in FLAG_FEATURES or ft.get("dtype") in ("string", "language"):
                    continue
                self.fmap[key] = stream_name(key, ft["dtype"])
        lp = self.root / "meta" / "ldp_episodes.parquet"
        if lp.exists():
            for r in _parquet(lp, pq.read_table).to_pylist():
                self.ldp[int(r["episode_index"])] = r
        self._loaded = True

    def _load_v3(self) -> None:
        files = sorted((self.root / "meta" / "episodes").glob("chunk-*/file-*.parquet"))
        if not files:
            raise SourceError(self.uri, "no meta/episodes/chunk-*/file-*.parquet (v3.0 episode table)")
        rows: list[dict[str, Any]] = []
        cols = ["episode_index", "length", "dataset_from_index", "dataset_to_index", "data/chunk_index",
                "data/file_index", "tasks"]
        for f in files:
            t = _parquet(f, pq.read_table)
            missing = [c for c in cols if c not in t.column_names]
            if missing:
                raise SourceFieldError(str(f), "episodes", missing[0], "column missing")
            extra = [c for c in t.column_names if c.startswith("videos/")]
            rows.extend(t.select(cols + extra).to_pylist())
        self.episodes = sorted(rows, key=lambda r: r["episode_index"])
        tp = self.root / "meta" / "tasks.parquet"
        if tp.exists():
            import pandas as pd

            df = _parquet(tp, pd.read_parquet)
            self.tasks = {int(i): str(t) for t, i in zip(df.index, df["task_index"], strict=True)}

    def _load_v2(self) -> None:
        ep_path = self.root / "meta" / "episodes.jsonl"
        if not ep_path.exists():
            raise SourceError(self.uri, "no meta/episodes.jsonl (v2.1 episode list)")
        self.episodes = sorted(_jsonl(ep_path), key=lambda r: r["episode_index"])
        tp = self.root / "meta" / "tasks.jsonl"
        if tp.exists():
            self.tasks = {int(r["task_index"]): str(r["task"]) for r in _jsonl(tp)}

    def _data_file(self, ep: dict[str, Any]) -> Path:
        tpl = self.info["data_path"]
        if self.version == "v3.0":
            rel = tpl.format(chunk_index=ep["data/chunk_index"], file_index=ep["data/file_index"])
        else:
            chunk = int(ep["episode_index"]) // int(self.info.get("chunks_size", CHUNKS_SIZE))
            rel = tpl.format(episode_chunk=chunk, episode_index=ep["episode_index"])
        return self.root / rel

    def episode_keys(self) -> list[str]:
        self._load()
        return [f"episode_{int(e['episode_index']):06d}" for e in self.episodes]

    def validate(self) -> None:
        self._load()
        feats = self.info["features"]
        videos = [k for k, ft in feats.items() if ft.get("dtype") == "video" and k in self.fmap]
        if videos:
            _require_av(f"{self.uri}: decoding LeRobot video features ({', '.join(videos)})")
        for k in self.fmap:
            if k not in feats:
                raise SourceFieldError(self.uri, "info", k, "feature named in meta/ldp_data.json is not in info.json")
        seen: set[Path] = set()
        for ep in self.episodes:
            f = self._data_file(ep)
            if f in seen:
                continue
            seen.add(f)
            if not f.exists():
                raise SourceFieldError(self.uri, f"episode_{int(ep['episode_index']):06d}", "data",
                                       f"file {f.relative_to(self.root)} is missing")
            names = _parquet(f, pq.read_schema).names
            for k in self.fmap:
                if feats[k]["dtype"] != "video" and k not in names:
                    raise SourceFieldError(str(f), "data", k, "feature column missing")
            for k, ft in feats.items():  # every declared feature, mapped to a stream or not
                if ft.get("dtype") != "video" and k not in names:
                    raise SourceFieldError(str(f), "data", k, "declared in meta/info.json features, but the "
                                           "parquet file has no such column")
            if "episode_index" not in names:
                raise SourceFieldError(str(f), "data", "episode_index", "column missing")
        total = self.info.get("total_episodes")
        if total is not None and int(total) != len(self.episodes):
            raise SourceError(self.uri, f"info.json says {total} episodes but the episode table has {len(self.episodes)}")

    def _frames(self, ep: dict[str, Any]) -> pa.Table:
        f = self._data_file(ep)
        if self._file_cache is None or self._file_cache[0] != f:
            self._file_cache = (f, _parquet(f, pq.read_table))
        table = self._file_cache[1]
        idx = _arrow.to_numpy(table.column("episode_index"), "int64")
        rows = np.flatnonzero(idx == int(ep["episode_index"]))
        key = f"episode_{int(ep['episode_index']):06d}"
        if len(rows) == 0:
            raise SourceFieldError(str(f), key, "episode_index", "no frames for this episode")
        if rows[-1] - rows[0] + 1 != len(rows):
            raise SourceFieldError(str(f), key, "episode_index", "frames are not contiguous")
        part = table.slice(int(rows[0]), len(rows))
        if "frame_index" in part.column_names:
            fi = _arrow.to_numpy(part.column("frame_index"), "int64")
            order = np.argsort(fi, kind="stable")
            if not np.array_equal(fi[order], np.arange(len(fi))):
                raise SourceFieldError(str(f), key, "frame_index", "is not 0..length-1")
            if not np.array_equal(order, np.arange(len(fi))):
                part = part.take(pa.array(order))
        if int(ep.get("length", len(rows))) != len(rows):
            raise SourceFieldError(str(f), key, "length", f"{len(rows)} frames but the episode table says {ep['length']}")
        return part

    def iter_episodes(self) -> Iterator[Episode]:
        self._load()
        feats = self.info["features"]
        fps = float(self.info["fps"])
        for ep in self.episodes:
            e = int(ep["episode_index"])
            key = f"episode_{e:06d}"
            part = self._frames(ep)
            n = part.num_rows
            side = self.ldp.get(e)
            wanted = set(side["streams"]) if side is not None else None
            final = self.finals.get(e) if side is not None else None
            streams = self._streams(part, ep, key, wanted, video=True)
            if final is not None:  # the final observation an ldp-data export left out of the frames
                last = self._streams(final, ep, key, wanted, video=False)
                streams = {k: np.concatenate([v, last[k]]) for k, v in streams.items()}
                part = pa.concat_tables([part.select([c for c in part.column_names if c in final.column_names]),
                                         final.select([c for c in part.column_names if c in final.column_names])])
                n = part.num_rows
            if "action" in streams:
                a = streams["action"].astype(np.float32, copy=True)
                vcol = next((c for c in (self.valid_feature, LEGACY_VALID_FEATURE) if c in part.column_names), None)
                if vcol is not None:
                    ok = _arrow.to_numpy(part.column(vcol), "bool").reshape(n)
                    a[~ok] = np.nan
                streams["action"] = a
            info = {name: StreamInfo(names=s.names, units=s.units, rate_hz=s.rate_hz, source=s.source, resize=s.resize)
                    for name, s in self.specs.items() if name in streams}
            if side is not None:
                epi = Episode(
                    streams=streams, source_kind=side["source_kind"], source_uri=side["source_uri"],
                    source_key=side["source_key"], task=side["task"], optimal=tri(side["is_optimal"]),
                    success=tri(side["success"]), quality=side["quality"] or None, tags=list(side["tags"] or []),
                    attrs=json.loads(side["attrs"]) or {}, terminal_obs=bool(side["terminal_obs"]),
                    report=json.loads(side["report"]), stream_info=info,
                )
                splits = json.loads(side["splits"] or "{}")
            else:
                task = self._task(ep, part)
                success = None
                if "success" in streams and streams["success"].dtype == np.bool_:
                    success = bool(streams["success"][-1])
                for feat, ft in feats.items():
                    if feat in self.fmap and self.fmap[feat] not in info:
                        shape = ft.get("shape") or []
                        names = ft.get("names") if isinstance(ft.get("names"), list) and len(shape) == 1 else None
                        if names and not all(isinstance(x, str) for x in names):
                            names = None
                        info[self.fmap[feat]] = StreamInfo(names=names, rate_hz=fps, source=f"lerobot:{feat}")
                epi = Episode(
                    streams=streams, source_kind="lerobot", source_uri=self.uri, source_key=key, task=task,
                    optimal=None, success=success,
                    attrs={"lerobot": {"codebase_version": self.version, "robot_type": self.info.get("robot_type"),
                                       "fps": self.info["fps"], "episode_index": e}},
                    stream_info={k: v for k, v in info.items() if k in streams},
                )
                splits = {}
            if splits:
                self.splits_of[id(epi)] = splits
            yield epi

    def _streams(self, part: pa.Table, ep: dict[str, Any], key: str, wanted: set[str] | None, *,
                 video: bool) -> dict[str, np.ndarray]:
        """The mapped features of ``part`` as store streams (``video=False``: video features are
        PNG columns of the table, as in the final-observation file)."""
        feats = self.info["features"]
        n = part.num_rows
        streams: dict[str, np.ndarray] = {}
        for feat, name in self.fmap.items():
            if wanted is not None and name not in wanted:
                continue
            ft = feats[feat]
            spec = self.specs.get(name)
            try:
                if ft["dtype"] == "video" and video:
                    arr = self._decode_video(feat, ep, n)
                elif ft["dtype"] in ("image", "video"):
                    if feat not in part.column_names:
                        raise ValueError("column missing")
                    arr = _arrow.decode_images(_arrow.image_bytes(part.column(feat), self.root),
                                               spec.shape if spec else ft.get("shape"))
                else:
                    arr = _arrow.to_numpy(part.column(feat), ft["dtype"])
                    if spec is not None:
                        arr = arr.reshape(n, *spec.shape).astype(spec.dtype, copy=False)
                    elif arr.ndim == 1 and name not in NEXT_STREAMS:
                        arr = arr.reshape(n, 1)
            except (ValueError, OSError, KeyError) as exc:
                raise SourceFieldError(self.uri, key, feat, str(exc)) from None
            streams[name] = arr
        return streams

    def _task(self, ep: dict[str, Any], part: pa.Table) -> str:
        if "task_index" in part.column_names and self.tasks:
            ti = int(_arrow.to_numpy(part.column("task_index").slice(0, 1), "int64")[0])
            if ti in self.tasks:
                return self.tasks[ti]
        tasks = ep.get("tasks") or []
        return str(tasks[0]) if tasks else ""

    def _decode_video(self, feat: str, ep: dict[str, Any], n: int) -> np.ndarray:
        av = _require_av(f"{self.uri}: decoding video feature {feat}")
        fps = float(self.info["fps"])
        if self.version == "v3.0":
            tpl = self.info.get("video_path") or VIDEO_PATH
            path = self.root / tpl.format(video_key=feat, chunk_index=ep[f"videos/{feat}/chunk_index"],
                                          file_index=ep[f"videos/{feat}/file_index"])
            t0 = float(ep[f"videos/{feat}/from_timestamp"])
        else:
            chunk = int(ep["episode_index"]) // int(self.info.get("chunks_size", CHUNKS_SIZE))
            tpl = self.info.get("video_path") or "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4"
            path = self.root / tpl.format(episode_chunk=chunk, video_key=feat, episode_index=ep["episode_index"])
            t0 = 0.0
        if not path.exists():
            raise ValueError(f"video file {path.name} is missing")
        frames: list[np.ndarray] = []
        with av.open(str(path)) as container:
            stream = container.streams.video[0]
            tb = float(stream.time_base)
            if t0 > 0:
                container.seek(int(t0 / tb), stream=stream, backward=True, any_frame=False)
            for frame in container.decode(stream):
                t = frame.pts * tb if frame.pts is not None else t0 + len(frames) / fps
                i = int(round((t - t0) * fps))
                if i < len(frames):
                    continue  # before the episode (decoding starts at the keyframe before it)
                if i >= n:
                    break
                if i != len(frames):
                    raise ValueError(f"{path.name}: frame {len(frames)} of the episode is missing (next is {i})")
                frames.append(frame.to_ndarray(format="rgb24"))
        if len(frames) != n:
            raise ValueError(f"decoded {len(frames)} frames of {path.name}, expected {n}")
        return np.stack(frames)

    def close(self) -> None:
        self._file_cache = None


def _parquet(path: Path, read: Any) -> Any:
    """``read(path)`` (a parquet reader), or a one-line :class:`SourceError` naming the file."""
    try:
        return read(path)
    except (OSError, ValueError, pa.ArrowException) as exc:
        msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise SourceError(str(path), f"cannot be read as parquet (truncated or corrupt?): {msg}") from None


def _jsonl(path: Path) -> list[dict[str, Any]]:
    out = []
    for i, line in enumerate(path.read_text().splitlines()):
        if line.strip():
            try:
                out.append(json.loads(line))
            except json.JSONDecodeError as exc:
                raise SourceError(str(path), f"line {i + 1}: not valid JSON: {exc}") from None
    return out
