"""Episode quality scores, written as numeric episode-table columns ``score.<method>[.<part>]``.

``score_store(store, method, where=...)`` computes one method for the episodes a query selects
and replaces that method's columns (episodes it did not select read as unscored, NaN); the
provenance log records the run and each column's array attributes record its method, options
and provenance index. Every method's main column is oriented **higher = better**:

| column | meaning |
|---|---|
| ``score.smoothness`` | SPARC of the end-effector (else joint) speed profile (≤ 0; nearer 0 = smoother) |
| ``score.smoothness.jerk`` | log dimensionless jerk of the same path (higher = smoother) |
| ``score.idle`` | share of steps in motion, 1 − idle fraction |
| ``score.idle.fraction`` / ``.head`` / ``.tail`` | idle share; idle steps at the start / end |
| ``score.mi`` | mean KSG contribution to I(state; action), nats (DemInf-style) |
| ``score.success-classifier`` | mean P(success) of the episode's states (Demo-SCORE-style) |
| ``score.success-classifier.cv`` | 1 where that value is out-of-fold (success known), 0 where not |

:func:`select` is the hook a study uses to derive an optimal set from a score;
:func:`label_optimal_from_score` writes such a set into the ``optimal`` flags.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ldp_data.errors import ConfigError, QueryError
from ldp_data.models import EpisodeRecord
from ldp_data.scores import _common as C
from ldp_data.scores import motion
from ldp_data.store import Query, Store
from ldp_data.store.query import as_query

METHODS = ("smoothness", "idle", "mi", "success-classifier")
PARTS = {
    "smoothness": ("score.smoothness", "score.smoothness.jerk"),
    "idle": ("score.idle", "score.idle.fraction", "score.idle.head", "score.idle.tail"),
    "mi": ("score.mi",),
    "success-classifier": ("score.success-classifier", "score.success-classifier.cv"),
}


@dataclass
class ScoreOptions:
    """Options of every method (each uses the ones that concern it)."""

    key: str | None = None  # smoothness / idle: the path stream (default: end-effector, else joints)
    idle_threshold: float = 0.05  # idle: share of the episode's 95th-percentile speed
    embedding: str = "lowdim"  # mi / classifier: 'lowdim' (obs/* streams) or 'latent' (latent/* streams)
    state_keys: tuple[str, ...] = ()  # mi / classifier: explicit state streams (overrides embedding)
    pca: int = 8  # mi / classifier: project the z-scored state on this many principal components (0: off)
    k: int = 5  # mi: neighbours
    action_horizon: int = 1  # mi: actions per sample (an action chunk)
    reference: int = 10000  # mi: reference rows (bounds memory and time)
    max_steps: int = 50  # mi: rows scored per episode, evenly spaced (0: all)
    folds: int = 5  # classifier: cross-validation folds (by episode)
    epochs: int = 60  # classifier
    max_rows: int = 20000  # classifier: training rows (memory and time bound)
    seed: int = 0

    def check(self) -> None:
        if not 0 < self.idle_threshold < 1:
            raise ConfigError(f"--idle-threshold: expected a share in (0, 1), got {self.idle_threshold}")
        for name, low in (("k", 1), ("action_horizon", 1), ("reference", 16), ("folds", 2), ("epochs", 1),
                          ("max_rows", 100)):
            if getattr(self, name) < low:
                raise ConfigError(f"--{name.replace('_', '-')}: must be at least {low}, got {getattr(self, name)}")
        if self.pca < 0 or self.max_steps < 0:
            raise ConfigError("--pca and --max-steps must be >= 0")


@dataclass
class ScoreResult:
    method: str
    columns: dict[str, np.ndarray]  # full columns (one value per store episode)
    scored: int
    selected: int
    unscorable: list[int] = field(default_factory=list)
    stats: dict[str, Any] = field(default_factory=dict)
    seconds: float = 0.0
    dry_run: bool = False

    def as_dict(self) -> dict[str, Any]:
        from ldp_data.curation import id_ranges

        main = self.columns[PARTS[self.method][0]]
        ok = main[np.isfinite(main)]
        q = np.quantile(ok, [0.0, 0.25, 0.5, 0.75, 1.0]).round(6).tolist() if len(ok) else []
        return {"method": self.method, "columns": list(self.columns), "selected": self.selected,
                "scored": self.scored, "unscorable": id_ranges(self.unscorable),
                "quantiles": dict(zip(["min", "q25", "median", "q75", "max"], q, strict=False)),
                "stats": self.stats, "seconds": round(self.seconds, 2), "dry_run": self.dry_run}


def _smoothness_idle(store: Store, recs: list[EpisodeRecord], method: str, o: ScoreOptions,
                     progress: C.Progress | None) -> tuple[dict[int, list[float]], dict[str, Any]]:
    key = C.path_key(store, o.key)
    cols = C.path_columns(key)
    fs = C.rate_hz(store, key)
    grip = next((g for g in C.GRIPPER_CANDIDATES if g in store.stream_specs), None) if method == "idle" else None
    streams = [key] + ([grip] if grip else [])
    out: dict[int, list[float]] = {}
    for rec, data in C.iter_episodes(store, recs, streams, progress):
        x = np.asarray(data[key], dtype=np.float64).reshape(rec.length, -1)[:, cols]
        ok = np.isfinite(x).all(axis=1)
        if not C.has_stream(store, rec, key) or ok.sum() < 2:
            continue
        x = x[ok]
        v = motion.speed(x, 1.0 / fs)
        if method == "smoothness":
            out[rec.id] = [motion.sparc(v, fs), motion.log_dimensionless_jerk(x, 1.0 / fs)]
        else:
            gv = None
            if grip and grip in rec.streams:
                g = np.asarray(data[grip], dtype=np.float64).reshape(rec.length, -1)[ok]
                gv = motion.speed(g, 1.0 / fs) if np.isfinite(g).all() else None
            idle = motion.idle_mask(v, gv, o.idle_threshold)
            # the ends: the arm alone (a gripper settling at reset is not the operator starting)
            head, tail = motion.runs_at_ends(motion.idle_mask(v, None, o.idle_threshold), len(x))
            frac = float(idle.mean()) if len(idle) else float("nan")
            out[rec.id] = [1.0 - frac, frac, float(head), float(tail)]
    return out, {"key": key, "rate_hz": fs, **({"gripper_key": grip} if grip else {})}


def _state_action(store: Store, recs: list[EpisodeRecord], o: ScoreOptions, with_actions: bool,
                  progress: C.Progress | None = None):
    """Yield (rec, state rows, action rows or None) for the valid rows of each episode."""
    keys = C.state_keys(store, o.embedding, o.state_keys)
    streams = keys + (["action"] if with_actions else [])
    for rec, data in C.iter_episodes(store, recs, streams, progress):
        if not all(C.has_stream(store, rec, k) for k in keys):
            yield rec, None, None
            continue
        s = C.features(data, keys)
        ok = np.isfinite(s).all(axis=1)
        a = None
        if with_actions:
            a, aok = C.action_rows(data, o.action_horizon)
            ok &= aok
            a = a[ok]
        yield rec, s[ok], a


def _mi(store: Store, recs: list[EpisodeRecord], o: ScoreOptions,
        progress: C.Progress | None) -> tuple[dict[int, list[float]], dict[str, Any]]:
    from ldp_data.scores.mi import KSG, Reference

    recs = C.need_actions(store, recs, "mi")
    keys = C.state_keys(store, o.embedding, o.state_keys)
    ms = ma = None
    ref = Reference(o.reference, o.seed)
    for rec, s, a in _state_action(store, recs, o, True, progress):  # pass 1: moments + reference
        if s is None or a is None or not len(s):
            continue
        if ms is None:
            ms, ma = C.Moments(s.shape[1]), C.Moments(a.shape[1])
        ms.add(s)
        ma.add(a)  # type: ignore[union-attr]
        ref.offer(s, a, rec.id)
    if ms is None or ma is None or ref.s is None or len(ref.s) <= o.k:
        raise QueryError(f"{store.path}: score mi: fewer than {o.k + 1} steps with a state and a valid action")
    ts, ta = C.Transform.fit(ms, o.pca), C.Transform.fit(ma)
    ksg = KSG(ts(ref.s), ta(ref.a), ref.ep, o.k)
    out: dict[int, list[float]] = {}
    for rec, s, a in _state_action(store, recs, o, True, progress):  # pass 2: contributions
        if s is None or a is None or not len(s):
            continue
        if o.max_steps and len(s) > o.max_steps:
            pick = np.linspace(0, len(s) - 1, o.max_steps).round().astype(int)
            s, a = s[pick], a[pick]
        c = ksg.contributions(ts(s), ta(a), rec.id)
        if np.isfinite(c).any():
            out[rec.id] = [float(np.nanmean(c))]
    est = float(np.mean([v[0] for v in out.values()])) if out else float("nan")
    return out, {"state_keys": keys, "state_dims": ts.dims, "action_dims": ta.dims, "k": o.k,
                 "reference_rows": int(len(ref.s)), "mi_estimate_nats": round(est, 4)}


def _classifier(store: Store, recs: list[EpisodeRecord], o: ScoreOptions,
                progress: C.Progress | None) -> tuple[dict[int, list[float]], dict[str, Any]]:
    from ldp_data.scores.classifier import auc, predict, train_mlp

    keys = C.state_keys(store, o.embedding, o.state_keys)
    labelled = [r for r in recs if r.success is not None]
    n_pos = sum(bool(r.success) for r in labelled)
    if n_pos == 0 or n_pos == len(labelled):
        raise QueryError(
            f"{store.path}: score success-classifier needs episodes of known success of both kinds among the "
            f"selected ones; it has {n_pos} successful and {len(labelled) - n_pos} failed (label some with "
            f"--success, or roll out failures)")
    if min(n_pos, len(labelled) - n_pos) < o.folds:
        raise QueryError(f"{store.path}: score success-classifier: {n_pos} successful and {len(labelled) - n_pos} "
                         f"failed episodes are too few for {o.folds} folds (lower --folds)")
    per_ep = max(8, o.max_rows // max(len(labelled), 1))
    m: C.Moments | None = None
    xs, ys, es = [], [], []
    for rec, s, _ in _state_action(store, labelled, o, False, progress):  # pass 1: training rows
        if s is None or not len(s):
            continue
        if m is None:
            m = C.Moments(s.shape[1])
        m.add(s)
        pick = np.linspace(0, len(s) - 1, min(per_ep, len(s))).round().astype(int)
        xs.append(s[pick])
        ys.append(np.full(len(pick), float(bool(rec.success))))
        es.append(np.full(len(pick), rec.id))
    if m is None:
        raise QueryError(f"{store.path}: score success-classifier: no labelled episode has the state streams")
    tr = C.Transform.fit(m, o.pca)
    x, y, e = tr(np.concatenate(xs)), np.concatenate(ys), np.concatenate(es)
    ids = np.array(sorted(set(e.tolist())))
    rng = np.random.default_rng(o.seed)
    fold_of = dict(zip(rng.permutation(ids).tolist(), (np.arange(len(ids)) % o.folds).tolist(), strict=True))
    fe = np.array([fold_of[int(i)] for i in e])
    nets = [train_mlp(x[fe != f], y[fe != f], epochs=o.epochs, seed=o.seed + f) for f in range(o.folds)]
    out: dict[int, list[float]] = {}
    for rec, s, _ in _state_action(store, recs, o, False, progress):  # pass 2: scores
        if s is None or not len(s):
            continue
        z = tr(s)
        if rec.id in fold_of:
            out[rec.id] = [float(predict(nets[fold_of[rec.id]], z).mean()), 1.0]
        else:
            out[rec.id] = [float(np.mean([predict(n, z).mean() for n in nets])), 0.0]
    cv = [(out[i][0], float(bool(store.episode(i).success))) for i in fold_of if i in out]
    sc, lab = np.array([c[0] for c in cv]), np.array([c[1] for c in cv])
    return out, {"state_keys": keys, "state_dims": tr.dims, "folds": o.folds, "train_episodes": len(ids),
                 "train_rows": int(len(x)), "unknown_success_scored": sum(1 for r in recs if r.success is None
                                                                         and r.id in out),
                 "cv_accuracy": round(float(((sc >= 0.5) == (lab > 0.5)).mean()), 4) if len(cv) else None,
                 "cv_auc": round(auc(sc, lab), 4) if len(cv) else None}


_RUNNERS: dict[str, Callable[..., tuple[dict[int, list[float]], dict[str, Any]]]] = {
    "smoothness": lambda st, recs, o, p: _smoothness_idle(st, recs, "smoothness", o, p),
    "idle": lambda st, recs, o, p: _smoothness_idle(st, recs, "idle", o, p),
    "mi": _mi,
    "success-classifier": _classifier,
}


def check_method(method: str) -> str:
    if method not in METHODS:
        raise ConfigError(f"--method: unknown score method '{method}' (methods: {', '.join(METHODS)})")
    return method


def score_store(store: Store, method: str, where: str | Query | None = None, options: ScoreOptions | None = None,
                *, dry_run: bool = False, progress: C.Progress | None = None,
                on_total: Callable[[int], None] | None = None) -> ScoreResult:
    """Score the episodes ``where`` selects with ``method`` and (unless ``dry_run``) replace the
    method's ``score.*`` columns, recorded in the provenance log."""
    check_method(method)
    o = options or ScoreOptions()
    o.check()
    q = as_query(where)
    recs = store.episodes(q)
    if not recs:
        raise QueryError(f"{store.path}: score {method}: the query '{q.text}' selects no episodes")
    if on_total:
        on_total(len(recs) * (1 if method in ("smoothness", "idle") else 2))
    t0 = time.perf_counter()
    values, stats = _RUNNERS[method](store, recs, o, progress)
    parts = PARTS[method]
    n = store.n_episodes
    columns = {name: np.full(n, np.nan) for name in parts}
    for i, vals in values.items():
        for name, v in zip(parts, vals, strict=True):
            columns[name][i] = v
    main = columns[parts[0]]
    unscorable = sorted(r.id for r in recs if not np.isfinite(main[r.id]))
    for name in parts[1:]:  # a part without its main value is not a score either
        columns[name][~np.isfinite(main)] = np.nan
    res = ScoreResult(method=method, columns=columns, scored=len(recs) - len(unscorable), selected=len(recs),
                      unscorable=unscorable, stats=stats, seconds=time.perf_counter() - t0, dry_run=dry_run)
    if dry_run:
        return res
    args = {"method": method, "where": q.text, "options": {k: v for k, v in vars(o).items()}}
    with store.operation("score", args) as op:
        meta = {"method": method, "where": q.text, "options": args["options"], "provenance": op.index,
                "higher_is_better": True}
        store.write_columns({name: columns[name] for name in parts},
                            {name: {**meta, "part": name} for name in parts})
        op.summary.update({k: v for k, v in res.as_dict().items() if k != "dry_run"})
    return res


def drop_scores(store: Store, method: str) -> list[str]:
    """Remove a method's columns (recorded in the log); returns the names dropped."""
    check_method(method)
    names = [n for n in PARTS[method] if n in store.table.extra]
    if names:
        with store.operation("score", {"method": method, "drop": True}) as op:
            store.write_columns(dict.fromkeys(names))
            op.summary["dropped"] = names
    return names


# -- the study hook -----------------------------------------------------------------------------

def select(store: Store, score: str, rule: str = "top-half", where: str | Query | None = None) -> list[int]:
    """Episode ids chosen by a score: what a study cell takes as its optimal set.

    ``score`` is a column (``score.mi``) or a method (``mi``: its main column). ``rule``:
    ``top-half`` / ``bottom-half``, ``top:N`` / ``bottom:N`` (a count), ``top:P%`` / ``bottom:P%``,
    or a comparison ``OP VALUE`` with VALUE a number or a quantile ``qNN`` (``>= q50``, ``< 0.2``),
    quantiles taken over the scored episodes ``where`` selects. Unscored episodes are never chosen;
    ties break by episode id. Returns the ids sorted ascending.
    """
    col = score_column(store, score)
    recs = [r for r in store.episodes(where) if col in r.scores]
    if not recs:
        raise QueryError(f"{store.path}: no episode selected by '{as_query(where).text}' has a {col}")
    return choose(np.array([r.id for r in recs]), np.array([r.scores[col] for r in recs]), rule)


def score_column(store: Store, score: str) -> str:
    """``score.mi`` for ``mi`` or ``score.mi``; a one-line error when the store has no such column."""
    col = score if score.startswith("score.") else f"score.{score}"
    if col not in store.score_names:
        raise QueryError(f"{store.path}: no score '{col}' (scores: {', '.join(store.score_names) or 'none'}; "
                         f"compute one with ldp-data score)")
    return col


def choose(ids: np.ndarray, vals: np.ndarray, rule: str) -> list[int]:
    """The ids a score ``rule`` picks among scored episodes ``ids`` with values ``vals`` (higher is
    better; see :func:`select` for the rules); sorted ascending, ties broken by id."""
    import re

    rule = rule.strip()
    m = re.fullmatch(r"(top|bottom)(?:-half|:(\d+(?:\.\d+)?)(%?))", rule)
    if m:
        if m.group(2) is None:
            count = len(ids) // 2 if m.group(1) == "top" else len(ids) - len(ids) // 2
            count = max(count, 1)
        elif m.group(3):
            pct = float(m.group(2))
            if not 0 < pct <= 100:
                raise ConfigError(f"score rule '{rule}': the share must be in (0, 100]%")
            count = max(1, int(round(pct / 100 * len(ids))))
        else:
            count = int(float(m.group(2)))
        order = np.lexsort((ids, -vals if m.group(1) == "top" else vals))
        return sorted(ids[order[:count]].tolist())
    m = re.fullmatch(r"(<=|>=|<|>|==|=)\s*(\S+)", rule)
    if not m:
        raise ConfigError(f"score rule '{rule}': expected top-half, bottom-half, top:N, top:P%, bottom:..., "
                          f"or OP VALUE (e.g. '>= q50', '< 0.2')")
    thr = threshold(m.group(2), vals, rule)
    ops = {"<": np.less, "<=": np.less_equal, ">": np.greater, ">=": np.greater_equal, "=": np.equal, "==": np.equal}
    return sorted(ids[ops[m.group(1)](vals, thr)].tolist())


def label_optimal_from_score(store: Store, score: str, rule: str = "top-half", where: str | Query | None = None,
                             *, dry_run: bool = False) -> dict[str, Any]:
    """Set ``optimal`` from a score: true for the episodes :func:`select` picks, false for the
    other scored episodes ``where`` selects (unscored ones keep their flag), through ``label``
    (recorded in the provenance log when it changes something).
    Returns ``{"optimal": ids, "suboptimal": ids, "changed": n, "dry_run": ...}``."""
    from ldp_data.curation import LabelChange, label

    chosen = set(select(store, score, rule, where))
    col = score if score.startswith("score.") else f"score.{score}"
    base = as_query(where)
    others = {r.id for r in store.episodes(base) if col in r.scores} - chosen
    text = f"{col} {rule}" + (f" within ({base.text})" if base.text else "")
    res_t = label(store, Query(text=text, predicates=(lambda r: r.id in chosen,)), LabelChange(optimal=True),
                  dry_run=dry_run)
    res_f = label(store, Query(text=f"not ({text})", predicates=(lambda r: r.id in others,)),
                  LabelChange(optimal=False), dry_run=dry_run)
    return {"optimal": sorted(chosen), "suboptimal": sorted(others), "changed": res_t.changed + res_f.changed,
            "dry_run": dry_run}


def threshold(text: str, values: np.ndarray, clause: str) -> float:
    """A number, or ``qNN`` (the NN-th percentile of ``values``)."""
    import re

    m = re.fullmatch(r"q(\d+(?:\.\d+)?)", text)
    if m:
        p = float(m.group(1))
        if not 0 <= p <= 100:
            raise QueryError(f"'{clause}': quantile {text} outside q0..q100")
        if not len(values):
            return float("nan")
        return float(np.quantile(values, p / 100))
    try:
        return float(text)
    except ValueError:
        raise QueryError(f"'{clause}': expected a number or a quantile like q25, got '{text}'") from None
