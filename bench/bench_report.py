"""Benchmark: coverage report time and peak RSS on a store of >= 100,000 frames.

    .venv/bin/python bench/bench_report.py                      # 1024 episodes x ~100 steps, 32x32 images
    .venv/bin/python bench/bench_report.py --episodes 2000 --image-size 64 --store big.zarr

The store (synthetic: expert / action-free / suboptimal episodes with an end-effector position,
an object, 7 joints, 7-D actions, one camera and an 8-D latent stream) is generated first, or
reused when ``--store`` already exists. The report then runs in a fresh process, so its peak RSS
is the report's alone; the baseline RSS of that process after importing everything is printed
beside it.
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def child(store: str, out: str, compare: str | None) -> None:
    import ldp_data.report  # noqa: F401 - imports (numpy, zarr, matplotlib) counted in the baseline
    from ldp_data.report import build_report

    base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    t0 = time.perf_counter()
    res = build_report(store, out, compare=compare)
    dt = time.perf_counter() - t0
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    side = res.numbers["sides"][0]
    print(json.dumps({"seconds": dt, "baseline_rss_mb": base / 1024, "peak_rss_mb": peak / 1024,
                      "frames": side["composition"]["frames"], "episodes": side["composition"]["episodes"],
                      "figures": len(res.pngs), "html_bytes": res.html.stat().st_size,
                      "outliers": len(side["outliers"])}))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=1024)
    ap.add_argument("--length", type=int, default=100)
    ap.add_argument("--image-size", type=int, default=32)
    ap.add_argument("--store", type=str, default=None, help="store to (re)use; default: a temporary one")
    ap.add_argument("--compare", type=str, default=None, help="also time a --compare (e.g. 'optimal=false')")
    ap.add_argument("--child", nargs=2, metavar=("STORE", "OUT"), help=argparse.SUPPRESS)
    ap.add_argument("--smoke", action="store_true", help="tiny sizes that finish in seconds, so CI can check the script still runs (the figures mean nothing)")
    args = ap.parse_args()
    if args.smoke:
        args.episodes, args.length, args.image_size = 6, 12, 16
    if args.child:
        child(*args.child, args.compare)
        return
    tmp = tempfile.TemporaryDirectory(prefix="bench_report_")
    store = Path(args.store) if args.store else Path(tmp.name) / "store.zarr"
    if not (store / "zarr.json").exists():
        from ldp_data.report.example import write_example_store

        n = args.episodes
        t0 = time.perf_counter()
        write_example_store(store, expert=n // 10, action_free=n * 4 // 10, suboptimal=n - n // 10 - n * 4 // 10,
                            length=args.length, image_size=args.image_size, latent_dim=8,
                            on_episode=lambda i: print(f"\rgenerating: {i + 1}/{n} episodes", end="", file=sys.stderr))
        dt = time.perf_counter() - t0
        print(file=sys.stderr)
        from ldp_data.store import Store

        with Store.open(store) as st:
            steps = st.n_steps
        print(f"generated {steps} frames ({args.image_size}x{args.image_size} images) in {dt:.1f} s "
              f"({steps / dt:.0f} steps/s)")
    out = Path(tmp.name) / "report"
    cmd = [sys.executable, __file__, "--child", str(store), str(out)] + (["--compare", args.compare] if args.compare else [])
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode:
        sys.exit(proc.stderr)
    r = json.loads(proc.stdout.strip().splitlines()[-1])
    print(f"report: {r['episodes']} episodes, {r['frames']} frames, {r['figures']} figures, "
          f"{r['outliers']} outliers, HTML {r['html_bytes'] / 1e6:.2f} MB")
    print(f"report time {r['seconds']:.1f} s ({r['frames'] / r['seconds']:.0f} frames/s); "
          f"peak RSS {r['peak_rss_mb']:.0f} MB (after imports: {r['baseline_rss_mb']:.0f} MB)")
    tmp.cleanup()


if __name__ == "__main__":
    main()
