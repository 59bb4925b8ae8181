"""``ldp-data merge``: fold store shards (or collections) into one store.

Every episode is copied whole — every raw step (a trimmed episode's hidden head and tail too),
its stored content hash, flags (``optimal``, ``success``, ``actions_stripped`` with the actions
kept behind it, ``terminal_obs``), task, quality, tags, source fields, attrs and report — and then
its splits, trims and scores are set in the merged store. An episode already there (same content
hash: the same file in two shards, or a rerun) is counted as a duplicate, never copied twice, and
gets the source's splits, trims and scores only where it has none. Counts in = added + duplicates.

Derived streams (latents) are not copied: they depend on a model, ``train`` encodes them again.
The source shards' provenance logs are kept in the merge's own provenance record.

A merge into a new store builds it in a hidden sibling directory and renames it into place when
done: killed or failed, there is no store at ``OUT`` (the hidden build is removed by the next
store created there). A merge into an existing store is one transaction as an ingest is: any
error rolls it back; a kill leaves whole episodes that a rerun skips by hash.
"""

from __future__ import annotations

import os
import shutil
import time
import uuid
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ldp_data.episode import Episode, StreamInfo
from ldp_data.errors import CollectionError, LdpWarning
from ldp_data.models import EpisodeRecord, StreamSpec
from ldp_data.store.collection import Collection, is_manifest, merge_specs, raw_rows

MANAGED = ("action_valid",)


@dataclass
class _CopiedEpisode(Episode):
    """An episode read back from a store: it keeps the content hash it was stored under (a
    stream the store widened, e.g. float64 actions kept as float32, would otherwise hash anew)."""

    stored_hash: str = ""

    def content_hash(self, salt: str = "") -> str:
        return self.stored_hash if self.stored_hash and not salt else super().content_hash(salt)


@dataclass
class MergeResult:
    out: str
    created: bool
    sources: list[dict[str, Any]] = field(default_factory=list)
    episodes_in: int = 0
    added: list[int] = field(default_factory=list)
    steps_added: int = 0
    duplicates: list[dict[str, Any]] = field(default_factory=list)
    derived_not_copied: list[str] = field(default_factory=list)
    seconds: float = 0.0

    def as_dict(self) -> dict[str, Any]:
        return {"out": self.out, "created": self.created, "sources": self.sources, "episodes_in": self.episodes_in,
                "added": len(self.added), "steps_added": self.steps_added, "duplicates": len(self.duplicates),
                "duplicate_sources": self.duplicates, "derived_streams_not_copied": self.derived_not_copied,
                "added_ids": self.added[:1000], "seconds": round(self.seconds, 2)}


def _shards_of(sources: Sequence[str | Path]) -> tuple[list[tuple[str, Any, int]], list[Any]]:
    """``(label, store, episodes to copy)`` for every shard named (a store, or a manifest's
    shards at their pinned counts), and the handles to close."""
    from ldp_data.store.store import Store

    shards: list[tuple[str, Any, int]] = []
    handles: list[Any] = []
    try:
        for s in sources:
            if is_manifest(s):
                coll = Collection.open(s)
                handles.append(coll)
                for k, (entry, st) in enumerate(zip(coll.manifest.shards, coll.shards, strict=True)):
                    shards.append((f"{s}#{k} ({entry.path})", st, coll.n_shown[k]))
            else:
                st = Store.open(s)
                handles.append(st)
                shards.append((str(s), st, st.n_episodes))
    except BaseException:
        for h in handles:
            h.close()
        raise
    return shards, handles


def _stream_info(spec: StreamSpec) -> StreamInfo:
    return StreamInfo(names=spec.names, units=spec.units, rate_hz=spec.rate_hz, source=spec.source, resize=spec.resize)


def read_whole(st: Any, rec: EpisodeRecord) -> _CopiedEpisode:
    """Episode ``rec`` of store ``st`` as it was appended: every raw step and stream."""
    lo, hi = rec.start - rec.trim_head, rec.stop + rec.trim_tail
    specs = st.stream_specs
    streams = {name: raw_rows(st, name, lo, hi) for name in rec.streams if name not in MANAGED}
    return _CopiedEpisode(
        streams=streams, source_kind=rec.source_kind, source_uri=rec.source_uri, source_key=rec.source_key,
        task=rec.task, optimal=rec.optimal, success=rec.success, quality=rec.quality or None, tags=list(rec.tags),
        attrs=st.episode_attrs(rec.id), stream_info={n: _stream_info(specs[n]) for n in streams if n in specs},
        terminal_obs=rec.terminal_obs, report=st.episode_report(rec.id), actions_hidden=rec.actions_stripped,
        stored_hash=rec.content_hash,
    )


def merge(sources: Sequence[str | Path], out: str | Path, *,
          on_total: Callable[[int], None] | None = None, on_episode: Callable[[], None] | None = None) -> MergeResult:
    """Copy every episode of ``sources`` (store directories and collection manifests, in order)
    into the store ``out`` (created when missing); see the module docstring for what is kept."""
    from ldp_data.store.store import _BUILD_PREFIX, Store, _remove_abandoned_builds

    t0 = time.perf_counter()
    if not sources:
        raise CollectionError("merge: name at least one shard or collection")
    out_p = Path(out)
    if is_manifest(out_p):
        raise CollectionError(f"{out_p}: is a collection manifest; merge into a store directory")
    shards, handles = _shards_of(sources)
    try:
        out_key = os.path.realpath(out_p)
        for label, st, _ in shards:
            if os.path.realpath(st.path) == out_key:
                raise CollectionError(f"{out_p}: is also a source ({label}); merge into a new or another store")
        exists = (out_p / "zarr.json").exists()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", LdpWarning)  # derived streams that disagree: not copied anyway
            spec_sets = [(label, st.stream_specs) for label, st, _ in shards]
            if exists:
                with Store.open(out_p) as dest:
                    spec_sets.insert(0, (f"{out_p} (the merge target)", dest.stream_specs))
            merge_specs([(lab, {n: s for n, s in sp.items() if s.derived_from is None}) for lab, sp in spec_sets],
                        "merge")
        derived = sorted({n for _, sp in spec_sets for n, s in sp.items() if s.derived_from is not None})
        res = MergeResult(out=str(out_p), created=not exists, derived_not_copied=derived)
        total = sum(n for _, _, n in shards)
        if on_total:
            on_total(total)
        args = {"sources": [str(s) for s in sources],
                "shards": [{"path": label, "episodes": n,
                            "provenance": [r.model_dump(mode="json") for r in st.provenance()]}
                           for label, st, n in shards]}
        if exists:
            with Store.open(out_p, mode="a", command="merge") as dest:
                _copy_all(dest, shards, args, res, on_episode)
        else:
            if out_p.exists() and (not out_p.is_dir() or any(out_p.iterdir())):
                raise CollectionError(f"{out_p}: exists and is not a store; merge into a new path or an existing store")
            first = shards[0][1].info
            out_p.parent.mkdir(parents=True, exist_ok=True)
            _remove_abandoned_builds(out_p)  # a merge killed earlier left its hidden build behind
            build = out_p.parent / f"{_BUILD_PREFIX.format(name=out_p.name)}merge-{os.getpid()}-{uuid.uuid4().hex[:8]}"
            try:
                with Store.create(build, image_codec=first.image_codec, frames_per_chunk=first.frames_per_chunk,
                                  steps_per_shard=first.steps_per_shard, command="merge") as dest:
                    _copy_all(dest, shards, args, res, on_episode)
                try:
                    os.rename(build, out_p)  # replaces an empty directory; fails if a store appeared there
                except OSError:
                    raise CollectionError(f"{out_p}: another process wrote here during the merge; nothing "
                                          f"was merged") from None
            finally:
                if build.exists():
                    shutil.rmtree(build, ignore_errors=True)
        if res.episodes_in != len(res.added) + len(res.duplicates):  # counts in = counts out
            raise CollectionError(f"merge: {res.episodes_in} episodes read, {len(res.added)} added + "
                                  f"{len(res.duplicates)} duplicates")
        res.sources = [{"path": label, "episodes": n} for label, _, n in shards]
        res.seconds = time.perf_counter() - t0
        return res
    finally:
        for h in handles:
            h.close()


def _copy_all(dest: Any, shards: list[tuple[str, Any, int]], args: dict[str, Any], res: MergeResult,
              on_episode: Callable[[], None] | None) -> None:
    before = dest.snapshot()
    with dest.operation("merge", args) as op:
        try:
            # dest id -> (splits, trim head, trim tail, scores) from the source, and whether it is new
            carried: dict[int, tuple[dict[str, str], int, int, dict[str, float], bool]] = {}
            with dest.grouped_commits():
                _copy_episodes(dest, shards, res, carried, on_episode)
            _carry_table(dest, carried, shards)
        except BaseException:
            dest.rollback(before)
            raise
        op.summary.update({k: v for k, v in res.as_dict().items()
                           if k in ("episodes_in", "added", "steps_added", "duplicates")})


def _copy_episodes(dest: Any, shards: list[tuple[str, Any, int]], res: MergeResult,
                   carried: dict[int, tuple[dict[str, str], int, int, dict[str, float], bool]],
                   on_episode: Callable[[], None] | None) -> None:
    """Append every shard's episodes to ``dest`` in order, noting what each one carries."""
    for label, st, n in shards:
        for rec in st.episodes()[:n]:
            res.episodes_in += 1
            ep = read_whole(st, rec)
            got = dest.append_episode(ep)
            if got.duplicate:
                res.duplicates.append({"source": f"{label}: episode {rec.id} ({rec.source_uri}:{rec.source_key})",
                                       "existing_id": got.duplicate_of})
                dest_id, new = int(got.duplicate_of), False
            else:
                dest_id, new = int(got.id), True
                res.added.append(dest_id)
                res.steps_added += ep.length
            if dest_id not in carried or (new and not carried[dest_id][4]):
                carried[dest_id] = (dict(rec.splits), rec.trim_head, rec.trim_tail, dict(rec.scores), new)
            if on_episode:
                on_episode()


def _carry_table(dest: Any, carried: dict[int, tuple[dict[str, str], int, int, dict[str, float], bool]],
                 shards: list[tuple[str, Any, int]]) -> None:
    """Set the copied episodes' splits, trims and scores; a duplicate keeps what it has."""
    recs = {r.id: r for r in dest.episodes()}
    ids, vals = [], []
    for i, (splits, *_rest) in carried.items():
        have = recs[i].splits
        want = {**splits, **have}  # the merged store's own value wins for a duplicate
        if splits and want != have:
            ids.append(i)
            vals.append(want)
    if ids:
        dest.update_episodes({"splits": (np.asarray(ids, dtype=np.int64), vals)})
    n = dest.n_episodes
    columns: dict[str, np.ndarray] = {}
    attrs: dict[str, dict[str, Any]] = {}
    if any(h or t for _, h, t, _, _ in carried.values()):
        head = np.array([r.trim_head for r in dest.episodes()], dtype=np.int64)
        tail = np.array([r.trim_tail for r in dest.episodes()], dtype=np.int64)
        for i, (_, h, t, _, _) in carried.items():
            if (h or t) and not (head[i] or tail[i]):
                head[i], tail[i] = h, t
        columns.update({"trim.head": head, "trim.tail": tail})
    names = sorted({s for *_, sc, _ in carried.values() for s in sc})
    for name in names:
        col = np.array([r.scores.get(name, np.nan) for r in dest.episodes()], dtype=np.float64)
        for i, (*_, sc, _) in carried.items():
            if name in sc and np.isnan(col[i]):
                col[i] = sc[name]
        columns[name] = col
        info = dest.column_info(name) if name in dest.score_names else {}
        if not info:
            info = next((st.column_info(name) for _, st, _ in shards if name in st.score_names), {})
        attrs[name] = info
    if columns:
        dest.write_columns(columns, attrs)
    assert all(len(v) == n for v in columns.values())


__all__ = ["MergeResult", "merge", "read_whole"]
