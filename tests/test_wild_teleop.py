"""Teleop recordings in the wild (issue 12): a multi-rate recording with a dropout, a slow pose
topic, joint states on a sim clock and the topic types robots really publish (Odometry,
PoseWithCovarianceStamped, TFMessage, rcl_interfaces/Log, a burst topic); and an MCAP whose
schema encoding is not the one its messages are decoded with. Written with the real writers."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest
import yaml

from ldp_data.errors import SourceError
from ldp_data.sources.teleop import ingest_recording, parse_mapping
from tests.helpers import assert_one_line_error, run_cli, store_fingerprint
from tests.teleop_fixtures import (
    T0_NS,
    TeleopSpec,
    _typestore,
    base_mapping,
    msgdef,
    teleop_messages,
    to_rosbags,
    write_mcap,
    write_mcap_raw,
)

POSE_HZ = 7.7


def _stamp(ns: int) -> dict[str, int]:
    return {"sec": ns // 1_000_000_000, "nanosec": ns % 1_000_000_000}


def _extra(duration: float) -> list[tuple[str, str, int, dict[str, Any]]]:
    out: list[tuple[str, str, int, dict[str, Any]]] = []
    pose = {"position": {"x": 1.0, "y": 2.0, "z": 0.5}, "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}
    for k in range(int(duration * 20)):
        ns = T0_NS + int(k * 0.05e9)
        out.append(("/odom", "nav_msgs/msg/Odometry", ns, {
            "header": {"stamp": _stamp(ns), "frame_id": "odom"}, "child_frame_id": "base",
            "pose": {"pose": pose, "covariance": [0.0] * 36}, "twist": {"covariance": [0.0] * 36}}))
        out.append(("/tf", "tf2_msgs/msg/TFMessage", ns + 1000, {"transforms": [{
            "header": {"stamp": _stamp(ns), "frame_id": "base"}, "child_frame_id": "ee",
            "transform": {"translation": {"x": 0.1}, "rotation": {"w": 1.0}}}]}))
    for k in range(int(duration * 10)):
        ns = T0_NS + int(k * 0.1e9) + 3_000_000
        out.append(("/amcl_pose", "geometry_msgs/msg/PoseWithCovarianceStamped", ns, {
            "header": {"stamp": _stamp(ns), "frame_id": "map"}, "pose": {"pose": pose, "covariance": [0.0] * 36}}))
    for k in range(3):
        ns = T0_NS + 500_000_000 + k * 100_000  # three messages within 0.2 ms
        out.append(("/burst", "std_msgs/msg/Float64", ns, {"data": float(k)}))
        out.append(("/rosout", "rcl_interfaces/msg/Log", ns + 7, {
            "stamp": _stamp(ns), "level": 20, "name": "node", "msg": "hello", "file": "f.py", "function": "g",
            "line": 3}))
    return out


@pytest.fixture(scope="module")
def wild(tmp_path_factory: pytest.TempPathFactory) -> Path:
    spec = TeleopSpec(duration_s=4.0, pose_hz=POSE_HZ, header_offset_s=-5000.0, dropout=(1.2, 1.45))
    return write_mcap_raw(tmp_path_factory.mktemp("wild") / "wild.mcap", spec, extra=_extra(spec.duration_s))


def test_describe_median_rates_gaps_clocks_and_candidates(wild: Path, tmp_path: Path) -> None:
    proc = run_cli("ingest", "mcap", "--describe", str(wild), "--json")
    assert proc.returncode == 0, proc.stderr
    rows = {r["topic"]: r for r in json.loads(proc.stdout)["topics"]}
    assert rows["/ee_pose"]["rate_hz"] == pytest.approx(POSE_HZ, rel=0.02)
    js = rows["/joint_states"]
    assert js["rate_hz"] == pytest.approx(100, rel=0.05)  # median: the dropout does not lower it
    assert js["longest_gap_s"] == pytest.approx(0.25, abs=0.02) and js["longest_gap_at_s"] == pytest.approx(1.2, abs=0.03)
    assert "another clock" in js["clock_warning"]
    assert "clock_warning" not in rows["/ee_pose"]
    assert rows["/burst"]["rate_hz"] is None  # spans 0.2 ms: no rate, not 10^4 Hz
    assert "pose.pose.position.x" in rows["/odom"]["numeric_fields"]
    assert "level" in rows["/rosout"]["numeric_fields"] and "INFO" not in rows["/rosout"]["numeric_fields"]
    text = run_cli("ingest", "mcap", "--describe", str(wild)).stdout
    burst_line = next(line for line in text.splitlines() if "/burst" in line)
    assert " n/a " in burst_line
    assert "WARNING: header stamps are" in next(line for line in text.splitlines() if "/joint_states " in line)


def test_starter_mapping_fits_the_slowest_topic(wild: Path, tmp_path: Path) -> None:
    starter = tmp_path / "starter.yaml"
    run_cli("ingest", "mcap", "--describe", str(wild), "--emit-mapping", str(starter), check=True)
    text = starter.read_text()
    m = yaml.safe_load(text)
    assert m["rate_hz"] <= POSE_HZ
    by_topic = {e["topic"]: e for e in m["streams"].values()}
    assert by_topic["/odom"]["field"] == "pose.pose" and by_topic["/amcl_pose"]["field"] == "pose.pose"
    assert "/tf" not in by_topic and "/rosout" not in by_topic
    assert by_topic["/ee_pose"]["max_age_s"] >= 1.5 / POSE_HZ * 0.98
    assert by_topic["/joint_states"].get("time_source") != "header"  # header on another clock
    assert "# /rosout (rcl_interfaces/msg/Log)" in text and "candidate fields" in text
    assert "pose.pose.position.x" not in text.split("/odom")[1].split("\n")[0]  # mapped: no candidate list
    eps = ingest_recording(wild, parse_mapping(m))
    total = sum(e.length for e in eps)
    assert total >= 0.8 * 4.0 * m["rate_hz"] * 0.8
    proc = run_cli("ingest", "mcap", str(wild), "--mapping", str(starter), "--store", str(tmp_path / "s.zarr"))
    assert proc.returncode == 0, proc.stderr
    assert "grid steps" not in proc.stderr  # the starter keeps most of the grid


def test_sparse_ingest_and_clock_fallback_are_said_on_the_console(wild: Path, tmp_path: Path) -> None:
    m = base_mapping(rate_hz=30)
    for s in m["streams"].values():
        s["max_age_s"] = 0.05
    mp = tmp_path / "m.yaml"
    mp.write_text(yaml.safe_dump(m))
    proc = run_cli("ingest", "mcap", str(wild), "--mapping", str(mp), "--store", str(tmp_path / "s.zarr"), "--json")
    assert proc.returncode == 0, proc.stderr
    d = json.loads(proc.stdout)
    kept = [w for w in d["warnings"] if "grid steps" in w]
    assert len(kept) == 1 and "wild.mcap" in kept[0] and "rate_hz 30" in kept[0]
    clock = [w for w in d["warnings"] if "another clock" in w]
    assert len(clock) == 1 and "/joint_states" in clock[0] and "using log time" in clock[0]
    assert "warning:" in proc.stderr and "grid steps" in proc.stderr and "another clock" in proc.stderr


def _write_with_schema_encoding(path: Path, topic_encoding: dict[str, str]) -> Path:
    """The teleop recording through the plain mcap writer, CDR payloads, with the schema
    encoding of some topics declared as something else (e.g. protobuf)."""
    from mcap.writer import Writer

    ts = _typestore()
    with open(path, "wb") as f:
        w = Writer(f)
        w.start(profile="ros2", library="ldp-data tests")
        chans: dict[str, int] = {}
        for topic, mt, lg, pb, m in teleop_messages(TeleopSpec(duration_s=2.0)):
            if topic not in chans:
                sid = w.register_schema(mt, topic_encoding.get(topic, "ros2msg"), msgdef(mt).encode())
                chans[topic] = w.register_channel(topic, "cdr", sid)
            w.add_message(chans[topic], lg, bytes(ts.serialize_cdr(to_rosbags(ts, mt, m), mt)), pb)
        w.finish()
    return path


def test_schema_encoding_not_the_decoded_one(tmp_path: Path) -> None:
    store = tmp_path / "s.zarr"
    run_cli("ingest", "mcap", str(write_mcap(tmp_path / "good.mcap", TeleopSpec(duration_s=2.0))), "--mapping",
            str(_mapping_file(tmp_path)), "--store", str(store), check=True)
    before = store_fingerprint(store)
    bad = _write_with_schema_encoding(tmp_path / "proto.mcap", {"/joint_states": "protobuf"})
    with pytest.raises(SourceError, match=r"topic /joint_states: schema encoding 'protobuf' cannot describe 'cdr'"):
        ingest_recording(bad, parse_mapping(base_mapping()))
    proc = run_cli("ingest", "mcap", str(bad), "--mapping", str(_mapping_file(tmp_path)), "--store", str(store))
    assert_one_line_error(proc, "proto.mcap", "/joint_states", "protobuf")
    assert store_fingerprint(store) == before
    # the same mismatch on a topic the mapping does not use is not in the way
    other = _write_with_schema_encoding(tmp_path / "proto_unmapped.mcap", {"/camera/front/compressed": "protobuf"})
    m = base_mapping()
    del m["streams"]["obs/front_image"]
    assert ingest_recording(other, parse_mapping(m))


def _mapping_file(tmp_path: Path) -> Path:
    p = tmp_path / "base.yaml"
    if not p.exists():
        p.write_text(yaml.safe_dump(base_mapping()))
    return p


def test_numeric_fields_lists_every_leaf() -> None:
    from ldp_data.sources.teleop.describe import numeric_fields

    ts = _typestore()
    msg = to_rosbags(ts, "nav_msgs/msg/Odometry", {"pose": {"covariance": [0.0] * 36}, "twist": {"covariance": [0.0] * 36}})
    fields = numeric_fields(msg)
    assert "pose.pose.orientation.w" in fields and "twist.twist.angular.z" in fields
    assert "pose.covariance[0:36]" in fields
    assert not any(f.startswith("header") for f in fields)
