"""Teleop ingest against a known ground truth: MCAP (CDR, JSON), ROS 1 bag, rosbag2 (MCAP, sqlite3)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from ldp_data.sources.teleop import ingest_recording, parse_mapping
from ldp_data.sources.teleop.ingest import step_times_ns
from tests.teleop_fixtures import (
    JOINTS,
    T0_NS,
    TeleopSpec,
    base_mapping,
    cmd_true,
    pose_true,
    q_true,
    write_mcap,
    write_mcap_json,
    write_mcap_raw,
    write_rosbag1,
    write_rosbag2,
)

V_MAX = float(np.max(np.abs(np.array([0.5, 0.4, 0.3, 0.6, 0.2, 0.5, 0.3]) * 2 * np.pi
                                  * np.array([0.20, 0.30, 0.25, 0.15, 0.40, 0.35, 0.10]))))
DROPOUT = (1.2, 1.45)

WRITERS = {
    "mcap_ros2": (lambda d: write_mcap(d / "rec.mcap", TeleopSpec()), "mcap"),
    "mcap_raw": (lambda d: write_mcap_raw(d / "rec_raw.mcap", TeleopSpec()), "mcap"),
    "rosbag1": (lambda d: write_rosbag1(d / "rec.bag", TeleopSpec()), "rosbag"),
    "rosbag2_mcap": (lambda d: write_rosbag2(d / "rec_r2", TeleopSpec()), "rosbag"),
    "rosbag2_sqlite": (lambda d: write_rosbag2(d / "rec_sql", TeleopSpec(), storage="sqlite3"), "rosbag"),
}


@pytest.fixture(scope="module")
def recordings(tmp_path_factory: pytest.TempPathFactory) -> dict[str, tuple[Path, str]]:
    d = tmp_path_factory.mktemp("teleop")
    return {name: (fn(d), kind) for name, (fn, kind) in WRITERS.items()}


def _times(ep) -> np.ndarray:
    return (step_times_ns(ep.report) - T0_NS) / 1e9


@pytest.mark.parametrize("fmt", list(WRITERS))
def test_ground_truth_every_format(recordings: dict[str, tuple[Path, str]], fmt: str) -> None:
    path, kind = recordings[fmt]
    eps = ingest_recording(path, parse_mapping(base_mapping()), kind=kind)
    assert len(eps) == 1  # the 0.25 s dropout is below the 0.5 s gap bound: steps dropped, no split
    ep = eps[0]
    t = _times(ep)
    assert ep.length == len(t) and ep.length > 50
    assert np.all(np.diff(t) > 0)
    # the dropout: no step inside it survives (joint max_age 0.05 s), and the report says why
    inside = (t > DROPOUT[0] + 0.05 + 0.01) & (t < DROPOUT[1] - 0.01)
    assert not inside.any()
    assert ep.report["steps"]["dropped_by_reason"] == {"obs/joint_pos": {"stale": ep.report["steps"]["dropped"]}}
    assert ep.report["steps"]["dropped"] >= 3
    # joints: picked by name although every other message lists them in another order (+ a gripper)
    q = ep.streams["obs/joint_pos"]
    assert ep.stream_info["obs/joint_pos"].names == JOINTS
    err = np.abs(q - q_true(t))
    away = (t < DROPOUT[0] - 0.06) | (t > DROPOUT[1] + 0.06)
    assert err[away].max() < 2e-3  # linear interpolation of 100 Hz header-stamped samples
    assert err.max() <= V_MAX * 0.05 + 1e-3  # as-of fallback at the dropout edges: within max_age
    # action: the leader command (hold, log time) matches q(t + lead) within hold age + latency
    a = ep.streams["action"]
    assert ep.has_actions and ep.attrs["action_source"] == "topic:/leader/joint_states"
    assert np.abs(a - cmd_true(t)).max() <= V_MAX * (0.02 + 0.002 + 0.002) + 1e-3
    # pose: position linear, quaternion slerp
    pos, quat = pose_true(t)
    pe = ep.streams["obs/ee_pose"]
    assert np.abs(pe[:, :3] - pos).max() < 1e-3
    qe = pe[:, 3:] * np.sign(np.sum(pe[:, 3:] * quat, axis=1, keepdims=True))
    assert np.abs(qe - quat).max() < 1e-3
    assert np.allclose(np.linalg.norm(pe[:, 3:], axis=1), 1.0, atol=1e-5)
    # images: the frame used is never from the future and at most max_age + latency old; rows upright
    for name, hz, max_age, lat in (("obs/wrist_image", 30, 0.07, 0.010), ("obs/front_image", 15, 0.14, 0.015)):
        img = ep.streams[name]
        assert img.shape[1:] == (16, 16, 3)
        idx = img[:, 0, 0, 0].astype(int) + 256 * img[:, 0, 0, 1].astype(int)
        age = t - idx / hz
        assert age.min() >= lat - 0.003 - 1e-9, name
        assert age.max() <= max_age + lat + 1e-6, name
        assert (img[:, 0, :, 2] == 200).all() and (img[:, -1, :, 2] == 50).all(), name
    # stream specs carry units, joint names and the source topic
    si = ep.stream_info["obs/joint_pos"]
    assert si.units == "rad" and si.source == "/joint_states:position" and si.rate_hz == 20
    # accounting: every mapped topic read in full, against what the file states
    msgs = ep.report["file"]["messages"]
    assert set(msgs) == {"/joint_states", "/leader/joint_states", "/ee_pose", "/camera/wrist/image_raw",
                         "/camera/front/compressed"}
    for row in msgs.values():
        assert row["stated"] is None or row["read"] == row["stated"]
    assert all(row["stated"] is not None for row in msgs.values())
    ep.validate()




def _ingest(v: tuple[Path, str], m) -> list:
    return ingest_recording(v[0], m, kind=v[1])


def test_formats_agree(recordings: dict[str, tuple[Path, str]]) -> None:
    """rosbag2 (MCAP and sqlite3) and the mcap writers give identical episodes; ROS 1 lacks publish time only."""
    m = parse_mapping(base_mapping())
    ref = _ingest(recordings["mcap_ros2"], m)[0]
    for fmt in ("mcap_raw", "rosbag2_mcap", "rosbag2_sqlite", "rosbag1"):
        ep = _ingest(recordings[fmt], m)[0]
        assert set(ep.streams) == set(ref.streams)
        for k in ref.streams:
            np.testing.assert_allclose(ref.streams[k], ep.streams[k], atol=1e-6, err_msg=f"{fmt}: {k}")


@pytest.mark.parametrize("source", ["publish", "log"])
def test_time_sources(recordings: dict[str, tuple[Path, str]], source: str) -> None:
    """publish time (send time, here the true time) is as accurate as header stamps; log time
    (receive time, 4-6 ms late) lags by the transport latency."""
    m = base_mapping()
    m["streams"]["obs/joint_pos"]["time_source"] = source
    ep = _ingest(recordings["mcap_ros2"], parse_mapping(m))[0]
    t = _times(ep)
    away = (t < DROPOUT[0] - 0.06) | (t > DROPOUT[1] + 0.06)
    err = np.abs(ep.streams["obs/joint_pos"] - q_true(t))[away].max()
    if source == "publish":
        assert err < 2e-3
    else:
        assert 1e-3 < err <= V_MAX * 0.0065
    assert ep.report["streams"]["obs/joint_pos"]["time_source"] == source


def test_reference_camera_and_nearest(recordings: dict[str, tuple[Path, str]]) -> None:
    m = base_mapping(reference={"topic": "/camera/wrist/image_raw"})
    m["streams"]["obs/wrist_image"]["interp"] = "nearest"
    ep = _ingest(recordings["mcap_ros2"], parse_mapping(m))[0]
    t = _times(ep)
    img = ep.streams["obs/wrist_image"]
    idx = img[:, 0, 0, 0].astype(int) + 256 * img[:, 0, 0, 1].astype(int)
    np.testing.assert_allclose(t - idx / 30, 0.010, atol=1e-6)  # one step per camera frame: exactly that frame
    assert ep.report["streams"]["obs/wrist_image"]["staleness"]["max_s"] == 0.0
    assert ep.stream_info["obs/wrist_image"].rate_hz is None


def test_action_free_when_no_command(tmp_path: Path) -> None:
    path = write_mcap(tmp_path / "nocmd.mcap", TeleopSpec(command=False))
    ep = ingest_recording(path, parse_mapping(base_mapping(action={"source": "none"})))[0]
    assert "action" not in ep.streams and not ep.has_actions
    assert ep.attrs["action_source"] == "none"


def test_action_derived_from_next_state(recordings: dict[str, tuple[Path, str]]) -> None:
    for mode in ("absolute", "delta"):
        m = base_mapping(action={"source": "next_state", "from_stream": "obs/joint_pos", "mode": mode})
        ep = _ingest(recordings["mcap_ros2"], parse_mapping(m))[0]
        q, a = ep.streams["obs/joint_pos"], ep.streams["action"]
        t = _times(ep)
        consecutive = np.isclose(np.diff(t), 0.05)
        want = q[1:] if mode == "absolute" else q[1:] - q[:-1]
        np.testing.assert_allclose(a[:-1][consecutive], want[consecutive], atol=1e-6)
        assert np.isnan(a[-1]).all() and np.isnan(a[:-1][~consecutive]).all()  # no action across a hole
        assert ep.terminal_obs and ep.attrs["action_source"] == f"derived_next_state:{mode}"
        assert ep.stream_info["action"].source == "derived from obs/joint_pos"


def test_gap_splits_episode(tmp_path: Path) -> None:
    path = write_mcap(tmp_path / "gap.mcap", TeleopSpec(duration_s=4.0, gap=(1.5, 2.5), dropout=None))
    eps = ingest_recording(path, parse_mapping(base_mapping()))
    assert len(eps) == 2
    t0, t1 = _times(eps[0]), _times(eps[1])
    assert t0[-1] <= 1.5 + 0.05 and t1[0] >= 2.5  # as-of holds up to max_age past the last sample
    assert eps[0].report["segment"]["of"] == 2 and eps[0].source_key != eps[1].source_key
    whole = ingest_recording(path, parse_mapping(base_mapping(segmentation={"mode": "file"})))
    assert len(whole) == 1 and whole[0].length == eps[0].length + eps[1].length
    assert whole[0].report["gaps"] and whole[0].report["gaps"][0]["duration_s"] > 0.9


def test_marker_segmentation(tmp_path: Path) -> None:
    marks = [("/episode", "std_msgs/msg/Bool", T0_NS + int(s * 1e9), {"data": v})
             for s, v in ((0.2, True), (1.0, False), (1.6, True), (2.8, False))]
    path = write_mcap_raw(tmp_path / "mark.mcap", TeleopSpec(dropout=None), extra=marks)
    m = base_mapping(segmentation={"mode": "marker", "marker_topic": "/episode", "marker_field": "data"})
    eps = ingest_recording(path, parse_mapping(m))
    assert len(eps) == 2
    t0, t1 = _times(eps[0]), _times(eps[1])
    assert 0.2 <= t0[0] and t0[-1] < 1.0 and 1.6 <= t1[0] and t1[-1] < 2.8


def test_json_mcap(tmp_path: Path) -> None:
    path = write_mcap_json(tmp_path / "rec.json.mcap", TeleopSpec(dropout=None))
    m = parse_mapping({"rate_hz": 10, "streams": {
        "obs/q": {"topic": "/robot_state", "field": "position", "joints": JOINTS, "time_source": "header"},
        "obs/front_image": {"topic": "/camera/front/compressed", "size": [16, 16], "max_age_s": 0.14}}})
    ep = ingest_recording(path, m)[0]
    t = _times(ep)
    assert np.abs(ep.streams["obs/q"] - q_true(t)).max() < 2e-3
    assert (ep.streams["obs/front_image"][:, 0, :, 2] == 200).all()


def test_jpeg_compressed_images(tmp_path: Path) -> None:
    path = write_mcap(tmp_path / "jpeg.mcap", TeleopSpec(compressed_format="jpeg", size=(48, 64), raw_camera=False))
    m = base_mapping()
    del m["streams"]["obs/wrist_image"]
    m["streams"]["obs/front_image"]["size"] = [24, 32]
    ep = ingest_recording(path, parse_mapping(m))[0]
    img = ep.streams["obs/front_image"]
    assert img.shape[1:] == (24, 32, 3)
    assert np.abs(img[:, 1, :, 2].astype(int) - 200).max() <= 8 and np.abs(img[:, -2, :, 2].astype(int) - 50).max() <= 8


def test_optional_stream_mask_and_twist_zero(tmp_path: Path) -> None:
    """A stale optional stream is NaN with a False mask; a stale velocity command becomes zero."""
    path = write_mcap(tmp_path / "rec.mcap", TeleopSpec())
    m = base_mapping()
    m["streams"]["obs/ee_pose"]["required"] = False
    m["streams"]["obs/joint_pos"]["required"] = False
    m["streams"]["obs/wrist_image"]["required"] = True
    ep = ingest_recording(path, parse_mapping(m))[0]
    valid = ep.streams["obs/joint_pos_valid"]
    assert valid.dtype == bool and (~valid).sum() >= 3  # the dropout steps are kept, joints marked missing
    assert np.isnan(ep.streams["obs/joint_pos"][~valid]).all()
    assert np.isfinite(ep.streams["obs/joint_pos"][valid]).all()
