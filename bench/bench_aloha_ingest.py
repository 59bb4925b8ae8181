"""Ingest speed for ACT/ALOHA episodes: frames/s and peak RSS of `ingest aloha` (480x640 -> 64x64).

Writes ``--episodes`` ACT sim files (raw uint8 frames, one camera ``top``, ``--length`` steps;
or JPEG-compressed real-layout files with ``--compress``) into a scratch directory, then
ingests them into a fresh store in a child process (the timed part, measured with the child's
own peak RSS), exactly as ``ldp-data ingest aloha DIR --store S --image-size 64`` does.

    python bench/bench_aloha_ingest.py                      # the issue's case: 50 x 400 frames
    python bench/bench_aloha_ingest.py --episodes 5 --length 100 --keep-dir scratch/act
"""

from __future__ import annotations

import argparse
import json
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def write_files(d: Path, episodes: int, length: int, size: tuple[int, int], compress: bool) -> float:
    import h5py
    import numpy as np

    from ldp_data.testing.aloha import synthetic_frames, write_act_episode_file

    if compress:
        for i in range(episodes):
            write_act_episode_file(d / f"episode_{i}.hdf5", length=length, cameras=("cam_high", "cam_left_wrist"),
                                   size=size, compress=True, effort=True, sim=False, seed=i)  # fmt: skip
    else:
        # One set of frames (a slow thing to synthesise at 480x640) shared by every file; the
        # joint data differ per file, so the store keeps them all.
        frames = synthetic_frames(length, size[0], size[1], seed=0)
        rng = np.random.default_rng(0)
        for i in range(episodes):
            with h5py.File(d / f"episode_{i}.hdf5", "w") as f:
                f.attrs["sim"] = True
                f.create_dataset("observations/images/top", data=frames, chunks=(1, *size, 3))
                f.create_dataset("observations/qpos", data=rng.normal(size=(length, 14)).astype(np.float32))
                f.create_dataset("observations/qvel", data=rng.normal(size=(length, 14)).astype(np.float32))
                f.create_dataset("action", data=rng.normal(size=(length, 14)).astype(np.float32))
    return sum(p.stat().st_size for p in d.iterdir()) / 1e6


def ingest_child(src: str, store: str, image_size: int) -> None:
    from ldp_data.sources.aloha import AlohaOptions, AlohaSource, episode_files
    from ldp_data.sources.base import ingest_sources, iter_factories
    from ldp_data.store import Store

    opts = AlohaOptions(image_size=(image_size, image_size))
    files = episode_files([src])
    t0 = time.perf_counter()
    with Store.open_or_create(store, command="bench") as st:
        s = ingest_sources(st, iter_factories(files, lambda p: AlohaSource(p, opts)), command="bench", args={})
    wall = time.perf_counter() - t0
    print(json.dumps({"seconds": wall, "episodes": len(s.added), "steps": s.steps_added}))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--length", type=int, default=400)
    ap.add_argument("--height", type=int, default=480)
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--image-size", type=int, default=64)
    ap.add_argument("--compress", action="store_true", help="real layout: JPEG rows, 2 cameras, effort")
    ap.add_argument("--keep-dir", type=Path, default=None, help="write the files here and keep them")
    ap.add_argument("--_child", nargs=2, help=argparse.SUPPRESS)
    ap.add_argument("--smoke", action="store_true", help="tiny sizes that finish in seconds, so CI can check the script still runs (the figures mean nothing)")
    a = ap.parse_args()
    if a.smoke:
        a.episodes, a.length, a.height, a.width, a.image_size = 2, 12, 48, 64, 16
    if a._child:
        ingest_child(a._child[0], a._child[1], a.image_size)
        return
    scratch = Path(tempfile.mkdtemp(prefix="bench_aloha_"))
    src = a.keep_dir or scratch / "act"
    src.mkdir(parents=True, exist_ok=True)
    try:
        t0 = time.perf_counter()
        mb = write_files(src, a.episodes, a.length, (a.height, a.width), a.compress)
        print(f"wrote {a.episodes} files, {mb:.0f} MB, in {time.perf_counter() - t0:.1f} s", file=sys.stderr)
        store = scratch / "store.zarr"
        proc = subprocess.run(
            [sys.executable, __file__, "--image-size", str(a.image_size), "--_child", str(src), str(store)],
            capture_output=True, text=True, check=True,
        )  # fmt: skip
        res = json.loads(proc.stdout.strip().splitlines()[-1])
        peak_mb = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
        cams = 2 if a.compress else 1
        frames = res["steps"] * cams
        store_mb = sum(p.stat().st_size for p in store.rglob("*") if p.is_file()) / 1e6
        print(f"layout          : {'real, JPEG rows (2 cams) + effort' if a.compress else 'sim, raw uint8 (1 cam)'}")
        print(f"episodes x steps: {res['episodes']} x {a.length}  ({frames} frames {a.height}x{a.width} -> "
              f"{a.image_size}x{a.image_size})")  # fmt: skip
        print(f"source size     : {mb:.0f} MB")
        print(f"ingest time     : {res['seconds']:.1f} s")
        print(f"frames/s        : {frames / res['seconds']:.0f}")
        print(f"source MB/s     : {mb / res['seconds']:.0f}")
        print(f"peak RSS        : {peak_mb:.0f} MB (ingest process)")
        print(f"store size      : {store_mb:.1f} MB")
    finally:
        shutil.rmtree(scratch, ignore_errors=True)


if __name__ == "__main__":
    main()
