"""The episode table: one zarr array per column under ``meta/episodes/``.

Rows past the committed episode count are invisible (an interrupted append may leave them);
the next writer overwrites them. Columns are loaded whole on open — one row per episode is
small even for 10^5 episodes.
"""

from __future__ import annotations

import json
from typing import Any

import numpy as np
import zarr

from ldp_data.models import EpisodeRecord

ROW_CHUNK = 1024
BIG_COLUMNS = {"attrs": 16, "report": 16}  # large JSON values: small chunks keep appends O(1)


def chunk_rows(name: str) -> int:
    return BIG_COLUMNS.get(name, ROW_CHUNK)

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


def _tri_in(v: bool | None) -> int:
    return -1 if v is None else int(bool(v))


def _tri_out(v: int) -> bool | None:
    return None if v < 0 else bool(v)


def create_columns(group: zarr.Group) -> None:
    for name, (dtype, fill) in COLUMNS.items():
        if dtype == "str":
            group.create_array(name, shape=(0,), dtype=str, chunks=(chunk_rows(name),), fill_value="")
        else:
            group.create_array(name, shape=(0,), dtype=dtype, chunks=(ROW_CHUNK,), fill_value=fill)


class Table:
    """In-memory copy of the committed columns plus write-through helpers."""

    def __init__(self, group: zarr.Group, n: int, pending: list[dict[str, Any]] | None = None) -> None:
        """Load rows ``[0, n)``: the first ``n - len(pending)`` from the column arrays, the rest
        (small columns only; big ones are always in the arrays) from the commit record."""
        self.group = group
        pending = pending or []
        flushed = n - len(pending)
        self.n = n
        self.cols: dict[str, np.ndarray] = {}
        for name in COLUMNS:
            arr = group[name]
            upto = n if name in BIG_COLUMNS else flushed
            dtype = object if COLUMNS[name][0] == "str" else COLUMNS[name][0]
            data = np.asarray(arr[:upto], dtype=dtype) if upto else np.zeros((0,), dtype=dtype)
            if name not in BIG_COLUMNS and pending:
                data = np.concatenate([data, np.asarray([row[name] for row in pending], dtype=dtype)])
            self.cols[name] = data
        self._records: list[EpisodeRecord] | None = None
        self._arrays: dict[str, zarr.Array] = {}

    # -- reading ---------------------------------------------------------------------------
    def record(self, i: int) -> EpisodeRecord:
        c = self.cols
        stripped = bool(c["actions_stripped"][i])
        return EpisodeRecord(
            id=i,
            start=int(c["start"][i]),
            length=int(c["length"][i]),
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
            terminal_obs=bool(c["terminal_obs"][i]),
            ingest=int(c["ingest"][i]),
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

    def big_writes(self, i: int, row: dict[str, Any]) -> list[tuple[zarr.Array, int, Any]]:
        """Writes of row ``i``'s big columns, issued with the episode's data."""
        writes = []
        for name in BIG_COLUMNS:
            arr = self._array(name)
            if arr.shape[0] < i + 1:
                arr.resize((_capacity(i + 1),))
            writes.append((arr, i, np.asarray(_encode(name, row.get(name, COLUMNS[name][1])), dtype=str)))
        return writes

    def flush_writes(self, lo: int, hi: int) -> list[tuple[zarr.Array, slice, Any]]:
        """Writes that put in-memory rows ``[lo, hi)`` of the small columns into the arrays."""
        writes = []
        for name, (dtype, _) in COLUMNS.items():
            if name in BIG_COLUMNS or hi <= lo:
                continue
            arr = self._array(name)
            if arr.shape[0] < hi:
                arr.resize((_capacity(hi),))
            vals = self.cols[name][lo:hi]
            writes.append((arr, slice(lo, hi), np.asarray(vals, dtype=str if dtype == "str" else dtype)))
        return writes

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

    def write_column_values(self, name: str, ids: np.ndarray, values: list[Any]) -> None:
        """Overwrite ``name`` at ``ids`` on disk and in memory (label / split)."""
        arr = self.group[name]
        col = self.set_values(name, ids, values)
        # write whole touched chunks at once: one read-modify-write per chunk
        rows = chunk_rows(name)
        for c in sorted({i // rows for i in ids.tolist()}):
            lo, hi = c * rows, min((c + 1) * rows, self.n)
            if COLUMNS[name][0] == "str":
                arr[lo:hi] = np.asarray(col[lo:hi], dtype=str)
            else:
                arr[lo:hi] = col[lo:hi]
        self._records = None

    def truncate(self) -> None:
        """Drop uncommitted rows left by an interrupted writer."""
        self._arrays.clear()
        for name in COLUMNS:
            arr = self.group[name]
            if arr.shape[0] > self.n:
                arr.resize((self.n,))


def _capacity(n: int) -> int:
    return ((n + ROW_CHUNK - 1) // ROW_CHUNK) * ROW_CHUNK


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
