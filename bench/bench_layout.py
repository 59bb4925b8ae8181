"""Image layout benchmark on real rendered frames: store size, ingest speed, random access.

    .venv/bin/python bench/bench_layout.py --source lift_84.hdf5      # a robomimic file with images
    .venv/bin/python bench/bench_layout.py --episodes 60               # render one first (robosuite)
    .venv/bin/python bench/bench_layout.py --smoke                     # CI: seconds, figures mean nothing
    .venv/bin/python bench/bench_layout.py --source F --parts stores --only-default \
        --baseline-tree CHECKOUT                                       # before / after in the same rounds

Without ``--source`` it renders ``--episodes`` scripted-noisy Lift rollouts (84x84, agentview +
robot0_eye_in_hand, horizon 150) into ``bench/out/`` with the project's own ``rollout`` command.

Three parts, every figure a ratio to a baseline measured in the same run:

1. **Codecs** (a sample of the frames, one process): bytes per frame vs PNG (PIL at its default
   compression, one file per frame, as LeRobot stores images), encode frames/s on one thread, and
   the decode time of one random frame and of a 9-step window (every chunk they touch) — for
   zstd at several levels and chunk sizes, channel-planar frames (zarr's ``transpose`` codec),
   temporal delta, blosc bit-shuffle, zstd with a per-stream trained dictionary, and, where
   ``imagecodecs`` is importable, PNG / WebP-lossless / JPEG-XL-lossless. Codec-level only: no
   store, no file I/O.
2. **Stores** (real ldp-data stores, ``ingest robomimic`` code path, each ingest in a fresh
   process for its peak RSS): store size vs the PNG total of all frames, ingest steps/s vs a
   floor — h5py read of every demo plus zstd-3 of every frame on one thread, nothing written —
   random single steps (both cameras) and random 9-step windows (both cameras) through the
   ``Store`` API, and a check that plain zarr-python reads the frames back bit-exact. With
   ``--baseline-tree`` (a checkout of older code), its default ingest runs in the same rounds
   and the median of the per-round ratios, now / then, is printed.
3. **Peak RSS at two file sizes** (``--rss``): the source and a 3x copy of its demos, ingested
   with the default layout and workers: memory must not grow with the file.

Candidates are interleaved and repeated (``--reps``, rotating order); medians are printed. The
``imagecodecs`` rows need it importable, e.g. ``pip install --target bench/.deps imagecodecs``.
"""

from __future__ import annotations

import argparse
import functools
import io
import json
import os
import resource
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import h5py
import numpy as np
import zstandard

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
OUT = HERE / "out"
CAMERAS = ("agentview", "robot0_eye_in_hand")
WINDOW = 9


# -- source ---------------------------------------------------------------------------------
def render_source(episodes: int, horizon: int) -> Path:
    path = OUT / f"lift_noisy_{episodes}x{horizon}_84.hdf5"
    if path.exists():
        return path
    tmp = path.with_suffix(".partial.hdf5")
    cmd = [sys.executable, "-m", "ldp_data.cli", "rollout", "--env", "Lift", "--policy", "scripted-noisy",
           "--episodes", str(episodes), "--horizon", str(horizon), "--cameras", ",".join(CAMERAS),
           "--image-size", "84", "--out", str(tmp), "--json"]
    print(f"# rendering {episodes} Lift rollouts into {path.name} (robosuite; minutes)", file=sys.stderr)
    env = dict(os.environ, PYTHONPATH=str(ROOT), MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"))
    proc = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True)
    if proc.returncode:
        raise SystemExit(f"rollout failed:\n{proc.stderr[-3000:]}")
    tmp.rename(path)
    return path


def synthetic_source(steps: int) -> Path:
    """Smoke size only: smooth synthetic scenes (fast to make; not what real renders compress like)."""
    from ldp_data.testing.synthetic import write_robomimic

    path = OUT / f"synthetic_{steps}.hdf5"
    write_robomimic(path, n_demos=max(steps // 50, 2), length=50, image_size=84, cameras=CAMERAS,
                    with_next_obs=True, seed=1)
    return path


def demo_names(f: h5py.File) -> list[str]:
    return sorted(f["data"].keys(), key=lambda k: int(k.split("_")[1]))


def cameras_in(src: Path) -> list[str]:
    with h5py.File(src, "r") as f:
        obs = f["data"][demo_names(f)[0]]["obs"]
        return [c for c in CAMERAS if f"{c}_image" in obs] or [k[:-6] for k in obs if k.endswith("_image")]


def sample_frames(src: Path, max_steps: int) -> dict[str, np.ndarray]:
    """Consecutive frames of the first demos, up to ``max_steps`` per camera (the codec sample)."""
    out: dict[str, list[np.ndarray]] = {c: [] for c in cameras_in(src)}
    n = 0
    with h5py.File(src, "r") as f:
        for d in demo_names(f):
            for c in out:
                out[c].append(f["data"][d]["obs"][f"{c}_image"][()])
            n += out[next(iter(out))][-1].shape[0]
            if n >= max_steps:
                break
    return {c: np.concatenate(v)[:max_steps] for c, v in out.items()}


def png_total(src: Path) -> tuple[int, int]:
    """Bytes of every frame of every camera as one PNG file each (PIL default), and the frame count."""
    from PIL import Image

    total = frames = 0
    with h5py.File(src, "r") as f:
        for d in demo_names(f):
            for c in cameras_in(src):
                for fr in f["data"][d]["obs"][f"{c}_image"][()]:
                    buf = io.BytesIO()
                    Image.fromarray(fr).save(buf, format="PNG")
                    total += buf.tell()
                    frames += 1
    return total, frames


# -- part 1: codecs -------------------------------------------------------------------------
Codec = tuple[int, Callable[[np.ndarray], bytes], Callable[[bytes], np.ndarray]]  # (frames per chunk, enc, dec)


def _zstd(level: int, fpc: int, order: tuple[int, ...] | None = None, tdelta: bool = False,
          dict_data: zstandard.ZstdCompressionDict | None = None) -> Callable[[tuple[int, ...]], Codec]:
    def make(shape: tuple[int, ...]) -> Codec:
        cctx = zstandard.ZstdCompressor(level=level, dict_data=dict_data)
        dctx = zstandard.ZstdDecompressor(dict_data=dict_data)
        full = (fpc, *shape)
        tshape = tuple(full[i] for i in order) if order else full
        inv = tuple(np.argsort(order)) if order else None

        def enc(x: np.ndarray) -> bytes:
            if order:
                x = x.transpose(order)
            if tdelta:  # along the last (time) axis: numcodecs Delta on time-innermost bytes
                x = np.diff(x, axis=-1, prepend=np.zeros((*x.shape[:-1], 1), np.uint8))
            return cctx.compress(np.ascontiguousarray(x).data)

        def dec(b: bytes) -> np.ndarray:
            x = np.frombuffer(dctx.decompress(b, max_output_size=int(np.prod(full))), np.uint8).reshape(tshape)
            if tdelta:
                x = np.cumsum(x, axis=-1, dtype=np.uint8)
            return x.transpose(inv) if inv else x

        return fpc, enc, dec

    return make


def _blosc(fpc: int, shuffle: int) -> Callable[[tuple[int, ...]], Codec]:
    def make(shape: tuple[int, ...]) -> Codec:
        from numcodecs import Blosc

        c = Blosc(cname="zstd", clevel=3, shuffle=shuffle)
        full = (fpc, *shape)
        return fpc, (lambda x: c.encode(np.ascontiguousarray(x))), \
            (lambda b: np.frombuffer(c.decode(b), np.uint8).reshape(full))

    return make


def _image(name: str) -> Callable[[tuple[int, ...]], Codec] | None:
    sys.path.insert(0, str(HERE / ".deps"))
    try:
        import imagecodecs as ic
    except ImportError:
        return None
    fns = {"png": (ic.png_encode, ic.png_decode, {}),
           "webp-lossless": (ic.webp_encode, ic.webp_decode, {"lossless": True}),
           "jpegxl-lossless": (ic.jpegxl_encode, ic.jpegxl_decode, {"lossless": True, "effort": 1})}
    enc, dec, kw = fns[name]

    def make(shape: tuple[int, ...]) -> Codec:
        return 1, (lambda x: bytes(enc(x[0], **kw))), (lambda b: dec(b)[None])

    make.stride = 10  # type: ignore[attr-defined] # slow encoders: every 10th frame (one frame per chunk)
    return make


def codec_candidates(frames: dict[str, np.ndarray], quick: bool,
                     first: dict[str, np.ndarray] | None = None) -> dict[str, Callable[[str, tuple[int, ...]], Codec]]:
    """Every codec of the table; ``first`` (each camera's first-episode frames) adds the store's
    own default, a raw-content dictionary of evenly spaced frames of that episode."""
    planar = (0, 3, 1, 2)  # T,C,H,W: zarr's transpose codec, a core v3 codec
    time_inner = (1, 2, 3, 0)  # H,W,C,T
    c: dict[str, Callable[[str, tuple[int, ...]], Codec]] = {}

    def add(name: str, factory: Callable[[tuple[int, ...]], Codec] | None) -> None:
        if factory is not None:
            c[name] = lambda cam, shape, f=factory: f(shape)
            c[name].stride = getattr(factory, "stride", 1)  # type: ignore[attr-defined]

    for lvl in ((3,) if quick else (1, 3, 6)):
        add(f"zstd:{lvl} fpc1", _zstd(lvl, 1))
    for fpc in ((4,) if quick else (2, 4, 8)):
        add(f"zstd:3 fpc{fpc}", _zstd(3, fpc))
        add(f"zstd:3 fpc{fpc} planar", _zstd(3, fpc, planar))
    if not quick:
        add("zstd:1 fpc4", _zstd(1, 4))
        add("zstd:1 fpc4 planar", _zstd(1, 4, planar))
        add("zstd:3 fpc1 planar", _zstd(3, 1, planar))
        add("zstd:3 fpc4 time-delta", _zstd(3, 4, time_inner, tdelta=True))
        add("zstd:3 fpc8 time-delta", _zstd(3, 8, time_inner, tdelta=True))
        add("blosc-zstd:3 bitshuffle fpc1", _blosc(1, 2))
        add("blosc-zstd:3 bitshuffle fpc4", _blosc(4, 2))
    def trained(size: int) -> dict[str, zstandard.ZstdCompressionDict]:
        """One dictionary per stream, trained on every 8th sample frame."""
        return {cam: zstandard.train_dictionary(size, [fr[i].tobytes() for i in range(0, fr.shape[0], 8)][:2000],
                                                level=3) for cam, fr in frames.items()}

    dicts = trained(112_640)
    c["zstd:3 fpc1 + trained dictionary"] = lambda cam, shape: _zstd(3, 1, dict_data=dicts[cam])(shape)
    if first:
        sys.path.insert(0, str(ROOT))
        from ldp_data.store.zstd_dict import sample_dictionary

        raw = {cam: zstandard.ZstdCompressionDict(sample_dictionary(fr), dict_type=zstandard.DICT_TYPE_RAWCONTENT)
               for cam, fr in first.items()}
        c["zstd:3 fpc1 + raw dictionary of episode 1 (default)"] = lambda cam, shape: _zstd(3, 1, dict_data=raw[cam])(shape)
    if not quick:  # smaller dictionaries: less to keep in cache per decode, less shared context
        for kib in (16, 32, 64):
            d_k = trained(kib * 1024)
            c[f"zstd:3 fpc1 + trained dictionary {kib} KiB"] = functools.partial(
                lambda cam, shape, d: _zstd(3, 1, dict_data=d[cam])(shape), d=d_k)
    if not quick:
        for name in ("png", "webp-lossless", "jpegxl-lossless"):
            add(f"imagecodecs {name}", _image(name))
    return c


def measure_codec(make: Callable[[str, tuple[int, ...]], Codec], frames: dict[str, np.ndarray],
                  rng: np.random.Generator, probes: int) -> dict[str, float]:
    """Size and encode speed over the sample (every ``make.stride``-th frame for slow image
    codecs), bit-exact round trips, decode times of random frames and windows."""
    nbytes = 0
    enc_s = 0.0
    n_frames = 0
    one: list[float] = []
    win: list[float] = []
    stride = getattr(make, "stride", 1)
    for cam, fr in frames.items():
        fpc, enc, dec = make(cam, fr.shape[1:])
        fr = fr[::stride]
        n = fr.shape[0] - fr.shape[0] % fpc
        t = time.perf_counter()
        chunks = [enc(fr[i : i + fpc]) for i in range(0, n, fpc)]
        enc_s += time.perf_counter() - t
        nbytes += sum(len(b) for b in chunks)
        n_frames += n
        for k in range(0, n, max(1, n // 50)):  # bit-exact round trip on a spread of chunks
            got = dec(chunks[k // fpc])
            if not np.array_equal(got, fr[k - k % fpc : k - k % fpc + fpc]):
                raise SystemExit(f"codec round trip is not bit-exact ({cam}, frame {k})")
        for i in rng.integers(0, n - WINDOW, size=probes // stride):
            t = time.perf_counter()
            dec(chunks[i // fpc])[i % fpc].copy()
            one.append(time.perf_counter() - t)
            t = time.perf_counter()
            lo, hi = i // fpc, (i + WINDOW - 1) // fpc
            np.concatenate([dec(chunks[k]) for k in range(lo, hi + 1)])[i - lo * fpc : i - lo * fpc + WINDOW]
            win.append(time.perf_counter() - t)
    return {"bytes_per_frame": nbytes / n_frames, "encode_fps": n_frames / enc_s,
            "frame_us": statistics.median(one) * 1e6, "window_us": statistics.median(win) * 1e6}


def png_per_frame(frames: dict[str, np.ndarray]) -> float:
    from PIL import Image

    total = n = 0
    for fr in frames.values():
        for x in fr:
            buf = io.BytesIO()
            Image.fromarray(x).save(buf, format="PNG")
            total += buf.tell()
            n += 1
    return total / n


# -- part 2: stores -------------------------------------------------------------------------
def floor_child(src: str) -> None:
    """h5py read of every demo (images, low-dim, actions) + zstd-3 of every frame, one thread."""
    cctx = zstandard.ZstdCompressor(level=3)
    t = time.perf_counter()
    steps = 0
    with h5py.File(src, "r") as f:
        for d in demo_names(f):
            g = f["data"][d]
            for k, ds in g["obs"].items():
                a = ds[()]
                if k.endswith("_image"):
                    for fr in a:
                        cctx.compress(fr.data)
            g["actions"][()]
            steps += g["actions"].shape[0]
    print(json.dumps({"seconds": time.perf_counter() - t, "steps": steps,
                      "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}))


def ingest_child(srcs: list[str], store: str, layout: dict) -> None:
    from ldp_data.sources.base import ingest_sources, iter_factories, start_early
    from ldp_data.sources.robomimic import RobomimicOptions, RobomimicSource
    from ldp_data.store import Store

    kw = {k: layout[k] for k in ("image_codec", "frames_per_chunk") if k in layout}
    if "frames_per_chunk" in kw:
        kw["steps_per_shard"] = max(256, kw["frames_per_chunk"])
    workers = layout.get("workers")
    factories = iter_factories(srcs, functools.partial(RobomimicSource, options=RobomimicOptions()))
    t = time.perf_counter()
    start_early(factories, workers)  # as `ingest robomimic` does, before it opens the store (and
    with _DescendantRss() as worker_rss:  # before this starts a thread: it may fork the workers then)
        with Store.create(store, **kw) as st:
            s = ingest_sources(st, factories, command="bench", args={}, workers=workers)
    print(json.dumps({"seconds": time.perf_counter() - t, "steps": s.steps_added,
                      "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
                      "worker_peak_rss_mb": max(worker_rss.peak_mb,
                                                resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024)}))


class _DescendantRss:
    """The largest RSS any descendant process reached, sampled every 20 ms: ingest workers fork
    from a fork server, so they are not this process's children and RUSAGE_CHILDREN never sees
    them."""

    def __init__(self) -> None:
        import threading

        self.peak_mb = 0.0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        import psutil

        me = psutil.Process()
        while not self._stop.wait(0.02):
            for p in me.children(recursive=True):
                try:
                    self.peak_mb = max(self.peak_mb, p.memory_info().rss / 2**20)
                except psutil.Error:
                    continue

    def __enter__(self) -> _DescendantRss:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()


def child(args: list[str], tree: str | None = None) -> dict:
    """Run this script's ``args`` part in a fresh process, with the ldp-data of ``tree`` (default:
    this one) first on its path."""
    env = dict(os.environ, PYTHONPATH=tree or str(ROOT))
    proc = subprocess.run([sys.executable, __file__, *args], capture_output=True, text=True, cwd=ROOT, env=env)
    if proc.returncode:
        raise SystemExit(proc.stderr[-3000:])
    return json.loads(proc.stdout.strip().splitlines()[-1])


def dir_size(p: Path) -> int:
    return sum(f.stat().st_size for f in p.rglob("*") if f.is_file())


def image_bytes(store: Path) -> int:
    return sum(dir_size(d) for d in (store / "data" / "obs").glob("*_image"))


def read_times(store: Path, cams: list[str], rng: np.random.Generator, reads: int) -> tuple[float, float]:
    """Median-free rates: random single steps (both cameras) and random 9-step windows per second."""
    from ldp_data.store import Store

    st = Store.open(store)
    names = [f"obs/{c}_image" for c in cams]
    recs = [r for r in st.episodes() if r.length >= WINDOW]
    steps = rng.integers(0, st.n_steps, size=reads)
    wins = [(r.id, int(rng.integers(0, r.length - WINDOW + 1))) for r in (recs[i] for i in rng.integers(0, len(recs), size=reads))]
    for n in names:
        st.read_frame(n, 0)
    t = time.perf_counter()
    for i in steps:
        for n in names:
            st.read_frame(n, int(i))
    step_rate = reads / (time.perf_counter() - t)
    t = time.perf_counter()
    for ep, s in wins:
        st.read_steps(ep, s, s + WINDOW, streams=names)
    return step_rate, reads / (time.perf_counter() - t)


def zarr_reads_back(store: Path, src: Path, cams: list[str]) -> bool:
    """Plain zarr-python (no ldp-data code) reads the first and last demo's frames bit-exact."""
    import zarr

    if "ldp_data.zstd_dict" in (store / "data" / "obs" / f"{cams[0]}_image" / "zarr.json").read_text():
        import ldp_data.store.zstd_dict  # noqa: F401 - the optional layout: zarr-python needs its codec registered
    root = zarr.open_group(str(store), mode="r")
    ends = root["meta/episode_ends"][:]
    with h5py.File(src, "r") as f:
        names = demo_names(f)
        for k in (0, len(names) - 1):
            lo = int(ends[k - 1]) if k else 0
            for c in cams:
                want = f["data"][names[k]]["obs"][f"{c}_image"][()]
                got = root[f"data/obs/{c}_image"][lo : lo + want.shape[0]]
                if not np.array_equal(got, want):
                    return False
    return True


def store_layouts(quick: bool) -> dict[str, dict]:
    from ldp_data.models import StoreInfo

    d = StoreInfo.model_fields
    default = {"image_codec": d["image_codec"].default, "frames_per_chunk": d["frames_per_chunk"].default}
    layouts = {f"default ({default['image_codec']} fpc{default['frames_per_chunk']})": default}
    if quick:
        return layouts
    for codec, fpc in (("zstd:3", 1), ("zstd:3", 2), ("zstd:3", 4), ("zstd:3", 8), ("zstd:1", 8), ("zstd-dict:3", 1)):
        if (codec, fpc) != (default["image_codec"], default["frames_per_chunk"]):
            layouts[f"{codec} fpc{fpc}"] = {"image_codec": codec, "frames_per_chunk": fpc}
    return layouts


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--source", type=Path, help="robomimic HDF5 with image observations (default: render one)")
    ap.add_argument("--episodes", type=int, default=60, help="rollouts to render when no --source is given")
    ap.add_argument("--reps", type=int, default=3, help="alternating repetitions (medians are printed)")
    ap.add_argument("--reads", type=int, default=1000, help="random steps and windows read per store and rep")
    ap.add_argument("--sample-steps", type=int, default=3000, help="frames per camera in the codec table")
    ap.add_argument("--parts", default="codecs,stores,rss", help="comma-separated: codecs, stores, rss")
    ap.add_argument("--workers", type=_workers_arg, nargs="+", default=[None, 0, 1, 2],
                    help="ingest workers to compare (default layout); 'auto' is the CLI's default (auto_workers)")
    ap.add_argument("--only-default", action="store_true", help="stores part: the default layout only (floor and workers)")
    ap.add_argument("--baseline-tree", type=Path, help="stores part: also ingest with the ldp-data of this checkout "
                    "(older code), in the same rounds, and print the per-round ratio")
    ap.add_argument("--json", action="store_true", help="print every figure as one JSON object on stdout")
    ap.add_argument("--smoke", action="store_true", help="tiny synthetic sizes that finish in seconds, so CI can check the script still runs (the figures mean nothing)")
    args = ap.parse_args()
    global OUT
    if args.smoke:
        args.reps, args.reads, args.sample_steps, args.workers = 1, 20, 100, [None, 2]
        OUT = Path(tempfile.mkdtemp(prefix="bench_layout_"))
    OUT.mkdir(parents=True, exist_ok=True)
    say = (lambda *a: print(*a, file=sys.stderr)) if args.json else print
    src = args.source or (synthetic_source(200) if args.smoke else render_source(args.episodes, 150))
    if not src.exists():
        raise SystemExit(f"{src}: no such file")
    cams = cameras_in(src)
    parts = set(args.parts.split(","))
    result: dict = {"source": src.name, "cameras": cams, "cpus": os.cpu_count(), "reps": args.reps}
    with h5py.File(src, "r") as f:
        result["steps"] = sum(f["data"][d]["actions"].shape[0] for d in demo_names(f))
        result["episodes"] = len(f["data"])
    say(f"# image layouts on {src.name}: {result['episodes']} episodes, {result['steps']} steps, "
        f"cameras {', '.join(cams)}, {os.cpu_count()} CPUs, {args.reps} alternating reps (medians)")
    rng = np.random.default_rng(0)

    if "codecs" in parts:
        frames = sample_frames(src, args.sample_steps)
        n = next(iter(frames.values())).shape[0]
        png = png_per_frame(frames)
        with h5py.File(src, "r") as f:
            first = {c: f["data"][demo_names(f)[0]]["obs"][f"{c}_image"][()] for c in frames}
        cands = codec_candidates(frames, quick=args.smoke, first=first)
        runs: dict[str, list[dict]] = {k: [] for k in cands}
        names = list(cands)
        for rep in range(args.reps):
            for name in names[rep % len(names):] + names[: rep % len(names)]:
                if rep and getattr(cands[name], "stride", 1) > 1:
                    continue  # slow encoders: one pass (their decode times are not close calls)
                runs[name].append(measure_codec(cands[name], frames, rng, 20 if args.smoke else 300))
        base = "zstd:3 fpc1"
        table = {}
        for name, rs in runs.items():
            table[name] = {k: statistics.median(r[k] for r in rs) for k in rs[0]}
            table[name]["vs_png"] = table[name]["bytes_per_frame"] / png
        say(f"\n## codecs: {n} consecutive frames per camera; PNG (PIL default) {png:,.0f} B/frame")
        say(f"{'candidate':<34} {'B/frame':>8} {'vs PNG':>7} {'enc f/s':>8} {'frame µs':>9} {'window µs':>10}  (vs {base})")
        for name, r in table.items():
            b = table.get(base, r)
            say(f"{name:<34} {r['bytes_per_frame']:8,.0f} {r['vs_png']:7.2f} {r['encode_fps']:8,.0f} "
                f"{r['frame_us']:9.1f} {r['window_us']:10.1f}  ({r['frame_us'] / b['frame_us']:.2f}x / "
                f"{r['window_us'] / b['window_us']:.2f}x)")
        result["codecs"] = {"png_bytes_per_frame": png, "sample_frames_per_camera": n, "candidates": table}

    if "stores" in parts:
        png_bytes, n_png = png_total(src)
        say(f"\n## stores: PNG of all {n_png} frames {png_bytes / 1e6:.1f} MB (PIL default, one file per frame)")
        layouts = store_layouts(quick=args.smoke or args.only_default)
        first = next(iter(layouts))
        jobs = [("floor", None)] + [(name if w is None else f"{name} | workers {w}", {**lay, "workers": w})
                                    for name, lay in layouts.items() for w in (args.workers if name == first else [None])]
        baseline = "baseline tree, default" if args.baseline_tree else None
        if baseline:
            jobs.insert(2, (baseline, {**layouts[first], "workers": None, "tree": str(args.baseline_tree.resolve())}))
        runs = {name: [] for name, _ in jobs}
        for rep in range(args.reps):
            for name, lay in jobs[rep % len(jobs):] + jobs[: rep % len(jobs)]:
                if lay is None:
                    runs[name].append(child(["_floor", str(src)]))
                    continue
                store = OUT / f"layout_{abs(hash(name))}.zarr"
                shutil.rmtree(store, ignore_errors=True)
                tree = lay.get("tree")
                r = child(["_ingest", json.dumps({k: v for k, v in lay.items() if k != "tree"}), str(store), str(src)], tree)
                r["image_mb"] = image_bytes(store) / 1e6
                r["store_mb"] = dir_size(store) / 1e6
                if lay.get("workers") is None and tree is None:  # reads do not depend on the workers (same bytes)
                    r["step_rate"], r["window_rate"] = read_times(store, cams, rng, args.reads)
                    if rep == 0:
                        r["zarr_bit_exact"] = zarr_reads_back(store, src, cams)
                        if not r["zarr_bit_exact"]:
                            raise SystemExit(f"{name}: plain zarr-python did not read the frames back bit-exact")
                runs[name].append(r)
                shutil.rmtree(store, ignore_errors=True)
        floor = statistics.median(r["steps"] / r["seconds"] for r in runs["floor"])
        table = {"floor": {"steps_per_s": floor}}
        ref = "zstd:3 fpc1" if "zstd:3 fpc1" in runs else first
        for name, rs in runs.items():
            if name == "floor":
                continue
            row = {"steps_per_s": statistics.median(r["steps"] / r["seconds"] for r in rs),
                   "vs_floor": statistics.median(r["steps"] / r["seconds"] / floor for r in rs),
                   "peak_rss_mb": max(r["peak_rss_mb"] for r in rs), "store_mb": rs[0]["store_mb"],
                   "image_mb": rs[0]["image_mb"], "vs_png": rs[0]["image_mb"] * 1e6 / png_bytes}
            if "step_rate" in rs[0]:
                row["steps_read_per_s"] = statistics.median(r["step_rate"] for r in rs)
                row["windows_per_s"] = statistics.median(r["window_rate"] for r in rs)
                row["zarr_bit_exact"] = rs[0].get("zarr_bit_exact")
            table[name] = row
        say(f"floor (h5py read + zstd-3 per frame, 1 thread): {floor:,.0f} steps/s")
        say(f"{'layout':<32} {'ingest st/s':>11} {'vs floor':>8} {'RSS MB':>7} {'images MB':>9} {'vs PNG':>7} "
            f"{'steps/s':>8} {'win/s':>7}  (read rates vs {ref})")
        for name, r in table.items():
            if name == "floor":
                continue
            reads = ""
            if "steps_read_per_s" in r:
                b = table[ref]
                reads = (f"{r['steps_read_per_s']:8,.0f} {r['windows_per_s']:7,.0f}  ({r['steps_read_per_s'] / b['steps_read_per_s']:.2f}x"
                         f" / {r['windows_per_s'] / b['windows_per_s']:.2f}x)")
            say(f"{name:<32} {r['steps_per_s']:11,.0f} {r['vs_floor']:8.2f} {r['peak_rss_mb']:7.0f} {r['image_mb']:9.1f} "
                f"{r['vs_png']:7.2f} {reads}")
        if baseline:
            pairs = [a["steps"] / a["seconds"] / (b["steps"] / b["seconds"]) for a, b in zip(runs[first], runs[baseline], strict=True)]
            table[first]["vs_baseline"] = statistics.median(pairs)
            say(f"{first} now / baseline tree, per round: {', '.join(f'{x:.2f}' for x in pairs)}; "
                f"median {table[first]['vs_baseline']:.2f}x")
        result["stores"] = {"png_mb": png_bytes / 1e6, "png_frames": n_png, "layouts": table}

    if "rss" in parts:
        big = OUT / f"{src.stem}_x3.hdf5"
        if not big.exists():
            make_copies(src, big, 3)
        rows = {}
        for w in args.workers:
            for s in (src, big):
                store = OUT / "layout_rss.zarr"
                shutil.rmtree(store, ignore_errors=True)
                r = child(["_ingest", json.dumps({"workers": w}), str(store), str(s)])
                shutil.rmtree(store, ignore_errors=True)
                rows[f"workers {'auto' if w is None else w}, {s.name}"] = {"steps": r["steps"], "peak_rss_mb": r["peak_rss_mb"],
                                                  "worker_peak_rss_mb": r["worker_peak_rss_mb"],
                                                  "steps_per_s": r["steps"] / r["seconds"]}
        say("\n## ingest peak RSS at two file sizes (default layout)")
        for k, r in rows.items():
            say(f"{k:<48} {r['steps']:>7} steps  peak RSS {r['peak_rss_mb']:6.0f} MB (largest worker process "
                f"{r['worker_peak_rss_mb']:4.0f} MB)  {r['steps_per_s']:7,.0f} steps/s")
        result["rss"] = rows
        if args.smoke:
            big.unlink()
    if args.json:
        print(json.dumps(result, indent=1, default=float))
    if args.smoke:
        shutil.rmtree(OUT, ignore_errors=True)


def _workers_arg(text: str) -> int | None:
    return None if text == "auto" else int(text)


def make_copies(src: Path, dst: Path, times: int) -> None:
    """A file with every demo of ``src`` ``times`` times (renumbered), the same attributes; each
    copy's first action moved by one float step, so the store does not skip it as a duplicate."""
    tmp = dst.with_suffix(".partial")
    with h5py.File(src, "r") as f, h5py.File(tmp, "w") as g:
        data = g.create_group("data")
        for k, v in f["data"].attrs.items():
            data.attrs[k] = v
        k = 0
        for _ in range(times):
            for d in demo_names(f):
                f.copy(f["data"][d], data, name=f"demo_{k}")
                if k >= len(f["data"]):  # the store skips an episode it already holds: make each copy differ
                    a = data[f"demo_{k}"]["actions"]
                    v = np.float32(a[0, 0])  # the store keeps actions as float32: step in float32
                    for _ in range(k // len(f["data"])):  # copy c: c float steps up
                        v = np.nextafter(v, np.float32(np.inf))
                    a[0, 0] = v
                k += 1
        if "mask" in f:
            f.copy(f["mask"], g, name="mask")
    tmp.rename(dst)


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == "_floor":
        floor_child(sys.argv[2])
    elif len(sys.argv) > 1 and sys.argv[1] == "_ingest":
        ingest_child(sys.argv[4:], sys.argv[3], json.loads(sys.argv[2]))
    else:
        main()
