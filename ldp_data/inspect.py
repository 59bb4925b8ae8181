"""``ldp-data inspect``: what a store holds, as numbers a script can read.

Action ranges stream over the action array in blocks, so memory stays bounded by the block.
"""

from __future__ import annotations

import os
from collections import Counter, defaultdict
from pathlib import Path
from typing import Any

import numpy as np

from ldp_data.models import EpisodeRecord
from ldp_data.store import Query, Store
from ldp_data.store.query import as_query

BLOCK = 65536


def _flag(v: bool | None) -> str:
    return "unknown" if v is None else ("true" if v else "false")


def role(rec: EpisodeRecord) -> str:
    """The LDP data role of an episode, from its flags (DESIGN.md's table)."""
    if rec.optimal is True:
        return "expert" if rec.has_actions else "action-free"
    if rec.optimal is False:
        return "suboptimal" if rec.has_actions else "play"
    return "unknown-with-actions" if rec.has_actions else "unknown-no-actions"


def _dir_size(path: str) -> int | None:
    if "://" in path:
        return None
    total = 0
    for root, _, files in os.walk(path):
        for f in files:
            try:
                total += os.path.getsize(os.path.join(root, f))
            except OSError:
                pass
    return total


def action_stats(store: Store, recs: list[EpisodeRecord]) -> dict[str, Any] | None:
    """Per-dimension min/max/mean/std of valid, non-stripped action rows of ``recs``."""
    if "action" not in store.stream_specs or not recs:
        return None
    act = store.array("action")
    valid_arr = store.array("action_valid")
    mask = np.zeros((store.n_steps,), dtype=bool)
    for r in recs:
        if r.has_actions:
            mask[r.start : r.stop] = True
    dim = store.stream_specs["action"].shape[0]
    lo = np.full(dim, np.inf)
    hi = np.full(dim, -np.inf)
    s1 = np.zeros(dim)
    s2 = np.zeros(dim)
    n = 0
    for b in range(0, store.n_steps, BLOCK):
        sel = mask[b : b + BLOCK]
        if not sel.any():
            continue
        rows = act[b : b + len(sel)]
        ok = sel & valid_arr[b : b + len(sel)]
        rows = rows[ok].astype(np.float64)
        if rows.size == 0:
            continue
        lo = np.minimum(lo, rows.min(axis=0))
        hi = np.maximum(hi, rows.max(axis=0))
        s1 += rows.sum(axis=0)
        s2 += (rows**2).sum(axis=0)
        n += rows.shape[0]
    if n == 0:
        return {"valid_steps": 0}
    mean = s1 / n
    std = np.sqrt(np.maximum(s2 / n - mean**2, 0))
    names = store.stream_specs["action"].names
    return {"valid_steps": n, "dims": dim, "names": names, "min": lo.tolist(), "max": hi.tolist(),
            "mean": mean.tolist(), "std": std.tolist()}


def score_summary(store: Store, recs: list[EpisodeRecord]) -> dict[str, Any]:
    """Per score column: how many of ``recs`` are scored, the quantiles, and the median by role."""
    out: dict[str, Any] = {}
    for name in store.score_names:
        vals = np.array([r.scores[name] for r in recs if name in r.scores])
        by_role: dict[str, list[float]] = defaultdict(list)
        for r in recs:
            if name in r.scores:
                by_role[role(r)].append(r.scores[name])
        q = np.quantile(vals, [0, 0.25, 0.5, 0.75, 1]).tolist() if len(vals) else [None] * 5
        out[name] = {"scored": int(len(vals)), "unscored": len(recs) - int(len(vals)),
                     **dict(zip(("min", "q25", "median", "q75", "max"), q, strict=True)),
                     "median_by_role": {k: float(np.median(v)) for k, v in sorted(by_role.items())},
                     "method": store.column_info(name).get("method")}
    return out


def summarize(store: Store, query: str | Query | None = None) -> dict[str, Any]:
    q = as_query(query)
    recs = store.episodes(q)
    groups: dict[tuple[str, str, str], list[int]] = defaultdict(lambda: [0, 0])
    roles: dict[str, list[int]] = defaultdict(lambda: [0, 0])
    splits: dict[str, dict[str, list[int]]] = defaultdict(lambda: defaultdict(lambda: [0, 0]))
    tags: Counter[str] = Counter()
    quality: Counter[str] = Counter()
    success: Counter[str] = Counter()
    for r in recs:
        g = groups[(r.source_kind, _flag(r.optimal), _flag(r.has_actions))]
        g[0] += 1
        g[1] += r.length
        ro = roles[role(r)]
        ro[0] += 1
        ro[1] += r.length
        for name, part in r.splits.items():
            sp = splits[name][part]
            sp[0] += 1
            sp[1] += r.length
        tags.update(r.tags)
        if r.quality:
            quality[r.quality] += 1
        success[_flag(r.success)] += 1
    lengths = np.array([r.length for r in recs]) if recs else np.zeros(0, dtype=int)
    streams = [
        {"name": name, "dtype": spec.dtype, "shape": spec.shape, "kind": spec.kind, "codec": spec.codec,
         "names": spec.names, "units": spec.units, "rate_hz": spec.rate_hz, "resize": spec.resize,
         "derived_from": spec.derived_from}
        for name, spec in store.stream_specs.items()
    ]
    collection = store.describe() if hasattr(store, "shard_paths") else None  # a collection of shards
    size = _dir_size(store.path) if collection is None else sum(_dir_size(p) or 0 for p in store.shard_paths)
    out = {
        "store": str(Path(store.path).name) if "://" not in store.path else store.path,
        "schema_version": store.info.schema_version,
        "query": q.text,
        "episodes": len(recs),
        "frames": int(lengths.sum()),
        "store_episodes": store.n_episodes,
        "store_frames": store.n_steps,
        "disk_bytes": size,
        "by_source_flags": [
            {"source": k[0], "optimal": k[1], "has_actions": k[2], "episodes": v[0], "frames": v[1]}
            for k, v in sorted(groups.items())
        ],
        "by_role": {k: {"episodes": v[0], "frames": v[1]} for k, v in sorted(roles.items())},
        "splits": {n: {p: {"episodes": c[0], "frames": c[1]} for p, c in sorted(parts.items())}
                   for n, parts in sorted(splits.items())},
        "lengths": {"min": int(lengths.min()) if len(lengths) else 0,
                    "mean": float(lengths.mean()) if len(lengths) else 0.0,
                    "max": int(lengths.max()) if len(lengths) else 0},
        "streams": streams,
        "actions": action_stats(store, recs),
        "tags": dict(sorted(tags.items())),
        "quality": dict(sorted(quality.items())),
        "success": dict(sorted(success.items())),
        "stripped_episodes": sum(r.actions_stripped for r in recs),
        "trimmed_episodes": sum(bool(r.trim_head or r.trim_tail) for r in recs),
        "scores": score_summary(store, recs),
        "provenance_records": len(store.provenance()),
    }
    if collection is not None:
        out["collection"] = collection
    return out


def render_summary(summary: dict[str, Any]) -> None:
    """Print the summary as rich tables on stdout."""
    from rich.console import Console
    from rich.table import Table

    con = Console()
    size = summary["disk_bytes"]
    con.print(f"[bold]{summary['store']}[/bold]  format v{summary['schema_version']}  "
              f"{summary['episodes']} episodes, {summary['frames']} frames"
              + (f"  (query: {summary['query']})" if summary["query"] else "")
              + (f"  {size / 1e6:.1f} MB on disk" if size is not None else ""))
    coll = summary.get("collection")
    if coll:
        t = Table(title=f"collection: {len(coll['shards'])} shards")
        for c in ("shard", "path", "episodes", "steps", "ids"):
            t.add_column(c)
        for sh in coll["shards"]:
            t.add_row(str(sh["index"]), sh["path"], str(sh["episodes"]), str(sh["steps"]), "{}..{}".format(*sh["ids"]))
        con.print(t)
        for sh in coll["shards"]:
            if sh["not_shown"]:
                con.print(f"shard {sh['index']} holds {sh['not_shown']} episodes past the manifest's pin "
                          f"(rerun 'ldp-data collection create' to include them)")
        if coll["duplicate_episodes"]:
            con.print(f"{coll['duplicate_episodes']} episodes repeat another episode's content (the same file in "
                      f"two shards?); merge keeps one copy")
        if coll["dropped_streams"]:
            con.print("derived streams left out (they differ between shards): " + ", ".join(coll["dropped_streams"]))
    t = Table(title="episodes by source × flags")
    for c in ("source", "optimal", "has_actions", "episodes", "frames"):
        t.add_column(c, justify="right" if c in ("episodes", "frames") else "left")
    for g in summary["by_source_flags"]:
        t.add_row(g["source"], g["optimal"], g["has_actions"], str(g["episodes"]), str(g["frames"]))
    con.print(t)
    t = Table(title="LDP roles")
    for c in ("role", "episodes", "frames"):
        t.add_column(c)
    for k, v in summary["by_role"].items():
        t.add_row(k, str(v["episodes"]), str(v["frames"]))
    con.print(t)
    if summary["splits"]:
        t = Table(title="splits")
        for c in ("split", "part", "episodes", "frames"):
            t.add_column(c)
        for name, parts in summary["splits"].items():
            for p, v in parts.items():
                t.add_row(name, p, str(v["episodes"]), str(v["frames"]))
        con.print(t)
    t = Table(title="streams")
    for c in ("stream", "dtype", "shape", "kind", "codec", "notes"):
        t.add_column(c)
    for s in summary["streams"]:
        notes = ", ".join(x for x in (f"{len(s['names'])} names" if s["names"] else "", s["units"] or "",
                                       f"{s['rate_hz']} Hz" if s["rate_hz"] else "", s["resize"] or "") if x)
        t.add_row(s["name"], s["dtype"], str(tuple(s["shape"])), s["kind"], s["codec"], notes)
    con.print(t)
    ln = summary["lengths"]
    con.print(f"lengths: min {ln['min']}  mean {ln['mean']:.1f}  max {ln['max']}")
    a = summary["actions"]
    if a and a.get("valid_steps"):
        t = Table(title=f"actions ({a['valid_steps']} valid steps)")
        for c in ("dim", "min", "max", "mean", "std"):
            t.add_column(c)
        for d in range(a["dims"]):
            name = a["names"][d] if a["names"] else str(d)
            t.add_row(name, f"{a['min'][d]:.3f}", f"{a['max'][d]:.3f}", f"{a['mean'][d]:.3f}", f"{a['std'][d]:.3f}")
        con.print(t)
    if summary["tags"]:
        con.print("tags: " + ", ".join(f"{k} ({v})" for k, v in summary["tags"].items()))
    if summary["quality"]:
        con.print("quality: " + ", ".join(f"{k} ({v})" for k, v in summary["quality"].items()))
    if summary.get("scores"):
        t = Table(title="scores (higher = better for each method's main column)")
        for c in ("score", "scored", "min", "q25", "median", "q75", "max", "median by role"):
            t.add_column(c, no_wrap=c == "score")

        def g(v: float | None) -> str:
            return "" if v is None else f"{v:.4g}"

        for name, sc in summary["scores"].items():
            t.add_row(name, str(sc["scored"]), *(g(sc[k]) for k in ("min", "q25", "median", "q75", "max")),
                      ", ".join(f"{k} {v:.3g}" for k, v in sc["median_by_role"].items()))
        con.print(t)
    if summary.get("trimmed_episodes"):
        con.print(f"trimmed (idle head/tail hidden): {summary['trimmed_episodes']} episodes")
    con.print("success: " + ", ".join(f"{k} ({v})" for k, v in summary["success"].items())
              + f"   stripped: {summary['stripped_episodes']}   provenance records: {summary['provenance_records']}")
