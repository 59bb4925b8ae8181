"""Episode queries: a small, explicit language over the episode table.

A query is clauses joined by ``and`` (every clause must hold)::

    optimal=true and has_actions=false
    source=robomimic and tag:better and length>=100
    id in 0..49 and success!=true
    split:paper=expert
    not tag:worse

Fields: ``id``, ``length``, ``start`` (numbers: ``= != < <= > >=``, ``in A..B`` inclusive,
``in [1,5,9]``); ``optimal``, ``success`` (``true``/``false``/``unknown``); ``has_actions``,
``actions_stripped``, ``terminal_obs`` (``true``/``false``); ``source`` (= source_kind), ``uri``
(glob on source_uri), ``key`` (glob on source_key), ``task``, ``quality``, ``hash`` (prefix).
``tag:NAME`` holds when the episode has the tag (globs allowed, e.g. ``tag:*_train``);
``split:NAME=PART`` when the episode is in that part of that split (``split:NAME`` — in any part).
``not`` negates one clause. The empty query selects every episode.

Scores (``ldp-data score``): ``score.NAME OP VALUE`` with ``OP`` one of ``< <= > >= = !=`` and
``VALUE`` a number or a quantile ``qNN`` of that score over every scored episode of the store
(``score.mi < q25``: the lowest quarter); ``score.NAME=none`` selects the unscored episodes.
An unscored episode matches no comparison. A score the store does not have is an error.
"""

from __future__ import annotations

import fnmatch
import re
from collections.abc import Callable, Iterable
from dataclasses import dataclass

from ldp_data.errors import QueryError
from ldp_data.models import EpisodeRecord

_NUM_FIELDS = {"id", "length", "start"}
_TRI_FIELDS = {"optimal", "success"}
_BOOL_FIELDS = {"has_actions", "actions_stripped", "terminal_obs"}
_STR_FIELDS = {"source": "source_kind", "uri": "source_uri", "key": "source_key", "task": "task",
               "quality": "quality", "hash": "content_hash"}
_OPS = ("<=", ">=", "!=", "=", "<", ">")

Predicate = Callable[[EpisodeRecord], bool]


@dataclass(frozen=True)
class Query:
    """A parsed query; call :meth:`matches` on records or :meth:`filter` on a list."""

    text: str
    predicates: tuple[Predicate, ...]
    score_clauses: tuple[ScoreClause, ...] = ()

    @classmethod
    def parse(cls, text: str | None) -> Query:
        text = (text or "").strip()
        if not text or text == "all":
            return cls(text="", predicates=())
        clauses = re.split(r"\s+and\s+", text)
        found: list[ScoreClause] = []
        preds = tuple(_parse_clause(c.strip(), text, found) for c in clauses)
        return cls(text=text, predicates=preds, score_clauses=tuple(found))

    def matches(self, rec: EpisodeRecord) -> bool:
        return all(p(rec) for p in self.predicates)

    def filter(self, records: Iterable[EpisodeRecord], scores: Iterable[str] | None = None) -> list[EpisodeRecord]:
        """The matching records. Score quantiles are taken over ``records``; ``scores`` names the
        score columns that exist (default: those any record has) — a clause on another fails."""
        if self.score_clauses:
            records = list(records)
            known = set(scores) if scores is not None else {k for r in records for k in r.scores}
            for sc in self.score_clauses:
                sc.bind(records, known)
        return [r for r in records if self.matches(r)]

    def __and__(self, other: Query) -> Query:
        text = " and ".join(t for t in (self.text, other.text) if t)
        return Query(text=text, predicates=self.predicates + other.predicates,
                     score_clauses=self.score_clauses + other.score_clauses)


def as_query(q: str | Query | None) -> Query:
    return q if isinstance(q, Query) else Query.parse(q)


def _parse_bool(value: str, clause: str) -> bool:
    v = value.lower()
    if v in ("true", "1", "yes"):
        return True
    if v in ("false", "0", "no"):
        return False
    raise QueryError(f"query clause '{clause}': expected true or false, got '{value}'")


def _parse_tri(value: str, clause: str) -> bool | None:
    if value.lower() in ("unknown", "none", "null"):
        return None
    return _parse_bool(value, clause)


def _parse_clause(clause: str, full: str, found: list[ScoreClause] | None = None) -> Predicate:
    if not clause:
        raise QueryError(f"query '{full}': empty clause")
    if clause.startswith("not "):
        inner = _parse_clause(clause[4:].strip(), full, found)
        return lambda r: not inner(r)
    if clause.startswith("tag:"):
        pattern = clause[4:]
        if not pattern:
            raise QueryError(f"query clause '{clause}': tag name missing")
        if any(ch in pattern for ch in "*?["):
            return lambda r: any(fnmatch.fnmatchcase(t, pattern) for t in r.tags)
        return lambda r: pattern in r.tags
    if clause.startswith("split:"):
        body = clause[6:]
        name, _, part = body.partition("=")
        if not name:
            raise QueryError(f"query clause '{clause}': split name missing")
        if part:
            return lambda r: r.splits.get(name) == part
        return lambda r: name in r.splits
    m = re.fullmatch(r"(\w+)\s+in\s+(.+)", clause)
    if m:
        fld, rng = m.group(1), m.group(2).strip()
        if fld not in _NUM_FIELDS:
            raise QueryError(f"query clause '{clause}': 'in' works on {sorted(_NUM_FIELDS)}, not '{fld}'")
        if ".." in rng:
            lo_s, _, hi_s = rng.partition("..")
            try:
                lo, hi = int(lo_s), int(hi_s)
            except ValueError:
                raise QueryError(f"query clause '{clause}': range must be A..B with integers") from None
            return lambda r: lo <= getattr(r, fld) <= hi
        if rng.startswith("[") and rng.endswith("]"):
            try:
                values = {int(v) for v in rng[1:-1].split(",") if v.strip()}
            except ValueError:
                raise QueryError(f"query clause '{clause}': list must hold integers") from None
            return lambda r: getattr(r, fld) in values
        raise QueryError(f"query clause '{clause}': expected 'in A..B' or 'in [a,b,...]'")
    for op in _OPS:
        if op in clause:
            fld, _, value = (s.strip() for s in clause.partition(op))
            if fld.startswith("score."):
                sc = ScoreClause(fld, op, value, clause)
                if found is not None:
                    found.append(sc)
                return sc
            return _compare(fld, op, value, clause)
    raise QueryError(
        f"query clause '{clause}': expected FIELD OP VALUE, tag:NAME or split:NAME=PART"
    )


def _compare(fld: str, op: str, value: str, clause: str) -> Predicate:
    if fld in _NUM_FIELDS:
        try:
            num = int(value)
        except ValueError:
            raise QueryError(f"query clause '{clause}': '{fld}' needs an integer, got '{value}'") from None
        ops: dict[str, Callable[[int, int], bool]] = {
            "=": lambda a, b: a == b, "!=": lambda a, b: a != b, "<": lambda a, b: a < b,
            "<=": lambda a, b: a <= b, ">": lambda a, b: a > b, ">=": lambda a, b: a >= b,
        }
        fn = ops[op]
        return lambda r: fn(getattr(r, fld), num)
    if op not in ("=", "!="):
        raise QueryError(f"query clause '{clause}': '{fld}' supports only = and !=")
    neg = op == "!="
    if fld in _TRI_FIELDS:
        tri = _parse_tri(value, clause)
        return lambda r: (getattr(r, fld) is tri) != neg
    if fld in _BOOL_FIELDS:
        b = _parse_bool(value, clause)
        return lambda r: (getattr(r, fld) is b) != neg
    if fld in _STR_FIELDS:
        attr = _STR_FIELDS[fld]
        if fld == "hash":
            return lambda r: r.content_hash.startswith(value) != neg
        if fld == "quality" and value.lower() in ("none", "unknown", ""):
            return lambda r: (r.quality is None) != neg
        if fld == "task":  # any spelling of a known task matches its canonical name (Lift = lift)
            from ldp_data.tasks import canonical_task

            want = canonical_task(value)
            return lambda r: fnmatch.fnmatchcase(canonical_task(r.task or ""), want) != neg
        return lambda r: fnmatch.fnmatchcase(getattr(r, attr) or "", value) != neg
    known = sorted(_NUM_FIELDS | _TRI_FIELDS | _BOOL_FIELDS | set(_STR_FIELDS))
    raise QueryError(f"query clause '{clause}': unknown field '{fld}' (known: {', '.join(known)})")


class ScoreClause:
    """``score.NAME OP VALUE``: VALUE a number, ``qNN`` (resolved by :meth:`bind` over the
    records being filtered) or ``none`` (unscored)."""

    def __init__(self, name: str, op: str, value: str, clause: str) -> None:
        self.name, self.op, self.clause = name, op, clause
        self.unscored = value.lower() in ("none", "unknown", "nan")
        self.quantile: float | None = None
        self.value: float | None = None
        m = re.fullmatch(r"q(\d+(?:\.\d+)?)", value)
        if self.unscored:
            if op not in ("=", "!="):
                raise QueryError(f"query clause '{clause}': 'none' works with = and != only")
        elif m:
            self.quantile = float(m.group(1))
            if not 0 <= self.quantile <= 100:
                raise QueryError(f"query clause '{clause}': quantile q{m.group(1)} outside q0..q100")
        else:
            try:
                self.value = float(value)
            except ValueError:
                raise QueryError(f"query clause '{clause}': '{name}' needs a number, a quantile like q25, "
                                 f"or none; got '{value}'") from None
        self._fn: Callable[[float, float], bool] = {
            "=": lambda a, b: a == b, "!=": lambda a, b: a != b, "<": lambda a, b: a < b,
            "<=": lambda a, b: a <= b, ">": lambda a, b: a > b, ">=": lambda a, b: a >= b,
        }[op]

    def bind(self, records: list[EpisodeRecord], known: set[str]) -> None:
        if self.name not in known:
            have = ", ".join(sorted(known)) or "none"
            raise QueryError(f"query clause '{self.clause}': no score '{self.name}' in this store (scores: {have}; "
                             f"compute one with ldp-data score)")
        if self.quantile is not None:
            import numpy as np

            vals = [r.scores[self.name] for r in records if self.name in r.scores]
            self.value = float(np.quantile(vals, self.quantile / 100)) if vals else float("nan")

    def __call__(self, rec: EpisodeRecord) -> bool:
        v = rec.scores.get(self.name)
        if self.unscored:
            return (v is None) != (self.op == "!=")
        if self.value is None:
            raise QueryError(f"query clause '{self.clause}': a quantile needs the whole table; "
                             f"use Query.filter (or Store.episodes), not matches")
        return v is not None and self._fn(v, self.value)
