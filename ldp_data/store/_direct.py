"""Direct appending and reading of the store's arrays, in zarr v3's own on-disk format.

Every stream is an ordinary zarr v3 array — images ``sharding_indexed`` with inner chunks of
``frames_per_chunk`` frames (``bytes`` + ``zstd`` inside, index at the end with ``crc32c``),
other streams plain chunks with ``bytes`` + ``zstd`` — and zarr-python reads them as any other
array. Going through zarr's general codec pipeline costs a few milliseconds per write and about
a millisecond per inner chunk, which would dominate both appending (every episode touches every
stream's last chunk) and random access (one frame per sample). This module writes and reads the
same bytes directly: an appender keeps the open chunk (or shard) of its array in memory, so each
chunk is compressed once per append and written with one atomic file replace; a reader keeps
shard indexes cached and fetches one inner chunk with one ``pread``.

The ``ldp_data.zstd_dict`` codec (the default for images; ``zstd_dict.py``: zstd with a dictionary) takes the
place of ``zstd`` the same way. Only local stores whose arrays have exactly these codec chains take this path
(:func:`supported`); anything else goes through zarr.
"""

from __future__ import annotations

import os
from collections import OrderedDict
from pathlib import Path

import google_crc32c
import numpy as np
import zarr
import zstandard
from zarr.codecs import BytesCodec, Crc32cCodec, ShardingCodec, ZstdCodec

from ldp_data.store._frames import EncodedRows, FrameEncoding, frame_encoding_for

EMPTY = np.uint64(2**64 - 1)
ENCODE_THREADS = max(1, min(os.cpu_count() or 1, 8))  # chunks of one append compressed at once
ENCODE_BATCH = 64  # chunks planned, compressed together, then placed (bounds the encoded bytes held)


def _bytes_ok(codec: object) -> bool:
    return isinstance(codec, BytesCodec) and (codec.endian is None or codec.endian.value == "little")


def _zstd_ok(codec: object) -> bool:
    from ldp_data.store.zstd_dict import ZstdDictCodec

    return (isinstance(codec, ZstdCodec) and not codec.checksum) or isinstance(codec, ZstdDictCodec)


def supported(arr: zarr.Array, local_root: Path | None) -> bool:
    """True when ``arr`` is local and stored with a codec chain this module reads and writes."""
    if local_root is None or arr.metadata.chunk_key_encoding.name != "default":  # type: ignore[union-attr]
        return False
    if arr.dtype.kind not in "biuf" or arr.dtype.byteorder == ">":
        return False
    codecs = list(arr.metadata.codecs)  # type: ignore[union-attr]
    if len(codecs) == 1 and isinstance(codecs[0], ShardingCodec):
        sc = codecs[0]
        index = list(sc.index_codecs)
        return (sc.index_location.value == "end" and _chain_ok(list(sc.codecs))
                and len(index) == 2 and _bytes_ok(index[0]) and isinstance(index[1], Crc32cCodec)
                and tuple(sc.chunk_shape[1:]) == tuple(arr.shape[1:]))
    return _chain_ok(codecs) and tuple(arr.chunks[1:]) == tuple(arr.shape[1:])


def _chain_ok(codecs: list[object]) -> bool:
    """``bytes`` then ``zstd``, or ``bytes`` alone (uncompressed)."""
    if len(codecs) == 2:
        return _bytes_ok(codecs[0]) and _zstd_ok(codecs[1])
    return len(codecs) == 1 and _bytes_ok(codecs[0])


class _Layout:
    """Where an array's chunks live and how one is encoded."""

    def __init__(self, arr: zarr.Array, local_root: Path) -> None:
        codecs = list(arr.metadata.codecs)  # type: ignore[union-attr]
        self.sharded = isinstance(codecs[0], ShardingCodec)
        if self.sharded:
            sc = codecs[0]
            self.rows_per_chunk = int(sc.chunk_shape[0])
            self.rows_per_file = int(arr.shards[0])  # type: ignore[index]
            chain = list(sc.codecs)
        else:
            self.rows_per_chunk = self.rows_per_file = int(arr.chunks[0])
            chain = codecs
        level = int(chain[1].level) if len(chain) == 2 else None  # type: ignore[attr-defined]
        self.chunks_per_file = self.rows_per_file // self.rows_per_chunk
        self.row_shape = tuple(arr.shape[1:])
        self.dtype = np.dtype(arr.dtype).newbyteorder("<")
        self.fill = np.asarray(arr.fill_value, dtype=self.dtype)
        self.chunk_nbytes = self.rows_per_chunk * int(np.prod(self.row_shape, dtype=np.int64)) * self.dtype.itemsize
        self.dir = local_root / arr.path
        self._sep = arr.metadata.chunk_key_encoding.separator  # type: ignore[union-attr]
        self._ndim = arr.ndim
        self._cctx = zstandard.ZstdCompressor(level=level) if level is not None else None  # standard zstd frames
        self._dctx = zstandard.ZstdDecompressor() if level is not None else None
        self._dict_codec = chain[1] if len(chain) == 2 and hasattr(chain[1], "dictionary") else None
        if self._dict_codec is not None:  # ldp_data.zstd_dict: the same frames, with its dictionary
            self._cctx, self._dctx = self._dict_codec.compressor(), self._dict_codec.decompressor()
        self.frame_encoding: FrameEncoding | None = None  # set where a chunk holds one row
        if self.rows_per_chunk == 1:
            self.frame_encoding = frame_encoding_for(self.dtype, self.row_shape, chain[1] if len(chain) == 2 else None)

    def new_decompressor(self) -> zstandard.ZstdDecompressor | None:
        """A fresh decompressor for this layout's chunks (one per thread: they are not thread-safe)."""
        if self._dict_codec is not None:
            return self._dict_codec.decompressor()
        return zstandard.ZstdDecompressor() if self._dctx is not None else None

    def file_for(self, k: int) -> Path:
        return self.dir / self._sep.join(["c", str(k)] + ["0"] * (self._ndim - 1))

    def encode(self, rows: np.ndarray) -> bytes:
        raw = np.ascontiguousarray(rows, dtype=self.dtype)
        return self._cctx.compress(raw.data) if self._cctx is not None else raw.tobytes()

    def encode_many(self, blocks: list[np.ndarray]) -> list[bytes]:
        """``encode`` of each block, the blocks compressed on up to :data:`ENCODE_THREADS` threads
        at once (zstd's own, outside the GIL); the bytes are the same as one by one."""
        threads = min(len(blocks), ENCODE_THREADS)
        if self._cctx is None or threads < 2:
            return [self.encode(b) for b in blocks]
        raws = [np.ascontiguousarray(b, dtype=self.dtype) for b in blocks]
        out = self._cctx.multi_compress_to_buffer([r.data for r in raws], threads=threads)
        return [out[i].tobytes() for i in range(len(raws))]

    def decode(self, data: bytes) -> np.ndarray:
        raw = self._dctx.decompress(data, max_output_size=self.chunk_nbytes) if self._dctx is not None else data
        return np.frombuffer(raw, dtype=self.dtype).reshape((self.rows_per_chunk, *self.row_shape))

    def decode_many(self, pieces: list[memoryview]) -> list[np.ndarray]:
        """``decode`` of each compressed chunk (each zstd call outside the GIL). One call per
        chunk: zstd's ``multi_decompress_to_buffer`` over a window's chunks measured 10-25 %
        slower here (84x84 frames, 9 a window), its result buffers costing more than the calls."""
        if self._dctx is None:
            return [self.decode(p) for p in pieces]
        shape = (self.rows_per_chunk, *self.row_shape)
        dctx, nbytes, out = self._dctx, self.chunk_nbytes, []
        for p in pieces:
            raw = dctx.decompress(p, max_output_size=nbytes)
            if len(raw) != nbytes:
                raise ValueError(f"{self.dir}: a chunk decodes to {len(raw)} bytes, not {nbytes}")
            out.append(np.frombuffer(raw, dtype=self.dtype).reshape(shape))
        return out

    def empty_chunk(self) -> np.ndarray:
        return np.full((self.rows_per_chunk, *self.row_shape), self.fill, dtype=self.dtype)


def _parse_index(blob: bytes, n_chunks: int, path: Path) -> np.ndarray:
    n = n_chunks * 16
    if len(blob) < n + 4:
        raise OSError(f"{path}: shard shorter than its index")
    idx_bytes = blob[-(n + 4) : -4]
    if np.uint32(google_crc32c.value(idx_bytes)).tobytes() != blob[-4:]:
        raise OSError(f"{path}: shard index checksum mismatch")
    return np.frombuffer(idx_bytes, dtype="<u8").reshape(n_chunks, 2)


def _atomic_write(path: Path, parts: list[bytes]) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        fh = open(tmp, "wb")  # noqa: SIM115 - the parent may not exist yet
    except FileNotFoundError:
        path.parent.mkdir(parents=True, exist_ok=True)
        fh = open(tmp, "wb")  # noqa: SIM115
    with fh:
        fh.write(b"".join(parts))
    os.replace(tmp, path)


class DirectReader:
    """Random access to rows of one local array (images: one ``pread`` per frame)."""

    def __init__(self, arr: zarr.Array, local_root: Path, open_files: int = 256) -> None:
        self.lay = _Layout(arr, local_root)
        self._fds: OrderedDict[int, int] = OrderedDict()  # file number -> open descriptor (LRU)
        self._indexes: dict[int, tuple[int, np.ndarray | None]] = {}  # file -> (inode, shard index), kept
        self._open_files = open_files
        self._last: tuple[int, np.ndarray] | None = None  # (chunk number, decoded rows)

    def close(self) -> None:
        for fd in self._fds.values():
            os.close(fd)
        self._fds.clear()

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:  # noqa: BLE001 - interpreter shutdown
            pass

    def _file(self, k: int) -> tuple[int, np.ndarray | None] | None:
        fd = self._fds.get(k)
        if fd is not None:
            self._fds.move_to_end(k)
            return fd, self._indexes[k][1]
        path = self.lay.file_for(k)
        try:
            fd = os.open(path, os.O_RDONLY)
        except FileNotFoundError:
            return None
        st = os.fstat(fd)
        cached = self._indexes.get(k)
        if cached is None or cached[0] != st.st_ino:  # a writer may have replaced the file since
            index = None
            if self.lay.sharded:
                n = self.lay.chunks_per_file * 16 + 4
                index = _parse_index(os.pread(fd, n, max(st.st_size - n, 0)), self.lay.chunks_per_file, path)
            self._indexes[k] = (st.st_ino, index)
        while self._fds and len(self._fds) >= max(self._open_files, 1):
            _, old_fd = self._fds.popitem(last=False)
            os.close(old_fd)
        self._fds[k] = fd
        return fd, self._indexes[k][1]

    def _chunk(self, c: int) -> np.ndarray | None:
        if self._last is not None and self._last[0] == c:
            return self._last[1]
        lay = self.lay
        entry = self._file(c // lay.chunks_per_file)
        if entry is None:
            return None
        fd, index = entry
        if index is None:
            data = os.pread(fd, os.fstat(fd).st_size, 0)
        else:
            off, nbytes = index[c % lay.chunks_per_file]
            if off == EMPTY:
                return None
            data = os.pread(fd, int(nbytes), int(off))
        rows = lay.decode(data)
        self._last = (c, rows)
        return rows

    def row(self, i: int) -> np.ndarray:
        rows = self._chunk(i // self.lay.rows_per_chunk)
        if rows is None:
            return np.full(self.lay.row_shape, self.lay.fill, dtype=self.lay.dtype)
        return rows[i % self.lay.rows_per_chunk].copy()

    def rows(self, lo: int, hi: int) -> np.ndarray:
        lay = self.lay
        out = np.empty((hi - lo, *lay.row_shape), dtype=lay.dtype)
        r = lay.rows_per_chunk
        c = lo // r
        while c * r < hi:
            chunk = self._chunk(c)
            a, b = max(lo, c * r), min(hi, (c + 1) * r)
            out[a - lo : b - lo] = chunk[a - c * r : b - c * r] if chunk is not None else lay.fill
            c += 1
        return out


class DirectAppender:
    """Appends rows at the end of a local array, replacing whole chunk / shard files atomically.

    The chunk (or shard) holding the current end stays in memory — a shard as its encoded inner
    chunks, a partly filled chunk as raw rows — so nothing is decoded again and each inner chunk
    is compressed once when it fills up (and once per append while it is partly filled). The
    caller grows the array's shape (metadata) before appending past it.
    """

    def __init__(self, arr: zarr.Array, local_root: Path, end: int) -> None:
        self.lay = _Layout(arr, local_root)
        self.end = end
        self._file_no = end // self.lay.rows_per_file
        self._encoded: dict[int, bytes | None] = {}  # chunk index within the open file -> bytes (None: _partial's)
        self._partial: np.ndarray | None = None  # raw rows [chunk start, end) of a partly filled chunk
        self.unflushed = False  # the file holding the end has rows not yet written (flush=False)
        if end % self.lay.rows_per_file:
            self._load_open_file()

    def _load_open_file(self) -> None:
        lay = self.lay
        path = lay.file_for(self._file_no)
        if not path.exists():
            rem = self.end % lay.rows_per_chunk
            self._partial = lay.empty_chunk()[:rem].copy() if rem else None
            return
        blob = path.read_bytes()
        base = self._file_no * lay.rows_per_file
        full = (self.end - base) // lay.rows_per_chunk
        rem = self.end % lay.rows_per_chunk
        if lay.sharded:
            index = _parse_index(blob, lay.chunks_per_file, path)
            for j in range(full + (1 if rem else 0)):
                off, nbytes = index[j]
                if off == EMPTY:
                    continue
                data = blob[int(off) : int(off + nbytes)]
                if j < full:
                    self._encoded[j] = data
                else:
                    self._partial = lay.decode(data)[:rem].copy()
            if rem and self._partial is None:
                self._partial = lay.empty_chunk()[:rem].copy()
        else:
            self._partial = lay.decode(blob)[:rem].copy() if rem else None

    def append(self, rows: np.ndarray | EncodedRows | None, n: int, *, flush: bool = True) -> None:
        """Append ``n`` rows (``rows`` of shape (n, *row)); ``None`` appends fill values.

        The rows are cut into chunks (the first one completing a partly filled chunk), up to
        :data:`ENCODE_BATCH` chunks are compressed together (:meth:`_Layout.encode_many`), then
        placed in order, each shard file replaced when it fills. :class:`EncodedRows` made with
        this array's own encoding are placed as they are (decoded first otherwise).

        The file holding the new end is written at once, or with ``flush=False`` only by
        :meth:`flush` (a store committing appends in groups writes it once per group)."""
        lay = self.lay
        r = lay.rows_per_chunk
        if isinstance(rows, EncodedRows):
            if rows.encoding == lay.frame_encoding and self._partial is None and len(rows.chunks) == n:
                self._place(rows.chunks, flush)
                return
            rows = rows.decode()
        if rows is not None:
            rows = np.asarray(rows, dtype=lay.dtype)
        pos = 0
        while pos < n:
            blocks: list[np.ndarray] = []
            takes: list[int] = []
            partial = self._partial
            while pos < n and len(blocks) < ENCODE_BATCH:
                have = partial.shape[0] if partial is not None else 0
                take = min(r - have, n - pos)
                new = rows[pos : pos + take] if rows is not None else np.broadcast_to(lay.fill, (take, *lay.row_shape))
                block = np.concatenate([partial, new]) if partial is not None else new
                if block.shape[0] == r:
                    blocks.append(block)
                    partial = None
                else:
                    padded = lay.empty_chunk()
                    padded[: block.shape[0]] = block
                    blocks.append(padded)
                    partial = np.array(block)
                takes.append(take)
                pos += take
            # a chunk left partly filled by an append that does not flush is compressed when it is
            # written (the next append usually completes it first, so it is compressed only once)
            lazy = not flush and partial is not None and pos >= n
            datas: list[bytes | None] = list(lay.encode_many(blocks[:-1] if lazy else blocks))
            if lazy:
                datas.append(None)
            for data, take in zip(datas, takes, strict=True):
                self._encoded[(self.end // r) % lay.chunks_per_file] = data
                self.end += take
                if self.end % lay.rows_per_file == 0:
                    self._flush()
                    self._encoded = {}
                    self._file_no += 1
            self._partial = partial
        self._end_file(flush)

    def _place(self, chunks: tuple[bytes, ...], flush: bool) -> None:
        """Put finished one-row chunks after the current end, replacing each shard as it fills."""
        lay = self.lay
        for data in chunks:
            self._encoded[self.end % lay.chunks_per_file] = data
            self.end += 1
            if self.end % lay.rows_per_file == 0:
                self._flush()
                self._encoded = {}
                self._file_no += 1
        self._end_file(flush)

    def _end_file(self, flush: bool) -> None:
        """After an append: write the partly filled file at the end, now or at :meth:`flush`."""
        self.unflushed = bool(self.end % self.lay.rows_per_file) and not flush
        if flush and self.end % self.lay.rows_per_file:
            self._flush()

    def flush(self) -> None:
        """Write the partly filled file at the end if an append left it to this."""
        if self.unflushed:
            self._flush()
            self.unflushed = False

    def _flush(self) -> None:
        lay = self.lay
        for j, data in self._encoded.items():
            if data is None:  # the partly filled chunk, left uncompressed by a deferred append
                assert self._partial is not None
                padded = lay.empty_chunk()
                padded[: self._partial.shape[0]] = self._partial
                self._encoded[j] = lay.encode(padded)
        path = lay.file_for(self._file_no)
        if not lay.sharded:
            _atomic_write(path, [self._encoded[0]])
            return
        index = np.full((lay.chunks_per_file, 2), EMPTY, dtype="<u8")
        parts = []
        off = 0
        for j in sorted(self._encoded):
            data = self._encoded[j]
            index[j] = (off, len(data))
            parts.append(data)
            off += len(data)
        idx = index.tobytes()
        parts += [idx, np.uint32(google_crc32c.value(idx)).tobytes()]
        _atomic_write(path, parts)
