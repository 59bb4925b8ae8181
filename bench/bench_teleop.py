"""Teleop ingest throughput vs the bare ``mcap`` reader, on a generated recording.

The recording: two 640x480 cameras at 30 Hz (CompressedImage JPEG, as DROID-style rigs record),
JointState at 100 Hz and a leader-arm command at 50 Hz, ``--minutes`` long (default 10). It is
written to a temporary directory and deleted afterwards.

Each measurement runs in its own process so peak RSS is its own:

* floor: ``mcap.reader.make_reader(f).iter_messages()`` over every message, no decoding;
* ingest: ``ingest_recording`` (decode joints, sync to a 30 Hz grid, decode + resize the frames
  kept steps use) and then the append of the episode into a new store.

Usage: python bench/bench_teleop.py [--minutes 10] [--size 64] [--keep DIR]
"""

from __future__ import annotations

import argparse
import io
import json
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

JOINTS = [f"panda_joint{i}" for i in range(1, 8)]
T0 = 1_700_000_000_000_000_000


def _jpegs(n: int, seed: int) -> list[bytes]:
    from PIL import Image

    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:480, 0:640]
    out = []
    for i in range(n):
        img = np.stack([(xx + 7 * i) % 256, (yy + 3 * i) % 256, ((xx + yy) // 4 + i) % 256], axis=2).astype(np.uint8)
        img = np.clip(img.astype(int) + rng.integers(-8, 8, img.shape), 0, 255).astype(np.uint8)
        buf = io.BytesIO()
        Image.fromarray(img).save(buf, format="JPEG", quality=90)
        out.append(buf.getvalue())
    return out


def generate(path: Path, minutes: float) -> dict[str, int]:
    from mcap_ros2.writer import Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    defs = {t: ts.generate_msgdef(t, ros_version=2)[0] for t in ("sensor_msgs/msg/JointState", "sensor_msgs/msg/CompressedImage")}
    dur = minutes * 60.0
    rng = np.random.default_rng(0)
    cams = {"/cam/front/compressed": _jpegs(60, 1), "/cam/wrist/compressed": _jpegs(60, 2)}
    events: list[tuple[int, str, int]] = []
    for topic, hz in (("/joint_states", 100), ("/leader/joint_states", 50), *((c, 30) for c in cams)):
        n = int(dur * hz)
        t = (np.arange(n) / hz + rng.uniform(0, 0.002, n)) * 1e9
        events.extend((int(x), topic, k) for k, x in enumerate(t))
    events.sort()
    counts: dict[str, int] = {}
    with open(path, "wb") as f:
        w = Writer(f, chunk_size=4 * 1024 * 1024)
        sch = {k: w.register_msgdef(k, v) for k, v in defs.items()}
        for t_ns, topic, k in events:
            stamp = {"sec": (T0 + t_ns) // 1_000_000_000, "nanosec": (T0 + t_ns) % 1_000_000_000}
            if topic in cams:
                msg = {"header": {"stamp": stamp, "frame_id": topic}, "format": "jpeg", "data": cams[topic][k % 60]}
                s = sch["sensor_msgs/msg/CompressedImage"]
            else:
                q = np.sin(t_ns / 1e9 * np.linspace(0.1, 0.7, 7))
                msg = {"header": {"stamp": stamp, "frame_id": ""}, "name": JOINTS, "position": q.tolist(),
                       "velocity": [], "effort": []}
                s = sch["sensor_msgs/msg/JointState"]
            w.write_message(topic, s, msg, log_time=T0 + t_ns + 3_000_000, publish_time=T0 + t_ns)
            counts[topic] = counts.get(topic, 0) + 1
        w.finish()
    return counts


def run_floor(path: str) -> dict[str, float]:
    from mcap.reader import make_reader

    t = time.perf_counter()
    n = nbytes = 0
    with open(path, "rb") as f:
        for _s, _c, m in make_reader(f).iter_messages():
            n += 1
            nbytes += len(m.data)
    dt = time.perf_counter() - t
    return {"seconds": dt, "messages": n, "msg_per_s": n / dt, "payload_MiB_per_s": nbytes / dt / 2**20}


def run_ingest(path: str, size: int, store_dir: str) -> dict[str, float]:
    from ldp_data.sources.base import ingest_sources
    from ldp_data.sources.teleop import ingest_recording, parse_mapping
    from ldp_data.sources.teleop.ingest import TeleopSource
    from ldp_data.store import Store

    m = parse_mapping({
        "rate_hz": 30,
        "streams": {
            "obs/joint_pos": {"topic": "/joint_states", "field": "position", "joints": JOINTS, "max_age_s": 0.05},
            "obs/front_image": {"topic": "/cam/front/compressed", "size": [size, size], "max_age_s": 0.07},
            "obs/wrist_image": {"topic": "/cam/wrist/compressed", "size": [size, size], "max_age_s": 0.07},
        },
        "action": {"source": "topic", "stream": {"topic": "/leader/joint_states", "field": "position",
                                                 "joints": JOINTS, "interp": "hold", "max_age_s": 0.05}},
        "segmentation": {"mode": "file"},
    })
    t = time.perf_counter()
    eps = ingest_recording(path, m)
    build = time.perf_counter() - t
    msgs = sum(r["read"] for r in eps[0].report["file"]["messages"].values())
    frames = sum(ep.length for ep in eps) * 2
    del eps
    t = time.perf_counter()
    with Store.create(store_dir) as st:
        ingest_sources(st, [lambda: TeleopSource(path, m)], command="ingest mcap", args={})
    full = time.perf_counter() - t
    return {"build_seconds": build, "messages": msgs, "msg_per_s": msgs / build, "output_frames": frames,
            "frames_per_s": frames / build, "ingest_to_store_seconds": full,
            "frames_per_s_to_store": frames / full, "msg_per_s_to_store": msgs / full}


def _child(which: str, *args: str) -> dict[str, float]:
    out = subprocess.run([sys.executable, __file__, "--child", which, *args], capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--size", type=int, default=64, help="stored image size (square)")
    ap.add_argument("--keep", type=Path, default=None, help="keep the recording in this directory")
    ap.add_argument("--child", nargs="+", help=argparse.SUPPRESS)
    ap.add_argument("--smoke", action="store_true", help="tiny sizes that finish in seconds, so CI can check the script still runs (the figures mean nothing)")
    a = ap.parse_args()
    if a.smoke:
        a.minutes, a.size = 0.02, 16
    if a.child:
        which, *rest = a.child
        res = run_floor(rest[0]) if which == "floor" else run_ingest(rest[0], int(rest[1]), rest[2])
        res["peak_rss_MiB"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        print(json.dumps(res))
        return
    tmp = Path(tempfile.mkdtemp(prefix="bench_teleop_"))
    try:
        rec = tmp / "teleop.mcap"
        t = time.perf_counter()
        counts = generate(rec, a.minutes)
        gen = time.perf_counter() - t
        print(f"recording: {a.minutes:g} min, {sum(counts.values())} messages {counts}, "
              f"{rec.stat().st_size / 2**20:.0f} MiB, generated in {gen:.1f} s")
        floor = _child("floor", str(rec))
        ing = _child("ingest", str(rec), str(a.size), str(tmp / "store.zarr"))
        print(f"bare mcap iter_messages : {floor['msg_per_s']:9.0f} msg/s  ({floor['seconds']:.1f} s, "
              f"{floor['payload_MiB_per_s']:.0f} MiB/s payload), peak RSS {floor['peak_rss_MiB']:.0f} MiB")
        print(f"teleop ingest (episodes): {ing['msg_per_s']:9.0f} msg/s  {ing['frames_per_s']:7.0f} frames/s "
              f"({ing['build_seconds']:.1f} s, {ing['output_frames']} frames of {a.size}x{a.size})")
        print(f"teleop ingest + store   : {ing['msg_per_s_to_store']:9.0f} msg/s  {ing['frames_per_s_to_store']:7.0f} "
              f"frames/s ({ing['ingest_to_store_seconds']:.1f} s), peak RSS {ing['peak_rss_MiB']:.0f} MiB")
        print(f"ingest / floor time: {ing['build_seconds'] / floor['seconds']:.1f}x")
        if a.keep:
            a.keep.mkdir(parents=True, exist_ok=True)
            shutil.copy(rec, a.keep / rec.name)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
