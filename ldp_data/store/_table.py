"""The episode table: one zarr node per column under ``meta/episodes/``.

Numeric columns are 1-D arrays; text and JSON columns are text groups (UTF-8 ``bytes`` +
``offsets``, see ``_text.py``) — every array in a core zarr v3 data type. Store format version 1
kept text in zarr-python's ``string`` type; such a table is read (not written) here.

Rows past the committed episode count are invisible (an interrupted append may leave them);
the next writer overwrites them. Columns are loaded whole on open — one row per episode is
small even for 10^5 episodes — with every array read at once.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import zarr

from ldp_data.models import EpisodeRecord
from ldp_data.store import _extra
from ldp_data.store._nodes import NodeWriter, grow_capacity, resize
from ldp_data.store._text import TextColumn, create_text_column, read_concurrently

ROW_CHUNK = 1024
BIG_COLUMNS = {"attrs", "report"}  # large JSON values: written with each append, never pending

# column -> (numpy dtype or "str", fill)
COLUMNS: dict[str, tuple[Any, Any]] = {
    "start": (np.int64, 0),
    "length": (np.int64, 0),
    "ingest": (np.int64, -1),
    "optimal": (np.int8, -1),  # 1 true, 0 false, -1 unknown
    "success": (np.int8, -1),
    "source_has_actions": (np.bool_, False),
    "actions_stripped": (np.bool_, False),
    "terminal_obs": (np.bool_, False),
    "source_kind": ("str", ""),
    "source_uri": ("str", ""),
    "source_key": ("str", ""),
    "content_hash": ("str", ""),
    "task": ("str", ""),
    "quality": ("str", ""),
    "tags": ("str", "[]"),  # JSON list
    "splits": ("str", "{}"),  # JSON object
    "streams": ("str", "[]"),  # JSON list
    "attrs": ("str", "{}"),  # JSON object: source metadata kept verbatim
    "report": ("str", ""),  # JSON object or "" (e.g. a sync report)
}
JSON_COLUMNS = {"tags", "splits", "streams", "attrs", "report"}
TEXT_COLUMNS = [name for name, (dtype, _) in COLUMNS.items() if dtype == "str"]


def _tri_in(v: bool | None) -> int:
    return -1 if v is None else int(bool(v))


def _tri_out(v: int) -> bool | None:
    return None if v < 0 else bool(v)


def create_columns(group: zarr.Group | NodeWriter) -> None:
    for name, (dtype, fill) in COLUMNS.items():
        if dtype == "str":
            create_text_column(group, name, "json" if name in JSON_COLUMNS else "text")
        else:
            group.create_array(name, shape=(0,), dtype=dtype, chunks=(ROW_CHUNK,), fill_value=fill)


class Table:
    """In-memory copy of the committed columns plus write-through helpers."""

    def __init__(self, group: zarr.Group, n: int, pending: list[dict[str, Any]] | None = None,
                 *, version: int = 2, local_root: Path | None = None) -> None:
        """Load rows ``[0, n)``: the first ``n - len(pending)`` from the column arrays, the rest
        (small columns only; big ones are always in the arrays) from the commit record.
        ``version`` 1 reads text columns of zarr-python's ``string`` type (nothing is written)."""
        self.group = group
        self.version = version
        pending = pending or []
        flushed = n - len(pending)
        self.n = n
        self.text: dict[str, TextColumn] = {}
        upto = {name: n if name in BIG_COLUMNS else flushed for name in COLUMNS}
        plain = [name for name, (dtype, _) in COLUMNS.items() if dtype != "str" or version == 1]
        if version != 1:
            self.text = {name: TextColumn(group, name, local_root) for name in TEXT_COLUMNS}
        wanted = [name for name in plain if upto[name]]
        loaded = dict(zip(wanted, read_concurrently([(group[name], slice(0, upto[name])) for name in wanted]),
                          strict=True))
        if self.text:
            tcols = [name for name in TEXT_COLUMNS if upto[name]]
            offs = read_concurrently([self.text[name].offsets_read(upto[name]) for name in tcols])
            reads = {name: self.text[name].set_offsets(o) for name, o in zip(tcols, offs, strict=True)}
            heaps = [name for name in tcols if reads[name] is not None]
            bufs = dict(zip(heaps, read_concurrently([reads[name] for name in heaps]), strict=True))  # type: ignore[misc]
            for name in tcols:
                loaded[name] = np.asarray(self.text[name].values(bufs.get(name)), dtype=object)
        self.cols: dict[str, np.ndarray] = {}
        for name in COLUMNS:
            dtype = object if COLUMNS[name][0] == "str" else COLUMNS[name][0]
            data = np.asarray(loaded[name], dtype=dtype) if upto[name] else np.zeros((0,), dtype=dtype)
            if name not in BIG_COLUMNS and pending:
                data = np.concatenate([data, np.asarray([row[name] for row in pending], dtype=dtype)])
            self.cols[name] = data
        self.extra = _extra.load_extra(group, n)  # derived columns: score.*, trim.*
        self._records: list[EpisodeRecord] | None = None
        self._arrays: dict[str, zarr.Array] = {}

    # -- reading ---------------------------------------------------------------------------
    def record(self, i: int) -> EpisodeRecord:
        c = self.cols
        stripped = bool(c["actions_stripped"][i])
        head = int(_extra.extra_value(self.extra, "trim.head", i))
        tail = int(_extra.extra_value(self.extra, "trim.tail", i))
        return EpisodeRecord(
            id=i,
            start=int(c["start"][i]) + head,  # a trimmed episode reads as its kept steps
            length=int(c["length"][i]) - head - tail,
            source_kind=str(c["source_kind"][i]),
            source_uri=str(c["source_uri"][i]),
            source_key=str(c["source_key"][i]),
            content_hash=str(c["content_hash"][i]),
            task=str(c["task"][i]),
            optimal=_tri_out(int(c["optimal"][i])),
            has_actions=bool(c["source_has_actions"][i]) and not stripped,
            actions_stripped=stripped,
            success=_tri_out(int(c["success"][i])),
            quality=str(c["quality"][i]) or None,
            tags=json.loads(c["tags"][i] or "[]"),
            splits=json.loads(c["splits"][i] or "{}"),
            streams=json.loads(c["streams"][i] or "[]"),
            terminal_obs=bool(c["terminal_obs"][i]) and tail == 0,
            ingest=int(c["ingest"][i]),
            scores={k: float(v[i]) for k, v in self.extra.items()
                    if k.startswith(_extra.SCORE_PREFIX) and i < v.shape[0] and np.isfinite(v[i])},
            trim_head=head,
            trim_tail=tail,
        )

    def get(self, i: int) -> EpisodeRecord:
        """Row ``i``: from the cached list when built, else parsed alone (no full rebuild)."""
        return self._records[i] if self._records is not None else self.record(i)

    def records(self) -> list[EpisodeRecord]:
        if self._records is None:
            self._records = [self.record(i) for i in range(self.n)]
        return self._records

    def json_value(self, column: str, i: int) -> Any:
        raw = self.cols[column][i]
        return json.loads(raw) if raw else None

    # -- writing (uncommitted until the store's commit) -------------------------------------
    def _array(self, name: str) -> zarr.Array:
        arr = self._arrays.get(name)
        if arr is None:
            arr = self._arrays[name] = self.group[name]
        return arr

    @staticmethod
    def encode_row(row: dict[str, Any]) -> dict[str, Any]:
        """The small columns of ``row`` as JSON-able values (for the commit record)."""
        out = {}
        for name in COLUMNS:
            if name in BIG_COLUMNS:
                continue
            v = _encode(name, row.get(name, COLUMNS[name][1]))
            out[name] = v.item() if isinstance(v, np.generic) else v
        return out

    def _check_writable(self) -> None:
        if self.version != 2:
            raise AssertionError("a version-1 table is read-only")  # Store refuses to open it for writing

    def big_writes(self, i: int, row: dict[str, Any], *, flush: bool = True) -> list[Any]:
        """Writes of row ``i``'s big columns (past the commit point), issued with the episode's
        data (``flush=False``: the files at the columns' ends left to :meth:`unflushed`)."""
        self._check_writable()
        writes = []
        for name in BIG_COLUMNS:
            value = _encode(name, row.get(name, COLUMNS[name][1]))
            column = self.text[name]
            if column.rows == i:
                writes += column.append([value], flush=flush)
            else:
                byte_writes, offset_writes = column.put(np.array([i]), [value])
                writes += byte_writes + offset_writes
        return writes

    def flush_writes(self, lo: int, hi: int) -> list[Any]:
        """Writes that put in-memory rows ``[lo, hi)`` of the small columns into the arrays (past
        ``table_rows``, so all of them may be issued at once)."""
        self._check_writable()
        writes: list[Any] = []
        for name, (dtype, _) in COLUMNS.items():
            if name in BIG_COLUMNS or hi <= lo:
                continue
            vals = self.cols[name][lo:hi]
            if dtype == "str":
                column = self.text[name]
                if column.rows == lo:
                    writes += column.append([str(v) for v in vals])
                else:
                    byte_writes, offset_writes = column.put(np.arange(lo, hi), [str(v) for v in vals])
                    writes += byte_writes + offset_writes
                continue
            arr = self._array(name)
            if arr.shape[0] < hi:
                resize(arr, (grow_capacity(arr.shape[0], hi, ROW_CHUNK),))
            writes.append((arr, slice(lo, hi), np.asarray(vals, dtype=dtype)))
        return writes

    def unflushed(self) -> list[Any]:
        """The text columns' appenders holding rows not yet written (a grouped commit's)."""
        return [a for column in self.text.values() for a in column.unflushed()]

    def apply_row(self, i: int, row: dict[str, Any]) -> None:
        """After commit: reflect a written row in memory."""
        for name, (_, fill) in COLUMNS.items():
            value = _encode(name, row.get(name, fill))
            col = self.cols[name]
            if i >= col.shape[0]:  # grow by half: appends stay amortised O(1); rows past n are unused
                grown = np.empty((max(i + 1, col.shape[0] * 3 // 2 + 16),), dtype=col.dtype)
                grown[: col.shape[0]] = col
                col = self.cols[name] = grown
            col[i] = value
        self.n = max(self.n, i + 1)
        self._records = None

    def set_values(self, name: str, ids: np.ndarray, values: list[Any]) -> np.ndarray:
        """Overwrite ``name`` at ``ids`` in memory only (a reader overlaying a pending journal)."""
        col = self.cols[name]
        for i, v in zip(ids.tolist(), values, strict=True):
            col[i] = _encode(name, v)
        self._records = None
        return col

    def set_extra(self, name: str, values: np.ndarray | None) -> None:
        """After a derived column was written (or dropped, ``None``): reflect it in memory."""
        if values is None:
            self.extra.pop(name, None)
        else:
            self.extra[name] = np.asarray(values, dtype=_extra.dtype_fill(name)[0])
        self._records = None

    def write_column_values(self, name: str, ids: np.ndarray, values: list[Any]) -> None:
        """Overwrite ``name`` at ``ids`` on disk and in memory (label / split). Every row on disk
        is at all times its old or its new value: text goes to fresh bytes before its offsets
        row is re-pointed; numeric rows are rewritten a whole chunk (one atomic file) at a time."""
        self._check_writable()
        col = self.set_values(name, ids, values)
        if COLUMNS[name][0] == "str":
            byte_writes, offset_writes = self.text[name].put(ids, [str(col[i]) for i in ids.tolist()])
            for arr, sel, value in byte_writes + offset_writes:  # in this order
                arr[sel] = value
        else:
            arr = self.group[name]
            for c in sorted({i // ROW_CHUNK for i in ids.tolist()}):  # one read-modify-write per chunk
                lo, hi = c * ROW_CHUNK, min((c + 1) * ROW_CHUNK, self.n)
                arr[lo:hi] = col[lo:hi]
        self._records = None

    def truncate(self) -> None:
        """Drop uncommitted rows (and unreferenced text bytes) left by an interrupted writer."""
        self._check_writable()
        self._arrays.clear()
        for name, (dtype, _) in COLUMNS.items():
            if dtype == "str":
                self.text[name].truncate(self.n)
                continue
            arr = self.group[name]
            if arr.shape[0] > self.n:
                resize(arr, (self.n,))
        _extra.truncate(self.group, self.n)  # a derived value never outlives its episode



FLUSH_EVERY = 64  # pending rows kept in the commit record before the columns are written


def _encode(name: str, value: Any) -> Any:
    dtype = COLUMNS[name][0]
    if name in ("optimal", "success"):
        return _tri_in(value) if not isinstance(value, (int, np.integer)) or isinstance(value, bool) else int(value)
    if name in JSON_COLUMNS:
        if isinstance(value, str):
            return value
        return json.dumps(value, sort_keys=True, default=_json_default) if value is not None else ""
    if dtype == "str":
        return "" if value is None else str(value)
    return value


def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, bytes):
        return obj.decode("utf-8", errors="replace")
    raise TypeError(f"not JSON-serialisable: {type(obj).__name__}")
