"""``ldp-data migrate``: bring a store to the current format version, in place.

Version 1 → 2 rewrites the 12 text columns of the episode table and ``meta/provenance`` from
zarr-python's ``string`` type (which other zarr v3 readers cannot open) into text groups of
core types (UTF-8 ``bytes`` + int64 ``offsets``, ``_text.py``). Nothing else changes: every
stream, numeric column, flag, tag, split, provenance record and content hash stays as it is.

Crash safety (the same rule as every write: one atomic commit point)::

    1. stage    write <column>/bytes and <column>/offsets beside each old array's chunks;
                old readers see version 1 untouched (a rerun deletes and redoes the stage)
    2. commit   rewrite the root attribute with schema_version 2 (one atomic file replace)
    3. finish   turn each column's zarr.json into a group's and delete the old chunks
                (idempotent; any later writer also finishes it)

Killed at any moment the store opens: as version 1 (read-only, asking for ``migrate``) before
the commit, as version 2 after it. Running ``migrate`` again completes the job.
"""

from __future__ import annotations

import json
import shutil
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import zarr

from ldp_data import __version__
from ldp_data.errors import StoreError
from ldp_data.models import SCHEMA_VERSION, ProvenanceRecord
from ldp_data.store import _direct
from ldp_data.store._lock import WriterLock
from ldp_data.store._table import BIG_COLUMNS, JSON_COLUMNS, TEXT_COLUMNS, Table
from ldp_data.store._text import group_attributes, write_text_arrays_in

TEXT_NODES = [f"meta/episodes/{name}" for name in TEXT_COLUMNS] + ["meta/provenance"]


@dataclass
class MigrateResult:
    path: str
    from_version: int
    to_version: int
    migrated: bool  # False: the store was already current (leftovers of a killed run finished)
    n_episodes: int
    text_columns: int
    provenance_records: int
    seconds: float

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


def _remove_tree(path: Path) -> None:
    if path.is_dir():
        shutil.rmtree(path)
    elif path.exists():
        path.unlink()


def _values_kind(node: str) -> str:
    name = node.rsplit("/", 1)[-1]
    return "json" if name in JSON_COLUMNS or node == "meta/provenance" else "text"


def finish_text_groups(root_dir: Path) -> int:
    """Step 3 for every text node still holding version-1 leftovers; returns how many it finished."""
    done = 0
    for node in TEXT_NODES:
        d = root_dir / node
        meta = d / "zarr.json"
        try:
            kind = json.loads(meta.read_bytes()).get("node_type")
        except FileNotFoundError:
            continue
        if kind == "group" and not (d / "c").exists():
            continue
        if not ((d / "bytes" / "zarr.json").exists() and (d / "offsets" / "zarr.json").exists()):
            raise StoreError(f"{root_dir}: {node}: neither a version-1 string array nor a text group")
        if kind != "group":
            group = {"zarr_format": 3, "node_type": "group", "attributes": group_attributes(_values_kind(node))}
            _direct._atomic_write(meta, [json.dumps(group, indent=2).encode()])
        _remove_tree(d / "c")
        done += 1
    return done


def migrate(path: str | Path) -> MigrateResult:
    """Migrate the store at ``path`` to :data:`SCHEMA_VERSION` in place (see the module doc)."""
    from ldp_data.store.store import Store, read_info

    t0 = time.perf_counter()
    spath = str(path)
    if "://" in spath:
        raise StoreError(f"{spath}: remote stores are read-only; migrate a local copy")
    p = Path(spath)
    if not (p / "zarr.json").exists():
        raise StoreError(f"{p}: no store here")
    lock = WriterLock(p)
    lock.acquire("migrate")
    try:
        root = zarr.open_group(str(p), mode="r+", zarr_format=3)
        info = read_info(root, str(p))
        old = info.schema_version
        n_records = 0
        if old == 1:
            n_records = _stage_v1_to_v2(root, p, info)
            new = info.model_copy(deep=True)
            new.schema_version = SCHEMA_VERSION
            new.commit.revision += 1
            root.attrs["ldp_data"] = new.model_dump(mode="json")  # the commit point
        elif old != SCHEMA_VERSION:
            raise StoreError(f"{p}: no migration from store format version {old}")
        finish_text_groups(p)
        # as any writer: trim what an interrupted writer left, re-apply a pending label journal,
        # copy pending table rows into the columns; close() releases the lock
        st = Store(zarr.open_group(str(p), mode="r+", zarr_format=3), str(p), writable=True, lock=lock)
        n_eps = st.n_episodes
        if old == SCHEMA_VERSION:
            n_records = len(st.provenance())
        st.close()
    except BaseException:
        lock.release()
        raise
    return MigrateResult(path=str(p), from_version=old, to_version=SCHEMA_VERSION, migrated=old != SCHEMA_VERSION,
                         n_episodes=n_eps, text_columns=len(TEXT_NODES), provenance_records=n_records,
                         seconds=round(time.perf_counter() - t0, 3))


def _stage_v1_to_v2(root: zarr.Group, p: Path, info: Any) -> int:
    """Step 1: the version-2 arrays of every text node, written beside the version-1 chunks.
    Returns the number of provenance records (the migration's own included)."""
    table = Table(root["meta/episodes"], info.commit.n_episodes, info.pending_rows, version=1)
    flushed = info.commit.table_rows
    prov_arr = root["meta/provenance"]
    records = [str(s) for s in prov_arr[:] if s] if prov_arr.shape[0] else []
    started = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
    rec = ProvenanceRecord(index=len(records), command="migrate", args={"from_version": 1, "to_version": 2},
                           tool_version=__version__, started=started, finished=started, status="ok",
                           summary={"episodes": info.commit.n_episodes, "text_columns": len(TEXT_NODES)})
    records.append(rec.model_dump_json())
    for node in TEXT_NODES:
        if node == "meta/provenance":
            values = records
        else:
            name = node.rsplit("/", 1)[-1]
            rows = info.commit.n_episodes if name in BIG_COLUMNS else flushed
            values = [str(v) for v in table.cols[name][:rows]]
        for child in ("bytes", "offsets"):
            _remove_tree(p / node / child)  # a stage left by a killed run
        write_text_arrays_in(str(p / node), values)
    return len(records)
