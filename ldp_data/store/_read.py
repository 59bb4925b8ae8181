"""The store's read path: low-dim streams held in memory, the episode index cached, and batches
and windows whose image chunks are decoded on a small thread pool.

A :class:`ReadCache` belongs to one :class:`~ldp_data.store.Store` object. It holds

* every non-image stream (low-dim observations, actions, masks, latents) whole, loaded on first
  access — about 40 floats a step, so ~160 B/step; the total is capped by
  ``LDP_DATA_LOWDIM_CACHE_MB`` (default 512 MiB per reader), past which a stream is read chunk by
  chunk as before. Images are never held: each read decodes only the chunks it needs.
* the episode index (each episode's stored extent, trimmed extent and ``actions_stripped``) and
  ``meta/episode_ends``.

Everything it holds is keyed on the store's committed state: every write to the store goes
through one commit (``Store._commit`` replaces ``Store.info``; a rollback also replaces
``Store.table``), so the cache checks that both objects are still the ones it was filled from and
starts again when either changed. Rows below the committed count never change otherwise.

Decoding: zstd (and ``pread``) release the GIL, so the chunks one batch or window needs are split
over ``LDP_DATA_READ_THREADS`` threads (default: the CPU count, between 2 and 4); a read of
fewer than :data:`PARALLEL_MIN` chunks (a window: fewer than :data:`SPAN_PARALLEL_BYTES`
compressed bytes) decodes them in the calling thread. A window of a
one-frame-per-chunk array (the default image layout) is planned per shard file, not per chunk:
its frames lie back to back in the file, so each thread's share of them is one ``pread`` and
a zstd call per frame; shards laid out otherwise go the general way.
"""

from __future__ import annotations

import copy
import os
import threading
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from ldp_data.errors import StoreError
from ldp_data.store._direct import EMPTY, DirectReader
from ldp_data.store._pool import decode_pool, read_threads

if TYPE_CHECKING:
    from ldp_data.store.store import Store

SMALL_BATCH = 2  # steps: a batch this small reads frame by frame in the calling thread
PARALLEL_MIN = 4  # chunks: below this a read decodes in the calling thread (pool hand-off costs more)
_MAX_READ = 8 << 20  # bytes: the longest single read of adjacent chunks
_WAVE_FILES = 128  # distinct files of one reader opened per wave (its descriptor LRU holds 256)
_CHUNK_COST = 1024  # bytes: what one more chunk costs to decode, beside its compressed size
SPAN_PARALLEL_BYTES = 48 << 10  # a window decoding less than this (compressed) stays in the calling
# thread: on 84x84 renders one camera's 9-frame window (~22 KB) decoded faster alone than split


def lowdim_budget() -> int:
    """Bytes of non-image streams one reader may hold in memory."""
    return int(float(os.environ.get("LDP_DATA_LOWDIM_CACHE_MB", "512")) * 2**20)


_LOCAL = threading.local()


def _layout_for(lay: Any) -> Any:
    """This thread's copy of a chunk layout: zstd decompressor objects must not be shared
    between threads, everything else about decoding is the layout's own."""
    clones = getattr(_LOCAL, "layouts", None)
    if clones is None:
        clones = _LOCAL.layouts = {}
    hit = clones.get(id(lay))
    if hit is not None and hit[0] is lay:
        return hit[1]
    mine = copy.copy(lay)
    if getattr(lay, "_dctx", None) is not None:
        mine._dctx = lay.new_decompressor()
    if len(clones) > 256:
        clones.clear()
    clones[id(lay)] = (lay, mine)
    return mine


@dataclass
class EpisodeIndex:
    """Per committed episode: the stored extent ``[raw_start, raw_stop)``, the extent a reader
    sees (``start``, ``length``: trims applied) and whether its actions are stripped."""

    raw_start: np.ndarray
    raw_stop: np.ndarray
    start: np.ndarray
    length: np.ndarray
    stripped: np.ndarray
    any_stripped: bool = False

    def episode_of(self, steps: np.ndarray) -> np.ndarray:
        return np.searchsorted(self.raw_stop, steps, side="right")


class ReadCache:
    """What one store object's reads share (see the module docstring)."""

    def __init__(self) -> None:
        self._info: object = None
        self._table: object = None
        self._reset()

    def _reset(self) -> None:
        self._lowdim: dict[str, np.ndarray | None] = {}
        self._held = 0
        self._index: EpisodeIndex | None = None
        self._ends: np.ndarray | None = None

    def check(self, st: Store) -> ReadCache:
        if self._info is not st.info or self._table is not st.table:
            self._reset()
            self._info, self._table = st.info, st.table
        return self

    @property
    def held_bytes(self) -> int:
        return self._held

    def lowdim(self, st: Store, name: str) -> np.ndarray | None:
        """Rows ``[0, n_steps)`` of a non-image stream, or None (an image stream, or over budget)."""
        if name in self._lowdim:
            return self._lowdim[name]
        spec = st.info.streams[name]
        rows: np.ndarray | None = None
        if spec.kind != "image":
            n = st.n_steps
            nbytes = n * np.dtype(spec.dtype).itemsize * int(np.prod(spec.shape or [1]))
            if self._held + nbytes <= lowdim_budget():
                reader = st._reader(name)
                rows = reader.rows(0, n) if reader is not None else np.asarray(st._data_array(name)[:n])
                rows.flags.writeable = False  # served by copy: a caller's edit cannot reach the cache
                self._held += nbytes
        self._lowdim[name] = rows
        return rows

    def index(self, st: Store) -> EpisodeIndex:
        if self._index is None:
            t = st.table
            n = st.n_episodes
            raw_start = np.asarray(t.cols["start"][:n], dtype=np.int64)
            raw_len = np.asarray(t.cols["length"][:n], dtype=np.int64)
            head = _extra_col(t.extra, "trim.head", n)
            tail = _extra_col(t.extra, "trim.tail", n)
            stripped = np.asarray(t.cols["actions_stripped"][:n], dtype=bool)
            self._index = EpisodeIndex(raw_start, raw_start + raw_len, raw_start + head, raw_len - head - tail,
                                       stripped, bool(stripped.any()))
        return self._index

    def episode_ends(self, st: Store) -> np.ndarray:
        if self._ends is None:
            n = st.n_episodes
            self._ends = np.asarray(st._meta_array("episode_ends")[:n]) if n else np.zeros((0,), np.int64)
        return self._ends.copy()


def _extra_col(extra: dict[str, np.ndarray], name: str, n: int) -> np.ndarray:
    col = extra.get(name)
    out = np.zeros((n,), dtype=np.int64)
    if col is not None:
        m = min(n, col.shape[0])
        out[:m] = col[:m]
    return out


# -- image chunks ---------------------------------------------------------------------------------
@dataclass
class _Task:
    lay: Any
    fd: int
    off: int  # -1: the whole (unsharded) file
    nbytes: int
    rows_in_chunk: np.ndarray  # which rows of the decoded chunk ...
    out_pos: np.ndarray  # ... go to which rows of out
    out: np.ndarray


@dataclass
class _Read:
    """One ``pread`` covering one or more chunks that lie back to back in one file."""

    fd: int
    off: int
    nbytes: int
    tasks: list[_Task]


def _coalesce(tasks: list[_Task]) -> list[_Read]:
    """Chunks adjacent in a file (a window's, mostly) are fetched with one read."""
    reads: list[_Read] = []
    for t in sorted(tasks, key=lambda t: (t.fd, t.off)):
        last = reads[-1] if reads else None
        if (last is not None and t.off >= 0 and last.fd == t.fd and last.off >= 0
                and last.off + last.nbytes == t.off and last.nbytes + t.nbytes <= _MAX_READ):
            last.nbytes += t.nbytes
            last.tasks.append(t)
        else:
            reads.append(_Read(t.fd, t.off, t.nbytes, [t]))
    return reads


def _run_all(reads: list[_Read]) -> None:
    for rd in reads:
        if rd.off < 0:  # an unsharded array: the file is the chunk
            data = memoryview(os.pread(rd.fd, os.fstat(rd.fd).st_size, 0))
        else:
            data = memoryview(os.pread(rd.fd, rd.nbytes, rd.off))
        lay = _layout_for(rd.tasks[0].lay)
        if lay.rows_per_chunk == 1 and lay._dctx is not None and rd.off >= 0:
            _run_frames(rd, data, lay)
            continue
        if len(rd.tasks) > 1 and lay._dctx is not None:  # one call decodes the read's chunks
            pieces = [data[t.off - rd.off : t.off - rd.off + t.nbytes] for t in rd.tasks]
            for t, rows in zip(rd.tasks, lay.decode_many(pieces), strict=True):
                t.out[t.out_pos] = rows[t.rows_in_chunk]
            continue
        for t in rd.tasks:
            piece = data if rd.off < 0 else data[t.off - rd.off : t.off - rd.off + t.nbytes]
            rows = lay.decode(piece)
            t.out[t.out_pos] = rows[t.rows_in_chunk]


def _decode_frame(lay: Any, dctx: Any, piece: memoryview, nbytes: int) -> bytes:
    """One one-row chunk decompressed, checked to be a whole row."""
    raw: bytes = dctx.decompress(piece, max_output_size=nbytes)
    if len(raw) != nbytes:
        raise ValueError(f"{lay.dir}: a chunk decodes to {len(raw)} bytes, not {nbytes}")
    return raw


def _run_frames(rd: _Read, data: memoryview, lay: Any) -> None:
    """:func:`_run_all` for one-row chunks (frames): each decoded straight into its output row
    (as :func:`_run_spans` does), a row asked for twice copied from the first."""
    dctx, nbytes = lay._dctx, lay.chunk_nbytes
    views: dict[int, memoryview] = {}
    for t in rd.tasks:
        dst = views.get(id(t.out))
        if dst is None:
            dst = views[id(t.out)] = memoryview(t.out.reshape(-1).view(np.uint8))  # gather's new arrays
        raw = _decode_frame(lay, dctx, data[t.off - rd.off : t.off - rd.off + t.nbytes], nbytes)
        pos = t.out_pos
        for p in (range(pos.start or 0, pos.stop) if isinstance(pos, slice) else pos.tolist()):
            dst[p * nbytes : (p + 1) * nbytes] = raw


@dataclass
class _Pending:
    reader: DirectReader
    chunk: int
    out_pos: np.ndarray
    rows_in_chunk: np.ndarray
    out: np.ndarray


def _plan(reader: DirectReader, rows: np.ndarray, out: np.ndarray) -> list[list[_Pending]]:
    """The chunks holding ``rows`` of one array (each once), in waves of at most ``_WAVE_FILES``
    files so that no descriptor a wave uses is closed by the reader's LRU during it."""
    lay = reader.lay
    r = lay.rows_per_chunk
    chunk = rows // r
    order = np.argsort(chunk, kind="stable")
    uniq, first = np.unique(chunk[order], return_index=True)
    bounds = [*first[1:].tolist(), len(order)]
    waves: list[list[_Pending]] = []
    wave: list[_Pending] = []
    files: set[int] = set()
    lo = 0
    for c, hi in zip(uniq.tolist(), bounds, strict=True):
        pos = order[lo:hi]
        lo = hi
        k = c // lay.chunks_per_file
        if k not in files and len(files) >= _WAVE_FILES:
            waves.append(wave)
            wave, files = [], set()
        files.add(k)
        wave.append(_Pending(reader, c, pos, rows[pos] - c * r, out))
    if wave:
        waves.append(wave)
    return waves


def _plan_range(reader: DirectReader, lo: int, hi: int, out: np.ndarray) -> list[list[_Pending]]:
    """The chunks holding rows ``[lo, hi)`` (a window: consecutive chunks, sliced, no sorting)."""
    r = reader.lay.rows_per_chunk
    pend = []
    for c in range(lo // r, (hi - 1) // r + 1):
        a, b = max(lo, c * r), min(hi, (c + 1) * r)
        pend.append(_Pending(reader, c, slice(a - lo, b - lo), slice(a - c * r, b - c * r), out))  # type: ignore[arg-type]
    return [pend[i : i + _WAVE_FILES] for i in range(0, len(pend), _WAVE_FILES)]


def _locate(p: _Pending) -> _Task | None:
    """Find the chunk's bytes (in the calling thread: the reader's descriptor cache is not
    shared); a chunk never written reads as the array's fill value."""
    lay = p.reader.lay
    entry = p.reader._file(p.chunk // lay.chunks_per_file)
    off, nbytes = -1, 0
    if entry is not None and entry[1] is not None:
        off, nbytes = (int(x) for x in entry[1][p.chunk % lay.chunks_per_file])
    if entry is None or off == int(EMPTY):
        p.out[p.out_pos] = lay.fill
        return None
    return _Task(lay, entry[0], off, nbytes, p.rows_in_chunk, p.out_pos, p.out)


@dataclass
class _Span:
    """Consecutive one-row chunks of one shard file, back to back on disk: rows ``[pos, pos +
    len(segs))`` of ``out`` (a window's frames of one camera, mostly)."""

    lay: Any
    fd: int
    segs: list[list[int]]  # each chunk's offset and size in the file (Python ints: a window's
    # dozen chunks are checked and split faster than numpy can be asked about them)
    out: np.ndarray
    pos: int
    nbytes: int  # compressed, in all


_EMPTY = int(EMPTY)


def _plan_spans(reader: DirectReader, lo: int, hi: int, out: np.ndarray) -> list[_Span] | None:
    """Rows ``[lo, hi)`` of a one-frame-per-chunk sharded array as spans (one per shard file),
    or None where the general path must plan them (other layouts, missing or empty chunks, chunks
    not stored back to back)."""
    lay = reader.lay
    if (lay.rows_per_chunk != 1 or not lay.sharded or lay._dctx is None
            or (hi - 1) // lay.chunks_per_file - lo // lay.chunks_per_file >= _WAVE_FILES):
        return None  # (that many files: the general path opens them in waves)
    spans = []
    c = lo
    while c < hi:
        k, first = divmod(c, lay.chunks_per_file)
        stop = min(hi, (k + 1) * lay.chunks_per_file)
        entry = reader._file(k)
        if entry is None or entry[1] is None:
            return None
        segs = entry[1][first : first + stop - c].tolist()
        at, total = segs[0][0], 0
        for o, n in segs:
            if o != at or o == _EMPTY:  # a chunk never written, or not right after the one before
                return None
            at, total = o + n, total + n
        if total > _MAX_READ:
            return None
        spans.append(_Span(lay, entry[0], segs, out, c - lo, total))
        c = stop
    return spans


def _run_spans(parts: list[tuple[_Span, int, int]]) -> None:
    """Chunks ``[a, b)`` of each span: one read, and one zstd call per chunk whose bytes are
    copied straight into the output's memory (through numpy, the array per chunk and the row
    assignment cost ~5 us a chunk: a fifth of a window's read)."""
    for sp, a, b in parts:
        segs = sp.segs[a:b]
        base = segs[0][0]
        data = memoryview(os.pread(sp.fd, segs[-1][0] + segs[-1][1] - base, base))
        lay = _layout_for(sp.lay)
        dctx, nbytes = lay._dctx, lay.chunk_nbytes
        dst = memoryview(sp.out.reshape(-1).view(np.uint8))  # gather's own new, contiguous array
        at = (sp.pos + a) * nbytes
        for o, n in segs:
            dst[at : at + nbytes] = _decode_frame(lay, dctx, data[o - base : o - base + n], nbytes)
            at += nbytes


def _decode_spans(spans: list[_Span]) -> None:
    """The spans' chunks, split over the decode pool by cost like :func:`_decode`."""
    n_chunks = sum(len(sp.segs) for sp in spans)
    n = min(read_threads(), n_chunks)
    nbytes = sum(sp.nbytes for sp in spans)
    if n_chunks < 2 * PARALLEL_MIN or n < 2 or nbytes < SPAN_PARALLEL_BYTES:
        _run_spans([(sp, 0, len(sp.segs)) for sp in spans])
        return
    total = nbytes + n_chunks * _CHUNK_COST
    shares: list[list[tuple[_Span, int, int]]] = [[]]
    done = 0
    cut = total / n  # where the next share starts
    for sp in spans:
        a = 0
        for j, (_, size) in enumerate(sp.segs):
            if done >= cut and len(shares) < n:
                if j > a:
                    shares[-1].append((sp, a, j))
                    a = j
                shares.append([])
                cut = total * len(shares) / n
            done += size + _CHUNK_COST
        shares[-1].append((sp, a, len(sp.segs)))
    shares = [s for s in shares if s]
    futures = [decode_pool().submit(_run_spans, s) for s in shares[1:]]
    _run_spans(shares[0])  # the calling thread takes a share too
    for f in futures:
        f.result()


def gather(jobs: Sequence[tuple[DirectReader, np.ndarray | slice]]) -> list[np.ndarray]:
    """Rows ``idx`` (global steps in any order, repeats allowed, or a ``slice(lo, hi)``) of each
    ``(reader, idx)``: every chunk decoded once, the chunks of all jobs together split over the
    decode pool."""
    outs: list[np.ndarray] = []
    plans: list[list[list[_Pending]]] = []
    spans: list[_Span] = []
    for reader, idx in jobs:
        lay = reader.lay
        if isinstance(idx, slice):
            out = np.empty((idx.stop - idx.start, *lay.row_shape), dtype=lay.dtype)
            if idx.stop > idx.start:
                fast = _plan_spans(reader, idx.start, idx.stop, out)
                if fast is not None:
                    spans.extend(fast)
                else:
                    plans.append(_plan_range(reader, idx.start, idx.stop, out))
            outs.append(out)
            continue
        out = np.empty((len(idx), *lay.row_shape), dtype=lay.dtype)
        outs.append(out)
        if len(idx):
            plans.append(_plan(reader, np.asarray(idx, dtype=np.int64), out))
    for d in range(max((len(p) for p in plans), default=0)):
        tasks = [t for p in plans if d < len(p) for pend in p[d] if (t := _locate(pend)) is not None]
        _decode(tasks)
    if spans:
        _decode_spans(spans)
    return outs


def _decode(tasks: list[_Task]) -> None:
    reads = _coalesce(tasks)
    if len(tasks) < PARALLEL_MIN or len(reads) == 1 and len(tasks) < 2 * PARALLEL_MIN:
        _run_all(reads)
        return
    # consecutive chunks (in file order), about the same decode cost per thread — compressed bytes
    # plus a fixed cost per chunk (a window's chunks of a static camera decode several times
    # faster than a moving one's) — each thread's share fetched with as few reads as it allows
    ordered = [t for r in reads for t in r.tasks]
    n = min(read_threads(), len(ordered))
    total = sum(t.nbytes + _CHUNK_COST for t in ordered)
    shares: list[list[_Task]] = [[]]
    done = 0
    for t in ordered:
        if done >= total * len(shares) / n and len(shares) < n:
            shares.append([])
        shares[-1].append(t)
        done += t.nbytes + _CHUNK_COST
    groups = [_coalesce(g) for g in shares if g]
    futures = [decode_pool().submit(_run_all, g) for g in groups[1:]]
    _run_all(groups[0])  # the calling thread takes a share too
    for f in futures:
        f.result()


# -- the Store-facing reads -----------------------------------------------------------------------
def rows_of(st: Store, names: Sequence[str], idx: np.ndarray) -> dict[str, np.ndarray]:
    """Rows ``idx`` (global steps) of each stream in ``names``: low-dim from memory, image chunks
    of all streams decoded together on the pool, anything else through zarr."""
    cache = st._read_cache()
    out: dict[str, np.ndarray] = {}
    jobs: list[tuple[str, DirectReader]] = []
    one = int(idx[0]) if len(idx) == 1 else None
    for name in names:
        held = cache.lowdim(st, name)
        if held is not None:
            out[name] = held[one : one + 1].copy() if one is not None else held[idx]
            continue
        reader = st._reader(name)
        if reader is not None and len(idx) <= SMALL_BATCH:
            out[name] = _rows_serial(reader, idx)
            continue
        if reader is not None:
            jobs.append((name, reader))
            continue
        arr = st._data_array(name)
        uniq, inv = np.unique(idx, return_inverse=True)
        vals = np.asarray(arr.get_orthogonal_selection((uniq,))) if len(uniq) else np.asarray(arr[0:0])
        out[name] = vals[inv]
    if jobs:
        for (name, _), rows in zip(jobs, gather([(r, idx) for _, r in jobs]), strict=True):
            out[name] = rows
        return {name: out[name] for name in names}
    return out


def _rows_serial(reader: DirectReader, idx: np.ndarray) -> np.ndarray:
    """A few rows one by one through the reader itself (no planning, no hand-off)."""
    lay = reader.lay
    out = np.empty((len(idx), *lay.row_shape), dtype=lay.dtype)
    r = lay.rows_per_chunk
    for k, i in enumerate(idx.tolist()):
        rows = reader._chunk(i // r)
        out[k] = rows[i % r] if rows is not None else lay.fill
    return out


def _names(st: Store, streams: Sequence[str] | None, default: Sequence[str]) -> list[str]:
    names = list(streams) if streams is not None else list(default)
    if "action" in names and "action_valid" not in names:
        names.append("action_valid")
    return names


def read_batch(st: Store, steps: Sequence[int] | np.ndarray, streams: Sequence[str] | None = None, *,
               include_stripped: bool = False) -> dict[str, np.ndarray]:
    idx = np.asarray(steps)
    if idx.ndim != 1 or (idx.size and idx.dtype.kind not in "iu"):
        raise StoreError(f"{st.path}: read_batch takes a 1-D sequence of integer step indices, got shape "
                         f"{idx.shape} of {idx.dtype}")
    idx = idx.astype(np.int64, copy=False)
    lo, hi = (int(idx.min()), int(idx.max())) if idx.size > 1 else (int(idx[0]),) * 2 if idx.size else (0, 0)
    if idx.size and (lo < 0 or hi >= st.n_steps):
        bad = int(idx[(idx < 0) | (idx >= st.n_steps)][0])
        raise StoreError(f"{st.path}: step {bad} outside [0, {st.n_steps})")
    names = _names(st, streams, st.stream_names)
    for name in names:
        if name not in st.info.streams:
            st.array(name)  # raises the one-line error naming the streams there are
    out = rows_of(st, names, idx)
    if not include_stripped and "action" in out and idx.size:
        index = st._read_cache().index(st)
        stripped = index.stripped[index.episode_of(idx)] if index.any_stripped else None
        if stripped is not None and stripped.any():
            out["action"][stripped] = np.nan
            out["action_valid"][stripped] = False
    return out


def read_steps(st: Store, ep_id: int, start: int, stop: int | None, streams: Sequence[str] | None,
               include_stripped: bool) -> dict[str, np.ndarray]:
    cache = st._read_cache()
    index = cache.index(st)
    if streams is None or not 0 <= ep_id < st.n_episodes:
        rec = st.episode(ep_id)  # the record's stream list; a clear error for a missing episode
        ep_start, ep_len, stripped = rec.start, rec.length, rec.actions_stripped
        default = [s for s in rec.streams if s not in ("action_valid",)]
        if "action" in st.info.streams and "action" not in default:
            default.append("action")  # action-free episodes read as NaN rows, mask False
    else:
        ep_start, ep_len = int(index.start[ep_id]), int(index.length[ep_id])
        stripped = bool(index.stripped[ep_id])
        default = []
    stop = ep_len if stop is None else stop
    if not 0 <= start <= stop <= ep_len:
        raise StoreError(f"episode {ep_id}: steps [{start}, {stop}) outside [0, {ep_len})")
    names = _names(st, streams, default)
    specs = st.info.streams
    for name in names:
        if name not in specs:
            raise StoreError(f"{st.path}: episode {ep_id}: no stream '{name}'")
    lo, hi = ep_start + start, ep_start + stop
    out: dict[str, np.ndarray] = {}
    images: list[tuple[str, DirectReader]] = []
    for name in names:
        held = cache.lowdim(st, name)
        if held is not None:
            out[name] = held[lo:hi].copy()
            continue
        reader = st._reader(name)
        if reader is not None and hi - lo > 1:
            images.append((name, reader))
        elif reader is not None:
            out[name] = reader.rows(lo, hi)
        else:
            out[name] = st._data_array(name)[lo:hi]
    if images:
        for (name, _), rows in zip(images, gather([(r, slice(lo, hi)) for _, r in images]), strict=True):
            out[name] = rows
        out = {name: out[name] for name in names}  # in the order asked for, as before
    if stripped and not include_stripped:
        if "action" in out:
            out["action"] = np.full_like(out["action"], np.nan)
        out["action_valid"] = np.zeros((hi - lo,), dtype=bool)
    return out


def read_frame(st: Store, stream: str, step: int) -> np.ndarray:
    held = st._read_cache().lowdim(st, stream)
    if held is not None:
        return held[step].copy()
    reader = st._reader(stream)
    return reader.row(step) if reader is not None else st._data_array(stream)[step]
