"""Ground truth for the episode scores: scripted Lift rollouts with graded defects.

    python bench/bench_scores.py generate OUT_DIR [--per-level 20] [--levels 5]
    python bench/bench_scores.py evaluate OUT_DIR [--json FILE]
    python bench/bench_scores.py mh OUT_DIR [--demos 30]
    python bench/bench_scores.py scale OUT_DIR [--episodes 250,1000]

``generate`` writes two state-only stores (no cameras) with the scripted Lift expert
(``--policy scripted-noisy`` with only the action noise, or only the pauses, switched on):

* ``noise.zarr`` — action-noise std 0, 0.1, 0.2, 0.3, 0.45 (level 0..4), ``--per-level``
  attempts each, every attempt kept (successes and failures), tag ``level:K``;
* ``pause.zarr`` — no noise; idle head of 0/5/10/20/30 steps plus random pauses (chance per
  step 0/0.01/0.02/0.03/0.05, 8 steps each), tag ``level:K``.

``evaluate`` scores both stores with every method and prints, per store and score column,
Spearman's rank correlation with the level (a quality score, higher = better, should fall as
the level rises: rho < 0) and how well it separates the cleanest level from the two worst
(AUC; the accuracy of calling the highest-scored n_clean episodes clean; the best single
threshold's accuracy, which is fitted on the same episodes and so optimistic).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

NOISE = [0.0, 0.1, 0.2, 0.3, 0.45]
PAUSE = [(0, 0.0), (5, 0.01), (10, 0.02), (20, 0.03), (30, 0.05)]
PAUSE_STEPS = 8
HORIZON = 200


def generate(out: Path, per_level: int, levels: int) -> None:
    from ldp_data.sim.experts import Perturbation
    from ldp_data.sim.rollout import RolloutOptions, run_rollouts
    from ldp_data.store import Store

    out.mkdir(parents=True, exist_ok=True)
    for name, perts in (
        ("noise", [Perturbation(action_noise_std=s) for s in NOISE[:levels]]),
        ("pause", [Perturbation(idle_head=h, pause_prob=p, pause_steps=PAUSE_STEPS) for h, p in PAUSE[:levels]]),
    ):
        path = out / f"{name}.zarr"
        t0 = time.perf_counter()
        with Store.open_or_create(path, command="rollout") as st:
            for level, pert in enumerate(perts):
                opts = RolloutOptions(env="Lift", policy="scripted-noisy", episodes=per_level, horizon=HORIZON,
                                      seed=1000 * (level + 1) + (0 if name == "noise" else 500), keep="all",
                                      perturbation=pert, tags=(f"level:{level}", f"gt:{name}"))
                s = run_rollouts(opts, store=st)
                print(f"{name} level {level}: {s.attempts} attempts, {s.successes} succeeded, {s.steps} steps, "
                      f"{s.seconds:.0f} s", flush=True)
            print(f"{path.name}: {st.n_episodes} episodes, {st.n_steps} steps in {time.perf_counter() - t0:.0f} s",
                  flush=True)


def _levels(st) -> dict[int, int]:
    out = {}
    for r in st.episodes():
        lv = [t for t in r.tags if t.startswith("level:")]
        if lv:
            out[r.id] = int(lv[0].split(":")[1])
    return out


def separation(values, labels) -> tuple[float, float, float]:
    """How well ``values`` tell label 0 (the cleanest level) from 1 (the two worst):
    ``(auc, split_acc, best_acc)``. ``auc``: chance that a clean episode scores above a bad one
    (0.5 = no separation; below 0.5 = the score runs the other way). ``split_acc``: call the
    ``n_clean`` highest-scored episodes clean (no threshold fitted). ``best_acc``: the best
    single threshold either way (fitted on these same episodes: optimistic)."""
    import numpy as np
    from scipy.stats import rankdata

    v = np.asarray(values, dtype=float)
    y = np.asarray(labels, dtype=int)
    clean = y == 0
    n1, n0 = int(clean.sum()), int((~clean).sum())
    r = rankdata(v)
    auc = float((r[clean].sum() - n1 * (n1 + 1) / 2) / (n1 * n0))
    tie = np.random.default_rng(0).random(len(v))  # ties in random order, not in episode (= level) order
    order = np.lexsort((tie, -v))
    pred = np.zeros(len(v), dtype=bool)
    pred[order[:n1]] = True
    split = float((pred == clean).mean())
    best = 0.0
    for t in np.unique(v):
        acc = float(((v > t) == clean).mean())
        best = max(best, acc, 1 - acc)
    return auc, split, best


def evaluate(out: Path, json_path: Path | None) -> None:
    import numpy as np
    from scipy.stats import spearmanr

    from ldp_data.scores import METHODS, score_store
    from ldp_data.store import Store

    results = []
    for name in ("noise", "pause"):
        path = out / f"{name}.zarr"
        for method in METHODS:
            t0 = time.perf_counter()
            with Store.open(path, mode="a", command="score") as st:
                try:
                    res = score_store(st, method)
                except Exception as exc:  # report a method that cannot run here, do not hide it
                    print(f"{name} {method}: {type(exc).__name__}: {exc}")
                    continue
            dt = time.perf_counter() - t0
            with Store.open(path) as st:
                levels = _levels(st)
                recs = st.episodes()
                cols = sorted({k for r in recs for k in r.scores if k.startswith(f"score.{method}")})
                for col in cols:
                    ids = [r.id for r in recs if r.id in levels and np.isfinite(r.scores.get(col, np.nan))]
                    v = np.array([st.episode(i).scores[col] for i in ids])
                    lv = np.array([levels[i] for i in ids])
                    rho = float(spearmanr(v, lv).statistic) if len(set(v.tolist())) > 1 else float("nan")
                    top = max(lv)
                    sel = (lv == 0) | (lv >= top - 1)
                    auc, split, best = separation(v[sel], (lv[sel] >= top - 1).astype(int))
                    row = {"store": name, "score": col, "episodes": len(ids), "spearman_vs_level": round(rho, 3),
                           "auc_clean_vs_worst2": round(auc, 3), "acc_split": round(split, 3),
                           "acc_best_threshold": round(best, 3), "seconds": round(dt, 1), "scored": res.scored,
                           "stats": res.stats}
                    results.append(row)
                    print(f"{name:5} {col:30} n={len(ids):3}  rho {rho:+.3f}  clean vs worst two: AUC {auc:.3f}, "
                          f"split acc {split:.3f}, best-threshold acc {best:.3f}   ({dt:.1f} s)", flush=True)
    if json_path:
        json_path.write_text(json.dumps(results, indent=2))


def mh(out: Path, demos: int) -> None:
    """The quickstart's MH-style store (better / okay / worse operators), every method scored, and
    the agreement of each score with the operator label (Spearman with worse=0 < okay=1 < better=2)."""
    import subprocess

    import numpy as np
    from scipy.stats import spearmanr

    from ldp_data.scores import METHODS, PARTS, score_store
    from ldp_data.store import Store

    work = out / "quickstart"
    subprocess.run([sys.executable, "-m", "ldp_data", "quickstart", str(work), "--demos", str(demos), "--json"],
                   check=True, capture_output=True, cwd=ROOT)
    path = work / "store.zarr"
    rank = {"worse": 0, "okay": 1, "better": 2}
    for method in METHODS:
        with Store.open(path, mode="a", command="score") as st:
            try:
                res = score_store(st, method)
            except Exception as exc:
                print(f"mh {method}: {type(exc).__name__}: {exc}")
                continue
            col = PARTS[method][0]
            recs = [r for r in st.episodes() if r.quality in rank and col in r.scores]
            v = np.array([r.scores[col] for r in recs])
            q = np.array([rank[r.quality] for r in recs])
            rho = float(spearmanr(v, q).statistic) if len(set(v.tolist())) > 1 else float("nan")
            med = {k: round(float(np.median(v[q == i])), 4) for k, i in rank.items() if (q == i).any()}
            extra = {k: res.stats[k] for k in ("cv_accuracy", "cv_auc") if k in res.stats}
            print(f"mh {col:26} n={len(recs)}  Spearman with operator rank {rho:+.3f}  medians {med} {extra}",
                  flush=True)


def scale(out: Path, sizes: list[int]) -> None:
    """Time ``ldp-data score`` (a fresh process per run) on synthetic state-only stores of each
    size and report the process's peak RSS: the time should grow with the store, memory not."""
    import subprocess

    from ldp_data.testing.reach import write_reach_store

    levels = [{"noise": 0.0}, {"noise": 0.3, "pauses": 2}, {"noise": 0.6, "head": 10},
              {"noise": 1.0, "tail": 10, "success": False}]
    probe = ("import resource, sys\n"
             "from ldp_data.cli import main\n"
             "sys.argv = ['ldp-data'] + sys.argv[1:]\n"
             "try:\n    main()\n"
             "finally:\n    print('maxrss_kb', resource.getrusage(resource.RUSAGE_SELF).ru_maxrss, file=sys.stderr)\n")
    for n in sizes:
        path = out / f"reach_{n}.zarr"
        if not path.exists():
            t0 = time.perf_counter()
            write_reach_store(path, levels, n // len(levels), length=150)
            print(f"built {path.name} in {time.perf_counter() - t0:.0f} s", flush=True)
        from ldp_data.store import Store

        with Store.open(path) as st:
            print(f"{path.name}: {st.n_episodes} episodes, {st.n_steps} steps", flush=True)
        for method in ("smoothness", "idle", "mi", "success-classifier"):
            t0 = time.perf_counter()
            proc = subprocess.run([sys.executable, "-c", probe, "score", str(path), "--method", method, "--json"],
                                  capture_output=True, text=True, cwd=ROOT)
            wall = time.perf_counter() - t0
            rss = [ln.split()[1] for ln in proc.stderr.splitlines() if ln.startswith("maxrss_kb")]
            if proc.returncode:
                print(f"{n} episodes {method}: failed: {proc.stderr.strip().splitlines()[-2:]}")
                continue
            d = json.loads(proc.stdout)
            print(f"{n:5} episodes  {method:18} {wall:6.1f} s wall (scoring {d['seconds']:.1f} s)  "
                  f"peak RSS {int(rss[0]) / 1024:.0f} MB  scored {d['scored']}", flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("what", nargs="?", choices=["generate", "evaluate", "mh", "scale"])
    ap.add_argument("out", type=Path, nargs="?")
    ap.add_argument("--smoke", action="store_true", help="seconds: `scale` on a 20-episode store in a temp dir")
    ap.add_argument("--per-level", type=int, default=20)
    ap.add_argument("--levels", type=int, default=5)
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--demos", type=int, default=30)
    ap.add_argument("--episodes", default="250,1000")
    a = ap.parse_args()
    if a.smoke:
        import tempfile

        with tempfile.TemporaryDirectory(prefix="bench-scores-") as tmp:
            scale(Path(tmp), [20])
        return
    if a.what is None or a.out is None:
        ap.error("give WHAT and OUT (or --smoke)")
    if a.what == "generate":
        generate(a.out, a.per_level, a.levels)
    elif a.what == "evaluate":
        evaluate(a.out, a.json)
    elif a.what == "mh":
        mh(a.out, a.demos)
    else:
        scale(a.out, [int(x) for x in a.episodes.split(",")])


if __name__ == "__main__":
    main()
