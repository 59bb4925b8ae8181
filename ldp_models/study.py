"""``ldp-data study STUDY.yaml``: what each kind of data buys, as one command.

A study file names a store (and, optionally, how to build it in simulation: scripted expert
demos, failed rollouts), the paper-protocol split, the recipe variants, the training seeds and
the evaluation protocol. :func:`run_study` trains every *cell* (variant × seed), evaluates each
cell with every listed sampler on the same fixed episode seeds (paired across variants; never
seeds a training episode was recorded with), and writes ``study.json``, ``study.md`` and
``study.png`` (success with 95 % Wilson intervals), plus the held-out planner / IDM errors of
each cell beside the "repeat the current state" baseline.

Resumable: a cell whose ``cell.json`` exists is skipped; a half-trained cell resumes from its
checkpoints. ``cells`` runs a subset; ``quick`` shrinks training and evaluation (into
``<out>-quick``) for a smoke test. Everything is seeded, so the same study twice gives the
same table.
"""

from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from ldp_data.errors import ConfigError, QueryError
from ldp_data.studies import QUICK, Study, Variant, cell_id, select_cells

__all__ = ["QUICK", "Study", "cell_id", "run_study", "select_cells", "summarise"]


def _cell_recipe(study: Study, variant: Variant, seed: int, quick: bool) -> Any:
    from ldp_data.recipes import Recipe

    over: dict[str, Any] = {**study.sets, **variant.sets, "store": study.store, "split": study.split.name,
                            "train.seed": seed}
    if study.eval.env:
        over["eval.env"] = study.eval.env
    if study.eval.horizon:
        over["eval.horizon"] = study.eval.horizon
    if quick:
        over.update(QUICK)
    try:
        return Recipe.load(variant.recipe, over)
    except ConfigError as exc:
        raise ConfigError(f"variants.{variant.name}.recipe: {exc}") from None


# -- building the store ---------------------------------------------------------------------------

ProgressFn = Callable[[str], None]


def build_store(study: Study, log: ProgressFn) -> None:
    """Roll out the study's ``build`` section into a new store (experts, then failures)."""
    from ldp_data.sim.rollout import RolloutOptions, run_rollouts
    from ldp_data.store import Store

    b = study.build
    assert b is not None
    with Store.open_or_create(study.store, command=f"study {study.name}: build") as st:
        for part in b.parts:
            label = part.name
            log(f"build: {label}: {part.count} {part.keep} of {part.policy} in {b.env}")
            opts = RolloutOptions(env=b.env, policy=part.policy, horizon=b.horizon, seed=part.seed, keep=part.keep,
                                  until_kept=part.count, tags=(f"study:{label}",))
            s = run_rollouts(opts, store=st, workers=b.workers)
            if s.kept < part.count:
                raise ConfigError(f"build.parts.{label}: only {s.kept} of {part.count} {part.keep} kept in "
                                  f"{s.attempts} attempts")
    if b.short_dp:
        _short_dp_failures(study, log)


def _short_dp_failures(study: Study, log: ProgressFn) -> None:
    """Train a DP for ``short_dp.steps`` on the experts, then keep its failed rollouts."""
    from ldp_data.curation import split_paper
    from ldp_data.recipes import Recipe
    from ldp_data.sim.rollout import RolloutOptions, run_rollouts
    from ldp_data.store import Store
    from ldp_models.training.pipeline import train

    b = study.build
    assert b is not None and b.short_dp is not None
    sd = b.short_dp
    with Store.open(study.store, mode="a", command=f"study {study.name}: short-DP split") as st:
        split_paper(st, "short_dp", expert=study.split.expert, pick="first")
    r = Recipe.load(sd.recipe, {"store": study.store, "split": "short_dp", "train.steps": sd.steps,
                                "train.warmup_steps": sd.warmup_steps, "train.checkpoint_every": sd.steps})
    run = Path(study.out or f"runs/study-{study.name}") / "short_dp"
    log(f"build: short DP: {sd.steps} steps on {study.split.expert} experts")
    train(r, run, device="cpu")
    log(f"build: short DP: rolling out until {sd.count} failures")
    opts = RolloutOptions(env=b.env, policy=f"run:{run.resolve()}", horizon=b.horizon, seed=sd.seed, keep="failures",
                          until_kept=sd.count, tags=("study:short_dp",))
    with Store.open(study.store, mode="a", command=f"study {study.name}: short-DP failures") as st:
        run_rollouts(opts, store=st, workers=b.workers)


def ensure_split(study: Study) -> dict[str, int]:
    """Make the study's split if the store lacks it; check its counts if it has it."""
    from ldp_data.curation import LabelChange, label, split_paper
    from ldp_data.store import Store

    sp = study.split
    want = {"expert": sp.expert, "action_free": sp.action_free, "suboptimal": sp.suboptimal, "val": sp.val}
    with Store.open(study.store) as st:
        have: dict[str, int] = {}
        for r in st.episodes():
            part = r.splits.get(sp.name)
            if part:
                have[part] = have.get(part, 0) + 1
    if have:
        diff = {k: (have.get(k, 0), n) for k, n in want.items() if have.get(k, 0) != n}
        if diff:
            raise ConfigError("split: the store's split '{}' has {} where the study asks for {} (use another "
                              "split.name)".format(sp.name, ", ".join(f"{k} {h}" for k, (h, _) in diff.items()),
                                                   ", ".join(f"{k} {n}" for k, (_, n) in diff.items())))
        return have
    try:
        with Store.open(study.store, mode="a", command=f"study {study.name}: split") as st:
            res = split_paper(st, sp.name, expert=sp.expert, action_free=sp.action_free, suboptimal=sp.suboptimal,
                              val=sp.val, seed=sp.seed, pick=sp.pick)
            if sp.strip_action_free and res.parts.get("action_free"):
                label(st, f"split:{sp.name}=action_free", LabelChange(strip_actions=True))
    except (ConfigError, QueryError) as exc:
        raise ConfigError(f"split: {exc}") from None
    return res.counts()


def check_eval_seeds(study: Study, env_name: str) -> None:
    """The eval episodes must be initial states no stored episode of this env was recorded from."""
    from ldp_models.evaluation import stored_rollout_seeds

    clash = stored_rollout_seeds(study.store, env_name, range(study.eval.seed, study.eval.seed + study.eval.episodes))
    if clash:
        raise ConfigError(f"eval.seed: episodes {clash[0]}..{clash[-1]} of the store were recorded from eval "
                          f"seeds ({len(clash)} clash); move eval.seed past every training seed")


# -- running --------------------------------------------------------------------------------------

def _claim(path: Path) -> Path | None:
    """Take a cell for this process (``O_EXCL`` lock file holding the pid); None when a live
    process holds it. A lock left by a killed process is taken over."""
    for _ in range(2):
        try:
            fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
        except FileExistsError:
            try:
                pid = int(path.read_text().strip() or "0")
            except (OSError, ValueError):
                pid = 0
            if pid and pid != os.getpid() and _alive(pid):
                return None
            path.unlink(missing_ok=True)
            continue
        with os.fdopen(fd, "w") as f:
            f.write(str(os.getpid()))
        return path
    return None


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _write_json(path: Path, obj: Any) -> None:
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(obj, indent=1))
    os.replace(tmp, path)


def run_study(study: Study, *, cells: str | None = None, quick: bool = False, out: str | Path | None = None,
              log: ProgressFn | None = None, on_cell: Callable[[int, int, str, float | None], None] | None = None,
              device: str = "cpu") -> dict[str, Any]:
    """Run (or resume) the study; returns the content of ``study.json``."""
    from ldp_data.recipes import resolve
    from ldp_data.store import Store
    from ldp_models.evaluation import SamplerChoice, evaluate_batched
    from ldp_models.training.pipeline import train

    say = log or (lambda msg: None)
    out_dir = Path(out or study.out or f"runs/study-{study.name}")
    if quick:
        out_dir = out_dir.with_name(out_dir.name + "-quick")
    chosen = select_cells(study, cells)
    if not Path(study.store).exists():
        if study.build is None:
            raise ConfigError(f"store: {study.store} does not exist and the study has no build section")
        build_store(study, say)
    split_counts = ensure_split(study)
    scores = ensure_scores(study, say)
    # every recipe against the store, before anything trains
    recipes = {}
    labels: dict[tuple[str, int], dict[str, int]] = {}
    with Store.open(study.store) as st:
        for v, seed in chosen:
            r = _cell_recipe(study, v, seed, quick)
            try:
                labels[(v.name, seed)] = _idm_labels(resolve(r, st), st)
            except ConfigError as exc:
                raise ConfigError(f"variants.{v.name}: {exc}") from None
            if not r.eval.env:
                raise ConfigError(f"variants.{v.name}: the recipe names no eval.env (set eval.env in the study)")
            recipes[(v.name, seed)] = r
    env_name = next(iter(recipes.values())).eval.env
    check_eval_seeds(study, env_name)
    episodes = 3 if quick else study.eval.episodes
    eval_seeds = list(range(study.eval.seed, study.eval.seed + episodes))
    samplers = study.eval.samplers
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "study.yaml").write_text(yaml.safe_dump(study.model_dump(mode="json"), sort_keys=False))
    t_study = time.perf_counter()
    durations: list[float] = []
    for k, (v, seed) in enumerate(chosen):
        cid = cell_id(v.name, seed)
        cdir = out_dir / "cells" / v.name / f"seed{seed}"
        if (cdir / "cell.json").exists():
            say(f"cell {k + 1}/{len(chosen)} {cid}: done before, skipped")
            continue
        cdir.mkdir(parents=True, exist_ok=True)
        lock = _claim(cdir / "cell.lock")
        if lock is None:
            say(f"cell {k + 1}/{len(chosen)} {cid}: running in another process, skipped")
            continue
        eta = (float(np.mean(durations)) * (len(chosen) - k)) if durations else None
        if on_cell:
            on_cell(k, len(chosen), cid, eta)
        say(f"cell {k + 1}/{len(chosen)} {cid}: training")
        t0 = time.perf_counter()
        r = recipes[(v.name, seed)]
        res = train(r, cdir / "run", device=device)
        train_s = time.perf_counter() - t0
        evals = {}
        for sp in samplers:
            f = cdir / f"eval_{sp.label}.json"
            if f.exists():
                evals[sp.label] = json.loads(f.read_text())
                continue
            say(f"cell {k + 1}/{len(chosen)} {cid}: eval {sp.label} on {len(eval_seeds)} episodes")
            er = evaluate_batched(cdir / "run", seeds=eval_seeds, horizon=r.eval.horizon if not quick else 30,
                                  sampler=SamplerChoice(sp.sampler, sp.steps, sp.eta),
                                  parallel=min(study.eval.parallel, len(eval_seeds)),
                                  sample_seed=study.eval.sample_seed)
            d = er.as_dict()
            _write_json(f, d)
            evals[sp.label] = d
        metrics = json.loads((cdir / "run" / "metrics.json").read_text())
        cell = {"variant": v.name, "seed": seed, "recipe": r.name, "method": r.method, "counts": res.counts,
                "idm_labels": labels[(v.name, seed)], "idm_optimal_from": (r.idm.optimal_from.model_dump()
                                                                          if r.idm.optimal_from else None),
                "metrics": metrics, "train_s": round(train_s, 1), "seconds": round(time.perf_counter() - t0, 1),
                "evals": {lab: {kk: e[kk] for kk in ("episodes", "successes", "success_rate", "ci95", "seconds",
                                                     "steps_to_success")} | {"per_episode": e["per_episode"]}
                          for lab, e in evals.items()}}
        _write_json(cdir / "cell.json", cell)
        lock.unlink(missing_ok=True)
        durations.append(time.perf_counter() - t0)
    summary = summarise(study, out_dir, split_counts, eval_seeds, quick)
    summary["scores"] = scores
    summary["wall_s_this_run"] = round(time.perf_counter() - t_study, 1)
    _write_json(out_dir / "study.json", summary)
    (out_dir / "study.md").write_text(markdown_table(summary))
    plot(summary, out_dir / "study.png")
    return summary


def ensure_scores(study: Study, log: ProgressFn) -> dict[str, Any]:
    """Compute each of the study's ``scores`` the store lacks; return what the columns record."""
    import dataclasses

    from ldp_data.scores import PARTS, ScoreOptions, check_method, score_store
    from ldp_data.store import Store

    out: dict[str, Any] = {}
    for k, sc in enumerate(study.scores):
        method = check_method(sc.method)
        known = {f.name for f in dataclasses.fields(ScoreOptions)}
        bad = sorted(set(sc.options) - known)
        if bad:
            raise ConfigError(f"scores.{k}.options: unknown option '{bad[0]}' (options: {', '.join(sorted(known))})")
        col = PARTS[method][0]
        with Store.open(study.store) as st:
            have = col in st.score_names
            info = st.column_info(col) if have else None
        if have and info is not None and (info.get("where") != sc.where or any(
                info.get("options", {}).get(key) != val for key, val in sc.options.items())):
            raise ConfigError(f"scores.{k}: the store's {col} was computed with where '{info.get('where')}' and "
                              f"options {info.get('options')}, not as the study asks (drop it with "
                              f"ldp-data score --drop, or use another store)")
        if not have:
            log(f"score: {method} on '{sc.where}'")
            given = dict(sc.options)
            if "state_keys" in given:  # YAML gives a list; the option is a tuple
                given["state_keys"] = tuple(given["state_keys"])
            opts = ScoreOptions(**given)
            with Store.open(study.store, mode="a", command=f"study {study.name}: score") as st:
                score_store(st, method, sc.where, opts)
                info = st.column_info(col)
        out[col] = {"where": sc.where, "options": (info or {}).get("options", {})}
    return out


def _idm_labels(data: Any, store: Any) -> dict[str, int]:
    """How the IDM's optimal half agrees with the episodes' own ``optimal`` flags."""
    flags = {r.id: r.optimal for r in store.episodes()}
    return {"idm_optimal": len(data.idm_optimal), "idm_suboptimal": len(data.idm_suboptimal),
            "idm_optimal_flagged_optimal": sum(flags[i] is True for i in data.idm_optimal),
            "idm_suboptimal_flagged_optimal": sum(flags[i] is True for i in data.idm_suboptimal)}


# -- summary ----------------------------------------------------------------------------------------

def _wilson(k: int, n: int) -> tuple[float, float]:
    from ldp_models.evaluation import wilson

    return wilson(k, n)


def summarise(study: Study, out_dir: Path, split_counts: dict[str, int], eval_seeds: list[int],
              quick: bool) -> dict[str, Any]:
    """Pool every finished cell into one row per (variant, sampler)."""
    cells = []
    for v in study.variants:
        for seed in study.seeds:
            f = out_dir / "cells" / v.name / f"seed{seed}" / "cell.json"
            if f.exists():
                cells.append(json.loads(f.read_text()))
    rows = []
    for v in study.variants:
        mine = [c for c in cells if c["variant"] == v.name]
        if not mine:
            continue
        for sp in study.eval.samplers:
            ev = [c["evals"][sp.label] for c in mine if sp.label in c["evals"]]
            if not ev:
                continue
            k = sum(e["successes"] for e in ev)
            n = sum(e["episodes"] for e in ev)
            rates = [e["success_rate"] for e in ev]

            def mean_metric(key: str, cs: list[dict[str, Any]] = mine) -> float | None:
                vals = [c["metrics"][key] for c in cs if key in c["metrics"]]
                return float(np.mean(vals)) if vals else None

            rows.append({
                "variant": v.name, "sampler": sp.label, "cost": sp.cost, "seeds": [c["seed"] for c in mine],
                "successes": k, "episodes": n, "success_rate": round(k / n, 4) if n else None,
                "ci95": [round(x, 4) for x in _wilson(k, n)],
                "per_seed": [round(r, 4) for r in rates],
                "mean_over_seeds": round(float(np.mean(rates)), 4),
                "std_over_seeds": round(float(np.std(rates)), 4),
                "eval_seconds": round(sum(e["seconds"] for e in ev), 1),
                "planner_forecast_mse": mean_metric("planner_forecast_mse"),
                "planner_repeat_mse": mean_metric("planner_repeat_mse"),
                "idm_action_mse": mean_metric("idm_action_mse"),
                "train_s": round(float(np.mean([c["train_s"] for c in mine])), 1),
                "idm_optimal_from": mine[0].get("idm_optimal_from"), "idm_labels": mine[0].get("idm_labels"),
            })
    return {"study": study.name, "quick": quick, "store": Path(study.store).name, "split": split_counts,
            "eval": {"env": study.eval.env, "episodes": len(eval_seeds), "seeds": [eval_seeds[0], eval_seeds[-1]],
                     "horizon": study.eval.horizon, "samplers": [s.label for s in study.eval.samplers]},
            "cells_done": len(cells), "cells_total": len(study.variants) * len(study.seeds),
            "wall_s_cells": round(sum(c["seconds"] for c in cells), 1),
            "rows": rows, "recommended_sampler": recommend_sampler(study, rows)}


def recommend_sampler(study: Study, rows: list[dict[str, Any]]) -> dict[str, Any] | None:
    """The cheapest sampler whose pooled success lies inside DDPM-100's 95 % interval for every
    variant (None when the study has no DDPM-100 reference)."""
    ref = {r["variant"]: r for r in rows if r["sampler"] == "ddpm100"}
    if not ref:
        return None
    ok = []
    for sp in sorted(study.eval.samplers, key=lambda s: s.cost):
        mine = [r for r in rows if r["sampler"] == sp.label and r["variant"] in ref]
        if mine and all(ref[r["variant"]]["ci95"][0] <= r["success_rate"] <= ref[r["variant"]]["ci95"][1]
                        for r in mine):
            ok.append(sp.label)
    best = next(iter(ok), None)
    return {"sampler": best, "within_ddpm100_ci": ok}


def _fmt(x: float | None) -> str:
    return "—" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.3f}"


def markdown_table(summary: dict[str, Any]) -> str:
    ev = summary["eval"]
    lines = [f"# Study {summary['study']}{' (quick)' if summary['quick'] else ''}", "",
             f"Store `{summary['store']}`, split {', '.join(f'{k} {v}' for k, v in summary['split'].items())}; "
             f"{ev['episodes']} eval episodes per cell (env seeds {ev['seeds'][0]}–{ev['seeds'][1]}, the same for "
             f"every cell), cells done {summary['cells_done']}/{summary['cells_total']}.", "",
             "| variant | sampler | success (seeds pooled) | 95 % CI | per seed | planner forecast MSE | repeat-state MSE | IDM action MSE | train s |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in summary["rows"]:
        lo, hi = r["ci95"]
        lines.append(f"| {r['variant']} | {r['sampler']} | {r['successes']}/{r['episodes']} ({100 * r['success_rate']:.0f} %) "
                     f"| {100 * lo:.0f}–{100 * hi:.0f} % | {', '.join(f'{100 * x:.0f}' for x in r['per_seed'])} "
                     f"| {_fmt(r['planner_forecast_mse'])} | {_fmt(r['planner_repeat_mse'])} | {_fmt(r['idm_action_mse'])} "
                     f"| {r['train_s']:.0f} |")
    rec = summary.get("recommended_sampler")
    if rec:
        lines += ["", f"Cheapest sampler inside DDPM-100's 95 % interval for every variant: "
                      f"**{rec['sampler'] or 'none'}** (inside: {', '.join(rec['within_ddpm100_ci']) or 'none'})."]
    seen = set()
    for r in summary["rows"]:
        lab, frm = r.get("idm_labels"), r.get("idm_optimal_from")
        if frm and lab and r["variant"] not in seen:
            seen.add(r["variant"])
            lines += ["", f"{r['variant']}: the IDM's optimal half is `{frm['score']}` {frm['rule']} within its "
                          f"selection — {lab['idm_optimal']} episodes, {lab['idm_optimal_flagged_optimal']} of them "
                          f"flagged optimal by success; its suboptimal half {lab['idm_suboptimal']} episodes, "
                          f"{lab['idm_suboptimal_flagged_optimal']} flagged optimal."]
    lines += ["", f"Wall time of the finished cells: {summary['wall_s_cells'] / 60:.1f} min."]
    return "\n".join(lines) + "\n"


def plot(summary: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = summary["rows"]
    variants = list(dict.fromkeys(r["variant"] for r in rows))
    samplers = list(dict.fromkeys(r["sampler"] for r in rows))
    fig, ax = plt.subplots(figsize=(max(5, 1.4 * len(variants) + 2), 3.6), dpi=120)
    width = 0.8 / max(1, len(samplers))
    for j, s in enumerate(samplers):
        xs, ys, lo, hi = [], [], [], []
        for i, v in enumerate(variants):
            r = next((r for r in rows if r["variant"] == v and r["sampler"] == s), None)
            if r is None:
                continue
            xs.append(i + (j - (len(samplers) - 1) / 2) * width)
            ys.append(r["success_rate"])
            lo.append(r["success_rate"] - r["ci95"][0])
            hi.append(r["ci95"][1] - r["success_rate"])
        ax.bar(xs, ys, width=width * 0.95, yerr=[lo, hi], capsize=3, label=s)
    ax.set_xticks(range(len(variants)), variants, rotation=20, ha="right")
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("success rate (95 % Wilson CI)")
    ax.set_title(f"{summary['study']}: {summary['eval']['episodes']} episodes per cell, seeds pooled")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
