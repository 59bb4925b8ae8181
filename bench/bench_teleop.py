"""Teleop ingest: throughput vs the bare ``mcap`` reader, and peak RSS vs recording length.

The recording: two cameras (640x480 by default) at 30 Hz (CompressedImage JPEG, as DROID-style
rigs record), JointState at 100 Hz, a leader-arm command at 50 Hz and a ``/episode`` Bool
marker (true at the start of each demonstration, false at its end): ``--episode-s`` long demos
with ``--idle-s`` between them, for ``--minutes`` (several values: one recording each). It is
written to a temporary directory with the real writers (``mcap_ros2``'s MCAP writer, or
``rosbags``' rosbag2 writer with ``--format rosbag2-sqlite3`` / ``rosbag2-mcap``) and deleted.

Each measurement runs in a fresh process, so its peak RSS (``ru_maxrss``) is its own:

* floor (MCAP only): ``mcap.reader.make_reader(f).iter_messages()`` over every message;
* ingest: ``ingest_sources`` with a ``TeleopSource`` into a new store, as ``ldp-data ingest
  mcap`` runs it (decode joints, sync to a 30 Hz grid, split at the markers, decode + resize the
  frames kept steps use, append each episode).

Ingest streams one episode at a time, so peak RSS should not grow with the recording's length:
the last line prints the largest / smallest peak RSS over the ``--minutes`` given.

Usage: python bench/bench_teleop.py [--minutes 2 10] [--size 64] [--format mcap] [--json OUT] [--keep DIR]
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
CAMS = ("/cam/front/compressed", "/cam/wrist/compressed")
MARKER = "/episode"


def _jpegs(n: int, seed: int, hw: tuple[int, int] = (480, 640)) -> list[bytes]:
    from PIL import Image

    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0 : hw[0], 0 : hw[1]]
    out = []
    for i in range(n):
        img = np.stack([(xx + 7 * i) % 256, (yy + 3 * i) % 256, ((xx + yy) // 4 + i) % 256], axis=2).astype(np.uint8)
        img = np.clip(img.astype(int) + rng.integers(-8, 8, img.shape), 0, 255).astype(np.uint8)
        buf = io.BytesIO()
        Image.fromarray(img).save(buf, format="JPEG", quality=90)
        out.append(buf.getvalue())
    return out


def _events(minutes: float, episode_s: float, idle_s: float) -> list[tuple[int, str, int]]:
    """(time ns since start, topic, index) of every message, sorted by time."""
    dur = minutes * 60.0
    rng = np.random.default_rng(0)
    events: list[tuple[int, str, int]] = []
    for topic, hz in (("/joint_states", 100), ("/leader/joint_states", 50), *((c, 30) for c in CAMS)):
        n = int(dur * hz)
        t = (np.arange(n) / hz + rng.uniform(0, 0.002, n)) * 1e9
        events.extend((int(x), topic, k) for k, x in enumerate(t))
    k, t = 0, 0.5
    while t + episode_s <= dur:  # start (even index) / stop (odd index) markers
        events.append((int(t * 1e9), MARKER, k))
        events.append((int((t + episode_s) * 1e9), MARKER, k + 1))
        k, t = k + 2, t + episode_s + idle_s
    events.sort()
    return events


def generate(path: Path, minutes: float, *, episode_s: float = 30.0, idle_s: float = 2.0,
             camera: tuple[int, int] = (480, 640), fmt: str = "mcap", chunk_kib: int = 4096) -> dict[str, int]:
    """Write the recording with the real writers; returns the message count per topic."""
    events = _events(minutes, episode_s, idle_s)
    cams = {c: _jpegs(60, i + 1, camera) for i, c in enumerate(CAMS)}
    counts: dict[str, int] = {}

    def plain(t_ns: int, topic: str, k: int) -> tuple[str, dict]:
        stamp = {"sec": (T0 + t_ns) // 1_000_000_000, "nanosec": (T0 + t_ns) % 1_000_000_000}
        if topic in cams:
            return "sensor_msgs/msg/CompressedImage", {"header": {"stamp": stamp, "frame_id": topic}, "format": "jpeg",
                                                        "data": cams[topic][k % 60]}
        if topic == MARKER:
            return "std_msgs/msg/Bool", {"data": k % 2 == 0}
        q = np.sin(t_ns / 1e9 * np.linspace(0.1, 0.7, 7))
        return "sensor_msgs/msg/JointState", {"header": {"stamp": stamp, "frame_id": ""}, "name": JOINTS,
                                              "position": q.tolist(), "velocity": [], "effort": []}

    if fmt == "mcap":
        from mcap_ros2.writer import Writer
        from rosbags.typesys import Stores, get_typestore

        ts = get_typestore(Stores.ROS2_HUMBLE)
        types = ("sensor_msgs/msg/JointState", "sensor_msgs/msg/CompressedImage", "std_msgs/msg/Bool")
        with open(path, "wb") as f:
            w = Writer(f, chunk_size=chunk_kib * 1024)
            sch = {t: w.register_msgdef(t, ts.generate_msgdef(t, ros_version=2)[0]) for t in types}
            for t_ns, topic, k in events:
                mt, msg = plain(t_ns, topic, k)
                w.write_message(topic, sch[mt], msg, log_time=T0 + t_ns + 3_000_000, publish_time=T0 + t_ns)
                counts[topic] = counts.get(topic, 0) + 1
            w.finish()
        return counts
    from rosbags.rosbag2 import StoragePlugin
    from rosbags.rosbag2 import Writer as BagWriter

    from tests.teleop_fixtures import _typestore, to_rosbags

    ts = _typestore()
    plugin = StoragePlugin.SQLITE3 if fmt == "rosbag2-sqlite3" else StoragePlugin.MCAP
    with BagWriter(path, version=9, storage_plugin=plugin) as w:
        conns: dict[str, object] = {}
        for t_ns, topic, k in events:
            mt, msg = plain(t_ns, topic, k)
            if topic not in conns:
                conns[topic] = w.add_connection(topic, mt, typestore=ts)
            w.write(conns[topic], T0 + t_ns + 3_000_000, ts.serialize_cdr(to_rosbags(ts, mt, msg), mt))
            counts[topic] = counts.get(topic, 0) + 1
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


def mapping(size: int):
    from ldp_data.sources.teleop import parse_mapping

    return parse_mapping({
        "rate_hz": 30,
        "streams": {
            "obs/joint_pos": {"topic": "/joint_states", "field": "position", "joints": JOINTS, "max_age_s": 0.05},
            "obs/front_image": {"topic": CAMS[0], "size": [size, size], "max_age_s": 0.07},
            "obs/wrist_image": {"topic": CAMS[1], "size": [size, size], "max_age_s": 0.07},
        },
        "action": {"source": "topic", "stream": {"topic": "/leader/joint_states", "field": "position",
                                                 "joints": JOINTS, "interp": "hold", "max_age_s": 0.05}},
        "segmentation": {"mode": "marker", "marker_topic": MARKER, "marker_field": "data"},
    })


def run_ingest(path: str, size: int, store_dir: str, kind: str) -> dict[str, float]:
    """``ingest_sources`` + ``TeleopSource`` into a new store: what ``ldp-data ingest mcap`` runs."""
    from ldp_data.sources.base import ingest_sources
    from ldp_data.sources.teleop.ingest import TeleopSource
    from ldp_data.store import Store

    m = mapping(size)
    t = time.perf_counter()
    with Store.create(store_dir) as st:
        summary = ingest_sources(st, [lambda: TeleopSource(path, m, kind=kind)], command="ingest mcap", args={})
    dt = time.perf_counter() - t
    frames = summary.steps_added * 2
    return {"seconds": dt, "episodes": len(summary.added), "steps": summary.steps_added, "output_frames": frames,
            "frames_per_s": frames / dt}


def _child(which: str, *args: str) -> dict[str, float]:
    out = subprocess.run([sys.executable, __file__, "--child", which, *args], capture_output=True, text=True)
    if out.returncode:
        raise SystemExit(f"bench child {which} failed:\n{out.stderr[-3000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def measure(minutes: float, tmp: Path, a: argparse.Namespace) -> dict[str, object]:
    """Generate one recording, run floor and ingest in fresh processes, delete it."""
    suffix = ".mcap" if a.format == "mcap" else ""
    name = f"teleop_{minutes:g}min_{a.camera[0]}x{a.camera[1]}_{a.episode_s:g}s_{a.format}{suffix}"
    rec = (a.keep or tmp) / name
    if a.keep and rec.exists():  # reuse a kept recording (e.g. to run two versions of the code on it)
        counts, gen = {"(kept)": 0}, 0.0
    else:
        (a.keep or tmp).mkdir(parents=True, exist_ok=True)
        t = time.perf_counter()
        counts = generate(rec, minutes, episode_s=a.episode_s, idle_s=a.idle_s, camera=a.camera, fmt=a.format,
                          chunk_kib=a.chunk_kib)
        gen = time.perf_counter() - t
    nbytes = sum(f.stat().st_size for f in ([rec] if rec.is_file() else rec.rglob("*")))
    print(f"recording: {minutes:g} min ({a.format}), {sum(counts.values())} messages, {nbytes / 2**20:.0f} MiB, "
          f"generated in {gen:.1f} s")
    kind = "mcap" if a.format == "mcap" else "rosbag"
    row: dict[str, object] = {"minutes": minutes, "messages": sum(counts.values()), "file_MiB": nbytes / 2**20}
    if a.format == "mcap":
        floor = _child("floor", str(rec))
        print(f"  bare mcap iter_messages: {floor['msg_per_s']:9.0f} msg/s ({floor['seconds']:.1f} s, "
              f"{floor['payload_MiB_per_s']:.0f} MiB/s payload), peak RSS {floor['peak_rss_MiB']:.0f} MiB")
        row["floor"] = floor
    ing = _child("ingest", str(rec), str(a.size), str(tmp / "store.zarr"), kind)
    shutil.rmtree(tmp / "store.zarr", ignore_errors=True)
    print(f"  teleop ingest + store  : {ing['frames_per_s']:7.0f} frames/s ({ing['seconds']:.1f} s, {ing['episodes']} "
          f"episodes, {ing['output_frames']} frames of {a.size}x{a.size}), peak RSS {ing['peak_rss_MiB']:.0f} MiB")
    if a.format == "mcap":
        print(f"  ingest / floor time: {ing['seconds'] / row['floor']['seconds']:.1f}x")  # type: ignore[index]
    row["ingest"] = ing
    if not a.keep:
        shutil.rmtree(rec, ignore_errors=True) if rec.is_dir() else rec.unlink()
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, nargs="+", default=[2.0, 10.0], help="one recording per value")
    ap.add_argument("--size", type=int, default=64, help="stored image size (square)")
    ap.add_argument("--camera", default="480x640", help="recorded camera size HxW (JPEG)")
    ap.add_argument("--episode-s", type=float, default=30.0, help="length of each demonstration")
    ap.add_argument("--idle-s", type=float, default=2.0, help="time between demonstrations")
    ap.add_argument("--format", choices=["mcap", "rosbag2-sqlite3", "rosbag2-mcap"], default="mcap")
    ap.add_argument("--chunk-kib", type=int, default=4096,
                    help="MCAP chunk size (a reader holds a chunk or two: keep several chunks per recording)")
    ap.add_argument("--json", type=Path, default=None, help="write the figures here")
    ap.add_argument("--keep", type=Path, default=None,
                    help="write the recordings to this directory and keep them; a run that finds one there reuses it")
    ap.add_argument("--child", nargs="+", help=argparse.SUPPRESS)
    ap.add_argument("--smoke", action="store_true", help="tiny sizes that finish in seconds, so CI can check the script still runs (the figures mean nothing)")
    a = ap.parse_args()
    if a.child:
        which, *rest = a.child
        res = run_floor(rest[0]) if which == "floor" else run_ingest(rest[0], int(rest[1]), rest[2], rest[3])
        res["peak_rss_MiB"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        print(json.dumps(res))
        return
    if a.smoke:
        a.minutes, a.size, a.camera, a.episode_s, a.idle_s = [0.03, 0.06], 16, "48x64", 0.5, 0.2
    h, w = (int(v) for v in a.camera.lower().split("x"))
    a.camera = (h, w)
    tmp = Path(tempfile.mkdtemp(prefix="bench_teleop_"))
    try:
        rows = [measure(m, tmp, a) for m in a.minutes]
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    rss = [float(r["ingest"]["peak_rss_MiB"]) for r in rows]  # type: ignore[index]
    ratio = max(rss) / min(rss)
    print(f"peak RSS of ingest over {', '.join(f'{m:g}' for m in a.minutes)} min: "
          f"{', '.join(f'{v:.0f}' for v in rss)} MiB; largest / smallest = {ratio:.3f}")
    if a.json:
        a.json.write_text(json.dumps({"format": a.format, "size": a.size, "camera": list(a.camera),
                                      "episode_s": a.episode_s, "runs": rows, "rss_ratio": ratio}, indent=2))


if __name__ == "__main__":
    main()
