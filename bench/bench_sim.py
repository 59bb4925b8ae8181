"""Benchmark the simulator paths: rendered frames/s (1 vs 2 workers) and rollout steps/s.

    MUJOCO_GL=egl python bench/bench_sim.py [--size 64] [--demos 2] [--steps 150] [--experts 20]

* render: replays the real robosuite Lift demo (``../shared/data/robosuite_raw``) into a fresh
  store, ``--demos`` copies of it (each a distinct file), with 1 and then 2 worker processes;
  frames/s counts rendered camera frames over the whole command (env start-up included);
* rollout: the scripted Lift expert for ``--steps`` env steps without cameras and with one
  ``agentview`` camera at ``--size``;
* experts (``--experts N``): success rate of each scripted expert over N seeds (0 skips it).

Prints one line per figure; nothing is written outside a temporary directory.
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
DEMO = Path(os.environ.get("LDP_DATA_SHARED_DATA") or ROOT.parent / "shared" / "data") / "robosuite_raw" / "lift_panda_demo.hdf5"


def bench_render(tmp: Path, size: int, demos: int, steps: int | None = None) -> None:
    import h5py

    from ldp_data.sim.replay import RenderOptions, render_into_store
    from ldp_data.store import Store

    if not DEMO.exists():
        print(f"render: skipped ({DEMO.name} not found in ../shared/data)")
        return
    files = []
    for i in range(demos):  # distinct content per copy (a shorter cut), so none is a duplicate
        f = tmp / f"lift_{i}_demo.hdf5"
        shutil.copy(DEMO, f)
        with h5py.File(f, "a") as h:
            g = h["data/demo_1"]
            for name in ("states", "actions", "joint_torques"):
                arr = g[name][()]
                del g[name]
                g[name] = arr[: (steps + i if steps else arr.shape[0] - 10 * i)]
        files.append(f)
    opts = RenderOptions(cameras=["agentview"], image_size=(size, size))
    for workers in (1, 2):
        with Store.open_or_create(tmp / f"render_{workers}.zarr") as st:
            t0 = time.perf_counter()
            s = render_into_store(st, files, opts, workers=workers)
            wall = time.perf_counter() - t0
        print(f"render  workers={workers}  {s.frames} frames {size}x{size} in {wall:.1f} s"
              f"  -> {s.frames / wall:.1f} frames/s (whole command, env start-up included)")


def bench_rollout(size: int, steps: int) -> None:
    from ldp_data.sim.rollout import RolloutOptions, iter_attempts

    for cams in ([], ["agentview"]):
        opts = RolloutOptions(env="Lift", policy="scripted", episodes=10_000, horizon=steps, cameras=cams,
                              image_size=size, stop_on_success=False)
        it = iter_attempts(opts)
        att = next(it)  # env built on the first attempt; time only the stepping
        t0 = time.perf_counter()
        att = next(it)
        wall = time.perf_counter() - t0
        it.close()
        label = "no camera" if not cams else f"agentview {size}x{size}"
        print(f"rollout Lift scripted  {label:18s} {att.length} steps in {wall:.2f} s -> {att.length / wall:.1f} steps/s")


def bench_experts(n: int, max_horizon: int | None = None) -> None:
    from ldp_data.sim.experts import Perturbation
    from ldp_data.sim.rollout import RolloutOptions, iter_attempts

    runs = [("Lift", "scripted", None, 150), ("Lift", "scripted-noisy", Perturbation.noisy_default(), 150),
            ("PickPlaceCan", "scripted", None, 400), ("NutAssemblySquare", "scripted", None, 400)]
    for env, policy, pert, horizon in runs:
        horizon = min(horizon, max_horizon or horizon)
        t0 = time.perf_counter()
        atts = list(iter_attempts(RolloutOptions(env=env, policy=policy, episodes=n, horizon=horizon,
                                                 perturbation=pert)))
        wins = sum(a.success for a in atts)
        steps = sum(a.length for a in atts)
        print(f"expert  {env:18s} {policy:15s} {wins}/{n} succeeded (seeds 0..{n - 1}, horizon {horizon})"
              f"  mean length {steps / n:.0f}  {time.perf_counter() - t0:.0f} s")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=64)
    ap.add_argument("--demos", type=int, default=2)
    ap.add_argument("--steps", type=int, default=150)
    ap.add_argument("--experts", type=int, default=20)
    ap.add_argument("--skip-render", action="store_true")
    ap.add_argument("--smoke", action="store_true", help="tiny sizes that finish in seconds, so CI can check the script still runs (the figures mean nothing)")
    a = ap.parse_args()
    if a.smoke:
        a.size, a.demos, a.steps, a.experts = 16, 1, 4, 1
    print(f"cpus: {os.cpu_count()}  MUJOCO_GL={os.environ.get('MUJOCO_GL')}")
    if not a.skip_render:
        with tempfile.TemporaryDirectory() as d:
            bench_render(Path(d), a.size, a.demos, steps=a.steps if a.smoke else None)
    bench_rollout(a.size, a.steps)
    if a.experts:
        bench_experts(a.experts, max_horizon=a.steps if a.smoke else None)


if __name__ == "__main__":
    main()
