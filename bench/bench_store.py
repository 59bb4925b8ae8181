"""Store benchmark: robomimic ingest throughput and memory, random-access reads vs peers.

    .venv/bin/python bench/bench_store.py            # 20,000 + 40,000 steps, two 84x84 cameras
    .venv/bin/python bench/bench_store.py --steps 5000 --reads 500   # quick look

Prints, for a generated robomimic file whose frames are smooth synthetic tabletop scenes:
ingest time steps/s and MB/s, peak RSS (two file sizes: it must not grow with the file), store
size vs source size — for one frame per chunk and for multi-frame chunks — then random reads of
single time steps (both cameras) from the store, from h5py directly, and through robomimic's
``SequenceDataset`` with ``hdf5_cache_mode=None`` (the uncached loader robomimic users have),
all in this run. robomimic is installed for the benchmark only:

    .venv/bin/pip install --no-deps --target bench/.deps robomimic==0.3.0 tqdm termcolor
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import h5py
import numpy as np

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
OUT = HERE / "out"
CAMERAS = ("agentview", "robot0_eye_in_hand")
DEMO_LEN = 200


def make_source(steps: int) -> Path:
    from ldp_data.testing.synthetic import write_robomimic

    path = OUT / f"robomimic_{steps}.hdf5"
    if not path.exists():
        t = time.time()
        write_robomimic(path, n_demos=steps // DEMO_LEN, length=DEMO_LEN, image_size=84, cameras=CAMERAS,
                        with_next_obs=True, seed=1)
        print(f"  generated {path.name} in {time.time() - t:.1f} s", file=sys.stderr)
    return path


def ingest_child(src: str, store: str, fpc: int, codec: str) -> None:
    """Run in a fresh process so ru_maxrss is this ingest's peak alone."""
    sys.path.insert(0, str(ROOT))
    from ldp_data.sources.base import ingest_sources
    from ldp_data.sources.robomimic import RobomimicOptions, RobomimicSource
    from ldp_data.store import Store

    t = time.perf_counter()
    with Store.create(store, frames_per_chunk=fpc, steps_per_shard=max(256, fpc), image_codec=codec) as st:
        s = ingest_sources(st, [lambda: RobomimicSource(src, RobomimicOptions())], command="bench", args={})
    dt = time.perf_counter() - t
    print(json.dumps({"seconds": dt, "steps": s.steps_added, "episodes": len(s.added),
                      "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}))


def dir_size(p: Path) -> int:
    return sum(f.stat().st_size for f in p.rglob("*") if f.is_file())


def run_ingest(src: Path, fpc: int, codec: str) -> dict:
    store = OUT / f"store_{src.stem}_fpc{fpc}_{codec.replace(':', '')}.zarr"
    if store.exists():
        shutil.rmtree(store)
    proc = subprocess.run([sys.executable, __file__, "_ingest", str(src), str(store), str(fpc), codec],
                          capture_output=True, text=True, cwd=ROOT)
    if proc.returncode:
        raise SystemExit(proc.stderr)
    r = json.loads(proc.stdout.strip().splitlines()[-1])
    r["store"] = store
    r["store_mb"] = dir_size(store) / 1e6
    r["source_mb"] = src.stat().st_size / 1e6
    r["files"] = sum(1 for f in store.rglob("*") if f.is_file())
    return r


def image_mb(steps: int) -> float:
    return steps * len(CAMERAS) * 84 * 84 * 3 / 1e6


def reads_store(store: Path, idx: np.ndarray) -> float:
    from ldp_data.store import Store

    st = Store.open(store)
    names = [f"obs/{c}_image" for c in CAMERAS]
    for n in names:
        st.read_frame(n, int(idx[0]))  # open the arrays
    t = time.perf_counter()
    for i in idx:
        for n in names:
            st.read_frame(n, int(i))
    return len(idx) / (time.perf_counter() - t)


def reads_h5py(src: Path, idx: np.ndarray) -> float:
    f = h5py.File(src, "r")
    demos = sorted(f["data"].keys(), key=lambda k: int(k[5:]))
    lens = np.array([f["data"][d]["actions"].shape[0] for d in demos])
    ends = np.cumsum(lens)
    dsets = [[f["data"][d]["obs"][f"{c}_image"] for c in CAMERAS] for d in demos]
    t = time.perf_counter()
    for i in idx:
        e = int(np.searchsorted(ends, i, side="right"))
        off = int(i - (ends[e] - lens[e]))
        for ds in dsets[e]:
            ds[off]
    return len(idx) / (time.perf_counter() - t)


def reads_robomimic(src: Path, idx: np.ndarray) -> float | None:
    sys.path.insert(0, str(HERE / ".deps"))
    try:
        import robomimic.utils.obs_utils as ObsUtils
        from robomimic.utils.dataset import SequenceDataset
    except ImportError:
        return None
    keys = [f"{c}_image" for c in CAMERAS]
    ObsUtils.initialize_obs_utils_with_obs_specs({"obs": {"rgb": keys, "low_dim": []}})
    import contextlib
    import io

    with contextlib.redirect_stdout(io.StringIO()):
        ds = SequenceDataset(hdf5_path=str(src), obs_keys=keys, dataset_keys=("actions",), frame_stack=1,
                             seq_length=1, pad_frame_stack=True, pad_seq_length=True, get_pad_mask=False,
                             goal_mode=None, hdf5_cache_mode=None, hdf5_use_swmr=True, hdf5_normalize_obs=False,
                             filter_by_attribute=None, load_next_obs=False)
    n = len(ds)
    sel = idx % n
    ds[int(sel[0])]
    t = time.perf_counter()
    for i in sel:
        ds[int(i)]
    return len(sel) / (time.perf_counter() - t)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, nargs="+", default=[20000, 40000])
    ap.add_argument("--chunks", type=int, nargs="+", default=[1, 8], help="frames per chunk to compare")
    ap.add_argument("--codecs", nargs="+", default=["zstd:3", "zstd:1", "none"])
    ap.add_argument("--reads", type=int, default=2000)
    ap.add_argument("--smoke", action="store_true", help="tiny sizes that finish in seconds, so CI can check the script still runs (the figures mean nothing)")
    args = ap.parse_args()
    global OUT
    if args.smoke:  # and a scratch directory, not bench/out
        args.steps, args.chunks, args.codecs, args.reads = [400], [1], ["zstd:3"], 20
        OUT = Path(tempfile.mkdtemp(prefix="bench_store_"))
    OUT.mkdir(exist_ok=True)
    print(f"# ldp-data store benchmark: two 84x84 cameras, demos of {DEMO_LEN} steps, {os.cpu_count()} CPUs")
    results = []
    for steps in args.steps:
        src = make_source(steps)
        for codec in args.codecs:
            for fpc in args.chunks:
                r = run_ingest(src, fpc, codec)
                r.update(steps_total=steps, fpc=fpc, codec=codec)
                results.append(r)
                print(f"ingest {steps:>6} steps  codec {codec:<11} {fpc} frame/chunk: "
                      f"{r['steps'] / r['seconds']:8.0f} steps/s  {image_mb(r['steps']) / r['seconds']:6.1f} MB/s (raw images)  "
                      f"peak RSS {r['peak_rss_mb']:6.0f} MB  store {r['store_mb']:7.1f} MB vs source {r['source_mb']:7.1f} MB "
                      f"(ratio {r['store_mb'] / r['source_mb']:.2f}; raw {image_mb(r['steps']):.0f} MB -> "
                      f"{image_mb(r['steps']) / r['store_mb']:.1f}x)  {r['files']} files")
    big = max(args.steps)
    src = make_source(big)
    rng = np.random.default_rng(0)
    with h5py.File(src) as f:
        total = sum(f["data"][d]["actions"].shape[0] for d in f["data"])
    idx = rng.integers(0, total, size=args.reads)
    print(f"\nrandom single-step reads (both cameras), {args.reads} reads over {big} steps:")
    h5 = reads_h5py(src, idx)
    rm = reads_robomimic(src, idx)
    print(f"  h5py direct                         {h5:9.0f} steps/s")
    if rm is None:
        print("  robomimic SequenceDataset           not installed (see the module docstring)")
    else:
        print(f"  robomimic SequenceDataset uncached  {rm:9.0f} steps/s")
    for r in results:
        if r["steps_total"] != big:
            continue
        rate = reads_store(r["store"], idx)
        vs = f"  {rate / rm:5.1f}x robomimic" if rm else ""
        print(f"  ldp-data store {r['codec']:<11} {r['fpc']} f/chunk {rate:9.0f} steps/s  {rate / h5:5.2f}x h5py{vs}")
    for r in results:
        shutil.rmtree(r["store"], ignore_errors=True)
    if args.smoke:
        shutil.rmtree(OUT, ignore_errors=True)


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == "_ingest":
        ingest_child(sys.argv[2], sys.argv[3], int(sys.argv[4]), sys.argv[5])
    else:
        main()
