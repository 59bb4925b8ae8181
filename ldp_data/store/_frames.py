"""What an ingest worker needs to compress frames as the store would, without zarr.

A worker process imports this, not the store: zarr and the store's records cost ~0.4 s of CPU
to import, paid by each worker before its first episode. :class:`FrameEncoding` says how an
array of one-row chunks compresses a row (``_direct`` places such rows as they are), and
:func:`dict_context` keeps the per-thread zstd contexts of a dictionary, shared with the zarr
codec (:class:`~ldp_data.store.zstd_dict.ZstdDictCodec`) so a thread digests a dictionary once.
"""

from __future__ import annotations

import hashlib
import threading
from dataclasses import dataclass
from functools import cached_property
from typing import Any

import numpy as np
import zstandard

DICT_TYPES = {"auto": zstandard.DICT_TYPE_AUTO, "raw": zstandard.DICT_TYPE_RAWCONTENT}
_LOCAL = threading.local()  # per thread: (kind, dictionary key) -> zstd context


def dict_key(level: int, dict_type: str, dictionary: bytes) -> tuple[int, str, bytes]:
    """What names a dictionary's contexts: its level, type and a digest of its bytes."""
    return (int(level), dict_type, hashlib.blake2b(dictionary, digest_size=16).digest())


def dict_context(kind: str, key: tuple[int, str, bytes], dictionary: bytes) -> Any:
    """This thread's compressor (``"c"``) or decompressor (``"d"``) for a dictionary (zstd
    contexts are not thread-safe; making one digests the dictionary, so each thread keeps its own)."""
    mine = getattr(_LOCAL, "contexts", None)
    if mine is None:
        mine = _LOCAL.contexts = {}
    ctx = mine.get((kind, key))
    if ctx is None:
        if len(mine) > 64:
            mine.clear()
        level, dict_type, _ = key
        zd = zstandard.ZstdCompressionDict(dictionary, dict_type=DICT_TYPES[dict_type])
        ctx = mine[(kind, key)] = (zstandard.ZstdCompressor(level=level, dict_data=zd) if kind == "c"
                                   else zstandard.ZstdDecompressor(dict_data=zd))
    return ctx


@dataclass(frozen=True)
class FrameEncoding:
    """How an array whose chunks hold one row each compresses a row, in a form that pickles.

    A one-row chunk does not depend on where it lands, so an ingest worker given this makes the
    very bytes the array's appender would (:meth:`encode`), and the writer only places them
    (:meth:`DirectAppender.append` of :class:`EncodedRows`). ``level`` None: rows stored raw."""

    dtype: str
    row_shape: tuple[int, ...]
    level: int | None
    dictionary: bytes | None = None  # ldp_data.zstd_dict: its dictionary and how zstd reads it
    dict_type: str = "raw"

    @cached_property
    def _dict_key(self) -> tuple[int, str, bytes]:
        return dict_key(self.level or 3, self.dict_type, self.dictionary or b"")

    def _context(self, kind: str) -> Any:
        """This thread's zstd compressor (``"c"``) or decompressor (``"d"``); None: rows stored raw.
        A dictionary's contexts are those its array's codec uses (:func:`dict_context`)."""
        if self.level is None:
            return None
        if self.dictionary is not None:
            return dict_context(kind, self._dict_key, self.dictionary)
        return zstandard.ZstdCompressor(level=self.level) if kind == "c" else zstandard.ZstdDecompressor()

    def fits(self, arr: np.ndarray) -> bool:
        """Whether ``arr`` (T, *row) has exactly this dtype and row shape (else the writer casts or
        refuses it, which it must see raw to do)."""
        return arr.dtype == np.dtype(self.dtype) and tuple(arr.shape[1:]) == self.row_shape

    def encode(self, arr: np.ndarray) -> EncodedRows:
        cctx = self._context("c")
        raw = np.ascontiguousarray(arr)
        if cctx is None:
            return EncodedRows(self, tuple(r.tobytes() for r in raw))
        return EncodedRows(self, tuple(cctx.compress(r.data) for r in raw))


def frame_encoding_for(dtype: Any, row_shape: tuple[int, ...], codec: Any) -> FrameEncoding:
    """How an array of one-row chunks of ``dtype`` and ``row_shape`` compresses a row with its
    bytes-to-bytes ``codec``: None (rows stored raw), zarr's zstd, or ``ldp_data.zstd_dict``
    (one with a ``dictionary``). What an array's appender holds and what a new store plans."""
    dt, shape = np.dtype(dtype).newbyteorder("<").str, tuple(row_shape)
    if codec is None:
        return FrameEncoding(dt, shape, None)
    if hasattr(codec, "dictionary"):
        return FrameEncoding(dt, shape, int(codec.level), codec.dictionary, codec.dict_type)
    return FrameEncoding(dt, shape, int(codec.level))


@dataclass(frozen=True)
class EncodedRows:
    """A stream's rows of one episode, each already compressed as its own chunk."""

    encoding: FrameEncoding
    chunks: tuple[bytes, ...]

    @property
    def shape(self) -> tuple[int, ...]:
        return (len(self.chunks), *self.encoding.row_shape)

    @property
    def dtype(self) -> np.dtype:
        return np.dtype(self.encoding.dtype)

    def decode(self) -> np.ndarray:
        """The raw rows again (for a writer that cannot place the bytes as they are)."""
        enc = self.encoding
        dctx = enc._context("d")
        nbytes = int(np.prod(enc.row_shape, dtype=np.int64)) * self.dtype.itemsize
        raw = b"".join(dctx.decompress(c, max_output_size=nbytes) if dctx is not None else c for c in self.chunks)
        return np.frombuffer(raw, dtype=self.dtype).reshape(self.shape).copy()
