"""Teleop ingest on bad input: each case gives a clear one-line error or a reported skip, and the
store is never left half-written."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
import yaml

from ldp_data.errors import ConfigError, SourceError, SourceFieldError
from ldp_data.sources.teleop import ingest_recording, parse_mapping
from ldp_data.sources.teleop.ingest import TeleopSource
from tests.teleop_fixtures import JOINTS, TeleopSpec, base_mapping, write_mcap, write_mcap_raw, write_rosbag2


@pytest.fixture(scope="module")
def good(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_mcap(tmp_path_factory.mktemp("bad") / "good.mcap", TeleopSpec())


def test_not_an_mcap(tmp_path: Path) -> None:
    p = tmp_path / "x.mcap"
    p.write_bytes(b"PK\x03\x04 definitely a zip file, not an mcap" * 4)
    with pytest.raises(SourceError, match=r"x\.mcap: not an MCAP file \(bad magic\)"):
        ingest_recording(p, parse_mapping(base_mapping()))


def test_truncated_mcap_error_or_salvage(tmp_path: Path, good: Path) -> None:
    data = good.read_bytes()
    p = tmp_path / "cut.mcap"
    p.write_bytes(data[: int(len(data) * 0.6)])
    with pytest.raises(SourceError, match=r"cut\.mcap: MCAP is truncated.*--salvage"):
        ingest_recording(p, parse_mapping(base_mapping()))
    eps = ingest_recording(p, parse_mapping(base_mapping()), salvage=True)
    full = ingest_recording(good, parse_mapping(base_mapping()))[0]
    assert len(eps) == 1 and 0 < eps[0].length < full.length
    assert "truncated" in eps[0].tags and eps[0].attrs["truncated"] and eps[0].report["file"]["truncated"]
    n = eps[0].length  # the salvaged steps equal the first steps of the whole file
    for k in full.streams:
        np.testing.assert_array_equal(eps[0].streams[k], full.streams[k][:n], err_msg=k)


def test_absent_topic(good: Path) -> None:
    m = base_mapping()
    m["streams"]["obs/joint_pos"]["topic"] = "/joint_state"
    with pytest.raises(SourceError, match=r"obs/joint_pos: topic /joint_state is not in the recording; did you mean"):
        ingest_recording(good, parse_mapping(m))


def test_type_mismatch(good: Path) -> None:
    m = base_mapping()
    m["streams"]["obs/joint_pos"]["type"] = "sensor_msgs/msg/Imu"
    with pytest.raises(SourceError, match=r"is sensor_msgs/msg/JointState, the mapping expects sensor_msgs/msg/Imu"):
        ingest_recording(good, parse_mapping(m))
    m = base_mapping()
    m["streams"]["obs/ee_pose"]["field"] = "pose.velocity"
    with pytest.raises(SourceError, match=r"obs/ee_pose: topic /ee_pose .*no field 'velocity'"):
        TeleopSource(good, parse_mapping(m)).validate()
    m = base_mapping()
    m["streams"]["obs/wrist_image"]["topic"] = "/ee_pose"
    with pytest.raises(SourceError, match=r"obs/wrist_image: topic /ee_pose is geometry_msgs/msg/PoseStamped, not an image"):
        ingest_recording(good, parse_mapping(m))


def test_joints_by_name_required(good: Path) -> None:
    m = base_mapping()
    del m["streams"]["obs/joint_pos"]["joints"]
    with pytest.raises(SourceError, match=r"list the joints to take under `joints`"):
        ingest_recording(good, parse_mapping(m))
    m = base_mapping()
    m["streams"]["obs/joint_pos"]["joints"] = [*JOINTS, "elbow_nope"]
    with pytest.raises(SourceError, match=r"joints \['elbow_nope'\] missing"):
        ingest_recording(good, parse_mapping(m))


def test_nan_joint_values_skip_or_fail(tmp_path: Path) -> None:
    p = write_mcap(tmp_path / "nan.mcap", TeleopSpec(nan_at=50, dropout=None))
    m = base_mapping(rate_hz=100)
    ep = ingest_recording(p, parse_mapping(m))[0]
    bad = ep.report["file"]["bad_messages"]
    assert bad["count"] == 1 and "non-finite values (NaN/inf) in ['panda_joint3']" in bad["first"][0]["reason"]
    assert ep.report["steps"]["dropped_by_reason"]["obs/joint_pos"]["bad_message"] >= 1
    assert np.isfinite(ep.streams["obs/joint_pos"]).all()
    with pytest.raises(SourceFieldError, match=r"nan\.mcap: message 50 of /joint_states .*obs/joint_pos: non-finite"):
        ingest_recording(p, parse_mapping(m), bad_data="fail")


def test_header_on_another_clock(tmp_path: Path) -> None:
    p = write_mcap(tmp_path / "clk.mcap", TeleopSpec(header_offset_s=-5000.0))
    ep = ingest_recording(p, parse_mapping(base_mapping()))[0]
    notes = " ".join(ep.report["file"]["notes"])
    assert "header stamps of /joint_states are +5000.0" in notes and "using log time" in notes
    assert ep.report["streams"]["obs/joint_pos"]["time_source"] == "log (header on another clock)"
    assert ep.length > 50
    with pytest.raises(SourceError, match=r"another clock"):
        ingest_recording(p, parse_mapping(base_mapping(on_clock_mismatch="error")))


def test_unparseable_definition_in_unmapped_topic(tmp_path: Path) -> None:
    p = write_mcap_raw(tmp_path / "broken.mcap", TeleopSpec(), broken_topic=True)
    eps = ingest_recording(p, parse_mapping(base_mapping()))
    assert len(eps) == 1 and eps[0].length > 50
    m = base_mapping()
    m["streams"]["obs/diag"] = {"topic": "/diagnostics/broken"}
    with pytest.raises(SourceError, match=r"topic /diagnostics/broken: cannot parse the message definition"):
        ingest_recording(p, parse_mapping(m))


def test_fewer_messages_than_stated(tmp_path: Path) -> None:
    d = write_rosbag2(tmp_path / "bag", TeleopSpec())
    meta = yaml.safe_load((d / "metadata.yaml").read_text())
    for entry in meta["rosbag2_bagfile_information"]["topics_with_message_count"]:
        if entry["topic_metadata"]["name"] == "/joint_states":
            entry["message_count"] += 5
    (d / "metadata.yaml").write_text(yaml.safe_dump(meta))
    with pytest.raises(SourceError, match=r"topic /joint_states: read 277 messages but the file's .* states 282"):
        ingest_recording(d, parse_mapping(base_mapping()), kind="rosbag")


def test_mapped_topic_without_messages(tmp_path: Path) -> None:
    from mcap.writer import Writer

    from tests.teleop_fixtures import msgdef

    p = tmp_path / "empty.mcap"
    with open(p, "wb") as f:
        w = Writer(f)
        w.start(profile="ros2")
        sid = w.register_schema("sensor_msgs/msg/JointState", "ros2msg", msgdef("sensor_msgs/msg/JointState").encode())
        w.register_channel("/joint_states", "cdr", sid)
        w.finish()
    m = parse_mapping({"streams": {"obs/q": {"topic": "/joint_states", "field": "position", "joints": JOINTS}}})
    with pytest.raises(SourceError, match=r"topic /joint_states: mapped but 0 messages read"):
        ingest_recording(p, m)


def test_mapping_errors_name_the_field() -> None:
    with pytest.raises(ConfigError, match=r"action: Value error, action.source is 'topic' but action.stream"):
        parse_mapping(base_mapping(action={"source": "topic"}))
    with pytest.raises(ConfigError, match=r"streams.obs/joint_pos.joints"):
        m = base_mapping()
        m["streams"]["obs/joint_pos"]["joints"] = ["a", "a"]
        parse_mapping(m)
    with pytest.raises(ConfigError, match=r"streams.obs/q.bogus: Extra inputs"):
        parse_mapping({"streams": {"obs/q": {"topic": "/q", "bogus": 1}}})
    with pytest.raises(ConfigError, match=r"must look like obs/<key>"):
        parse_mapping({"streams": {"joints": {"topic": "/q"}}})


def test_failed_file_leaves_store_untouched(tmp_path: Path, good: Path) -> None:
    from ldp_data.sources.base import ingest_sources
    from ldp_data.store import Store
    from tests.helpers import store_fingerprint

    nan = write_mcap(tmp_path / "nan.mcap", TeleopSpec(nan_at=50))
    m = parse_mapping(base_mapping())
    store = tmp_path / "s.zarr"
    with Store.create(store) as st:
        ingest_sources(st, [lambda: TeleopSource(good, m)], command="ingest mcap", args={})
    before = store_fingerprint(store)
    other = tmp_path / "other.mcap"
    shutil.copy(good, other)
    write_mcap(other, TeleopSpec(seed=3))
    with Store.open(store, mode="a") as st, pytest.raises(SourceFieldError):
        ingest_sources(st, [lambda: TeleopSource(other, m), lambda: TeleopSource(nan, m, bad_data="fail")],
                       command="ingest mcap", args={})
    assert store_fingerprint(store) == before


def test_no_statistics_no_index(tmp_path: Path, good: Path) -> None:
    """Without statistics or indexes nothing can be cross-checked: counts are reported as unknown."""
    p = write_mcap_raw(tmp_path / "bare.mcap", TeleopSpec(), statistics=False)
    ep = ingest_recording(p, parse_mapping(base_mapping()))[0]
    ref = ingest_recording(good, parse_mapping(base_mapping()))[0]
    assert all(row["stated"] is None for row in ep.report["file"]["messages"].values())
    assert ep.report["file"]["messages"]["/joint_states"]["read"] == 277
    for k in ref.streams:
        np.testing.assert_allclose(ep.streams[k], ref.streams[k], atol=1e-6, err_msg=k)
