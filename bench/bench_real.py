"""Store reads on REAL rendered robosuite frames, each against its peer in the same run.

    .venv/bin/python bench/bench_real.py                       # renders 60 Lift rollouts into bench/out/
    .venv/bin/python bench/bench_real.py --source lift.hdf5    # any robomimic-format HDF5 with images
    .venv/bin/python bench/bench_real.py --baseline-tree ../ldp-data-old   # also an older checkout, interleaved
    .venv/bin/python bench/bench_real.py --smoke               # seconds: checks the script runs

Without ``--source`` the frames are rendered by the project's own rollout code (scripted-noisy
Lift, 84x84, cameras agentview + robot0_eye_in_hand, horizon 150), which needs robosuite and a
MuJoCo GL backend (``MUJOCO_GL=egl``). A second size, three times larger, is made by copying the
demos of the first (real frames, more of them). Each file is ingested into a store at the
default settings; then, in fresh processes and alternating their order over ``--reps``
repetitions, each of these reads for as long as ``--seconds``:

* random single step (both cameras + every low-dim observation + action): ``Store.read_batch``
  of one step (per-stream ``read_frame`` where the tree has no ``read_batch``) vs robomimic's
  ``SequenceDataset`` uncached (``hdf5_cache_mode=None``, ``seq_length=1``);
* random steps in batches of 64 (``read_batch``, the samplers' path), steps/s vs the same peer;
* random 9-step window with both cameras (``Store.read_steps``) vs robomimic uncached
  (``seq_length=9``) and vs LeRobot image mode (``LeRobotDataset`` with ``delta_timestamps`` over
  the dataset ``export lerobot`` writes; base size only: its PNG export is slow);
* ``read_steps(ep, t, t+1)`` vs one ``read_frame`` per stream, inside ldp-data (the single-step
  calls of one process run in alternating blocks over the same steps).

Every figure is printed, then the median over repetitions of the per-repetition ratio.
robomimic is installed for the benchmark only:

    .venv/bin/pip install --no-deps --target bench/.deps robomimic==0.3.0 tqdm termcolor

LeRobot is used when it imports in this interpreter, or through ``--lerobot-python`` (an
interpreter of a separate environment that has it: it pins its own torch); otherwise the output
says it was not measured.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
OUT = HERE / "out"
CAMERAS = ("agentview", "robot0_eye_in_hand")
WINDOW = 9
BATCH = 64


# -- inputs ---------------------------------------------------------------------------------------
def render(path: Path, episodes: int, horizon: int, seed: int) -> None:
    """Real frames from the project's rollout code (robosuite, offscreen rendering)."""
    tmp = path.with_name(path.name + ".partial")
    env = dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"), PYTHONPATH=str(ROOT))
    cmd = [sys.executable, "-m", "ldp_data", "rollout", "--env", "Lift", "--policy", "scripted-noisy",
           "--episodes", str(episodes), "--horizon", str(horizon), "--seed", str(seed),
           "--cameras", ",".join(CAMERAS), "--image-size", "84", "--out", str(tmp), "--json"]
    t = time.time()
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=ROOT)
    if proc.returncode:
        raise SystemExit(f"rendering failed:\n{proc.stderr[-3000:]}")
    tmp.rename(path)
    print(f"# rendered {episodes} rollouts into {path.name} in {time.time() - t:.0f} s", file=sys.stderr)


def grow(src: Path, dst: Path, factor: int) -> None:
    """A robomimic file with the demos of ``src`` repeated ``factor`` times (real frames). The
    store skips an episode whose content it already holds, so each copy's simulator ``states``
    (not read by any row here) has its time (column 0) moved on by 1000 s per copy."""
    import h5py

    tmp = dst.with_name(dst.name + ".partial")
    with h5py.File(src, "r") as f, h5py.File(tmp, "w") as g:
        for k, v in f.attrs.items():
            g.attrs[k] = v
        data = g.create_group("data")
        for k, v in f["data"].attrs.items():
            data.attrs[k] = v
        demos = sorted(f["data"].keys(), key=lambda k: int(k.split("_")[-1]))
        n = 0
        for _rep in range(factor):
            for d in demos:
                f.copy(f["data"][d], data, name=f"demo_{n}")
                if _rep and "states" in data[f"demo_{n}"]:
                    states = data[f"demo_{n}"]["states"]
                    moved = states[...]
                    moved[:, 0] += 1000.0 * _rep
                    states[...] = moved
                n += 1
        if "total" in data.attrs:
            data.attrs["total"] = int(f["data"].attrs["total"]) * factor
    tmp.rename(dst)


def mb(path: Path) -> float:
    """Megabytes of the files under ``path``."""
    return sum(f.stat().st_size for f in path.rglob("*") if f.is_file()) / 1e6


def count_steps(src: Path) -> tuple[int, list[str]]:
    import h5py

    with h5py.File(src, "r") as f:
        demo = next(iter(f["data"].values()))
        lowdim = sorted(k for k, v in demo["obs"].items() if not k.endswith("_image") and v.ndim == 2)
        return sum(f["data"][d]["actions"].shape[0] for d in f["data"]), lowdim


def ingest(src: Path, store: Path, image_codec: str | None = None) -> dict:
    """The source into a store at the default settings, or with ``image_codec`` (this tree's code)."""
    sys.path.insert(0, str(ROOT))
    from ldp_data.sources.base import ingest_sources
    from ldp_data.sources.robomimic import RobomimicOptions, RobomimicSource
    from ldp_data.store import Store

    if store.exists():
        shutil.rmtree(store)
    t = time.perf_counter()
    with Store.create(store, **({"image_codec": image_codec} if image_codec else {})) as st:
        s = ingest_sources(st, [lambda: RobomimicSource(str(src), RobomimicOptions())], command="bench", args={})
    return {"seconds": time.perf_counter() - t, "steps": s.steps_added, "episodes": len(s.added)}


def export_lerobot_images(store: Path, out: Path) -> None:
    from ldp_data.interop.lerobot import export_lerobot
    from ldp_data.store import Store

    if out.exists():
        shutil.rmtree(out)
    export_lerobot(Store.open(store), out, video=False)


# -- one side's measurements, in a fresh process --------------------------------------------------
def _timed(fn, n_max: int, seconds: float) -> float:  # noqa: ANN001
    """Calls of ``fn(i)`` per second, i = 0, 1, ... until ``seconds`` have passed (at least 5)."""
    fn(0)  # open files, warm the caches a reader keeps
    t0 = time.perf_counter()
    i = 0
    while i < n_max and (i < 5 or time.perf_counter() - t0 < seconds):
        fn(i + 1)
        i += 1
    return i / (time.perf_counter() - t0)


def _interleaved(fns: dict, n_max: int, seconds: float, block: int = 50) -> dict:  # noqa: ANN001
    """Calls per second of each ``fn(i)``, run in alternating blocks over the same indices so that
    a change of load between them cannot favour one (``seconds`` in all)."""
    for fn in fns.values():
        fn(0)
    spent = dict.fromkeys(fns, 0.0)
    calls = dict.fromkeys(fns, 0)
    t_end = time.perf_counter() + seconds
    i = 1
    while i + block < n_max and (i == 1 or time.perf_counter() < t_end):
        for name, fn in fns.items():
            t0 = time.perf_counter()
            for j in range(i, i + block):
                fn(j)
            spent[name] += time.perf_counter() - t0
            calls[name] += block
        i += block
    return {name: calls[name] / spent[name] for name in fns}


def measure_ldp(args: dict) -> dict:
    import numpy as np

    from ldp_data.store import Store

    st = Store.open(args["store"])
    cams = [f"obs/{c}_image" for c in CAMERAS]
    streams = cams + [f"obs/{k}" for k in args["lowdim"]] + ["action"]
    rng = np.random.default_rng(args["seed"])
    steps = rng.integers(0, st.n_steps, size=args["n"] + 1)
    recs = st.episodes()
    starts = np.array([r.start for r in recs])
    lengths = np.array([r.length for r in recs])
    ep_of = np.searchsorted(starts + lengths, steps, side="right")
    has_batch = hasattr(st, "read_batch")
    sec = args["seconds"]
    out: dict = {"api": "read_batch" if has_batch else "read_frame per stream"}

    def per_frame(i: int) -> None:
        for s in streams:
            st.read_frame(s, int(steps[i]))

    def one_step(i: int) -> None:
        t = int(steps[i] - starts[ep_of[i]])
        st.read_steps(int(ep_of[i]), t, t + 1, streams)

    single = {"per_frame": per_frame, "read_steps_1": one_step}
    if has_batch:
        single["step"] = lambda i: st.read_batch(steps[i : i + 1], streams)
    out.update(_interleaved(single, args["n"], 2 * sec))
    if not has_batch:
        out["step"] = out["per_frame"]
    else:
        batches = rng.integers(0, st.n_steps, size=(args["n"] // BATCH + 2, BATCH))
        out["batch64"] = BATCH * _timed(lambda i: st.read_batch(batches[i % len(batches)], streams),
                                        len(batches) - 1, sec)

    def window(i: int) -> None:
        e = int(ep_of[i])
        t = min(int(steps[i] - starts[e]), max(int(lengths[e]) - WINDOW, 0))
        st.read_steps(e, t, min(t + WINDOW, int(lengths[e])), streams)

    out["window"] = _timed(window, args["n"], sec)
    return out


def measure_robomimic(args: dict) -> dict:
    import numpy as np

    sys.path.insert(0, str(HERE / ".deps"))
    try:
        import robomimic.utils.obs_utils as ObsUtils
        from robomimic.utils.dataset import SequenceDataset
    except ImportError as exc:
        return {"missing": f"{type(exc).__name__}: {exc}"}
    import io

    keys = [f"{c}_image" for c in CAMERAS]
    ObsUtils.initialize_obs_utils_with_obs_specs({"obs": {"rgb": keys, "low_dim": list(args["lowdim"])}})

    def dataset(seq: int) -> SequenceDataset:
        with contextlib.redirect_stdout(io.StringIO()):
            return SequenceDataset(hdf5_path=args["source"], obs_keys=keys + list(args["lowdim"]),
                                   dataset_keys=("actions",), frame_stack=1, seq_length=seq,
                                   pad_frame_stack=True, pad_seq_length=True, get_pad_mask=False,
                                   goal_mode=None, hdf5_cache_mode=None, hdf5_use_swmr=True,
                                   hdf5_normalize_obs=False, filter_by_attribute=None, load_next_obs=False)

    out = {}
    for name, seq in (("step", 1), ("window", WINDOW)):
        ds = dataset(seq)
        rng = np.random.default_rng(args["seed"])
        idx = rng.integers(0, len(ds), size=args["n"] + 1)
        out[name] = _timed(lambda i, ds=ds, idx=idx: ds[int(idx[i])], args["n"], args["seconds"])
    return out


LEROBOT_CHILD = r"""
import json, sys, time
import numpy as np
args = json.loads(sys.argv[1])
try:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    import lerobot
except Exception as exc:
    print(json.dumps({"missing": f"{type(exc).__name__}: {exc}"})); raise SystemExit(0)
root = args["root"]
meta = LeRobotDataset("local/bench", root=root)
fps = meta.fps
keys = [k for k in meta.meta.features if k.startswith("observation.images.")] + ["observation.state", "action"]
dt = {k: [i / fps for i in range(args["window"])] for k in keys if k in meta.meta.features}
ds = LeRobotDataset("local/bench", root=root, delta_timestamps=dt)
idx = np.random.default_rng(args["seed"]).integers(0, len(ds), size=args["n"] + 1)
ds[int(idx[0])]
t0 = time.perf_counter(); i = 0
while i < args["n"] and (i < 5 or time.perf_counter() - t0 < args["seconds"]):
    item = ds[int(idx[i + 1])]; i += 1
assert tuple(item[keys[0]].shape[:1]) == (args["window"],), item[keys[0]].shape
print(json.dumps({"window": i / (time.perf_counter() - t0), "version": lerobot.__version__}))
"""


def run_side(side: dict, args: dict) -> dict:
    """One side's figures, measured in a fresh process (its own imports, caches and threads)."""
    env = dict(os.environ, OMP_NUM_THREADS="1")
    if side["kind"] == "lerobot":
        cmd = [side["python"], "-c", LEROBOT_CHILD, json.dumps({**args, "window": WINDOW})]
    else:
        env["PYTHONPATH"] = str(side.get("tree", ROOT))
        cmd = [sys.executable, __file__, "_measure", side["kind"], json.dumps(args)]
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=ROOT)
    if proc.returncode:
        raise SystemExit(f"{side['label']} failed:\n{proc.stderr[-3000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def lerobot_python(arg: str | None) -> str | None:
    if arg:
        return arg
    try:
        import lerobot  # noqa: F401
    except Exception:  # noqa: BLE001 - any import failure: not here
        return None
    return sys.executable


# -- the run --------------------------------------------------------------------------------------
ROWS = [  # (row, ldp figure, peer label, peer figure)
    ("random single step, 2 cameras + low-dim + action", "step", "robomimic", "step"),
    (f"random steps in batches of {BATCH} (read_batch) vs single-step peer", "batch64", "robomimic", "step"),
    (f"random {WINDOW}-step window, 2 cameras + low-dim + action", "window", "robomimic", "window"),
    (f"random {WINDOW}-step window, 2 cameras + low-dim + action", "window", "lerobot", "window"),
    ("read_steps(ep, t, t+1) vs read_frame per stream (same tree)", "read_steps_1", "self", "per_frame"),
]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--source", type=Path, help="robomimic-format HDF5 with agentview + robot0_eye_in_hand images "
                                                "(default: render one into bench/out/)")
    ap.add_argument("--episodes", type=int, default=60, help="rollouts to render without --source")
    ap.add_argument("--horizon", type=int, default=150)
    ap.add_argument("--factor", type=int, default=3, help="the second size: the demos copied this many times (1: none)")
    ap.add_argument("--reps", type=int, default=3, help="alternating repetitions (>= 3 for a median)")
    ap.add_argument("--seconds", type=float, default=3.0, help="time each side reads, per row and repetition")
    ap.add_argument("--baseline-tree", type=Path, help="another ldp-data checkout measured interleaved (before/after)")
    ap.add_argument("--lerobot-python", help="interpreter of an environment with lerobot (default: this one, if it has it)")
    ap.add_argument("--compare-codec", help="also read a store of this image codec (e.g. zstd:3), as one more side")
    ap.add_argument("--json", action="store_true", help="print the results as JSON on stdout")
    ap.add_argument("--smoke", action="store_true", help="a tiny render and short reads in a scratch directory, so CI "
                                                         "can check the script runs (the figures mean nothing)")
    args = ap.parse_args()
    global OUT
    if args.smoke:
        args.episodes, args.horizon, args.seconds, args.factor = 2, 8, 0.05, 2
        OUT = Path(tempfile.mkdtemp(prefix="bench_real_"))
    OUT.mkdir(exist_ok=True)
    try:
        run(args)
    finally:
        if args.smoke:
            shutil.rmtree(OUT, ignore_errors=True)


def run(args: argparse.Namespace) -> None:
    log = sys.stderr if args.json else sys.stdout
    src = args.source
    if src is None:
        src = OUT / f"lift_real_{args.episodes}x{args.horizon}_84.hdf5"
        if not src.exists():
            render(src, args.episodes, args.horizon, seed=0)
    if not src.exists():
        raise SystemExit(f"{src}: no such file")
    sources = [src]
    if args.factor > 1:
        big = OUT / f"{src.stem}_x{args.factor}.hdf5"
        if not big.exists() or big.stat().st_mtime < src.stat().st_mtime:
            grow(src, big, args.factor)
        sources.append(big)
    lr_py = lerobot_python(args.lerobot_python)
    sides = [{"label": "ldp-data", "kind": "ldp", "tree": ROOT}]
    if args.baseline_tree:
        sides.append({"label": "ldp-data@baseline", "kind": "ldp", "tree": args.baseline_tree.resolve()})
    sides.append({"label": "robomimic", "kind": "robomimic"})
    print(f"# ldp-data reads on real rendered frames: {os.cpu_count()} CPUs, {args.reps} alternating repetitions, "
          f"{args.seconds:g} s per figure", file=log)
    results = []
    for k, source in enumerate(sources):
        steps, lowdim = count_steps(source)
        store = OUT / f"{source.stem}.zarr"
        ing = ingest(source, store)
        if ing["steps"] < steps:
            print(f"  note: the store holds {ing['steps']} of the file's {steps} steps (duplicates skipped)", file=log)
        print(f"\n## {source.name}: {steps} steps, {ing['episodes']} episodes; low-dim {', '.join(lowdim)}; "
              f"store {mb(store):.1f} MB "
              f"(source {source.stat().st_size / 1e6:.1f} MB)", file=log)
        here = list(sides)
        if args.compare_codec:
            other = OUT / f"{source.stem}.{args.compare_codec.replace(':', '')}.zarr"
            ing_other = ingest(source, other, args.compare_codec)
            print(f"  also {args.compare_codec}: store {mb(other):.1f} MB, "
                  f"ingest {ing_other['steps'] / ing_other['seconds']:,.0f} steps/s (default: "
                  f"{ing['steps'] / ing['seconds']:,.0f})", file=log)
            here.insert(1, {"label": f"ldp-data {args.compare_codec}", "kind": "ldp", "tree": ROOT, "store": str(other)})
        if k == 0 and lr_py:
            lr_dir = OUT / f"{source.stem}.lerobot"
            t = time.perf_counter()
            export_lerobot_images(store, lr_dir)
            print(f"  LeRobot image-mode export: {time.perf_counter() - t:.0f} s", file=log)
            here.append({"label": "lerobot", "kind": "lerobot", "python": lr_py, "root": str(lr_dir)})
        elif k == 0:
            print("  LeRobot: not importable here (no --lerobot-python): its row is not measured", file=log)
        figs: dict[str, list[dict]] = {s["label"]: [] for s in here}
        for rep in range(args.reps):
            order = here[rep % len(here):] + here[: rep % len(here)]  # alternate who goes first
            for side in order:
                a = {"store": side.get("store", str(store)), "source": str(source), "root": side.get("root"), "lowdim": lowdim,
                     "seed": 100 + rep, "seconds": args.seconds, "n": 200000}
                r = run_side(side, a)
                figs[side["label"]].append(r)
                shown = "  ".join(f"{key} {v:,.0f}/s" for key, v in r.items() if isinstance(v, float))
                print(f"  rep {rep + 1} {side['label']:<18} {shown}" + (f"  [{r['api']}]" if "api" in r else "")
                      + (f"  [lerobot {r['version']}]" if "version" in r else "")
                      + (f"  ({r['missing']})" if "missing" in r else ""), file=log)
        summary = summarise(figs, [s["label"] for s in here if s["kind"] == "ldp"], log)
        results.append({"source": source.name, "steps": steps, "ingest": ing, "figures": figs, "ratios": summary})
        shutil.rmtree(store, ignore_errors=True)
        if args.compare_codec:
            shutil.rmtree(other, ignore_errors=True)
    if args.json:
        print(json.dumps({"results": results}, indent=1, default=str))


def summarise(figs: dict[str, list[dict]], ours: list[str], log) -> list[dict]:  # noqa: ANN001
    print("  median over repetitions of (ldp-data / peer), same repetition:", file=log)
    out = []
    for row, mine, peer, pfig in ROWS:
        if peer == "lerobot" and peer not in figs:
            print(f"    {row}: vs LeRobot image mode: not measured here (LeRobot not available, or not the "
                  "base size: its export is measured at the first size only)", file=log)
            continue
        for me in ours:
            peer_label = me if peer == "self" else peer
            pairs = [(a.get(mine), b.get(pfig)) for a, b in zip(figs[me], figs[peer_label], strict=True)]
            pairs = [(a, b) for a, b in pairs if a and b]
            if not pairs:
                continue
            ratio = statistics.median(a / b for a, b in pairs)
            vs = "per-stream read_frame" if peer == "self" else f"{peer} {pfig}"
            print(f"    {me:<18} {row}: {ratio:6.2f}x {vs}  "
                  f"({statistics.median(a for a, _ in pairs):,.0f}/s vs {statistics.median(b for _, b in pairs):,.0f}/s)",
                  file=log)
            out.append({"side": me, "row": row, "peer": peer_label, "ratio": ratio,
                        "ldp_per_s": [a for a, _ in pairs], "peer_per_s": [b for _, b in pairs]})
    if len(ours) == 2:  # after vs before, same repetition
        for key in ("step", "window", "read_steps_1"):
            pairs = [(a.get(key), b.get(key)) for a, b in zip(figs[ours[0]], figs[ours[1]], strict=True)]
            pairs = [(a, b) for a, b in pairs if a and b]
            if pairs:
                r = statistics.median(a / b for a, b in pairs)
                print(f"    {ours[0]} / {ours[1]} {key}: {r:6.2f}x", file=log)
                out.append({"side": ours[0], "row": key, "peer": ours[1], "ratio": r})
    return out


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == "_measure":
        sys.path.insert(0, os.environ.get("PYTHONPATH", str(ROOT)).split(os.pathsep)[0])
        kind, a = sys.argv[2], json.loads(sys.argv[3])
        print(json.dumps(measure_ldp(a) if kind == "ldp" else measure_robomimic(a)))
    else:
        main()
