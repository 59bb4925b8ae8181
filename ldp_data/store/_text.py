"""Variable-length text in core zarr v3 data types (store format version 2).

A text column is a group holding two plain arrays::

    <name>/            group; attribute "ldp_data_text" = TextColumnAttrs
      bytes            uint8 (B,): the UTF-8 encoded values, back to back
      offsets          int64 (R, 2): value i is bytes[offsets[i, 0] : offsets[i, 1]]

Any zarr v3 reader decodes it in a few lines. New values always go at the end of ``bytes``
(past every byte a row points at) and only then does their ``offsets`` row point at them, so a
row is never torn: an edit interrupted at any moment leaves each row old or new. Bytes no row
points at — an edited value's old bytes, or an interrupted writer's — are not data; a writer
trims the array to the largest ``offsets[:, 1]`` when it closes.
"""

from __future__ import annotations

import asyncio
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
import zarr
from zarr.core.sync import sync

from ldp_data.errors import StoreError
from ldp_data.models import TextColumnAttrs
from ldp_data.store._direct import DirectAppender, supported
from ldp_data.store._nodes import NodeWriter, grow_capacity, resize

TEXT_ATTR = "ldp_data_text"
BYTES_CHUNK = 65536  # bytes per chunk: an append rewrites (at most) one such chunk
OFFSETS_CHUNK = 1024  # rows per chunk of ``offsets`` (16 KB raw)


def group_attributes(values: str) -> dict[str, Any]:
    return {TEXT_ATTR: TextColumnAttrs(values=values).model_dump(mode="json")}  # type: ignore[arg-type]


ARRAYS: dict[str, dict[str, Any]] = {
    "bytes": {"shape": (0,), "dtype": np.uint8, "chunks": (BYTES_CHUNK,), "fill_value": 0},
    "offsets": {"shape": (0, 2), "dtype": np.int64, "chunks": (OFFSETS_CHUNK, 2), "fill_value": 0},
}


def create_text_column(parent: zarr.Group | NodeWriter, name: str, values: str) -> None:
    group = parent.create_group(name, attributes=group_attributes(values))
    for child, kw in ARRAYS.items():
        group.create_array(child, **kw)


def encode(values: list[str], start: int = 0) -> tuple[bytes, np.ndarray]:
    """``values`` back to back as UTF-8 from byte ``start`` on, and their ``(n, 2)`` offsets."""
    blobs = [v.encode("utf-8") for v in values]
    lens = np.fromiter((len(b) for b in blobs), dtype=np.int64, count=len(blobs))
    stops = start + np.cumsum(lens)
    return b"".join(blobs), np.stack([stops - lens, stops], axis=1).reshape(-1, 2)


def write_text_arrays_in(directory: str, values: list[str]) -> None:
    """A text column's two arrays holding ``values``, written inside ``directory`` with its group
    metadata left as it is: a migration writes them while the node is still a version-1 array
    (which zarr would refuse as the parent of new arrays, so each is the root of its own store)."""
    blob, ranges = encode(values)
    for child, data in (("bytes", np.frombuffer(blob, dtype=np.uint8)), ("offsets", ranges)):
        arr = zarr.create_array(f"{directory}/{child}", zarr_format=3, **{**ARRAYS[child], "shape": data.shape})
        if data.size:
            arr[...] = data


def decode(buf: bytes, ranges: np.ndarray, where: str) -> list[str]:
    """The strings ``buf[a:b]`` for each ``(a, b)`` row of ``ranges``."""
    if ranges.shape[0] == 0:
        return []
    a, b = ranges[:, 0], ranges[:, 1]
    bad = np.flatnonzero((a < 0) | (b < a) | (b > len(buf)))
    if bad.size:
        i = int(bad[0])
        raise StoreError(f"{where}: row {i}: offsets {ranges[i].tolist()} outside the {len(buf)} bytes stored")
    if buf.isascii():  # one decode, then character offsets equal byte offsets
        text = buf.decode("ascii")
        return [text[x:y] for x, y in ranges.tolist()]
    out = []
    for i, (x, y) in enumerate(ranges.tolist()):
        try:
            out.append(buf[x:y].decode("utf-8"))
        except UnicodeDecodeError as exc:
            raise StoreError(f"{where}: row {i}: not UTF-8 ({exc.reason})") from None
    return out


def read_concurrently(reads: list[tuple[zarr.Array, Any]]) -> list[np.ndarray]:
    """``arr[sel]`` for every item at once on zarr's event loop."""

    async def run() -> list[Any]:
        return list(await asyncio.gather(*(arr.async_array.getitem(sel) for arr, sel in reads)))

    return [np.asarray(x) for x in sync(run())] if reads else []


class TextColumn:
    """One text column: its arrays, and in memory its rows' offsets and the live end of ``bytes``.

    Opened through the parent group by path (``<name>/bytes``), so it also reads a column whose
    group metadata a migration has not rewritten yet.
    """

    def __init__(self, parent: zarr.Group, name: str, local_root: Path | None = None) -> None:
        self.name = name
        self._parent = parent
        self._local_root = local_root
        self._apps: tuple[DirectAppender, DirectAppender] | None = None  # (bytes, offsets) at their ends
        self.where = f"{parent.path}/{name}" if parent.path else name
        self.data: zarr.Array = parent[f"{name}/bytes"]  # type: ignore[assignment]
        self.offsets: zarr.Array = parent[f"{name}/offsets"]  # type: ignore[assignment]
        self.ranges = np.zeros((0, 2), dtype=np.int64)
        self.rows = 0  # rows [0, rows) of ``ranges`` are known
        self.end = 0  # bytes [0, end) may be pointed at; new values go from here

    # -- loading (two concurrent rounds for many columns: offsets, then bytes) ----------------
    def offsets_read(self, rows: int) -> tuple[zarr.Array, Any]:
        return self.offsets, slice(0, rows)

    def set_offsets(self, ranges: np.ndarray) -> tuple[zarr.Array, Any] | None:
        """Take the loaded offsets; return the read of the bytes they point into (None: nothing)."""
        self.ranges = np.asarray(ranges, dtype=np.int64).reshape(-1, 2).copy()
        self.rows = self.ranges.shape[0]
        self.end = int(self.ranges[:, 1].max()) if self.rows else 0
        if self.end > self.data.shape[0]:  # a writer re-pointed rows to bytes appended since we opened
            self.data = self._parent[f"{self.name}/bytes"]  # type: ignore[assignment]
        if self.end > self.data.shape[0]:
            raise StoreError(f"{self.where}: offsets point past the {self.data.shape[0]} bytes stored")
        return (self.data, slice(0, self.end)) if self.end else None

    def values(self, buf: np.ndarray | None) -> list[str]:
        raw = b"" if buf is None else np.ascontiguousarray(buf, dtype=np.uint8).tobytes()
        return decode(raw, self.ranges[: self.rows], self.where)

    def load(self, rows: int | None = None) -> list[str]:
        """Rows ``[0, rows)`` (default: all the offsets array holds), decoded."""
        rows = self.offsets.shape[0] if rows is None else rows
        ranges = read_concurrently([self.offsets_read(rows)])[0] if rows else np.zeros((0, 2), np.int64)
        read = self.set_offsets(ranges)
        return self.values(read_concurrently([read])[0] if read else None)

    # -- writing --------------------------------------------------------------------------
    def _place(self, ids: np.ndarray, values: list[str]) -> tuple[bytes, np.ndarray, int]:
        """Give ``values`` bytes at the end and point rows ``ids`` at them, in memory (growing the
        arrays' shapes as needed). Returns the bytes, their offsets and where they start."""
        start = self.end
        blob, ranges = encode(values, start)
        new_end = start + len(blob)
        if self.data.shape[0] < new_end:
            resize(self.data, (grow_capacity(self.data.shape[0], new_end, BYTES_CHUNK),))
        need = int(ids.max()) + 1 if ids.size else 0
        if need > self.ranges.shape[0]:
            grown = np.zeros((max(need, self.ranges.shape[0] * 3 // 2 + 16), 2), dtype=np.int64)
            grown[: self.rows] = self.ranges[: self.rows]
            self.ranges = grown
        if need > self.rows:
            self.ranges[self.rows : need] = (start, start)  # rows in between: empty values
        self.ranges[ids] = ranges
        self.rows = max(self.rows, need)
        self.end = new_end
        if self.offsets.shape[0] < need:
            resize(self.offsets, (grow_capacity(self.offsets.shape[0], need, OFFSETS_CHUNK), 2))
        return blob, ranges, start

    def append(self, values: list[str], *, flush: bool = True) -> list[Any]:
        """Writes of ``values`` as the next rows, past the commit point (issue them in any order):
        on a local store direct appends (callables) that keep each array's open chunk in memory,
        else zarr writes ``(array, selection, value)``. ``flush=False``: the direct appends leave
        the files at the end to :meth:`unflushed`'s ``flush`` (a grouped commit)."""
        lo = self.rows
        if self._apps is None and self._local_root is not None and supported(self.data, self._local_root) \
                and supported(self.offsets, self._local_root):
            self._apps = (DirectAppender(self.data, self._local_root, self.end),
                          DirectAppender(self.offsets, self._local_root, self.rows))
        if self._apps is None:
            byte_writes, offset_writes = self.put(np.arange(lo, lo + len(values)), values)
            return byte_writes + offset_writes
        heap, offs = self._apps
        blob, ranges, start = self._place(np.arange(lo, lo + len(values)), values)
        if heap.end != start or offs.end != lo:
            raise AssertionError(f"{self.where}: appender out of step")  # a write went around it
        out: list[Any] = [partial(offs.append, ranges, len(values), flush=flush)]
        if blob:
            out.append(partial(heap.append, np.frombuffer(blob, dtype=np.uint8), len(blob), flush=flush))
        return out

    def unflushed(self) -> list[DirectAppender]:
        """This column's appenders holding rows not yet written (``append(..., flush=False)``)."""
        return [a for a in self._apps or () if a.unflushed]

    def put(self, ids: np.ndarray, values: list[str]) -> tuple[list[tuple[zarr.Array, Any, Any]],
                                                               list[tuple[zarr.Array, Any, Any]]]:
        """Place ``values`` at the end of ``bytes`` and point rows ``ids`` at them (in memory).

        Returns zarr writes ``(byte_writes, offset_writes)``. Rows that readers may see must get
        their offset writes only after the byte writes have landed; rows past the commit point
        may get both at once. Offsets are written in whole chunks from memory, so rows beside
        ``ids`` in those chunks must be known (rows ``[0, self.rows)``)."""
        self._apps = None  # these writes go around the appenders: they reload from disk when next used
        ids = np.asarray(ids, dtype=np.int64).reshape(-1)
        blob, _, start = self._place(ids, values)
        byte_writes: list[tuple[zarr.Array, Any, Any]] = []
        if blob:
            byte_writes.append((self.data, slice(start, self.end), np.frombuffer(blob, dtype=np.uint8)))
        offset_writes: list[tuple[zarr.Array, Any, Any]] = []
        if ids.size and int(ids.max()) - int(ids.min()) + 1 == ids.size and np.all(np.diff(ids) == 1):
            lo, hi = int(ids[0]), int(ids[-1]) + 1
            offset_writes.append((self.offsets, slice(lo, hi), self.ranges[lo:hi].copy()))
        else:
            for c in sorted({int(i) // OFFSETS_CHUNK for i in ids.tolist()}):
                lo, hi = c * OFFSETS_CHUNK, min((c + 1) * OFFSETS_CHUNK, self.rows)
                offset_writes.append((self.offsets, slice(lo, hi), self.ranges[lo:hi].copy()))
        return byte_writes, offset_writes

    def truncate(self, rows: int) -> None:
        """Shrink the arrays to rows ``[0, rows)`` and the bytes they point at."""
        self._apps = None
        rows = min(rows, self.rows)
        self.rows = rows
        self.end = int(self.ranges[:rows, 1].max()) if rows else 0
        if self.offsets.shape[0] > rows:
            resize(self.offsets, (rows, 2))
        if self.data.shape[0] > self.end:
            resize(self.data, (self.end,))
