"""Curation: change flags, tags and quality by query (``label``) and make splits (``split``).

Every change goes through :meth:`Store.update_episodes` (journalled, then committed) inside a
provenance record that lists the ids it touched — the audit trail.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ldp_data.errors import ConfigError, QueryError
from ldp_data.models import EpisodeRecord
from ldp_data.store import Query, Store
from ldp_data.store.query import as_query

_UNSET: Any = object()


def id_ranges(ids: Sequence[int]) -> str:
    """``[0,1,2,5,7,8]`` → ``'0..2,5,7..8'`` (compact audit records)."""
    out: list[str] = []
    ids = sorted(ids)
    i = 0
    while i < len(ids):
        j = i
        while j + 1 < len(ids) and ids[j + 1] == ids[j] + 1:
            j += 1
        out.append(str(ids[i]) if i == j else f"{ids[i]}..{ids[j]}")
        i = j + 1
    return ",".join(out)


@dataclass
class LabelChange:
    optimal: Any = _UNSET  # True / False / None
    success: Any = _UNSET
    quality: Any = _UNSET  # str or None
    task: Any = _UNSET
    add_tags: Sequence[str] = ()
    remove_tags: Sequence[str] = ()
    strip_actions: bool | None = None  # True: hide actions; False: restore them

    def is_empty(self) -> bool:
        return (all(v is _UNSET for v in (self.optimal, self.success, self.quality, self.task))
                and not self.add_tags and not self.remove_tags and self.strip_actions is None)

    def describe(self) -> dict[str, Any]:
        d: dict[str, Any] = {}
        for k in ("optimal", "success", "quality", "task"):
            v = getattr(self, k)
            if v is not _UNSET:
                d[k] = v
        if self.add_tags:
            d["add_tags"] = list(self.add_tags)
        if self.remove_tags:
            d["remove_tags"] = list(self.remove_tags)
        if self.strip_actions is not None:
            d["strip_actions"] = self.strip_actions
        return d


@dataclass
class LabelResult:
    matched: int
    changed: int
    ids: list[int]
    dry_run: bool
    change: dict[str, Any]
    skipped_no_actions: list[int] = field(default_factory=list)

    def as_dict(self) -> dict[str, Any]:
        return {"matched": self.matched, "changed": self.changed, "dry_run": self.dry_run,
                "change": self.change, "ids": id_ranges(self.ids),
                "skipped_no_actions": id_ranges(self.skipped_no_actions)}


def label(store: Store, query: str | Query | None, change: LabelChange, *, dry_run: bool = False) -> LabelResult:
    """Apply ``change`` to every episode matching ``query``."""
    if change.is_empty():
        raise ConfigError("label: nothing to change (give --optimal/--suboptimal, --tag, --quality, "
                          "--strip-actions, ...)")
    q = as_query(query)
    recs = store.episodes(q)
    cols: dict[str, tuple[list[int], list[Any]]] = {}
    changed: set[int] = set()
    skipped: list[int] = []

    def put(col: str, rec: EpisodeRecord, value: Any, old: Any) -> None:
        if value != old or (value is None) != (old is None):
            ids, vals = cols.setdefault(col, ([], []))
            ids.append(rec.id)
            vals.append(value)
            changed.add(rec.id)

    for rec in recs:
        if change.optimal is not _UNSET:
            put("optimal", rec, change.optimal, rec.optimal)
        if change.success is not _UNSET:
            put("success", rec, change.success, rec.success)
        if change.quality is not _UNSET:
            put("quality", rec, change.quality or "", rec.quality or "")
        if change.task is not _UNSET:
            put("task", rec, change.task, rec.task)
        if change.add_tags or change.remove_tags:
            tags = (set(rec.tags) | set(change.add_tags)) - set(change.remove_tags)
            put("tags", rec, sorted(tags), sorted(rec.tags))
        if change.strip_actions is not None:
            source_has = rec.has_actions or rec.actions_stripped
            if change.strip_actions and not source_has:
                skipped.append(rec.id)  # nothing to strip: already action-free at the source
                continue
            put("actions_stripped", rec, bool(change.strip_actions), rec.actions_stripped)
    result = LabelResult(matched=len(recs), changed=len(changed), ids=sorted(changed), dry_run=dry_run,
                         change=change.describe(), skipped_no_actions=skipped)
    if dry_run or not changed:
        return result
    with store.operation("label", {"query": q.text, **change.describe()}) as op:
        store.update_episodes({c: (np.asarray(i, dtype=np.int64), v) for c, (i, v) in cols.items()})
        op.summary.update(result.as_dict())
    return result


# -- splits --------------------------------------------------------------------------------

def _ordered(recs: list[EpisodeRecord], seed: int) -> list[EpisodeRecord]:
    """A seeded shuffle that depends only on the episodes' content, not on ingest order."""
    base = sorted(recs, key=lambda r: (r.content_hash, r.id))
    perm = np.random.default_rng(seed).permutation(len(base))
    return [base[i] for i in perm]


def _stratum(rec: EpisodeRecord, by: Sequence[str]) -> tuple[Any, ...]:
    return tuple(getattr(rec, k) for k in by)


@dataclass
class SplitResult:
    name: str
    parts: dict[str, list[int]]
    dry_run: bool
    strata: dict[str, dict[str, int]] = field(default_factory=dict)

    def counts(self) -> dict[str, int]:
        return {p: len(ids) for p, ids in self.parts.items()}

    def as_dict(self) -> dict[str, Any]:
        return {"name": self.name, "counts": self.counts(), "dry_run": self.dry_run,
                "strata": self.strata, "ids": {p: id_ranges(v) for p, v in self.parts.items()}}


def _check_name(name: str) -> None:
    if not name or any(c in name for c in " =:,"):
        raise ConfigError(f"split name '{name}' must be non-empty without spaces, '=', ':' or ','")


def _write_split(store: Store, name: str, assignment: dict[int, str], args: dict[str, Any],
                 result: SplitResult) -> None:
    ids, values = [], []
    for rec in store.episodes():
        splits = dict(rec.splits)
        part = assignment.get(rec.id)
        if part is None:
            if name not in splits:
                continue
            del splits[name]  # re-running a split replaces it entirely
        else:
            if splits.get(name) == part:
                continue
            splits[name] = part
        ids.append(rec.id)
        values.append(splits)
    with store.operation("split", args) as op:
        if ids:
            store.update_episodes({"splits": (np.asarray(ids, dtype=np.int64), values)})
        op.summary.update(result.as_dict())


def split_fractions(
    store: Store, name: str, *, val: float = 0.1, test: float = 0.0, seed: int = 0,
    query: str | Query | None = None, stratify: Sequence[str] = ("optimal", "has_actions"),
    dry_run: bool = False,
) -> SplitResult:
    """Seeded train/val(/test) split of the episodes matching ``query``, stratified by flags."""
    _check_name(name)
    if not 0 <= val < 1 or not 0 <= test < 1 or val + test >= 1:
        raise ConfigError(f"split fractions must satisfy 0 <= val, test and val + test < 1 (got val={val}, test={test})")
    for k in stratify:
        if k not in EpisodeRecord.model_fields:
            raise ConfigError(f"--stratify: unknown field '{k}'")
    recs = store.episodes(query)
    if not recs:
        raise QueryError(f"split '{name}': the query '{as_query(query).text}' selects no episodes")
    groups: dict[tuple[Any, ...], list[EpisodeRecord]] = {}
    for r in recs:
        groups.setdefault(_stratum(r, stratify), []).append(r)
    assignment: dict[int, str] = {}
    strata: dict[str, dict[str, int]] = {}
    for key in sorted(groups, key=repr):
        members = _ordered(groups[key], seed)
        n = len(members)
        n_val = int(round(val * n))
        n_test = int(round(test * n))
        if val > 0 and n_val == 0 and n >= 2:
            n_val = 1  # every stratum with two or more episodes is represented in validation
        parts = ["val"] * n_val + ["test"] * n_test + ["train"] * (n - n_val - n_test)
        for rec, part in zip(members, parts, strict=True):
            assignment[rec.id] = part
        strata[",".join(f"{k}={v}" for k, v in zip(stratify, key, strict=True))] = dict(Counter(parts))
    result = SplitResult(name=name, parts=_parts(assignment), dry_run=dry_run, strata=strata)
    if not dry_run:
        _write_split(store, name, assignment, {"name": name, "val": val, "test": test, "seed": seed,
                                               "query": as_query(query).text, "stratify": list(stratify)}, result)
    return result


def split_paper(
    store: Store, name: str, *, expert: int, action_free: int = 0, suboptimal: int = 0, val: int = 0,
    seed: int = 0, query: str | Query | None = None, dry_run: bool = False, pick: str = "random",
) -> SplitResult:
    """The paper's protocol: ``expert`` optimal episodes with actions, ``action_free`` other
    optimal episodes (disjoint from the experts; their actions are for the user to strip),
    ``suboptimal`` non-optimal episodes with actions, and ``val`` held-out optimal episodes.

    ``pick='random'`` draws each part by a seeded shuffle; ``'first'`` takes the lowest ids in
    order (experts, then val, action-free, suboptimal), as the original code's
    ``train_n_episode_overfit`` keeps the first N demos."""
    _check_name(name)
    if pick not in ("random", "first"):
        raise ConfigError(f"--pick: expected random or first, got '{pick}'")
    for label_, n in (("--expert", expert), ("--action-free", action_free), ("--suboptimal", suboptimal), ("--val", val)):
        if n < 0:
            raise ConfigError(f"{label_} must be >= 0, got {n}")
    base = as_query(query)
    recs = store.episodes(base)
    optimal_act = [r for r in recs if r.optimal is True and r.has_actions]
    optimal_any = [r for r in recs if r.optimal is True]
    subopt = [r for r in recs if r.optimal is False and r.has_actions]
    if expert + val > len(optimal_act):
        raise QueryError(
            f"split '{name}': asked for {expert} expert + {val} val = {expert + val} optimal episodes with actions, "
            f"the store has {len(optimal_act)}"
        )
    def order(rs: list[EpisodeRecord], k: int) -> list[EpisodeRecord]:
        return sorted(rs, key=lambda r: r.id) if pick == "first" else _ordered(rs, seed + k)

    experts = order(optimal_act, 0)[:expert]
    taken = {r.id for r in experts}
    vals = [r for r in order(optimal_act, 1) if r.id not in taken][:val]
    taken |= {r.id for r in vals}
    pool = [r for r in order(optimal_any, 2) if r.id not in taken]
    if action_free > len(pool):
        raise QueryError(
            f"split '{name}': asked for {action_free} action-free episodes disjoint from the {expert} expert"
            f"{f' and {val} val' if val else ''} ones, but only {len(pool)} optimal episodes remain "
            f"({len(optimal_any)} optimal in all)"
        )
    afree = pool[:action_free]
    if suboptimal > len(subopt):
        raise QueryError(
            f"split '{name}': asked for {suboptimal} suboptimal episodes with actions, the store has {len(subopt)}"
        )
    sub = order(subopt, 3)[:suboptimal]
    assignment = {r.id: "expert" for r in experts}
    assignment.update({r.id: "val" for r in vals})
    assignment.update({r.id: "action_free" for r in afree})
    assignment.update({r.id: "suboptimal" for r in sub})
    result = SplitResult(name=name, parts=_parts(assignment), dry_run=dry_run)
    if not dry_run:
        _write_split(store, name, assignment, {"name": name, "protocol": "paper", "expert": expert,
                                               "action_free": action_free, "suboptimal": suboptimal,
                                               "val": val, "seed": seed, "pick": pick, "query": base.text}, result)
    return result


def _parts(assignment: dict[int, str]) -> dict[str, list[int]]:
    parts: dict[str, list[int]] = {}
    for i, p in sorted(assignment.items()):
        parts.setdefault(p, []).append(i)
    return parts
