"""A collection: several store shards read (and sampled) as one store.

Many workers (a SLURM array, a Kubernetes indexed job, ``xargs -P``) each ingest their share of
the files into their own store, a *shard*; a small JSON manifest names the shards::

    {"format": "ldp-data-collection", "version": 1,
     "shards": [{"path": "shards/part-0.zarr", "episodes": 40, "steps": 1640}, ...]}

Shard paths are relative to the manifest's directory (absolute paths are allowed). ``episodes``
pins how many episodes of the shard the collection shows (the first ``episodes``, in id order):
a shard that grows later does not shift the ids of the shards after it; ``null`` follows the
shard as it grows. :func:`ldp_data.store.Store.open` opens a manifest as a :class:`Collection`,
so every reader (samplers, recipes, ``inspect``, training) takes one where it takes a store.

Collection-wide numbering (``docs/store-format.md``): shard ``k`` (manifest order) holds
collection episode ids ``E_k .. E_k + n_k - 1`` and global steps ``S_k .. S_k + s_k - 1``, where
``E_k`` and ``S_k`` are the episode and step counts of the shards before it. Provenance records
are numbered the same way and each episode's ``ingest`` points into that numbering.

Streams must agree across shards (dtype, per-step shape, kind, element names): a mismatch is a
one-line :class:`~ldp_data.errors.CollectionError` naming both shards and the stream. A stream
some shards lack reads as its fill (NaN / False / 0) there, as a store's own episodes that lack a
stream do. A derived stream (``derived_from``, e.g. VAE latents) that is missing in a shard or
was derived by another producer there is left out of the collection, with a warning: rerun the
command that derives it (``train`` re-encodes latents into every shard).

Opened with ``mode='a'`` a collection takes every shard's writer lock and routes table edits
(``label``, ``split``, scores), episode reports and derived streams to the shards that hold the
episodes; each shard's edit is atomic on its own, so a kill between shards leaves some shards
edited — rerun the (deterministic) command. Appending episodes goes to a shard, never to a
collection.
"""

from __future__ import annotations

import contextlib
import itertools
import json
import os
import time
import warnings
from collections.abc import Iterable, Iterator, Sequence
from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from ldp_data import __version__
from ldp_data.errors import CollectionError, EpisodeNotFoundError, LdpWarning, ReadOnlyStoreError, StoreError
from ldp_data.models import SCHEMA_VERSION, CommitState, EpisodeRecord, ProvenanceRecord, StoreInfo, StreamSpec
from ldp_data.store.query import Query, as_query

COLLECTION_FORMAT = "ldp-data-collection"
COLLECTION_VERSION = 1
SPEC_FIELDS = ("dtype", "shape", "kind", "names")  # what must agree across shards


class CollectionWarning(LdpWarning):
    """A collection left a stream out, or a shard holds episodes the manifest does not show."""


class ShardEntry(BaseModel):
    """One shard of a collection."""

    model_config = ConfigDict(extra="forbid")

    path: str = Field(description="the shard's store directory, relative to the manifest's directory (or absolute)")
    episodes: int | None = Field(
        default=None, ge=0,
        description="episodes of the shard the collection shows (its first ones, by id); null: all, as it grows")
    steps: int | None = Field(default=None, ge=0, description="steps of those episodes, when pinned (a check)")


class CollectionManifest(BaseModel):
    """A collection manifest: a JSON file naming the store shards read as one store."""

    model_config = ConfigDict(extra="forbid")

    format: Literal["ldp-data-collection"] = COLLECTION_FORMAT
    version: int = Field(default=COLLECTION_VERSION, description="manifest format version (this code reads 1)")
    created: str = ""
    tool_version: str = ""
    shards: list[ShardEntry] = Field(min_length=1, description="the shards, in collection order")


def is_manifest(path: str | Path) -> bool:
    """Is ``path`` a local file that claims to be a collection manifest (not a store directory)?"""
    p = Path(path)
    if "://" in str(path) or not p.is_file():
        return False
    try:
        with p.open("rb") as f:
            head = f.read(4096)
    except OSError:
        return False
    return COLLECTION_FORMAT.encode() in head


def read_manifest(path: str | Path) -> CollectionManifest:
    """Parse and check a manifest; every problem is one line naming the file (and the field)."""
    p = Path(path)
    try:
        raw = json.loads(p.read_text())
    except FileNotFoundError:
        raise CollectionError(f"{p}: no such collection manifest") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise CollectionError(f"{p}: cannot read the collection manifest ({exc})") from None
    except json.JSONDecodeError as exc:
        raise CollectionError(f"{p}: not JSON (line {exc.lineno}, column {exc.colno}: {exc.msg})") from None
    if not isinstance(raw, dict) or raw.get("format") != COLLECTION_FORMAT:
        raise CollectionError(f"{p}: not a collection manifest (needs \"format\": \"{COLLECTION_FORMAT}\")")
    if raw.get("version") != COLLECTION_VERSION:
        raise CollectionError(f"{p}: collection manifest version {raw.get('version')!r}; this ldp-data reads "
                              f"version {COLLECTION_VERSION}")
    try:
        man = CollectionManifest.model_validate(raw)
    except ValidationError as exc:
        err = exc.errors()[0]
        where = ".".join(str(x) for x in err["loc"]) or "(top level)"
        raise CollectionError(f"{p}: {where}: {err['msg']}") from None
    seen: dict[str, int] = {}
    for i, sh in enumerate(man.shards):
        key = os.path.normpath(str(resolve_shard(p, sh.path)))
        if key in seen:
            raise CollectionError(f"{p}: shards.{i}.path: '{sh.path}' is already shard {seen[key]}")
        seen[key] = i
    return man


def resolve_shard(manifest: str | Path, shard_path: str) -> Path:
    sp = Path(shard_path)
    return sp if sp.is_absolute() else Path(manifest).parent / sp


def write_manifest(path: str | Path, shards: Sequence[str | Path], *, pin: bool = True,
                   allow_empty: bool = False) -> CollectionManifest:
    """Write a manifest at ``path`` naming ``shards`` (store directories), paths relative to the
    manifest's directory. ``pin`` records each shard's current episode and step counts. The file
    is replaced atomically. Every shard is opened (read-only) and checked first, and so is the
    collection as a whole (compatible streams), so a manifest that exists is one that opens."""
    out = Path(path)
    if not shards:
        raise CollectionError(f"{out}: a collection needs at least one shard")
    if out.exists() and out.is_dir():
        raise CollectionError(f"{out}: is a directory; the manifest is a file (e.g. {out.name}.json)")
    from ldp_data.store.store import Store

    entries = []
    base = out.resolve().parent
    for s in shards:
        sp = Path(s)
        with Store.open(sp) as st:
            n, steps = st.n_episodes, st.n_steps
        if n == 0 and not allow_empty:
            raise CollectionError(f"{sp}: the shard holds no episodes")
        rel = os.path.relpath(sp.resolve(), base)
        entries.append(ShardEntry(path=Path(rel).as_posix(), episodes=n if pin else None, steps=steps if pin else None))
    man = CollectionManifest(created=time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), tool_version=__version__,
                             shards=entries)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.parent / f".{out.name}.tmp-{os.getpid()}"
    tmp.write_text(man.model_dump_json(indent=2) + "\n")
    try:
        Collection.open(tmp).close()  # the streams agree, the pinned counts hold
        os.replace(tmp, out)
    finally:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
    return man


def _spec_key(spec: StreamSpec) -> tuple[Any, ...]:
    return tuple(getattr(spec, f) for f in SPEC_FIELDS)


def _fill(dtype: str) -> Any:
    dt = np.dtype(dtype)
    if np.issubdtype(dt, np.floating):
        return float("nan")
    return False if dt == np.bool_ else 0


def merge_specs(shards: Sequence[tuple[str, dict[str, StreamSpec]]], where: str) -> tuple[dict[str, StreamSpec], list[str]]:
    """The collection's stream specs from each shard's, and the derived streams left out.

    Raises :class:`CollectionError` naming the stream and both shards when specs disagree."""
    specs: dict[str, StreamSpec] = {}
    first: dict[str, str] = {}
    dropped: list[str] = []
    derived: set[str] = set()
    for label, shard_specs in shards:
        for name, spec in shard_specs.items():
            if spec.derived_from is not None:
                derived.add(name)
            if name not in specs:
                specs[name], first[name] = spec, label
                continue
            have = specs[name]
            if _spec_key(have) != _spec_key(spec):
                diff = [f for f in SPEC_FIELDS if getattr(have, f) != getattr(spec, f)]
                f = diff[0]
                raise CollectionError(
                    f"{where}: stream '{name}': {f} {getattr(spec, f)!r} in shard {label} but {getattr(have, f)!r} "
                    f"in shard {first[name]}; shards of a collection must agree (re-ingest with the same options)")
    for name in sorted(derived):
        have_all = all(name in s for _, s in shards)
        producers = {json.dumps(s[name].derived_from, sort_keys=True) for _, s in shards if name in s}
        if not have_all or len(producers) > 1:
            why = ("missing in some shards" if not have_all else "derived by different producers in different shards")
            warnings.warn(f"{where}: derived stream '{name}' is {why}; left out of the collection (rerun the "
                          f"command that derives it)", CollectionWarning, stacklevel=3)
            del specs[name]
            dropped.append(name)
    return specs, dropped


def raw_rows(st: Any, name: str, lo: int, hi: int) -> np.ndarray:
    """Rows ``[lo, hi)`` of a store's stream as stored (no trim, no strip mask): the store's
    direct chunk reader where it has one, its zarr array otherwise."""
    reader = st._reader(name)
    return np.asarray(reader.rows(lo, hi) if reader is not None else st._data_array(name)[lo:hi])


class ConcatArray:
    """A read-only row view of one stream over every shard (``view[a:b]``, ``view[i]``, ``shape``):
    what :meth:`Store.array` is for a single store. Shards without the stream read as fill."""

    def __init__(self, coll: Collection, name: str) -> None:
        self._c = coll
        self.name = name
        spec = coll.stream_specs[name]
        self.dtype = np.dtype(spec.dtype)
        self.shape = (coll.n_steps, *spec.shape)

    def __len__(self) -> int:
        return self.shape[0]

    def __getitem__(self, sel: Any) -> np.ndarray:
        if isinstance(sel, (int, np.integer)):
            i = int(sel) + (self.shape[0] if sel < 0 else 0)
            return self[i : i + 1][0] if 0 <= i < self.shape[0] else self._out_of_range(int(sel))
        if not isinstance(sel, slice) or sel.step not in (None, 1):
            raise StoreError(f"{self._c.path}: {self.name}: a collection stream reads by row ranges (a[i:j] or a[i])")
        lo, hi, _ = sel.indices(self.shape[0])
        hi = max(lo, hi)
        return self._c._rows(self.name, lo, hi)

    def _out_of_range(self, i: int) -> np.ndarray:
        raise StoreError(f"{self._c.path}: {self.name}: row {i} outside [0, {self.shape[0]})")


class _TableView:
    def __init__(self, extra: dict[str, np.ndarray]) -> None:
        self.extra = extra


class Collection:
    """Store shards read as one store: the read API of :class:`~ldp_data.store.Store` (what the
    samplers, recipes and ``inspect`` use) over collection-wide episode ids and global steps."""

    def __init__(self, path: str, manifest: CollectionManifest, shards: list[Any], writable: bool) -> None:
        self.path = path
        self.manifest = manifest
        self.shards = shards
        self.writable = writable
        self.shard_paths = [s.path for s in shards]
        where = path
        self.n_shown: list[int] = []
        self.hidden: list[int] = []  # episodes a shard holds past its pinned count
        for k, (entry, st) in enumerate(zip(manifest.shards, shards, strict=True)):
            n = st.n_episodes
            if entry.episodes is None:
                self.n_shown.append(n)
                self.hidden.append(0)
                continue
            if n < entry.episodes:
                raise CollectionError(f"{where}: shard {k} ({entry.path}) has {n} episodes, the manifest pins "
                                      f"{entry.episodes}: the shard was rolled back or replaced; rerun "
                                      f"'ldp-data collection create'")
            steps = int(st.episode_ends[entry.episodes - 1]) if entry.episodes else 0
            if entry.steps is not None and steps != entry.steps:
                raise CollectionError(f"{where}: shard {k} ({entry.path}): its first {entry.episodes} episodes hold "
                                      f"{steps} steps, the manifest says {entry.steps}: the shard was replaced; "
                                      f"rerun 'ldp-data collection create'")
            self.n_shown.append(entry.episodes)
            self.hidden.append(n - entry.episodes)
        steps = []
        for st, n in zip(shards, self.n_shown, strict=True):
            steps.append(int(st.episode_ends[n - 1]) if n else 0)
        self.ep_offsets = np.concatenate([[0], np.cumsum(self.n_shown)]).astype(np.int64)
        self.step_offsets = np.concatenate([[0], np.cumsum(steps)]).astype(np.int64)
        labels = [f"{k} ({e.path})" for k, e in enumerate(manifest.shards)]
        self._specs, self.dropped_streams = merge_specs(
            [(lab, st.stream_specs) for lab, st in zip(labels, shards, strict=True)], where)
        self._labels = labels
        prov_counts = [len(st.provenance()) for st in shards]
        self.prov_offsets = np.concatenate([[0], np.cumsum(prov_counts)]).astype(np.int64)
        self._records: list[EpisodeRecord] | None = None
        self._hashes: dict[str, int] | None = None
        versions = {st.format_version for st in shards}
        self.format_version = min(versions) if versions else SCHEMA_VERSION
        self.info = StoreInfo(
            schema_version=self.format_version, created=manifest.created, tool_version=manifest.tool_version,
            streams=dict(self._specs), commit=CommitState(n_episodes=self.n_episodes, n_steps=self.n_steps,
                                                          table_rows=self.n_episodes))

    # -- opening -----------------------------------------------------------------------------
    @classmethod
    def open(cls, path: str | Path, mode: str = "r", *, command: str = "") -> Collection:
        """Open a manifest: every shard read-only (``'r'``), or under its writer lock (``'a'``)."""
        from ldp_data.store.store import Store

        if mode not in ("r", "a"):
            raise StoreError(f"mode must be 'r' or 'a', got '{mode}'")
        man = read_manifest(path)
        shards: list[Any] = []
        try:
            for k, entry in enumerate(man.shards):
                sp = resolve_shard(path, entry.path)
                if not (sp / "zarr.json").exists():
                    raise CollectionError(f"{path}: shard {k} ({entry.path}): no store there")
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore", LdpWarning)  # one warning for the collection, below
                    shards.append(Store.open(sp, mode, command=command))
            return cls(str(path), man, shards, writable=mode == "a")
        except BaseException:
            for st in shards:
                st.close()
            raise

    def close(self) -> None:
        for st in self.shards:
            st.close()
        self.writable = False

    def __enter__(self) -> Collection:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- numbering -----------------------------------------------------------------------------
    def locate(self, ep_id: int) -> tuple[int, int]:
        """``(shard index, the episode's id in that shard)`` of a collection episode id."""
        if not 0 <= ep_id < self.n_episodes:
            raise EpisodeNotFoundError(f"{self.path}: no episode {ep_id} (collection has {self.n_episodes})")
        k = int(np.searchsorted(self.ep_offsets, ep_id, side="right")) - 1
        return k, int(ep_id - self.ep_offsets[k])

    def locate_step(self, step: int) -> tuple[int, int]:
        """``(shard index, the step's index in that shard)`` of a collection-wide step."""
        if not 0 <= step < self.n_steps:
            raise StoreError(f"{self.path}: step {step} outside [0, {self.n_steps})")
        k = int(np.searchsorted(self.step_offsets, step, side="right")) - 1
        return k, int(step - self.step_offsets[k])

    def collection_id(self, shard: int, local_id: int) -> int:
        return int(self.ep_offsets[shard] + local_id)

    # -- the Store read API --------------------------------------------------------------------
    @property
    def n_episodes(self) -> int:
        return int(self.ep_offsets[-1])

    @property
    def n_steps(self) -> int:
        return int(self.step_offsets[-1])

    @property
    def stream_specs(self) -> dict[str, StreamSpec]:
        return dict(self._specs)

    @property
    def stream_names(self) -> list[str]:
        return [n for n in self._specs if n != "action_valid"]

    @property
    def episode_ends(self) -> np.ndarray:
        parts = [st.episode_ends[:n] + off for st, n, off in zip(self.shards, self.n_shown, self.step_offsets, strict=False)]
        return np.concatenate(parts).astype(np.int64) if parts else np.zeros((0,), np.int64)

    @property
    def score_names(self) -> list[str]:
        return sorted({n for st in self.shards for n in st.score_names})

    @property
    def table(self) -> _TableView:
        """The derived episode-table columns (``extra``: ``score.*``, ``trim.*``) over the
        collection, as :attr:`Store.table` has them (a shard without a column reads its fill)."""
        from ldp_data.store._extra import dtype_fill

        names = sorted({n for st in self.shards for n in st.table.extra})
        extra = {}
        for name in names:
            dtype, fill = dtype_fill(name)
            parts = []
            for st, n in zip(self.shards, self.n_shown, strict=True):
                col = st.table.extra.get(name)
                part = np.full(n, fill, dtype=dtype)
                if col is not None:
                    m = min(n, len(col))
                    part[:m] = col[:m]
                parts.append(part)
            extra[name] = np.concatenate(parts)
        return _TableView(extra)

    def column_info(self, name: str) -> dict[str, Any]:
        for st in self.shards:
            if name in st.score_names or name in getattr(st.table, "extra", {}):
                return st.column_info(name)
        return {}

    def _remap(self, k: int, rec: EpisodeRecord) -> EpisodeRecord:
        return rec.model_copy(update={
            "id": int(self.ep_offsets[k] + rec.id), "start": int(self.step_offsets[k] + rec.start),
            "ingest": int(self.prov_offsets[k] + rec.ingest) if rec.ingest >= 0 else rec.ingest})

    def _all_records(self) -> list[EpisodeRecord]:
        if self._records is None:
            recs = []
            for k, (st, n) in enumerate(zip(self.shards, self.n_shown, strict=True)):
                recs.extend(self._remap(k, r) for r in st.episodes()[:n])
            self._records = recs
        return self._records

    def episodes(self, query: str | Query | None = None) -> list[EpisodeRecord]:
        return as_query(query).filter(self._all_records(), scores=self.score_names)

    def episode(self, ep_id: int) -> EpisodeRecord:
        self.locate(ep_id)
        return self._all_records()[ep_id]

    def episode_attrs(self, ep_id: int) -> dict[str, Any]:
        k, i = self.locate(ep_id)
        return self.shards[k].episode_attrs(i)

    def episode_report(self, ep_id: int) -> dict[str, Any] | None:
        k, i = self.locate(ep_id)
        return self.shards[k].episode_report(i)

    def _shard_streams(self, k: int, names: Sequence[str]) -> tuple[list[str], list[str]]:
        have = self.shards[k].stream_specs
        for n in names:
            if n not in self._specs:
                raise StoreError(f"{self.path}: no stream '{n}' (streams: {', '.join(self._specs)})")
        return [n for n in names if n in have], [n for n in names if n not in have]

    def read_steps(
        self, ep_id: int, start: int = 0, stop: int | None = None, streams: Sequence[str] | None = None,
        *, include_stripped: bool = False,
    ) -> dict[str, np.ndarray]:
        """Steps ``[start, stop)`` of one episode, as :meth:`Store.read_steps` (a stream the
        episode's shard lacks reads as fill; ``action`` comes with ``action_valid``)."""
        k, i = self.locate(ep_id)
        rec = self.shards[k].episode(i)
        stop = rec.length if stop is None else stop
        if streams is None:
            names = [s for s in rec.streams if s != "action_valid" and s in self._specs]
            if "action" in self._specs and "action" not in names:
                names.append("action")
        else:
            names = list(streams)
        if "action" in names and "action_valid" not in names:
            names.append("action_valid")
        if not 0 <= start <= stop <= rec.length:
            raise StoreError(f"{self.path}: episode {ep_id}: steps [{start}, {stop}) outside [0, {rec.length})")
        here, missing = self._shard_streams(k, names)
        out = self.shards[k].read_steps(i, start, stop, here, include_stripped=include_stripped) if here else {}
        for n in missing:
            spec = self._specs[n]
            out[n] = np.full((stop - start, *spec.shape), _fill(spec.dtype), dtype=spec.dtype)
        return {n: out[n] for n in names}

    def read_episode(self, ep_id: int, streams: Sequence[str] | None = None, *,
                     include_stripped: bool = False) -> dict[str, np.ndarray]:
        return self.read_steps(ep_id, 0, None, streams, include_stripped=include_stripped)

    def read_batch(self, steps: Sequence[int] | np.ndarray, streams: Sequence[str] | None = None, *,
                   include_stripped: bool = False) -> dict[str, np.ndarray]:
        """Rows of collection-wide ``steps`` (any order, repeats allowed), as :meth:`Store.read_batch`:
        each shard reads its own steps in one batch; a stream a shard lacks reads as fill."""
        idx = np.asarray(steps, dtype=np.int64).reshape(-1)
        if len(idx) and (idx.min() < 0 or idx.max() >= self.n_steps):
            bad = int(idx[(idx < 0) | (idx >= self.n_steps)][0])
            raise StoreError(f"{self.path}: step {bad} outside [0, {self.n_steps})")
        names = list(streams) if streams is not None else [s for s in self._specs if s != "action_valid"]
        for n in names:
            if n not in self._specs and n != "action_valid":
                raise StoreError(f"{self.path}: no stream '{n}' (streams: {', '.join(self._specs)})")
        if "action" in names and "action_valid" not in names:
            names.append("action_valid")
        out: dict[str, np.ndarray] = {}
        for n in names:
            spec = self._specs.get(n)
            shape, dtype = (tuple(spec.shape), spec.dtype) if spec is not None else ((), "bool")
            out[n] = np.full((len(idx), *shape), _fill(dtype), dtype=dtype)
        shard_of = np.searchsorted(self.step_offsets, idx, side="right") - 1
        for k in np.unique(shard_of):
            rows = np.flatnonzero(shard_of == k)
            st = self.shards[int(k)]
            ask = [n for n in names if n != "action_valid" and n in st.stream_specs]
            if ask:  # the shard's read adds action_valid with action; the rest stays fill
                got = st.read_batch(idx[rows] - self.step_offsets[int(k)], ask, include_stripped=include_stripped)
                for n, v in got.items():
                    out[n][rows] = v
        return out

    def read_frame(self, stream: str, step: int) -> np.ndarray:
        """One step of one stream by collection-wide step index (what the samplers call)."""
        k, local = self.locate_step(step)
        if stream not in self._specs:
            raise StoreError(f"{self.path}: no stream '{stream}' (streams: {', '.join(self._specs)})")
        st = self.shards[k]
        if stream not in st.stream_specs:
            spec = self._specs[stream]
            return np.full(tuple(spec.shape), _fill(spec.dtype), dtype=spec.dtype)
        return st.read_frame(stream, local)

    def array(self, stream: str) -> ConcatArray:
        """A row view of ``stream`` over every shard (slice it: ``c.array('action')[a:b]``)."""
        if stream not in self._specs:
            raise StoreError(f"{self.path}: no stream '{stream}' (streams: {', '.join(self._specs)})")
        return ConcatArray(self, stream)

    def _rows(self, name: str, lo: int, hi: int) -> np.ndarray:
        spec = self._specs[name]
        parts = []
        for k, st in enumerate(self.shards):
            a, b = max(lo, int(self.step_offsets[k])), min(hi, int(self.step_offsets[k + 1]))
            if a >= b:
                continue
            off = int(self.step_offsets[k])
            if name in st.stream_specs:
                parts.append(raw_rows(st, name, a - off, b - off))
            else:
                parts.append(np.full((b - a, *spec.shape), _fill(spec.dtype), dtype=spec.dtype))
        if not parts:
            return np.zeros((0, *spec.shape), dtype=spec.dtype)
        return np.concatenate(parts)

    def provenance(self) -> list[ProvenanceRecord]:
        out = []
        for k, st in enumerate(self.shards):
            for r in st.provenance():
                out.append(r.model_copy(update={"index": int(self.prov_offsets[k] + r.index)}))
        return out

    def find_hash(self, content_hash: str) -> int | None:
        if self._hashes is None:
            self._hashes = {}
            for r in self._all_records():
                self._hashes.setdefault(r.content_hash, r.id)
        return self._hashes.get(content_hash)

    def duplicates(self) -> list[tuple[int, int]]:
        """``(id, id of its first copy)`` for every episode whose content another one repeats
        (the same file ingested into two shards)."""
        first: dict[str, int] = {}
        out = []
        for r in self._all_records():
            if r.content_hash in first:
                out.append((r.id, first[r.content_hash]))
            else:
                first[r.content_hash] = r.id
        return out

    def describe(self) -> dict[str, Any]:
        """The shards, their counts and id ranges (for ``inspect``)."""
        rows = []
        for k, entry in enumerate(self.manifest.shards):
            rows.append({"index": k, "path": entry.path, "episodes": self.n_shown[k],
                         "steps": int(self.step_offsets[k + 1] - self.step_offsets[k]),
                         "ids": [int(self.ep_offsets[k]), int(self.ep_offsets[k + 1]) - 1],
                         "pinned": entry.episodes is not None, "not_shown": self.hidden[k]})
        return {"manifest": self.path, "shards": rows, "dropped_streams": list(self.dropped_streams),
                "duplicate_episodes": len(self.duplicates())}

    # -- writes routed to the shards (mode='a') -------------------------------------------------
    def _check_writable(self) -> None:
        if not self.writable:
            raise ReadOnlyStoreError(f"{self.path}: collection opened read-only; use Store.open(path, mode='a') to edit")

    def _read_only(self, what: str) -> ReadOnlyStoreError:
        return ReadOnlyStoreError(f"{self.path}: a collection does not {what}: write to one of its shards "
                                  f"(then rerun 'ldp-data collection create'), or 'ldp-data merge' it into one store")

    def append_episode(self, ep: Any) -> Any:
        raise self._read_only("take new episodes")

    def snapshot(self) -> StoreInfo:
        raise self._read_only("take new episodes")

    def rollback(self, to: StoreInfo) -> None:
        raise self._read_only("take new episodes")

    def add_stream_spec(self, name: str, spec: StreamSpec) -> None:
        raise self._read_only("register streams")

    def grouped_commits(self, *args: Any, **kwargs: Any) -> contextlib.AbstractContextManager[None]:
        raise self._read_only("take new episodes")

    def frame_encodings(self) -> dict[str, Any]:
        """Nothing: a collection takes no new episodes, so no ingest worker compresses for it."""
        return {}

    def planned_frame_encodings(self, ep: Any) -> dict[str, Any]:
        """Nothing, as :meth:`frame_encodings`."""
        return {}

    @contextlib.contextmanager
    def operation(self, command: str, args: dict[str, Any] | None = None) -> Iterator[ProvenanceRecord]:
        """One provenance record per shard; the yielded record's ``summary`` is copied to each."""
        self._check_writable()
        with contextlib.ExitStack() as stack:
            recs = [stack.enter_context(st.operation(command, {**(args or {}), "collection": self.path}))
                    for st in self.shards]
            first = recs[0]
            try:
                yield first
            finally:
                for r in recs[1:]:
                    r.summary.update(first.summary)

    def flush_table(self) -> None:
        self._check_writable()
        for st in self.shards:
            st.flush_table()

    def _by_shard(self, ids: np.ndarray) -> dict[int, np.ndarray]:
        ids = np.asarray(ids, dtype=np.int64)
        for i in ids:
            self.locate(int(i))
        ks = np.searchsorted(self.ep_offsets, ids, side="right") - 1
        return {int(k): np.flatnonzero(ks == k) for k in np.unique(ks)}

    def update_episodes(self, changes: dict[str, tuple[np.ndarray, list[Any]]]) -> None:
        """Table edits by collection id, each shard's part journalled and committed in that shard."""
        self._check_writable()
        per: dict[int, dict[str, tuple[np.ndarray, list[Any]]]] = {}
        for col, (ids, vals) in changes.items():
            ids = np.asarray(ids, dtype=np.int64)
            for k, pos in self._by_shard(ids).items():
                per.setdefault(k, {})[col] = (ids[pos] - self.ep_offsets[k], [vals[int(p)] for p in pos])
        for k in sorted(per):
            self.shards[k].update_episodes(per[k])
        self._records = None

    def set_episode_report(self, ep_id: int, report: dict[str, Any]) -> None:
        self._check_writable()
        k, i = self.locate(ep_id)
        self.shards[k].set_episode_report(i, report)
        self._records = None

    def write_columns(self, columns: dict[str, np.ndarray | None], attrs: dict[str, dict[str, Any]] | None = None) -> None:
        """Derived columns (scores, trims), one value per collection episode, split by shard."""
        self._check_writable()
        for name, values in columns.items():
            if values is not None and len(values) != self.n_episodes:
                raise StoreError(f"{self.path}: column '{name}': {len(values)} values for {self.n_episodes} episodes")
        for k in range(len(self.shards)):
            if self.hidden[k]:
                raise CollectionError(f"{self.path}: shard {k} ({self.manifest.shards[k].path}) holds "
                                      f"{self.hidden[k]} episodes past the manifest's pin; rerun "
                                      f"'ldp-data collection create' first")
        for k, st in enumerate(self.shards):
            lo, hi = int(self.ep_offsets[k]), int(self.ep_offsets[k + 1])
            st.write_columns({n: (None if v is None else np.asarray(v)[lo:hi]) for n, v in columns.items()}, attrs)
        self._records = None

    def write_derived_stream(
        self, name: str, shape: Sequence[int], dtype: str, derived_from: dict[str, Any],
        blocks: Iterable[tuple[int, np.ndarray]], *, kind: str = "latent",
    ) -> StreamSpec:
        """Write a derived stream into every shard from ``(collection step, rows)`` blocks given
        in step order (a block must not span two shards); shards no block reaches get the
        stream too (all fill), so the collection holds it whole."""
        self._check_writable()

        def shard_of(block: tuple[int, np.ndarray]) -> int:
            return self.locate_step(int(block[0]))[0]

        done: set[int] = set()
        spec = None
        for k, group in itertools.groupby(blocks, key=shard_of):
            if k in done or any(d > k for d in done):
                raise StoreError(f"{self.path}: derived stream '{name}': blocks must come in step order")
            off = int(self.step_offsets[k])
            end = int(self.step_offsets[k + 1])

            def local(g: Iterable[tuple[int, np.ndarray]], off: int = off, end: int = end) -> Iterator[tuple[int, np.ndarray]]:
                for lo, rows in g:
                    if lo + len(rows) > end:
                        raise StoreError(f"{self.path}: derived stream '{name}': a block at step {lo} runs past "
                                         f"its shard's last step {end - 1}")
                    yield lo - off, rows

            for j in range(len(self.shards)):  # shards before k no block reached
                if j < k and j not in done:
                    self.shards[j].write_derived_stream(name, shape, dtype, derived_from, iter(()), kind=kind)
                    done.add(j)
            spec = self.shards[k].write_derived_stream(name, shape, dtype, derived_from, local(group), kind=kind)
            done.add(k)
        for j in range(len(self.shards)):
            if j not in done:
                spec = self.shards[j].write_derived_stream(name, shape, dtype, derived_from, iter(()), kind=kind)
        assert spec is not None
        self._specs[name] = spec
        self.info.streams[name] = spec
        if name in self.dropped_streams:
            self.dropped_streams.remove(name)
        return spec



# -- array jobs: which files a task ingests into which shard ------------------------------------
INDEX_ENV = ("JOB_COMPLETION_INDEX", "SLURM_ARRAY_TASK_ID")  # Kubernetes indexed Job, SLURM array
COUNT_ENV = ("SLURM_ARRAY_TASK_COUNT",)
PLACEHOLDER = "{index}"


def shard_task(index: int | None, count: int | None, env: dict[str, str] | None = None) -> tuple[int, int]:
    """This task's ``(index, count)``: the options when given, else the scheduler's variables —
    ``JOB_COMPLETION_INDEX`` (Kubernetes indexed Job) or ``SLURM_ARRAY_TASK_ID`` minus
    ``SLURM_ARRAY_TASK_MIN`` (so ``--array=1-8`` gives 0..7) for the index, and
    ``SLURM_ARRAY_TASK_COUNT`` for the count."""
    env = dict(os.environ) if env is None else env

    def num(name: str, value: str) -> int:
        try:
            return int(value)
        except ValueError:
            raise CollectionError(f"{name}={value!r}: not an integer") from None

    if index is None:
        for name in INDEX_ENV:
            if env.get(name, "") != "":
                index = num(name, env[name])
                if name == "SLURM_ARRAY_TASK_ID":
                    index -= num("SLURM_ARRAY_TASK_MIN", env.get("SLURM_ARRAY_TASK_MIN", "0") or "0")
                break
        else:
            raise CollectionError("--num-shards: no shard index: give --shard-index, or run as a SLURM array task "
                                  "(SLURM_ARRAY_TASK_ID) or a Kubernetes indexed Job (JOB_COMPLETION_INDEX)")
    if count is None:
        for name in COUNT_ENV:
            if env.get(name, "") != "":
                count = num(name, env[name])
                break
        else:
            raise CollectionError("--shard-index: no shard count: give --num-shards (SLURM_ARRAY_TASK_COUNT "
                                  "is read when set)")
    if count < 1:
        raise CollectionError(f"--num-shards: must be >= 1, got {count}")
    if not 0 <= index < count:
        raise CollectionError(f"shard index {index} outside [0, {count}) (--shard-index / --num-shards)")
    return index, count


def files_for_shard(files: Sequence[str | Path], index: int, count: int) -> list[str]:
    """The files shard ``index`` of ``count`` ingests: the file list sorted by path with
    duplicates removed, then every ``count``-th from position ``index`` (position ``i`` goes to
    shard ``i mod count``). Every task of the array computes the same partition from the same
    list, in any order it was given."""
    ordered = sorted({str(f) for f in files})
    return ordered[index::count]


def shard_store_path(store: str | Path, index: int) -> Path:
    """``--store`` with ``{index}`` replaced: each task writes its own shard."""
    s = str(store)
    if PLACEHOLDER not in s:
        raise CollectionError(f"--store {s}: with --shard-index/--num-shards the store path must contain "
                              f"'{PLACEHOLDER}' (e.g. shards/part-{PLACEHOLDER}.zarr) so each task writes its own shard")
    return Path(s.replace(PLACEHOLDER, str(index)))
