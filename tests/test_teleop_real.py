"""Teleop ingest on real bags recorded by others (../shared/data/bags) and on split bags."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from ldp_data.errors import SourceError, SourceFieldError
from ldp_data.sources.teleop import ingest_recording, parse_mapping
from ldp_data.sources.teleop.describe import describe
from ldp_data.sources.teleop.readers import open_rosbag
from tests.teleop_fixtures import T0_NS, TeleopSpec, base_mapping, teleop_messages, write_mcap


@pytest.fixture
def bags(shared_data: Path) -> Path:
    d = shared_data / "bags"
    if not d.exists():
        pytest.skip("../shared/data/bags is not present")
    return d


TEST_BAG_MAPPING = {
    "rate_hz": 1,
    "streams": {
        "obs/joints": {"topic": "/test/sensor_msgs/joint_state", "field": "position", "joints": ["joint3", "joint1"],
                       "interp": "hold", "max_age_s": 10},
        "obs/cam_image": {"topic": "/test/sensor_msgs/image", "size": [32, 32], "max_age_s": 10, "required": False},
        "obs/jpeg_image": {"topic": "/test/sensor_msgs/compressed_image", "size": [32, 32], "max_age_s": 10,
                           "required": False},
        "obs/pose": {"topic": "/test/geometry_msgs/pose_stamped", "field": "pose", "interp": "hold", "max_age_s": 10},
    },
    "action": {"source": "topic", "stream": {"topic": "/test/geometry_msgs/twist", "interp": "hold", "max_age_s": 10,
                                             "required": False}},
    "segmentation": {"mode": "file"},
}


def test_test_bag_malformed_images_skip(bags: Path) -> None:
    eps = ingest_recording(bags / "test_bag_mcap", parse_mapping(TEST_BAG_MAPPING), kind="rosbag")
    ep = eps[0]
    assert ep.length >= 2
    np.testing.assert_allclose(ep.streams["obs/joints"][0], [0.3, 0.1], atol=1e-6)  # by name, reordered
    np.testing.assert_allclose(ep.streams["obs/pose"][0], [1, 2, 3, 0, 0, 0, 1], atol=1e-6)
    np.testing.assert_allclose(ep.streams["action"][0], [1, 0, 0, 0, 0, 0.5], atol=1e-6)  # Twist
    assert not ep.streams["obs/cam_image_valid"].any() and not ep.streams["obs/jpeg_image_valid"].any()
    reasons = {b["stream"]: b["reason"] for b in ep.report["file"]["bad_messages"]["first"]}
    assert reasons["obs/cam_image"] == "image data is 30 bytes, expected step*height = 1920*480 = 921600"
    assert reasons["obs/jpeg_image"].startswith("cannot decode jpeg image of 10 bytes")
    # no Statistics record: counts come from metadata.yaml
    msgs = ep.report["file"]["messages"]
    assert msgs["/test/sensor_msgs/image"] == {"type": "sensor_msgs/msg/Image", "read": 2, "stated": 2,
                                              "stated_by": "metadata.yaml"}


def test_test_bag_malformed_images_required_or_fail(bags: Path) -> None:
    m = dict(TEST_BAG_MAPPING, streams=dict(TEST_BAG_MAPPING["streams"]))
    m["streams"]["obs/cam_image"] = dict(m["streams"]["obs/cam_image"], required=True)
    with pytest.raises(SourceError, match=r"no episode: 0 of \d+ steps kept \(obs/cam_image: \d+ bad_message\)"):
        ingest_recording(bags / "test_bag_mcap", parse_mapping(m), kind="rosbag")
    with pytest.raises(SourceFieldError, match=r"obs/cam_image: image data is 30 bytes|obs/jpeg_image: cannot decode jpeg"):
        ingest_recording(bags / "test_bag_mcap", parse_mapping(TEST_BAG_MAPPING), kind="rosbag", bad_data="fail")


def test_cdr_test_custom_types(bags: Path) -> None:
    m = parse_mapping({"rate_hz": 50, "segmentation": {"mode": "file"}, "streams": {
        "obs/basic": {"topic": "/test_topic", "type": "test_msgs/msg/BasicTypes", "interp": "hold"},
        "obs/arr": {"topic": "/array_topic", "field": "float64_values_default", "interp": "hold"},
        "obs/nested": {"topic": "/array_topic", "field": "basic_types_values[1:2]", "interp": "hold",
                       "required": False}}})
    with pytest.raises(SourceError, match="not numeric"):  # a sequence of structs is not a vector
        ingest_recording(bags / "cdr_test", m, kind="rosbag")
    del m.streams["obs/nested"]
    ep = ingest_recording(bags / "cdr_test", m, kind="rosbag")[0]
    names = ep.stream_info["obs/basic"].names
    assert names is not None and names[names.index("int32_value")] == "int32_value"
    assert ep.streams["obs/basic"][0][names.index("int32_value")] == 123
    np.testing.assert_allclose(ep.streams["obs/arr"][0], [3.1415, 0.0, -3.1415], rtol=1e-6)
    assert ep.report["file"]["messages"]["/array_topic"]["read"] == 4 == ep.report["file"]["messages"]["/array_topic"]["stated"]


def test_split_bag_read_whole(bags: Path) -> None:
    rec = open_rosbag(bags / "multiple_files")  # three MCAP files, no metadata.yaml
    assert [f.name for f in rec.files] == [f"multiple_files_{i}.mcap" for i in range(3)]  # type: ignore[attr-defined]
    d = describe(rec)
    row = d["topics"][0]
    assert row["topic"] == "/chatter" and row["messages"] == 3177 == row["stated"]
    m = parse_mapping({"streams": {"obs/x": {"topic": "/chatter", "field": "data"}}})
    with pytest.raises(SourceError, match=r"field 'data' of std_msgs/msg/String is str, not numeric"):
        ingest_recording(bags / "multiple_files", m, kind="rosbag")


def test_generated_split_bag_read_whole(tmp_path: Path) -> None:
    """A teleop recording split over two MCAP files (with and without metadata.yaml) gives the
    same single episode as the unsplit file."""
    from mcap_ros2.writer import Writer

    from tests.teleop_fixtures import msgdef

    spec = TeleopSpec()
    whole = write_mcap(tmp_path / "whole.mcap", spec)
    d = tmp_path / "split"
    d.mkdir()
    msgs = teleop_messages(spec)
    cut = T0_NS + int(1.6e9)
    for i, part in enumerate(([x for x in msgs if x[2] < cut], [x for x in msgs if x[2] >= cut])):
        with open(d / f"split_{i}.mcap", "wb") as f:
            w = Writer(f)
            schemas = {}
            for topic, mt, lg, pb, msg in part:
                if mt not in schemas:
                    schemas[mt] = w.register_msgdef(mt, msgdef(mt))
                w.write_message(topic, schemas[mt], msg, log_time=lg, publish_time=pb)
            w.finish()
    m = parse_mapping(base_mapping())
    ref = ingest_recording(whole, m)[0]
    ep = ingest_recording(d, m, kind="rosbag")[0]
    assert ep.length == ref.length
    for k in ref.streams:
        np.testing.assert_array_equal(ep.streams[k], ref.streams[k], err_msg=k)
    # with a metadata.yaml listing the files in reverse name order: that order is used, counts checked
    import yaml

    counts: dict[str, int] = {}
    for topic, *_ in msgs:
        counts[topic] = counts.get(topic, 0) + 1
    meta = {"rosbag2_bagfile_information": {"version": 9, "storage_identifier": "mcap",
            "relative_file_paths": ["split_0.mcap", "split_1.mcap"],
            "topics_with_message_count": [{"topic_metadata": {"name": t, "type": "x", "serialization_format": "cdr"},
                                           "message_count": n} for t, n in counts.items()]}}
    (d / "metadata.yaml").write_text(yaml.safe_dump(meta))
    ep2 = ingest_recording(d, m, kind="rosbag")[0]
    assert ep2.report["file"]["messages"]["/joint_states"]["stated_by"] == "metadata.yaml"
    np.testing.assert_array_equal(ep2.streams["obs/joint_pos"], ref.streams["obs/joint_pos"])
    (d / "split_1.mcap").rename(d / "gone.mcap")
    with pytest.raises(SourceError, match=r"metadata.yaml lists files that are missing: \['split_1.mcap'\]"):
        ingest_recording(d, m, kind="rosbag")
    shutil.rmtree(d)
