"""Export / import throughput of the interop formats on a generated store.

Builds a store of ``--frames`` steps (default 20,000) with two 64×64 cameras plus low-dim streams
and actions in a temporary folder, then times, per format: export (store → format) and, for HF,
LeRobot and robomimic, import (format → a new store). Prints frames/s.

    .venv/bin/python bench/bench_interop.py               # 20,000 frames, 100-step episodes
    .venv/bin/python bench/bench_interop.py --frames 5000 --formats hf
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from ldp_data.episode import Episode  # noqa: E402
from ldp_data.store import Store  # noqa: E402
from ldp_data.testing.synthetic import _trajectory, render_frames  # noqa: E402


def build(path: Path, frames: int, length: int, size: int) -> float:
    t0 = time.perf_counter()
    rng = np.random.default_rng(0)
    n_eps = -(-frames // length)
    with Store.open_or_create(path, command="bench build") as st, st.operation("bench build"):
        for i in range(n_eps):
            t = min(length, frames - i * length)
            traj = _trajectory(t, rng)
            st.append_episode(Episode(
                streams={
                    "obs/agentview_image": render_frames(traj, size, "agent", seed=i),
                    "obs/robot0_eye_in_hand_image": render_frames(traj, size, "wrist", seed=i),
                    "obs/robot0_eef_pos": traj["eef"].astype(np.float32),
                    "obs/object": traj["cube"].astype(np.float32),
                    "action": rng.normal(size=(t, 7)).astype(np.float32),
                    "reward": np.zeros(t, np.float32),
                },
                source_kind="bench", source_uri="bench", source_key=f"demo_{i}", task="Lift", optimal=True,
                success=True, tags=["bench"]))
    return time.perf_counter() - t0


def du(path: Path) -> int:
    if path.is_file():
        return path.stat().st_size
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=20000)
    ap.add_argument("--length", type=int, default=100, help="steps per episode")
    ap.add_argument("--size", type=int, default=64, help="camera height = width")
    ap.add_argument("--formats", default="hf,lerobot,dp-zarr,robomimic")
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--smoke", action="store_true", help="tiny sizes that finish in seconds, so CI can check the script still runs (the figures mean nothing)")
    args = ap.parse_args()
    if args.smoke:
        args.frames, args.length, args.size = 40, 10, 16

    from ldp_data.interop.common import ingest_with_splits
    from ldp_data.interop.dp_zarr import export_dp_zarr
    from ldp_data.interop.hf import HFSource, export_hf
    from ldp_data.interop.lerobot import LeRobotSource, export_lerobot
    from ldp_data.interop.robomimic import export_robomimic
    from ldp_data.sources.robomimic import RobomimicSource

    tmp = Path(tempfile.mkdtemp(prefix="bench_interop_"))
    results: dict[str, dict[str, float]] = {}
    try:
        src = tmp / "src.zarr"
        s = build(src, args.frames, args.length, args.size)
        print(f"built store: {args.frames} frames, 2 cameras {args.size}x{args.size}, "
              f"{-(-args.frames // args.length)} episodes in {s:.1f} s ({du(src) / 1e6:.1f} MB)")
        exporters = {"hf": export_hf, "lerobot": export_lerobot, "dp-zarr": export_dp_zarr,
                     "robomimic": export_robomimic}
        importers = {"hf": HFSource, "lerobot": LeRobotSource,
                     "robomimic": lambda path, splits: RobomimicSource(str(path))}
        for fmt in [f.strip() for f in args.formats.split(",") if f.strip()]:
            out = tmp / (f"{fmt}.hdf5" if fmt == "robomimic" else fmt)
            with Store.open(src) as st:
                t0 = time.perf_counter()
                res = exporters[fmt](st, out)
                t_exp = time.perf_counter() - t0
            r = {"export_s": t_exp, "export_fps": res.frames / t_exp, "size_mb": du(out) / 1e6}
            if fmt in importers:
                back = tmp / f"{fmt}_back.zarr"
                splits: dict[int, dict[str, str]] = {}
                t0 = time.perf_counter()
                with Store.open_or_create(back, command="bench import") as st2:
                    d = ingest_with_splits(st2, [lambda fmt=fmt, out=out, splits=splits: importers[fmt](out, splits)], splits,
                                           command="bench import", args={})
                t_imp = time.perf_counter() - t0
                assert d["steps_added"] == res.frames
                r.update({"import_s": t_imp, "import_fps": res.frames / t_imp})
            results[fmt] = r
            line = f"{fmt:8s} export {r['export_fps']:8.0f} frames/s ({t_exp:6.1f} s, {r['size_mb']:.1f} MB)"
            if "import_fps" in r:
                line += f"   import {r['import_fps']:8.0f} frames/s ({r['import_s']:6.1f} s)"
            print(line, flush=True)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    if args.json:
        print(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
