"""Derived numeric columns of the episode table: ``score.<name>`` (float64, NaN = not scored)
and ``trim.head`` / ``trim.tail`` (int64, 0 = nothing trimmed).

They are ordinary 1-D zarr arrays under ``meta/episodes/`` next to the fixed columns, created by
the command that derives them (``ldp-data score``, ``ldp-data trim``) and replaced whole when it
is rerun. An array may be shorter than the table: rows past its end (episodes appended after the
column was written) read as its fill value. While a column is being (re)written its array
attribute ``writing`` is true; readers skip such a column, so a writer killed half-way leaves
the column absent (rerun the command), never half-updated.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import zarr

SCORE_PREFIX = "score."
TRIM_COLUMNS = ("trim.head", "trim.tail")
ROW_CHUNK = 1024


def is_extra(name: str) -> bool:
    return name.startswith(SCORE_PREFIX) or name in TRIM_COLUMNS


def dtype_fill(name: str) -> tuple[Any, Any]:
    return (np.int64, 0) if name in TRIM_COLUMNS else (np.float64, float("nan"))


def load_extra(group: zarr.Group, n: int) -> dict[str, np.ndarray]:
    """Every complete derived column, as an array of ``n`` rows (fill past the array's end)."""
    out: dict[str, np.ndarray] = {}
    for name in sorted(group.array_keys()):
        if not is_extra(name):
            continue
        arr = group[name]
        if arr.attrs.get("writing"):
            continue
        dtype, fill = dtype_fill(name)
        col = np.full((n,), fill, dtype=dtype)
        m = min(n, arr.shape[0])
        if m:
            col[:m] = arr[:m]
        out[name] = col
    return out


def extra_value(cols: dict[str, np.ndarray], name: str, i: int) -> Any:
    col = cols.get(name)
    if col is None or i >= col.shape[0]:
        return dtype_fill(name)[1]
    return col[i]


def write_column(group: zarr.Group, name: str, values: np.ndarray, attrs: dict[str, Any]) -> None:
    """Replace column ``name`` by ``values`` (one per episode): marked ``writing`` until done."""
    dtype, fill = dtype_fill(name)
    values = np.asarray(values, dtype=dtype)
    if name in group.array_keys():
        arr = group[name]
        arr.attrs.update({"writing": True})
        arr.resize((values.shape[0],))
    else:
        arr = group.create_array(name, shape=(values.shape[0],), dtype=dtype, chunks=(ROW_CHUNK,),
                                 fill_value=fill, attributes={"writing": True})
    if values.shape[0]:
        arr[:] = values
    arr.attrs.put({k: v for k, v in attrs.items() if k != "writing"})  # one write: complete again


def drop_column(group: zarr.Group, name: str) -> None:
    if name in group.array_keys():
        del group[name]


def column_attrs(group: zarr.Group, name: str) -> dict[str, Any]:
    return dict(group[name].attrs) if name in group.array_keys() else {}


def truncate(group: zarr.Group, n: int) -> None:
    """Drop rows past ``n`` (episodes rolled back): an id reused later starts unscored."""
    for name in group.array_keys():
        if is_extra(name):
            arr = group[name]
            if arr.shape[0] > n:
                arr.resize((n,))
