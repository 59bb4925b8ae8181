"""Hugging Face ``datasets`` export and import.

Export writes a ``datasets.Dataset`` with :meth:`~datasets.Dataset.save_to_disk`: one row per
step, in episode order. Columns:

* every stream under its store name (``obs/agentview_image`` as ``datasets.Image`` holding a
  lossless PNG, vectors as fixed-length ``List``; ``action`` NaN where ``action_valid`` is false);
* ``episode_index`` (0..E-1 in the export), ``frame_index`` (step within the episode), ``index``
  (row);
* the episode's facts, repeated on each of its rows: ``task``, ``optimal`` and ``success``
  (bool, null = unknown), ``has_actions``, ``quality``, ``tags`` and one ``split/<name>``
  column per split name (null = not in that split).

``ldp_data.json`` beside the dataset files keeps what a column cannot: the store's stream specs
and, per episode, its source kind/uri/key, attrs, report, streams and content hash. Import
(:class:`HFSource`) reads both and rebuilds the same episodes pixel for pixel; a dataset without
the sidecar (any other ``save_to_disk`` folder with an ``episode_index`` column) is imported
too, with unknown flags.
"""

from __future__ import annotations

import contextlib
import json
import shutil
import tempfile
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
from pydantic import ValidationError

from ldp_data.episode import Episode, StreamInfo
from ldp_data.errors import SourceError, SourceFieldError
from ldp_data.interop import _arrow
from ldp_data.interop.common import (
    FORMAT_VERSION,
    ExportResult,
    episode_meta,
    output_dir,
    read_export_steps,
    select_for_export,
)
from ldp_data.interop.models import ExportedEpisode, HFSidecar
from ldp_data.models import StreamSpec
from ldp_data.sources.base import EpisodeSource
from ldp_data.store import Store

SIDECAR = "ldp_data.json"
SIDECAR_FORMAT = "ldp-data-hf"
BOOKKEEPING = ("episode_index", "frame_index", "index", "timestamp", "task", "optimal", "success",
               "has_actions", "quality", "tags", "action_valid")
TOP_LEVEL_STREAMS = ("action", "reward", "done", "state", "success")


def _features(sel_specs: dict[str, StreamSpec], split_names: list[str]) -> Any:
    import datasets

    feats: dict[str, Any] = {}
    for name, spec in sel_specs.items():
        if spec.kind == "image":
            feats[name] = datasets.Image()
        else:
            f: Any = datasets.Value(np.dtype(spec.dtype).name)
            for n in reversed(spec.shape):
                f = datasets.Sequence(f, length=int(n))
            feats[name] = f
    if "action" in sel_specs:
        feats["action_valid"] = datasets.Value("bool")
    feats.update({
        "episode_index": datasets.Value("int64"), "frame_index": datasets.Value("int64"),
        "index": datasets.Value("int64"), "task": datasets.Value("string"),
        "optimal": datasets.Value("bool"), "success": datasets.Value("bool"),
        "has_actions": datasets.Value("bool"), "quality": datasets.Value("string"),
        "tags": datasets.Sequence(datasets.Value("string")),
    })
    for s in split_names:
        feats[f"split/{s}"] = datasets.Value("string")
    return datasets.Features(feats)


def export_hf(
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
    """Write the selected episodes as a ``datasets.Dataset`` folder at ``out``."""
    import datasets
    from datasets.arrow_writer import ArrowWriter

    t0 = time.perf_counter()
    sel = select_for_export(store, where, split, fmt="hf", requires_actions=False, drop_action_free=drop_action_free)
    split_names = sorted({k for r in sel.records for k in r.splits})
    features = _features(sel.specs, split_names)
    schema = features.arrow_schema
    if on_total:
        on_total(len(sel.records))
    metas = []
    with output_dir(out, overwrite=overwrite, store_path=store.path) as tmp:
        build = Path(tempfile.mkdtemp(prefix=".build-", dir=tmp.parent))
        try:
            arrow_path = build / "rows.arrow"
            writer = ArrowWriter(schema=schema, path=str(arrow_path), writer_batch_size=1000)
            row = 0
            for e, rec in enumerate(sel.records):
                data = read_export_steps(store, rec, sel.streams)
                n = rec.length
                cols: dict[str, pa.Array] = {}
                for name, spec in sel.specs.items():
                    arr = data[name]
                    cols[name] = _arrow.image_array(arr) if spec.kind == "image" else _arrow.vector_array(
                        arr.astype(spec.dtype, copy=False))
                if "action" in sel.specs:
                    cols["action_valid"] = pa.array(data["action_valid"])
                cols["episode_index"] = pa.array(np.full(n, e, np.int64))
                cols["frame_index"] = pa.array(np.arange(n, dtype=np.int64))
                cols["index"] = pa.array(np.arange(row, row + n, dtype=np.int64))
                cols["task"] = pa.array([rec.task] * n, pa.string())
                cols["optimal"] = pa.array([rec.optimal] * n, pa.bool_())
                cols["success"] = pa.array([rec.success] * n, pa.bool_())
                cols["has_actions"] = pa.array([rec.has_actions] * n, pa.bool_())
                cols["quality"] = pa.array([rec.quality or ""] * n, pa.string())
                cols["tags"] = pa.array([sorted(rec.tags)] * n, pa.list_(pa.string()))
                for s in split_names:
                    cols[f"split/{s}"] = pa.array([rec.splits.get(s)] * n, pa.string())
                writer.write_table(pa.Table.from_arrays([cols[f.name] for f in schema], schema=schema))
                meta = episode_meta(store, rec)
                meta["episode_index"] = e
                meta["from_index"], meta["to_index"] = row, row + n
                metas.append(meta)
                row += n
                if on_episode:
                    on_episode(n)
            writer.finalize()
            info = datasets.DatasetInfo(
                description=f"ldp-data export of {len(sel.records)} episodes ({row} steps); "
                            f"per-episode metadata in {SIDECAR}",
                features=features,
            )
            ds = datasets.Dataset.from_file(str(arrow_path), info=info)
            with quiet_datasets():
                ds.save_to_disk(str(tmp))
            del ds
        finally:
            shutil.rmtree(build, ignore_errors=True)
        sidecar = HFSidecar(version=FORMAT_VERSION, n_episodes=len(sel.records), n_frames=row, streams=sel.specs,
                            split_names=split_names, episodes=[ExportedEpisode.model_validate(m) for m in metas])
        (tmp / SIDECAR).write_text(sidecar.model_dump_json(indent=1))
    return ExportResult(format="hf", out=str(out), episodes=len(sel.records), frames=row, streams=sel.streams,
                        dropped_action_free=len(sel.dropped_action_free), seconds=time.perf_counter() - t0)


@contextlib.contextmanager
def quiet_datasets() -> Iterator[None]:
    """Silence ``datasets``' own tqdm bars (the CLI shows its own progress)."""
    import datasets

    was = datasets.are_progress_bars_disabled()
    datasets.disable_progress_bars()
    try:
        yield
    finally:
        if not was:
            datasets.enable_progress_bars()


# -- import ------------------------------------------------------------------------------------
def _stream_name_for(col: str, is_image: bool) -> str:
    """A foreign column's store name: images become ``obs/<col>_image``, vectors ``obs/<col>``."""
    if "/" in col or col in TOP_LEVEL_STREAMS:
        return col
    if is_image:
        return f"obs/{col}" if col.endswith("_image") else f"obs/{col}_image"
    return f"obs/{col}"


class HFSource(EpisodeSource):
    """A ``save_to_disk`` folder of a ``datasets.Dataset`` with one row per step."""

    kind = "hf"

    def __init__(self, path: str | Path, splits_of: dict[int, dict[str, str]] | None = None) -> None:
        self.path = Path(path)
        self.uri = str(path)
        self.splits_of = splits_of if splits_of is not None else {}
        self._ds: Any = None
        self._sidecar: dict[str, Any] | None = None
        self._ranges: list[tuple[int, int]] | None = None
        self._columns: dict[str, tuple[str, bool]] = {}  # column -> (stream, is_image)

    # -- opening ---------------------------------------------------------------------------
    def _open(self) -> Any:
        if self._ds is not None:
            return self._ds
        import datasets

        if not self.path.is_dir():
            raise SourceError(self.uri, "not a folder (expected a datasets.save_to_disk folder)")
        for f in sorted(self.path.glob("*.arrow")):
            _check_arrow_file(f)
        for name in ("state.json", "dataset_info.json"):
            meta = self.path / name
            if meta.is_file():
                try:
                    json.loads(meta.read_text())
                except (ValueError, UnicodeDecodeError) as exc:
                    raise SourceError(str(meta), f"not valid JSON: {exc}") from None
        try:
            ds = datasets.load_from_disk(str(self.path))
        except FileNotFoundError as exc:
            raise SourceError(self.uri, f"not a datasets.save_to_disk folder ({exc})") from None
        except (OSError, ValueError, KeyError, pa.ArrowException) as exc:
            raise SourceError(self.uri, f"cannot be loaded with datasets.load_from_disk: {_first_line(exc)}") from None
        if isinstance(ds, datasets.DatasetDict):
            raise SourceError(self.uri, f"is a DatasetDict ({', '.join(ds)}); give the folder of one split")
        if getattr(ds, "_indices", None) is not None:
            ds = ds.flatten_indices()
        self._ds = ds
        side = self.path / SIDECAR
        if side.exists():
            try:
                self._sidecar = json.loads(side.read_text())
            except json.JSONDecodeError as exc:
                raise SourceError(str(side), f"not valid JSON: {exc}") from None
            if self._sidecar.get("format") != SIDECAR_FORMAT:
                raise SourceError(str(side), f"format is '{self._sidecar.get('format')}', expected '{SIDECAR_FORMAT}'")
            if self._sidecar.get("version") != FORMAT_VERSION:
                raise SourceError(str(side), f"version {self._sidecar.get('version')} is not the supported {FORMAT_VERSION}")
            try:
                HFSidecar.model_validate(self._sidecar)
            except ValidationError as exc:
                err = exc.errors()[0]
                where = ".".join(str(x) for x in err["loc"])
                raise SourceError(str(side), f"{where}: {err['msg']}") from None
        return ds

    def _table(self) -> pa.Table:
        data = self._open().data
        return data.table if hasattr(data, "table") else data

    def _plan(self) -> None:
        if self._ranges is not None:
            return
        import datasets

        ds = self._open()
        feats = ds.features
        if "episode_index" not in feats:
            raise SourceError(self.uri, "no 'episode_index' column: cannot tell where episodes start")
        ep = _arrow.to_numpy(self._table().column("episode_index"), "int64")
        if len(ep) == 0:
            raise SourceError(self.uri, "the dataset has no rows")
        cut = np.flatnonzero(np.diff(ep)) + 1
        starts = np.concatenate([[0], cut])
        stops = np.concatenate([cut, [len(ep)]])
        if len(set(ep[starts].tolist())) != len(starts):
            raise SourceError(self.uri, "rows of an episode are not contiguous (episode_index repeats after a gap)")
        self._ranges = [(int(a), int(b)) for a, b in zip(starts, stops, strict=True)]
        if self._sidecar is not None:
            for name, spec in self._sidecar["streams"].items():
                if name not in feats:
                    raise SourceFieldError(self.uri, "dataset", name, f"column listed in {SIDECAR} is missing")
                self._columns[name] = (name, spec["kind"] == "image")
            return
        for col, f in feats.items():
            if col in BOOKKEEPING or col.startswith("split/"):
                continue
            is_image = isinstance(f, datasets.Image)
            if not is_image and not _numeric_feature(f):
                continue  # strings and other non-numeric columns are not streams
            self._columns[col] = (_stream_name_for(col, is_image), is_image)
        if not self._columns:
            raise SourceError(self.uri, "no image or numeric columns to import")

    def episode_keys(self) -> list[str]:
        self._plan()
        assert self._ranges is not None
        if self._sidecar is not None:
            return [f"episode_index={m['episode_index']}" for m in self._sidecar["episodes"]]
        return [f"episode_index={i}" for i in range(len(self._ranges))]

    def validate(self) -> None:
        self._plan()
        assert self._ranges is not None
        table = self._table()
        if self._sidecar is not None:
            eps = self._sidecar["episodes"]
            if len(eps) != len(self._ranges):
                raise SourceError(self.uri, f"{SIDECAR} lists {len(eps)} episodes but the dataset has {len(self._ranges)}")
            for meta, (a, b) in zip(eps, self._ranges, strict=True):
                if b - a != meta["length"]:
                    raise SourceFieldError(self.uri, f"episode_index={meta['episode_index']}", "length",
                                           f"{b - a} rows but {SIDECAR} says {meta['length']}")
            for name, spec in self._sidecar["streams"].items():
                t = table.schema.field(name).type
                if spec["kind"] == "image":
                    if not (pa.types.is_struct(t) and t.get_field_index("bytes") >= 0):
                        raise SourceFieldError(self.uri, "dataset", name, f"expected an Image column, found {t}")
                    continue
                want = _arrow.arrow_type(spec["dtype"], spec["shape"])
                if t != want:
                    raise SourceFieldError(self.uri, "dataset", name, f"column type {t} does not match the stream spec {want}")
        frame = table.column("frame_index") if "frame_index" in table.column_names else None
        if frame is not None:
            fi = _arrow.to_numpy(frame, "int64")
            for e, (a, b) in enumerate(self._ranges):
                if not np.array_equal(fi[a:b], np.arange(b - a)):
                    raise SourceFieldError(self.uri, f"episode {e}", "frame_index", "is not 0..length-1 in row order")

    # -- reading ---------------------------------------------------------------------------
    def iter_episodes(self) -> Iterator[Episode]:
        self._plan()
        assert self._ranges is not None
        table = self._table()
        specs = {k: StreamSpec.model_validate(v) for k, v in (self._sidecar or {}).get("streams", {}).items()}
        for e, (a, b) in enumerate(self._ranges):
            part = table.slice(a, b - a)
            meta = self._sidecar["episodes"][e] if self._sidecar is not None else None
            key = f"episode_index={e}"
            streams: dict[str, np.ndarray] = {}
            for col, (name, is_image) in self._columns.items():
                if meta is not None and name not in meta["streams"]:
                    continue  # the episode never had it (e.g. action-free): the store fills NaN
                spec = specs.get(name)
                try:
                    if is_image:
                        arr = _arrow.decode_images(_arrow.image_bytes(part.column(col), self.path),
                                                   spec.shape if spec else None)
                    else:
                        arr = _arrow.to_numpy(part.column(col), spec.dtype if spec else None)
                except (ValueError, OSError) as exc:
                    raise SourceFieldError(self.uri, key, col, str(exc)) from None
                if spec is not None and list(arr.shape[1:]) != spec.shape:
                    raise SourceFieldError(self.uri, key, col, f"per-step shape {list(arr.shape[1:])} != spec {spec.shape}")
                streams[name] = arr
            if "action" in streams:
                streams["action"] = streams["action"].astype(np.float32, copy=False)
            if meta is not None:
                ep = Episode(
                    streams=streams, source_kind=meta["source_kind"], source_uri=meta["source_uri"],
                    source_key=meta["source_key"], task=meta["task"], optimal=meta["optimal"],
                    success=meta["success"], quality=meta["quality"] or None, tags=list(meta["tags"]),
                    attrs=meta["attrs"] or {}, terminal_obs=bool(meta["terminal_obs"]), report=meta["report"],
                    stream_info={n: _stream_info(specs[n]) for n in streams if n in specs},
                )
                splits = dict(meta.get("splits") or {})
            else:
                ep, splits = self._foreign_episode(part, streams, key)
            if splits:
                self.splits_of[id(ep)] = splits
            yield ep

    def _foreign_episode(self, part: pa.Table, streams: dict[str, np.ndarray], key: str) -> tuple[Episode, dict[str, str]]:
        first = part.slice(0, 1).to_pylist()[0]
        ep = Episode(streams=streams, source_kind="hf", source_uri=self.uri, source_key=key,
                     task=str(first.get("task") or ""), optimal=first.get("optimal"),
                     success=first.get("success"), quality=first.get("quality") or None,
                     tags=list(first.get("tags") or []))
        if "action" in streams and not np.isfinite(streams["action"]).any():
            del streams["action"]
        splits = {k[6:]: v for k, v in first.items() if k.startswith("split/") and v}
        return ep, splits

    def close(self) -> None:
        self._ds = None


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


def _check_arrow_file(path: Path) -> None:
    """Read one Arrow file of the folder whole (memory-mapped) and check its structure (offsets,
    lengths, buffers), or raise a one-line :class:`SourceError` naming it."""
    try:
        with pa.memory_map(str(path)) as m:
            table = pa.ipc.open_stream(m).read_all()
            table.validate(full=True)
            hf_meta = (table.schema.metadata or {}).get(b"huggingface")
            if hf_meta is not None:
                json.loads(hf_meta)  # the features datasets reads back from the schema
    except (OSError, ValueError, UnicodeDecodeError, pa.ArrowException) as exc:
        raise SourceError(str(path), f"cannot be read as Arrow (truncated or corrupt?): {_first_line(exc)}") from None


def _numeric_feature(f: Any) -> bool:
    import datasets

    list_types = tuple(t for t in (getattr(datasets, n, None) for n in ("List", "LargeList", "Sequence"))
                       if isinstance(t, type))
    while isinstance(f, list_types):
        f = f.feature
    if isinstance(f, datasets.Value):
        return f.dtype in ("bool", "int8", "int16", "int32", "int64", "uint8", "uint16", "uint32", "uint64",
                           "float16", "float32", "float64")
    return False


def _stream_info(spec: StreamSpec) -> StreamInfo:
    return StreamInfo(names=spec.names, units=spec.units, rate_hz=spec.rate_hz, source=spec.source, resize=spec.resize)

