"""The episode store: one zarr v3 hierarchy holding every episode with honest flags.

Layout (the contract is ``docs/store-format.md``)::

    zarr.json                 root group; attribute ``ldp_data`` = StoreInfo (the commit point)
    data/<stream>             per-step arrays concatenated over episodes (images sharded)
    data/action_valid         per-step bool: the action row is real (never fabricated)
    meta/episode_ends         int64, one per episode (Diffusion Policy's convention)
    meta/episodes/<column>    the episode table, one array (numbers) or text group per column
    meta/provenance           text group: one JSON record per command that changed the store
    .ldp-lock                 the single-writer lock

Appending writes the episode's rows past the committed counts, then its table row, then
rewrites the root attribute with the new counts. Only that last (atomic) write makes the
episode visible; a crash before it leaves rows that readers ignore and the next writer drops.

Every array is in a core zarr v3 data type: text is UTF-8 ``bytes`` plus ``offsets`` (``_text.py``).
A version-1 store (text in zarr-python's ``string`` type) opens read-only until
``ldp-data migrate`` (``migrate.py``) rewrites it.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import time
import traceback
import uuid
import warnings
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import zarr
from zarr.codecs import BloscCodec, ZstdCodec

from ldp_data import __version__
from ldp_data.episode import Episode
from ldp_data.errors import (
    EpisodeNotFoundError,
    ReadOnlyStoreError,
    StoreError,
    StoreFormatError,
    StoreFormatWarning,
)
from ldp_data.models import (
    DEFAULT_FRAMES_PER_CHUNK,
    DEFAULT_IMAGE_CODEC,
    READABLE_VERSIONS,
    SCHEMA_VERSION,
    CommitState,
    EpisodeRecord,
    ProvenanceRecord,
    StoreInfo,
    StreamSpec,
)
from ldp_data.store import _read
from ldp_data.store._direct import DirectAppender, DirectReader, EncodedRows, FrameEncoding, supported
from ldp_data.store._extra import SCORE_PREFIX, column_attrs, drop_column, is_extra, write_column
from ldp_data.store._frames import frame_encoding_for
from ldp_data.store._lock import WriterLock
from ldp_data.store._nodes import NodeWriter, grow_capacity, resize
from ldp_data.store._prepare import PreparedEpisode, prepare_episode
from ldp_data.store._table import FLUSH_EVERY, Table, create_columns
from ldp_data.store._text import TextColumn, create_text_column
from ldp_data.store.query import Query, as_query

MANAGED_STREAMS = ("action_valid",)
GROUP_SECONDS = 0.5  # grouped_commits(): commit at least this often ...
GROUP_EPISODES = 64  # ... and after at most this many appends
_BUILD_PREFIX = ".{name}.ldp-new-"  # hidden sibling a new store is built in before its rename
LOWDIM_CHUNK = 4096


def _now() -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())


def make_codec(spec: str, sample: np.ndarray | None = None) -> Any:
    """``'zstd:3'``, ``'blosc-lz4:5'``, ``'blosc-zstd:3'`` → a zarr v3 bytes-to-bytes codec;
    ``'none'`` → no compression (raw frames: the fastest random reads, the largest store);
    ``'zstd-dict:3'`` → zstd with a raw-content dictionary of frames of ``sample`` (the stream's
    first rows; ``store/zstd_dict.py``: not a zarr core codec)."""
    name, _, level_s = spec.partition(":")
    if name == "none":
        return None
    try:
        level = int(level_s) if level_s else 3
    except ValueError:
        raise StoreError(f"codec '{spec}': the level must be an integer") from None
    if name == "zstd":
        return ZstdCodec(level=level)
    if name == "zstd-dict":
        from ldp_data.store.zstd_dict import ZstdDictCodec, sample_dictionary

        return ZstdDictCodec(level=level, dictionary=sample_dictionary(sample), dict_type="raw")
    if name.startswith("blosc-"):
        return BloscCodec(cname=name[6:], clevel=level, shuffle="noshuffle")
    raise StoreError(f"unknown codec '{spec}' (use zstd:N, zstd-dict:N, none, blosc-lz4:N or blosc-zstd:N)")


def _image_codec_for(codec: str, first: np.ndarray) -> str:
    """A new image stream's codec: the store's, except that ``zstd-dict:N`` falls back to plain
    ``zstd:N`` for a stream whose first episode the dictionary does not shrink by at least
    ``zstd_dict.MIN_GAIN`` (it would cost encode and decode time for little size)."""
    name, _, level = codec.partition(":")
    if name != "zstd-dict":
        return codec
    from ldp_data.store.zstd_dict import dictionary_pays

    lvl = int(level) if level else 3
    return codec if dictionary_pays(first, lvl) else f"zstd:{lvl}"


def lowdim_chunk_rows(spec: StreamSpec) -> int:
    """Rows per chunk for a non-image stream: about 64 KB raw, between 256 and 4096 rows, so
    the read-modify-write of the last chunk on every append stays small."""
    row = np.dtype(spec.dtype).itemsize * int(np.prod(spec.shape or [1]))
    return int(min(LOWDIM_CHUNK, max(256, 65536 // max(row, 1))))


def _fill_for(dtype: np.dtype) -> Any:
    if np.issubdtype(dtype, np.floating):
        return float("nan")
    if dtype == np.bool_:
        return False
    return 0


def _kind_for(name: str, arr: np.ndarray) -> str:
    if name.endswith("_image"):
        return "image"
    if name == "action":
        return "action"
    if name.startswith("latent"):
        return "latent"
    if arr.dtype == np.bool_:
        return "mask"
    if arr.ndim == 1:
        return "scalar"
    return "lowdim"


@dataclass(frozen=True)
class AppendResult:
    id: int | None  # None when the episode was a duplicate and nothing was written
    duplicate: bool
    duplicate_of: int | None = None


def empty_nodes(root: zarr.Group | NodeWriter) -> None:
    """The groups and arrays of a new, empty store, under ``root`` (a zarr group, or a
    :class:`NodeWriter` on one, which :meth:`Store.create` uses: the same files, faster)."""
    data = root.create_group("data")
    data.create_array("action_valid", shape=(0,), dtype=bool, chunks=(LOWDIM_CHUNK,), fill_value=False)
    meta = root.create_group("meta")
    meta.create_array("episode_ends", shape=(0,), dtype=np.int64, chunks=(LOWDIM_CHUNK,), fill_value=0)
    create_text_column(meta, "provenance", "json")
    create_columns(meta.create_group("episodes"))


class Store:
    """Front object over a store directory. Open with :meth:`open`, :meth:`create` or
    :meth:`open_or_create`; use as a context manager to release the writer lock."""

    def __init__(self, root: zarr.Group, path: str, writable: bool, lock: WriterLock | None,
                 new: bool = False) -> None:
        self._root = root
        self.path = path
        self.writable = writable
        self._lock = lock
        self._local_root = None if "://" in path else Path(path)
        self.info = self._read_info()
        self.format_version = self.info.schema_version
        if self.format_version != SCHEMA_VERSION:
            notice = (f"{path}: store format version {self.format_version} (text in zarr-python's 'string' "
                      f"type, unreadable by other zarr v3 readers) opens read-only with this ldp-data; "
                      f"run 'ldp-data migrate {path}' to upgrade it in place to version {SCHEMA_VERSION}")
            if writable:
                raise StoreError(notice)
            warnings.warn(notice, StoreFormatWarning, stacklevel=3)
        self.table = self._load_table()
        self._hashes: dict[str, int] | None = None
        self._op: ProvenanceRecord | None = None
        self._arrays: dict[str, zarr.Array] = {}
        self._clean_from: dict[str, int] = {}  # stream -> first row never written since recovery
        self._appenders: dict[str, DirectAppender | None] = {}
        self._readers: dict[str, DirectReader | None] = {}
        self._created: str | None = None  # "path" / "dir" when this process created the store
        self._group: _Group | None = None  # set inside grouped_commits()
        self._unflushed = False  # an appender holds rows that a grouped commit has not written yet
        if writable and not new:  # a store this process just made empty has nothing to recover
            self._recover()
        elif not writable:  # a writer killed mid-way through a label / split: show the journalled edit whole
            pending = root["meta"].attrs.get("pending_update")
            for col, (ids, vals) in (pending or {}).items():  # type: ignore[union-attr]
                self.table.set_values(col, np.asarray(ids, dtype=np.int64), list(vals))

    # -- opening -------------------------------------------------------------------------
    @classmethod
    def create(
        cls,
        path: str | Path,
        *,
        image_codec: str = DEFAULT_IMAGE_CODEC,
        frames_per_chunk: int = DEFAULT_FRAMES_PER_CHUNK,
        steps_per_shard: int = 256,
        command: str = "create",
    ) -> Store:
        """Create a new, empty store at ``path`` (which must not exist, or be an empty directory).

        ``image_codec``, ``frames_per_chunk`` and ``steps_per_shard`` set the layout of the image
        streams it will get (defaults: :data:`~ldp_data.models.DEFAULT_FRAMES_PER_CHUNK` frames per
        zstd chunk, 256 steps per shard file); the store records them, so any later reader and
        writer follows them.

        Creation is atomic: the store is built in a hidden sibling directory and renamed into
        place only once its commit point is written, so a kill during creation leaves either no
        store or a whole empty one, never a bare zarr group. ``command`` is what the writer lock
        names while this process holds it.
        """
        p = Path(path)
        if p.exists() and (not p.is_dir() or any(p.iterdir())):
            raise StoreError(f"{p}: exists and is not empty; open it instead of creating it")
        if frames_per_chunk < 1 or steps_per_shard < 1:
            raise StoreError(f"frames_per_chunk and steps_per_shard must be at least 1, got {frames_per_chunk}, {steps_per_shard}")
        if steps_per_shard % frames_per_chunk:
            raise StoreError("steps_per_shard must be a multiple of frames_per_chunk")
        make_codec(image_codec)
        existed = p.exists()
        p.parent.mkdir(parents=True, exist_ok=True)
        _remove_abandoned_builds(p)
        tmp = p.parent / f"{_BUILD_PREFIX.format(name=p.name)}{os.getpid()}-{uuid.uuid4().hex[:8]}"
        tmp.mkdir()
        lock = WriterLock(tmp)
        lock.acquire(command)
        try:
            root = zarr.open_group(str(tmp), mode="a", zarr_format=3)
            empty_nodes(NodeWriter(tmp))  # their zarr.json as zarr writes them, without its ~2 ms each
            info = StoreInfo(created=_now(), tool_version=__version__, image_codec=image_codec,
                             frames_per_chunk=frames_per_chunk, steps_per_shard=steps_per_shard)
            info.streams["action_valid"] = StreamSpec(dtype="bool", shape=[], kind="mask", codec="zstd:3")
            root.attrs["ldp_data"] = info.model_dump(mode="json")
            try:
                os.rename(tmp, p)  # replaces an empty directory; fails if another writer got there first
            except OSError:
                raise StoreError(f"{p}: another process created a store here at the same time; "
                                 "rerun to add to it") from None
            lock.path = p / lock.path.name  # the flock is on the file, which moved with the directory
            root = zarr.open_group(str(p), mode="r+", zarr_format=3)
        except BaseException:
            lock.release()
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        st = cls(root, str(p), writable=True, lock=lock, new=True)
        st._created = "dir" if existed else "path"
        return st

    @classmethod
    def open(cls, path: str | Path, mode: str = "r", *, command: str = "") -> Store:
        """``mode='r'`` reads (local path or any fsspec URL); ``mode='a'`` takes the writer lock.
        A collection manifest (``store/collection.py``) opens as a :class:`Collection` of its shards."""
        if mode not in ("r", "a"):
            raise StoreError(f"mode must be 'r' or 'a', got '{mode}'")
        spath = str(path)
        from ldp_data.store.collection import Collection, is_manifest

        if is_manifest(spath):
            return Collection.open(spath, mode, command=command)  # type: ignore[return-value]
        is_url = "://" in spath
        if not is_url and not (Path(spath) / "zarr.json").exists():
            raise StoreError(f"{spath}: no store here (create one with an ingest command or Store.create)")
        lock = None
        if mode == "a":
            if is_url:
                raise StoreError(f"{spath}: remote stores are read-only; write to a local directory")
            lock = WriterLock(Path(spath))
            lock.acquire(command)
        try:
            root = zarr.open_group(spath, mode="r" if mode == "r" else "r+", zarr_format=3)
            return cls(root, spath, writable=mode == "a", lock=lock)
        except BaseException:
            if lock:
                lock.release()
            raise

    @classmethod
    def open_or_create(cls, path: str | Path, *, command: str = "", **create_kw: Any) -> Store:
        """Open ``path`` for writing, or create it. A store this call created is removed again
        (the path left as it was) when the ``with`` block ends in an error before any episode
        was committed: a failed first ingest leaves nothing behind."""
        p = Path(path)
        if (p / "zarr.json").exists():
            return cls.open(p, mode="a", command=command)
        from ldp_data.store.collection import is_manifest

        if is_manifest(p):  # new episodes go into a shard
            raise ReadOnlyStoreError(f"{p}: a collection manifest does not take new episodes: write to a new "
                                     f"shard, then add it with 'ldp-data collection create'")
        return cls.create(p, command=command or "create", **create_kw)

    def close(self) -> None:
        if self.writable and self._lock is not None:
            self._end_group()
            self.flush_table()
            self._trim()  # leave arrays exactly as long as the data, for plain-zarr readers
        if self._lock is not None:
            self._lock.release()
            self._lock = None
        self.writable = False

    def __enter__(self) -> Store:
        return self

    def __exit__(self, exc_type: object, *exc: object) -> None:
        failed_new = exc_type is not None and self._created is not None and self.writable \
            and self.info.commit.n_episodes == 0 and self._local_root is not None
        if not failed_new:
            self.close()
            return
        # a first ingest that failed: take the store away while still holding its lock
        root = self._local_root
        assert root is not None
        gone = root.parent / f"{_BUILD_PREFIX.format(name=root.name)}{os.getpid()}-{uuid.uuid4().hex[:8]}"
        try:
            os.rename(root, gone)
            shutil.rmtree(gone, ignore_errors=True)
            if self._created == "dir":
                root.mkdir(exist_ok=True)
        finally:
            self.writable = False
            if self._lock is not None:
                self._lock.release()
                self._lock = None

    def _data_array(self, name: str) -> zarr.Array:
        arr = self._arrays.get(name)
        if arr is None:
            arr = self._arrays[name] = self._root[f"data/{name}"]
        return arr

    def _meta_array(self, name: str) -> zarr.Array:
        key = f"meta/{name}"
        arr = self._arrays.get(key)
        if arr is None:
            arr = self._arrays[key] = self._root[key]
        return arr

    def _reader(self, name: str) -> DirectReader | None:
        if self._unflushed:
            self._flush_appenders()
        if name not in self._readers:
            arr = self._data_array(name)
            ok = self._local_root is not None and supported(arr, self._local_root)
            self._readers[name] = DirectReader(arr, self._local_root) if ok and self._local_root else None
        return self._readers[name]

    def _appender(self, key: str, arr: zarr.Array) -> DirectAppender | None:
        if key not in self._appenders:
            ok = self._local_root is not None and supported(arr, self._local_root)
            end = self.info.commit.n_episodes if key == "meta/episode_ends" else self.info.commit.n_steps
            self._appenders[key] = DirectAppender(arr, self._local_root, end) if ok and self._local_root else None
        return self._appenders[key]

    def frame_encodings(self) -> dict[str, FrameEncoding]:
        """Image streams whose chunks hold one frame, appended directly: how each compresses a
        frame, for ingest workers (:func:`prepare_episode`) to do it beside this writer."""
        out: dict[str, FrameEncoding] = {}
        if not self.writable:
            return out
        for name, spec in self.info.streams.items():
            if spec.kind != "image":
                continue
            app = self._appender(name, self._data_array(name))
            if app is not None and app.lay.frame_encoding is not None:
                out[name] = app.lay.frame_encoding
        return out

    def planned_frame_encodings(self, ep: Episode) -> dict[str, FrameEncoding]:
        """What :meth:`frame_encodings` will hold for the image streams of ``ep`` that the store
        lacks, once ``ep`` is appended (each stream is made from its frames: the codec choice, the
        dictionary): ingest workers compress with these before the first append, while the
        writer still checks the files. Nothing is written. A wrong guess costs only time: the
        appender compresses again chunks made with another encoding than the array's."""
        if not self.writable or self._local_root is None:
            return {}
        ep = ep.without_empty_streams()
        try:
            specs = self._check_streams(ep, {k: v for k, v in ep.streams.items() if k not in self.info.streams})
        except StoreFormatError:
            return {}  # the append will say why
        out: dict[str, FrameEncoding] = {}
        for name, spec in specs.items():
            dtype = np.dtype(spec.dtype)
            if spec.kind != "image" or spec.frames_per_chunk != 1 or dtype.kind not in "biuf" or dtype.byteorder == ">":
                continue
            codec = make_codec(spec.codec, ep.streams[name])
            if isinstance(codec, ZstdCodec) and codec.checksum:
                continue  # not a chain the direct appender takes
            out[name] = frame_encoding_for(dtype, tuple(spec.shape), codec)
        return out

    def read_frame(self, stream: str, step: int) -> np.ndarray:
        """One step of one stream by global step index (fast for images): for samplers."""
        if not 0 <= step < self.n_steps:
            raise StoreError(f"{self.path}: step {step} outside [0, {self.n_steps})")
        if stream not in self.info.streams:
            self.array(stream)  # raises a clear error naming the streams there are
        return _read.read_frame(self, stream, step)

    def read_batch(
        self, steps: Sequence[int] | np.ndarray, streams: Sequence[str] | None = None, *,
        include_stripped: bool = False,
    ) -> dict[str, np.ndarray]:
        """Rows of global steps ``steps`` (any order, repeats allowed) of each stream, stacked:
        ``{stream: (len(steps), *shape)}``. Every stream by default; ``action`` comes with
        ``action_valid``, masked for stripped episodes as in :meth:`read_steps`. Low-dim rows come
        from memory, the image chunks of the whole batch are decoded on a small thread pool."""
        return _read.read_batch(self, steps, streams, include_stripped=include_stripped)

    def _read_cache(self) -> _read.ReadCache:
        """Low-dim streams and the episode index, valid for the current commit (``_read.py``)."""
        if self._unflushed:  # reading what this writer appended in a group not yet written
            self._flush_appenders()
        cache = self.__dict__.get("_rcache")
        if cache is None:
            cache = self.__dict__["_rcache"] = _read.ReadCache()
        return cache.check(self)

    def _maybe_dirty(self, name: str, start: int) -> bool:
        """Could rows from ``start`` on hold leftovers (not fill) of an earlier, undone write?"""
        return start < self._clean_from.get(name, 0)

    def _read_info(self) -> StoreInfo:
        return read_info(self._root, self.path)

    def _load_table(self, info: StoreInfo | None = None) -> Table:
        info = info or self.info
        return Table(self._root["meta/episodes"], info.commit.n_episodes, info.pending_rows,
                     version=self.format_version, local_root=self._local_root if self.writable else None)

    def _recover(self) -> None:
        """Drop whatever an interrupted writer left past the commit point."""
        if self._local_root is not None:
            from ldp_data.store.migrate import finish_text_groups

            finish_text_groups(self._local_root)  # a migration killed after its commit point
        self._trim()
        self._apply_pending_journal()

    def _trim(self) -> None:
        """Shrink every array to the committed counts (drops capacity and uncommitted rows)."""
        n_steps = self.info.commit.n_steps
        data = self._root["data"]
        self._arrays.clear()
        self._appenders.clear()
        self._readers.clear()
        # The chunk (or shard) holding the last committed row may still hold bytes of an undone
        # write past it; rows up to its end are rewritten with fill when an episode lacks them.
        self._clean_from = {}
        for name, arr in list(_iter_arrays(data)):
            if name not in self.info.streams:
                del data[name]
                continue
            if arr.shape[0] > n_steps:
                resize(arr, (n_steps, *arr.shape[1:]))
            block = arr.shards[0] if arr.shards else arr.chunks[0]  # a resize keeps them
            self._clean_from[name] = -(-n_steps // block) * block
        ends = self._root["meta/episode_ends"]
        if ends.shape[0] > self.info.commit.n_episodes:
            resize(ends, (self.info.commit.n_episodes,))
        self.table.truncate()
        self._apply_pending_journal()

    # -- reading -------------------------------------------------------------------------
    @property
    def n_episodes(self) -> int:
        return self.info.commit.n_episodes

    @property
    def n_steps(self) -> int:
        return self.info.commit.n_steps

    @property
    def stream_specs(self) -> dict[str, StreamSpec]:
        return dict(self.info.streams)

    @property
    def stream_names(self) -> list[str]:
        return [n for n in self.info.streams if n not in MANAGED_STREAMS]

    @property
    def episode_ends(self) -> np.ndarray:
        """Exclusive end step of each episode (read once per commit; a copy each time)."""
        return self._read_cache().episode_ends(self)

    def array(self, stream: str) -> zarr.Array:
        """The whole concatenated zarr array of ``stream`` (rows past ``n_steps`` are not data)."""
        if self._unflushed:
            self._flush_appenders()
        if stream not in self.info.streams:
            raise StoreError(f"{self.path}: no stream '{stream}' (streams: {', '.join(self.info.streams)})")
        return self._root[f"data/{stream}"]

    def episodes(self, query: str | Query | None = None) -> list[EpisodeRecord]:
        return as_query(query).filter(self.table.records(), scores=self.score_names)

    def episode(self, ep_id: int) -> EpisodeRecord:
        if not 0 <= ep_id < self.n_episodes:
            raise EpisodeNotFoundError(f"{self.path}: no episode {ep_id} (store has {self.n_episodes})")
        return self.table.get(ep_id)

    def episode_attrs(self, ep_id: int) -> dict[str, Any]:
        self.episode(ep_id)
        return self.table.json_value("attrs", ep_id) or {}

    def episode_report(self, ep_id: int) -> dict[str, Any] | None:
        self.episode(ep_id)
        return self.table.json_value("report", ep_id)

    def read_steps(
        self, ep_id: int, start: int = 0, stop: int | None = None, streams: Sequence[str] | None = None,
        *, include_stripped: bool = False,
    ) -> dict[str, np.ndarray]:
        """Steps ``[start, stop)`` of one episode (episode-relative), for the chosen streams.

        ``action`` comes with ``action_valid``; a stripped episode's actions read as NaN with a
        False mask unless ``include_stripped``. Low-dim rows come from memory; the window's image
        chunks (every image stream together) are decoded on a small thread pool.
        """
        return _read.read_steps(self, ep_id, start, stop, streams, include_stripped)

    def read_episode(
        self, ep_id: int, streams: Sequence[str] | None = None, *, include_stripped: bool = False
    ) -> dict[str, np.ndarray]:
        return self.read_steps(ep_id, 0, None, streams, include_stripped=include_stripped)

    def _provenance_strings(self) -> list[str]:
        if self.format_version == 1:
            arr = self._root["meta/provenance"]
            return [str(s) for s in arr[:]] if arr.shape[0] else []
        return TextColumn(self._root["meta"], "provenance").load()

    def provenance(self) -> list[ProvenanceRecord]:
        return [ProvenanceRecord.model_validate_json(s) for s in self._provenance_strings() if s]

    def find_hash(self, content_hash: str) -> int | None:
        if self._hashes is None:
            self._hashes = {str(h): i for i, h in enumerate(self.table.cols["content_hash"][: self.n_episodes])}
        return self._hashes.get(content_hash)

    # -- writing -------------------------------------------------------------------------
    def _check_writable(self) -> None:
        if not self.writable and self.format_version != SCHEMA_VERSION:
            raise ReadOnlyStoreError(
                f"{self.path}: store format version {self.format_version} is read-only with this ldp-data; "
                f"run 'ldp-data migrate {self.path}' first"
            )
        if not self.writable:
            raise ReadOnlyStoreError(
                f"{self.path}: opened read-only; use Store.open(path, mode='a') to write"
            )

    @contextlib.contextmanager
    def operation(self, command: str, args: dict[str, Any] | None = None) -> Iterator[ProvenanceRecord]:
        """Record a command in the provenance log; ``summary`` on the yielded record is kept."""
        self._check_writable()
        if self._op is not None:  # nested: the outer record covers it
            yield self._op
            return
        column = TextColumn(self._root["meta"], "provenance")
        index = len([s for s in column.load() if s])
        rec = ProvenanceRecord(index=index, command=command, args=_jsonable(args or {}),
                               tool_version=__version__, started=_now())
        self._op = rec
        try:
            yield rec
            rec.status = "ok"
        except BaseException as exc:
            rec.status = "failed"
            rec.summary.setdefault("error", f"{type(exc).__name__}: {exc}"[:500])
            raise
        finally:
            rec.finished = _now()
            self._op = None
            byte_writes, offset_writes = column.put(np.array([index]), [rec.model_dump_json()])
            for arr, sel, value in byte_writes + offset_writes:  # the record's bytes, then its row
                arr[sel] = value
            column.truncate(column.rows)  # no capacity left past the record

    def append_episode(self, ep: Episode | PreparedEpisode) -> AppendResult:
        """Validate and append one episode atomically; a duplicate (same hash) adds nothing.

        ``ep`` may come from :func:`prepare_episode` (run on an ingest worker: validation and
        the content hash, the costly part that needs no store, are then already done)."""
        self._check_writable()
        prepared = ep if isinstance(ep, PreparedEpisode) else prepare_episode(ep)
        ep, digest = prepared.episode, prepared.digest
        dup = self.find_hash(digest)
        if dup is not None:
            return AppendResult(id=None, duplicate=True, duplicate_of=dup)
        streams: dict[str, Any] = dict(ep.streams)
        for name, rows in prepared.encoded.items():  # compressed by a worker: kept so where it fits
            streams[name] = rows if name in self.info.streams else rows.decode()  # a new stream samples frames
        new_specs = self._check_streams(ep, streams)

        start, n = self.info.commit.n_steps, ep.length
        stop = start + n
        action = streams.get("action")
        valid = np.isfinite(action).all(axis=1) if action is not None else np.zeros((n,), dtype=bool)
        streams["action_valid"] = valid

        for name, spec in new_specs.items():
            self._create_stream(name, spec, streams[name])
        try:
            self._write_rows(ep, streams, new_specs, start, stop, digest, valid)
        except BaseException:
            self._arrays.clear()  # in-memory append state may be ahead of the disk: rebuild it
            self._appenders.clear()
            self._readers.clear()
            self._abandon_group()
            raise
        return AppendResult(id=self.info.commit.n_episodes - 1, duplicate=False)

    def _write_rows(self, ep: Episode, streams: dict[str, Any], new_specs: dict[str, StreamSpec],
                    start: int, stop: int, digest: str, valid: np.ndarray) -> None:
        n = stop - start
        writes = []
        direct: list[tuple[DirectAppender, np.ndarray | None]] = []
        all_specs = {**self.info.streams, **new_specs}
        for name in all_specs:
            arr = self._data_array(name)
            if arr.shape[0] < stop:
                block = arr.shards[0] if arr.shards else arr.chunks[0]
                resize(arr, (grow_capacity(arr.shape[0], stop, block), *arr.shape[1:]))
            appender = self._appender(name, arr)
            if appender is not None:
                direct.append((appender, streams.get(name)))
                self._readers.pop(name, None)
                continue
            if name in streams:
                rows = streams[name]
                writes.append((arr, slice(start, stop), rows.decode() if isinstance(rows, EncodedRows) else rows))
            elif arr.shape[0] > start and self._maybe_dirty(name, start):
                spec = all_specs[name]
                fill = np.full((n, *spec.shape), _fill_for(np.dtype(spec.dtype)), dtype=spec.dtype)
                writes.append((arr, slice(start, stop), fill))
        i = self.info.commit.n_episodes
        ends = self._meta_array("episode_ends")
        if ends.shape[0] < i + 1:
            resize(ends, (grow_capacity(ends.shape[0], i + 1, ends.chunks[0]),))
        now = self._group is None  # in a group the files at the ends are written when it commits
        ends_app = self._appender("meta/episode_ends", ends)
        if ends_app is not None:
            ends_app.append(np.array([stop], dtype=np.int64), 1, flush=now)
        else:
            writes.append((ends, i, np.int64(stop)))
        row = {
            "start": start, "length": n, "ingest": self._op.index if self._op else -1,
            "optimal": ep.optimal, "success": ep.success,
            "source_has_actions": bool(valid.any()), "actions_stripped": bool(ep.actions_hidden),
            "terminal_obs": ep.terminal_obs, "source_kind": ep.source_kind,
            "source_uri": ep.source_uri, "source_key": ep.source_key, "content_hash": digest,
            "task": ep.task, "quality": ep.quality or "", "tags": sorted(set(ep.tags)), "splits": {},
            "streams": sorted(k for k in streams if k != "action_valid"), "attrs": ep.attrs, "report": ep.report,
        }
        # compression releases the GIL: the big (image) streams go on two threads
        big = [d for d in direct if d[0].lay.chunk_nbytes >= 4096]
        small = [d for d in direct if d[0].lay.chunk_nbytes < 4096]
        for app, rows in small:
            app.append(rows, n, flush=now)
        if len(big) > 1:
            list(_pool().map(lambda d: d[0].append(d[1], n, flush=now), big))
        elif big:
            big[0][0].append(big[0][1], n, flush=now)
        self._unflushed = self._unflushed or not now
        writes.extend(self.table.big_writes(i, row, flush=now))
        # a new commit record: its streams and pending rows are new containers; the specs and
        # rows inside are shared with the last record, which nothing edits in place (an append
        # per episode: a deep copy of the growing record cost more than the rest of the commit)
        info = self.info.model_copy(update={"streams": {**self.info.streams, **new_specs},
                                            "pending_rows": [*self.info.pending_rows, Table.encode_row(row)]})
        self.table.apply_row(i, row)
        table_rows = info.commit.table_rows
        if len(info.pending_rows) >= FLUSH_EVERY:
            writes.extend(self.table.flush_writes(table_rows, i + 1))
            info.pending_rows = []
            table_rows = i + 1
        try:
            write_concurrently(writes)
        except BaseException:
            self.table = self._load_table()
            raise
        info.commit = CommitState(n_episodes=i + 1, n_steps=stop, revision=info.commit.revision + 1,
                                  table_rows=table_rows)
        self._commit(info, grouped=True)
        if self._hashes is not None:
            self._hashes[digest] = i

    def flush_table(self) -> None:
        """Move pending episode-table rows from the commit record into the column arrays."""
        self._check_writable()
        if not self.info.pending_rows:
            return
        try:
            write_concurrently(self.table.flush_writes(self.info.commit.table_rows, self.n_episodes))
        except BaseException:
            self.table = self._load_table()  # in-memory append state may be ahead of the disk
            raise
        info = self.info.model_copy(deep=True)
        info.pending_rows = []
        info.commit.table_rows = self.n_episodes
        info.commit.revision += 1
        self._commit(info)

    def snapshot(self) -> StoreInfo:
        """The current commit state, for :meth:`rollback`."""
        return self.info.model_copy(deep=True)

    def rollback(self, to: StoreInfo) -> None:
        """Undo every append since ``to`` (a :meth:`snapshot`): an ingest command undoing itself."""
        self._check_writable()
        if to.commit.n_episodes > self.n_episodes:
            raise StoreError("rollback target is newer than the store")
        self._commit(to.model_copy(deep=True))
        self.table = self._load_table(to)
        self._hashes = None
        self._recover()

    def _commit(self, info: StoreInfo, *, grouped: bool = False) -> None:
        """Make ``info`` the store's state: every file it counts on written, then the root record
        (an atomic file replace: the commit point). An append (``grouped``) inside
        :meth:`grouped_commits` only becomes the state in memory until its group is due."""
        g = self._group
        if grouped and g is not None:
            self.info = info
            g.pending += 1
            if g.pending < g.max_episodes and time.monotonic() - g.since < g.every_s:
                return
        self._flush_appenders()
        self._root.attrs["ldp_data"] = info.model_dump(mode="json")  # atomic file replace
        self.info = info
        if g is not None:
            g.durable, g.pending, g.since = info, 0, time.monotonic()

    @contextlib.contextmanager
    def grouped_commits(self, every_s: float = GROUP_SECONDS, max_episodes: int = GROUP_EPISODES) -> Iterator[None]:
        """Inside, appends are committed in groups: when ``every_s`` seconds or ``max_episodes``
        appends have passed since the last commit, and on leaving. An append is visible to this
        process at once; other readers, and a rerun after the process is killed, see whole groups.

        One commit per append writes the chunk or shard file at each stream's end and the root
        record every time (measured on real 150-step episodes: ~20 ms an append, most of the
        writer's time); in a group each is written once. A kill loses at most the appends of the
        last ``every_s`` seconds, which a rerun of the same ingest adds again (the ones committed
        are skipped as duplicates). A failed append undoes its group (the ingest commands undo
        the whole command anyway)."""
        self._check_writable()
        if self._group is not None:  # nested: the outer group covers it
            yield
            return
        self._group = _Group(every_s, max_episodes, self.info, 0, time.monotonic())
        try:
            yield
        finally:
            self._end_group()

    def _end_group(self) -> None:
        g, self._group = self._group, None
        if g is not None and self.writable and self.info is not g.durable:
            self._commit(self.info)

    def _abandon_group(self) -> None:
        """After a failed append inside a group: back to the group's last commit, as on disk."""
        g = self._group
        if g is None or self.info is g.durable:
            return
        self.info = g.durable
        g.pending = 0
        self._unflushed = False
        self.table = self._load_table(self.info)
        self._hashes = None
        self._trim()

    def _flush_appenders(self) -> None:
        """Write the files that appends in a group left at the streams' ends."""
        if not self._unflushed:
            return
        apps = [a for a in self._appenders.values() if a is not None and a.unflushed] + self.table.unflushed()
        if len(apps) > 1:
            list(_pool().map(DirectAppender.flush, apps))
        elif apps:
            apps[0].flush()
        self._unflushed = False

    def _check_streams(self, ep: Episode, streams: dict[str, Any]) -> dict[str, StreamSpec]:
        """The specs of ``streams`` (the episode's arrays, or :class:`EncodedRows` of existing
        streams) that the store lacks; raises where one does not fit the store's."""
        new: dict[str, StreamSpec] = {}
        for name, arr in streams.items():
            if name in MANAGED_STREAMS:
                raise StoreFormatError(f"{ep.source_uri}: {ep.source_key}: '{name}' is managed by the store")
            spec = self.info.streams.get(name)
            per_step = list(arr.shape[1:])
            if spec is None:
                info = ep.stream_info.get(name)
                kind = _kind_for(name, arr)
                dtype = np.float32 if name == "action" else arr.dtype
                new[name] = StreamSpec(
                    dtype=np.dtype(dtype).name,
                    shape=per_step, kind=kind,  # type: ignore[arg-type]
                    names=info.names if info else None, units=info.units if info else None,
                    rate_hz=info.rate_hz if info else None, source=info.source if info else None,
                    resize=info.resize if info else None,
                    codec=_image_codec_for(self.info.image_codec, arr) if kind == "image" else "zstd:3",
                    frames_per_chunk=self.info.frames_per_chunk if kind == "image" else 0,
                    steps_per_shard=self.info.steps_per_shard if kind == "image" else None,
                )
                if kind != "image":
                    new[name].frames_per_chunk = lowdim_chunk_rows(new[name])
                continue
            if per_step != spec.shape:
                hint = " (resize images on ingest, e.g. --image-size)" if spec.kind == "image" else ""
                raise StoreFormatError(
                    f"{ep.source_uri}: {ep.source_key}: {name}: per-step shape {per_step} does not match "
                    f"the store's {spec.shape}{hint}"
                )
            if not np.can_cast(arr.dtype, np.dtype(spec.dtype), casting="same_kind"):
                raise StoreFormatError(
                    f"{ep.source_uri}: {ep.source_key}: {name}: dtype {arr.dtype} does not fit the store's {spec.dtype}"
                )
        return new

    def _create_stream(self, name: str, spec: StreamSpec, sample: np.ndarray) -> None:
        data = self._root["data"]
        n = self.info.commit.n_steps
        shape = (n, *spec.shape)
        fill = _fill_for(np.dtype(spec.dtype))
        codec = make_codec(spec.codec, sample)
        if spec.kind == "image":
            chunks = (spec.frames_per_chunk, *spec.shape)
            shards = (spec.steps_per_shard or spec.frames_per_chunk, *spec.shape)
            data.create_array(name, shape=shape, dtype=spec.dtype, chunks=chunks, shards=shards,
                              compressors=codec if codec is not None else (), fill_value=fill)
        else:
            chunks = (lowdim_chunk_rows(spec), *spec.shape)
            data.create_array(name, shape=shape, dtype=spec.dtype, chunks=chunks, compressors=codec,
                              fill_value=fill)

    # -- table edits (label / split): journalled so a crash cannot half-apply them -------------
    def update_episodes(self, changes: dict[str, tuple[np.ndarray, list[Any]]]) -> None:
        """Set ``column -> (ids, values)``; written through a journal, then committed."""
        self._check_writable()
        if not changes:
            return
        self.flush_table()  # the journal edits the column arrays: they must hold every row
        journal = {col: [ids.tolist(), vals] for col, (ids, vals) in changes.items()}
        meta = self._root["meta"]
        meta.attrs["pending_update"] = json.loads(json.dumps(journal, default=str))
        self._apply_journal(journal)

    def _apply_pending_journal(self) -> None:
        pending = self._root["meta"].attrs.get("pending_update")
        if pending:
            self._apply_journal(pending)  # type: ignore[arg-type]

    def _apply_journal(self, journal: dict[str, Any]) -> None:
        for col, (ids, vals) in journal.items():
            self.table.write_column_values(col, np.asarray(ids, dtype=np.int64), list(vals))
        meta = self._root["meta"]
        attrs = dict(meta.attrs)
        attrs.pop("pending_update", None)
        meta.attrs.clear()
        meta.attrs.update(attrs)
        info = self.info.model_copy(deep=True)
        info.commit.revision += 1
        self._commit(info)

    # -- derived columns (score.*, trim.*): replaced whole by the command that derives them ------
    @property
    def score_names(self) -> list[str]:
        """The episode-table score columns, e.g. ``['score.idle', 'score.idle.head', ...]``."""
        return sorted(k for k in self.table.extra if k.startswith(SCORE_PREFIX))

    def column_info(self, name: str) -> dict[str, Any]:
        """What a derived column records about itself (method, options, provenance index, ...)."""
        return column_attrs(self._root["meta/episodes"], name)

    def write_columns(self, columns: dict[str, np.ndarray | None], attrs: dict[str, dict[str, Any]] | None = None) -> None:
        """Replace derived episode-table columns (``score.*``, ``trim.head``/``trim.tail``), one
        value per committed episode; ``None`` drops a column. Use inside :meth:`operation`."""
        self._check_writable()
        group = self._root["meta/episodes"]
        for name, values in columns.items():
            if not is_extra(name):
                raise StoreError(f"{self.path}: '{name}' is not a derived column (score.<name>, trim.head, trim.tail)")
            if values is not None and len(values) != self.n_episodes:
                raise StoreError(f"{self.path}: column '{name}': {len(values)} values for {self.n_episodes} episodes")
        for name, values in columns.items():
            if values is None:
                drop_column(group, name)
            else:
                write_column(group, name, values, (attrs or {}).get(name, {}))
            self.table.set_extra(name, values)
        info = self.info.model_copy(deep=True)
        info.commit.revision += 1
        self._commit(info)

    def set_episode_report(self, ep_id: int, report: dict[str, Any]) -> None:
        self.episode(ep_id)
        self.update_episodes({"report": (np.array([ep_id]), [report])})

    def add_stream_spec(self, name: str, spec: StreamSpec) -> None:
        """Register (or replace) a derived stream's spec after writing ``data/<name>``."""
        self._check_writable()
        info = self.info.model_copy(deep=True)
        info.streams[name] = spec
        info.commit.revision += 1
        self._commit(info)

    def write_derived_stream(
        self, name: str, shape: Sequence[int], dtype: str, derived_from: dict[str, Any],
        blocks: Iterable[tuple[int, np.ndarray]], *, kind: str = "latent",
    ) -> StreamSpec:
        """(Re)write ``data/<name>`` for every committed step from ``(start_step, rows)`` blocks,
        then register its spec (with ``derived_from``, e.g. the VAE checkpoint's hash). Steps no
        block covers read as fill (NaN). The old stream, if any, is dropped first."""
        self._check_writable()
        data = self._root["data"]
        if name in self.info.streams:
            info = self.info.model_copy(deep=True)
            del info.streams[name]
            self._commit(info)
        with contextlib.suppress(KeyError):
            del data[name]
        self._arrays.pop(name, None)
        self._appenders.pop(name, None)
        self._readers.pop(name, None)
        spec = StreamSpec(dtype=np.dtype(dtype).name, shape=list(shape), kind=kind,  # type: ignore[arg-type]
                          codec="zstd:3", frames_per_chunk=0, derived_from=derived_from)
        spec.frames_per_chunk = lowdim_chunk_rows(spec)
        arr = data.create_array(name, shape=(self.n_steps, *shape), dtype=spec.dtype,
                                chunks=(spec.frames_per_chunk, *shape), compressors=make_codec("zstd:3"),
                                fill_value=_fill_for(np.dtype(dtype)))
        for lo, rows in blocks:
            arr[lo : lo + len(rows)] = rows
        self.add_stream_spec(name, spec)
        return spec


_POOL: Any = None


@dataclass
class _Group:
    """The state of :meth:`Store.grouped_commits`: the last commit written and since when."""

    every_s: float
    max_episodes: int
    durable: StoreInfo
    pending: int
    since: float


def _remove_abandoned_builds(p: Path) -> None:
    """Delete hidden build directories of ``p`` left by a creator that was killed (their lock
    is free); a build another live process holds is left alone."""
    import fcntl

    for d in p.parent.glob(_BUILD_PREFIX.format(name=p.name) + "*"):
        lockfile = d / ".ldp-lock"
        try:
            fd = os.open(lockfile, os.O_RDWR)
        except OSError:  # no lock file: killed before taking it, or a creator just starting
            with contextlib.suppress(OSError):
                if time.time() - d.stat().st_mtime > 60:
                    shutil.rmtree(d, ignore_errors=True)
            continue
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            continue
        shutil.rmtree(d, ignore_errors=True)
        os.close(fd)


def _pool() -> Any:
    """Two threads for compressing image streams concurrently (created on first use)."""
    global _POOL
    if _POOL is None:
        from concurrent.futures import ThreadPoolExecutor

        _POOL = ThreadPoolExecutor(max_workers=2, thread_name_prefix="ldp-compress")
    return _POOL


def read_info(root: zarr.Group, path: str) -> StoreInfo:
    """The root attribute of an ldp-data store of a version this code opens."""
    raw = root.attrs.get("ldp_data")
    if not isinstance(raw, dict) or raw.get("format") != "ldp-data-store":
        raise StoreError(f"{path}: a zarr group, but not an ldp-data store")
    version = raw.get("schema_version")
    if version not in READABLE_VERSIONS:
        raise StoreError(
            f"{path}: store format version {version}, this ldp-data reads versions "
            f"{', '.join(map(str, READABLE_VERSIONS))}; upgrade ldp-data"
        )
    return StoreInfo.model_validate(raw)


def write_concurrently(writes: list[Any]) -> None:
    """Issue ``arr[sel] = value`` for every ``(arr, sel, value)`` item at once on zarr's event
    loop; call the callable items (direct appends) first."""
    import asyncio

    from zarr.core.sync import sync

    for w in writes:
        if callable(w):
            w()
    zarr_writes = [w for w in writes if not callable(w)]

    async def run() -> None:
        await asyncio.gather(*(arr.async_array.setitem(sel, value) for arr, sel, value in zarr_writes))

    if zarr_writes:
        sync(run())


def _iter_arrays(group: zarr.Group, prefix: str = "") -> Iterator[tuple[str, zarr.Array]]:
    for key, node in group.members():
        name = f"{prefix}{key}"
        if isinstance(node, zarr.Array):
            yield name, node
        else:
            yield from _iter_arrays(node, prefix=f"{name}/")


def _jsonable(obj: Any) -> Any:
    try:
        return json.loads(json.dumps(obj, default=str))
    except (TypeError, ValueError):
        return {"repr": repr(obj), "trace": traceback.format_exc(limit=1)}
