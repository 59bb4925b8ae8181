"""zarr v3 nodes written straight as their ``zarr.json``: a new store's empty groups and
arrays (:class:`NodeWriter`), and array resizes (:func:`resize`, :func:`grow_capacity`).

A new store has ~50 nodes (its episode table alone: 8 plain columns and 11 text columns of a
group and two arrays each). zarr-python spends ~2 ms of CPU on each ``create_array`` (its
metadata checks, its event loop): ~0.2 s before a new store takes its first episode, on the
critical path of every ingest into one. :class:`NodeWriter` writes the same files: each distinct
node's ``zarr.json`` is made once per process by zarr-python itself, into memory
(:func:`_array_json`, :func:`_group_json`), then copied to every node that has it. So the bytes
are zarr-python's, whatever its version writes (``test_nodes_are_those_zarr_writes``).

It has the two methods of :class:`zarr.Group` that creating a store's nodes uses, so the code
that lays out the table (``create_columns``, ``create_text_column``) takes either.
"""

from __future__ import annotations

import functools
import json
import os
import shutil
from pathlib import Path
from typing import Any

import numpy as np


class NodeWriter:
    """A zarr v3 group on local disk (its ``zarr.json`` already written) that new empty child
    groups and arrays are written into directly."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)

    def create_group(self, name: str, *, attributes: dict[str, Any] | None = None) -> NodeWriter:
        node = self.path / name
        node.mkdir()
        (node / "zarr.json").write_bytes(_group_json(json.dumps(attributes or {})))
        return NodeWriter(node)

    def create_array(self, name: str, *, shape: tuple[int, ...], dtype: Any, chunks: tuple[int, ...],
                     fill_value: Any) -> None:
        """An empty array (no chunk written) as ``zarr.Group.create_array`` makes it with these
        arguments and zarr's default codecs."""
        if 0 not in shape:
            raise ValueError(f"{name}: NodeWriter writes empty arrays only, got shape {shape}")
        node = self.path / name
        node.mkdir()
        fill = fill_value.item() if isinstance(fill_value, np.generic) else fill_value
        (node / "zarr.json").write_bytes(_array_json(tuple(shape), np.dtype(dtype).str, tuple(chunks), fill,
                                                     type(fill).__name__))


@functools.lru_cache(maxsize=64)
def _array_json(shape: tuple[int, ...], dtype: str, chunks: tuple[int, ...], fill_value: Any, fill_type: str) -> bytes:
    """The ``zarr.json`` zarr-python writes for an empty array of these (made once, in memory;
    ``fill_type`` keeps ``False`` and ``0`` apart in the cache)."""
    import zarr
    from zarr.storage import MemoryStore

    store = MemoryStore()
    zarr.create_array(store, shape=shape, dtype=np.dtype(dtype), chunks=chunks, fill_value=fill_value, zarr_format=3)
    return _read(store)


@functools.lru_cache(maxsize=64)
def _group_json(attributes: str) -> bytes:
    """The ``zarr.json`` zarr-python writes for a group with these attributes (JSON text)."""
    import zarr
    from zarr.storage import MemoryStore

    store = MemoryStore()
    zarr.open_group(store, mode="w", zarr_format=3, attributes=json.loads(attributes))
    return _read(store)


def _read(store: Any) -> bytes:
    from zarr.core.buffer import default_buffer_prototype
    from zarr.core.sync import sync

    buf = sync(store.get("zarr.json", prototype=default_buffer_prototype()))
    if buf is None:  # pragma: no cover - zarr wrote no metadata: nothing to copy
        raise RuntimeError("zarr-python wrote no zarr.json for a new node")
    return bytes(buf.to_bytes())


GROW_MIN_ROWS = 2048


def grow_capacity(capacity: int, needed: int, block: int) -> int:
    """The new length of an array that appends have outrun: at least ``needed`` rows, twice its
    length and :data:`GROW_MIN_ROWS`, a whole number of ``block`` (its chunk or shard). Each
    resize is a metadata write (~1 ms through zarr); rows past the committed count are not data
    and take no space (their chunks are never written), and closing trims the array to its data.
    (Growing by half from one block cost a 6.8k-step ingest of real renders 128 resizes, 0.25 s
    of its 2.5 s.)"""
    target = max(needed, 2 * capacity, GROW_MIN_ROWS)
    return -(-target // block) * block


def resize(arr: Any, shape: tuple[int, ...]) -> None:
    """``arr.resize(shape)`` along its first axis, for an array on local disk written straight:
    the chunk (or shard) files wholly past a shrunk end removed by listing the array's
    directory, then its ``zarr.json`` made by zarr-python's own metadata (``update_shape``) and
    replaced atomically, as zarr's resize does. zarr's resize costs ~1 ms of CPU (its event loop,
    and on a shrink a delete for every chunk position past the end, whether there is a file or
    not); a store's close trims ~45 arrays. Anything else — another store, other axes, a
    read-only store, chunk keys other than zarr's default — goes to ``arr.resize``."""
    from zarr.core.buffer import default_buffer_prototype
    from zarr.storage import LocalStore

    meta = arr.metadata
    store = arr.store
    shape = tuple(int(n) for n in shape)
    encoding = getattr(meta, "chunk_key_encoding", None)
    if (not isinstance(store, LocalStore) or store.read_only or getattr(meta, "zarr_format", None) != 3
            or getattr(encoding, "name", None) != "default" or len(shape) != len(meta.shape)
            or shape[1:] != tuple(meta.shape[1:])):
        arr.resize(shape)
        return
    node = Path(store.root) / arr.path
    try:  # zarr-python's own metadata objects: nothing on disk is touched before they are made
        new = meta.update_shape(shape)
        body = new.to_buffer_dict(default_buffer_prototype())["zarr.json"].to_bytes()
        block = int(meta.chunk_grid.chunk_shape[0])  # the files' rows: a shard's where sharded
        holder = arr.async_array  # where the new metadata goes
    except (AttributeError, KeyError, TypeError):  # another zarr-python's internals: its own resize
        arr.resize(shape)
        return
    if shape[0] < meta.shape[0]:
        _remove_chunks_from(node, -(-shape[0] // block), encoding.separator)
    tmp = node / f".zarr.json.{os.getpid()}.tmp"
    tmp.write_bytes(body)
    os.replace(tmp, node / "zarr.json")
    object.__setattr__(holder, "metadata", new)  # as zarr's own resize updates it


def _remove_chunks_from(node: Path, first: int, sep: str) -> None:
    """Remove the chunk files of ``node`` (an array's directory) from first-axis index ``first``
    on: ``c/<i>/...`` with the ``/`` separator, ``c.<i>....`` with ``.``."""
    base = node / "c" if sep == "/" else node
    try:
        entries = list(os.scandir(base))
    except FileNotFoundError:
        return  # no chunk written yet
    for e in entries:
        name = e.name if sep == "/" else (e.name.split(".")[1] if e.name.startswith("c.") else "")
        if not name.isdigit() or int(name) < first:
            continue
        if e.is_dir(follow_symlinks=False):
            shutil.rmtree(e.path)
        else:
            os.unlink(e.path)

