"""Fingerprints of teleop ingest on the test fixtures: one JSON line per episode.

Run it on two versions of the code and diff the outputs to show a change kept every episode,
frame, content hash, source key and sync report (paths made relative to the recording).

Usage: python bench/teleop_fingerprint.py OUT.jsonl [--shared-data DIR]
"""

from __future__ import annotations

import argparse
import copy
import json
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def _cases(d: Path, shared: Path | None):
    from tests.teleop_fixtures import (
        T0_NS,
        TeleopSpec,
        base_mapping,
        write_mcap,
        write_mcap_json,
        write_mcap_raw,
        write_rosbag1,
        write_rosbag2,
    )

    recs = {
        "mcap_ros2": (write_mcap(d / "rec.mcap", TeleopSpec()), "mcap"),
        "mcap_raw": (write_mcap_raw(d / "rec_raw.mcap", TeleopSpec()), "mcap"),
        "rosbag1": (write_rosbag1(d / "rec.bag", TeleopSpec()), "rosbag"),
        "rosbag2_mcap": (write_rosbag2(d / "rec_r2", TeleopSpec()), "rosbag"),
        "rosbag2_sqlite": (write_rosbag2(d / "rec_sql", TeleopSpec(), storage="sqlite3"), "rosbag"),
        "gap": (write_mcap(d / "gap.mcap", TeleopSpec(duration_s=4.0, gap=(1.5, 2.5), dropout=None)), "mcap"),
        "jpeg": (write_mcap(d / "jpeg.mcap", TeleopSpec(compressed_format="jpeg", size=(48, 64))), "mcap"),
        "nan": (write_mcap(d / "nan.mcap", TeleopSpec(nan_at=40)), "mcap"),
        "clock": (write_mcap(d / "clock.mcap", TeleopSpec(header_offset_s=100.0)), "mcap"),
        "json": (write_mcap_json(d / "rec.json.mcap", TeleopSpec(dropout=None)), "mcap"),
    }
    marks = [("/episode", "std_msgs/msg/Bool", T0_NS + int(s * 1e9), {"data": v})
             for s, v in ((0.2, True), (1.0, False), (1.6, True), (2.8, False))]
    recs["marker"] = (write_mcap_raw(d / "mark.mcap", TeleopSpec(dropout=None), extra=marks), "mcap")
    cuts = [("/cut", "std_msgs/msg/Bool", T0_NS + int(s * 1e9), {"data": True}) for s in (0.9, 1.9)]
    recs["cuts"] = (write_mcap_raw(d / "cuts.mcap", TeleopSpec(dropout=None), extra=cuts), "mcap")

    def corrupt(at_s):  # CompressedImage messages whose data is not an image, at these times
        return [("/camera/front/compressed", "sensor_msgs/msg/CompressedImage", T0_NS + int(t * 1e9),
                 {"header": {"stamp": {"sec": (T0_NS + int(t * 1e9)) // 10**9, "nanosec": (T0_NS + int(t * 1e9)) % 10**9}},
                  "format": "png", "data": b"not a png"}) for t in at_s]

    gap_spec = TeleopSpec(duration_s=4.0, gap=(1.5, 2.5), dropout=None)
    recs["bad_first"] = (write_mcap_raw(d / "bad_first.mcap", gap_spec, extra=corrupt([0.51, 0.52, 1.0])), "mcap")
    recs["bad_later"] = (write_mcap_raw(d / "bad_later.mcap", gap_spec, extra=corrupt([3.01, 3.02])), "mcap")
    # a 0.9 s burst of bad frames splits the second segment in two
    recs["bad_split"] = (write_mcap_raw(d / "bad_split.mcap", gap_spec,
                                        extra=corrupt([2.9 + 0.01 * k for k in range(90)])), "mcap")

    def var(**over):
        return base_mapping(**over)

    gap = var()
    file_ = var(segmentation={"mode": "file"})
    ref = var(reference={"topic": "/camera/wrist/image_raw"})
    ref["streams"]["obs/wrist_image"]["interp"] = "nearest"
    nxt = var(action={"source": "next_state", "from_stream": "obs/joint_pos", "mode": "delta"})
    align = var()
    align["action"]["align"] = "next"
    opt = var()
    opt["streams"]["obs/ee_pose"]["required"] = False
    opt["streams"]["obs/joint_pos"]["required"] = False
    opt["streams"]["obs/wrist_image"]["required"] = True
    mark = var(segmentation={"mode": "marker", "marker_topic": "/episode", "marker_field": "data"})
    cut = var(segmentation={"mode": "marker", "marker_topic": "/cut"})
    short = var(segmentation={"mode": "gap", "max_gap_s": 0.1, "min_steps": 5})
    for name in ("mcap_ros2", "mcap_raw", "rosbag1", "rosbag2_mcap", "rosbag2_sqlite"):
        yield name, "gap", recs[name], gap
    for mname, m in (("file", file_), ("ref", ref), ("next_state", nxt), ("align_next", align), ("optional", opt),
                     ("short_gaps", short)):
        yield "mcap_ros2", mname, recs["mcap_ros2"], m
    yield "gap", "gap", recs["gap"], gap
    yield "gap", "file", recs["gap"], file_
    yield "jpeg", "gap", recs["jpeg"], gap
    yield "nan", "gap", recs["nan"], gap
    yield "clock", "gap", recs["clock"], gap
    yield "marker", "marker", recs["marker"], mark
    yield "cuts", "cuts", recs["cuts"], cut
    for name in ("bad_first", "bad_later", "bad_split"):
        yield name, "gap", recs[name], gap
    yield "json", "json", recs["json"], {"rate_hz": 10, "streams": {
        "obs/q": {"topic": "/robot_state", "field": "position", "joints": [f"panda_joint{i}" for i in range(1, 8)],
                  "time_source": "header"},
        "obs/front_image": {"topic": "/camera/front/compressed", "size": [16, 16], "max_age_s": 0.14}}}
    if shared is not None and (shared / "bags" / "test_bag_mcap").exists():
        from tests.test_teleop_real import TEST_BAG_MAPPING

        yield "test_bag", "file", (shared / "bags" / "test_bag_mcap", "rosbag"), TEST_BAG_MAPPING


def _scrub(obj, base: str):
    if isinstance(obj, dict):
        return {k: _scrub(v, base) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_scrub(v, base) for v in obj]
    if isinstance(obj, str):
        return obj.replace(base, "<dir>")
    return obj


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out", type=Path)
    ap.add_argument("--shared-data", type=Path, default=None)
    a = ap.parse_args()
    from ldp_data.errors import LdpError
    from ldp_data.sources.teleop import ingest_recording, parse_mapping

    with tempfile.TemporaryDirectory() as td, open(a.out, "w") as out:
        d = Path(td)
        for rec_name, m_name, (path, kind), m in _cases(d, a.shared_data):
            base = str(path.parent)
            try:
                eps = ingest_recording(path, parse_mapping(copy.deepcopy(m)), kind=kind)
            except LdpError as exc:
                out.write(json.dumps({"case": f"{rec_name}/{m_name}", "error": _scrub(str(exc), base)}) + "\n")
                continue
            for ep in eps:
                row = {"case": f"{rec_name}/{m_name}", "key": ep.source_key, "length": ep.length,
                       "hash": ep.content_hash(), "streams": sorted(ep.streams),
                       "report": _scrub(json.loads(json.dumps(ep.report, default=str)), base),
                       "attrs": _scrub(json.loads(json.dumps(ep.attrs, default=str)), base),
                       "info": {k: repr(v) for k, v in sorted(ep.stream_info.items())}}
                out.write(json.dumps(row, sort_keys=True) + "\n")
            print(f"{rec_name}/{m_name}: {len(eps)} episode(s)")


if __name__ == "__main__":
    main()
