"""``ldp-data trim --idle``: hide idle heads and tails, reversibly.

Trimming writes the derived columns ``trim.head`` / ``trim.tail`` (steps hidden at each end);
nothing under ``data/`` changes. Every reader then sees the kept steps only: the episode
record's ``start`` / ``length`` describe them, ``read_steps`` / ``read_episode`` return them,
samplers and exports use them. ``trim --undo`` sets both back to 0. The idle runs are measured
on the whole (untrimmed) episode each time, so trimming again is idempotent.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ldp_data.errors import QueryError
from ldp_data.scores import _common as C
from ldp_data.scores import motion
from ldp_data.store import Query, Store
from ldp_data.store.query import as_query


@dataclass
class TrimResult:
    matched: int
    changed: list[int]
    steps_hidden: int  # after the command, over the matched episodes
    steps_before: int  # hidden before it, over the matched episodes
    dry_run: bool
    skipped: list[int] = field(default_factory=list)  # no path stream / too short
    key: str | None = None

    def as_dict(self) -> dict[str, Any]:
        from ldp_data.curation import id_ranges

        return {"matched": self.matched, "changed": len(self.changed), "ids": id_ranges(self.changed),
                "steps_hidden": self.steps_hidden, "steps_hidden_before": self.steps_before,
                "skipped": id_ranges(self.skipped), "key": self.key, "dry_run": self.dry_run}


def _column(store: Store, name: str, n: int) -> np.ndarray:
    """The current trims, one per committed episode (episodes appended since read 0)."""
    col = np.zeros(n, dtype=np.int64)
    old = store.table.extra.get(name)
    if old is not None:
        m = min(n, len(old))
        col[:m] = old[:m]
    return col


def trim_idle(store: Store, where: str | Query | None = None, *, undo: bool = False, key: str | None = None,
              idle_threshold: float = 0.05, dry_run: bool = False, progress: C.Progress | None = None) -> TrimResult:
    q = as_query(where)
    recs = store.episodes(q)
    if not recs:
        raise QueryError(f"{store.path}: trim: the query '{q.text}' selects no episodes")
    n = store.n_episodes
    head, tail = _column(store, "trim.head", n), _column(store, "trim.tail", n)
    before = int(sum(head[r.id] + tail[r.id] for r in recs))
    changed: list[int] = []
    skipped: list[int] = []
    path = None
    if undo:
        for r in recs:
            if head[r.id] or tail[r.id]:
                changed.append(r.id)
                head[r.id] = tail[r.id] = 0
    else:
        path = C.path_key(store, key)
        cols = C.path_columns(path)
        fs = C.rate_hz(store, path)
        arr = store.array(path)
        for r in recs:
            lo, hi = r.start - r.trim_head, r.stop + r.trim_tail  # the whole episode
            x = np.asarray(arr[lo:hi], dtype=np.float64).reshape(hi - lo, -1)[:, cols]
            if path not in r.streams or not np.isfinite(x).all() or len(x) < 3:
                skipped.append(r.id)
                if progress:
                    progress(1)
                continue
            h, t = motion.runs_at_ends(motion.idle_mask(motion.speed(x, 1.0 / fs), None, idle_threshold), len(x))
            if (h, t) != (head[r.id], tail[r.id]):
                changed.append(r.id)
                head[r.id], tail[r.id] = h, t
            if progress:
                progress(1)
    after = int(sum(head[r.id] + tail[r.id] for r in recs))
    res = TrimResult(matched=len(recs), changed=sorted(changed), steps_hidden=after, steps_before=before,
                     dry_run=dry_run, skipped=skipped, key=path)
    if dry_run or not changed:
        return res
    args = {"idle": not undo, "undo": undo, "where": q.text, "key": path, "idle_threshold": idle_threshold}
    with store.operation("trim", args) as op:
        attrs = {"provenance": op.index, "command": "trim"}
        if not head.any() and not tail.any():
            store.write_columns({"trim.head": None, "trim.tail": None})
        else:
            store.write_columns({"trim.head": head, "trim.tail": tail},
                                {"trim.head": attrs, "trim.tail": attrs})
        op.summary.update({k: v for k, v in res.as_dict().items() if k != "dry_run"})
    return res
