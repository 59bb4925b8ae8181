"""Teleop-like recordings with a known ground truth, written with the real writers.

A scripted 7-joint arm follows smooth sinusoids; the recording publishes

* ``/joint_states`` JointState ~100 Hz: jittered, transport latency on log time, a dropout, and
  the joint-name list reordered (plus an extra gripper joint) in every other message;
* ``/leader/joint_states`` JointState ~50 Hz: the command, q(t + LEAD) (the leader leads);
* ``/camera/wrist/image_raw`` Image rgb8 ~30 Hz with a padded row step;
* ``/camera/front/compressed`` CompressedImage (PNG or JPEG) ~15 Hz;
* ``/ee_pose`` PoseStamped ~50 Hz (position and a quaternion turning about z).

Frames encode their index in the red/green channels (R = i % 256, G = i // 256) and a
top/bottom marker in blue (200 top half, 50 bottom half), so tests can check which frame a step
used and that rows were read the right way up.

Writers: ``mcap_ros2.writer.Writer`` (MCAP, CDR), ``mcap.writer.Writer`` (JSON MCAP, a broken
unmapped schema), ``rosbags.rosbag2.Writer`` (MCAP or sqlite3 storage, optionally split) and
``rosbags.rosbag1.Writer`` (ROS 1).
"""

from __future__ import annotations

import base64
import io
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

JOINTS = [f"panda_joint{i}" for i in range(1, 8)]
GRIPPER = "panda_finger_joint1"
LEAD_S = 0.05
T0_NS = 1_700_000_000_000_000_000
AMP = np.array([0.5, 0.4, 0.3, 0.6, 0.2, 0.5, 0.3])
FREQ = np.array([0.20, 0.30, 0.25, 0.15, 0.40, 0.35, 0.10])
PHASE = np.linspace(0.0, 2.0, 7)


def q_true(t: np.ndarray | float) -> np.ndarray:
    """Ground-truth joint positions (rad) at times t (s since start), shape (N, 7)."""
    t = np.atleast_1d(np.asarray(t, dtype=np.float64))
    return AMP * np.sin(2 * np.pi * FREQ * t[:, None] + PHASE)


def cmd_true(t: np.ndarray | float) -> np.ndarray:
    return q_true(np.asarray(t) + LEAD_S)


def pose_true(t: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
    """Ground-truth end-effector position (N, 3) and quaternion xyzw (N, 4), yaw = 0.8 t."""
    t = np.atleast_1d(np.asarray(t, dtype=np.float64))
    pos = np.stack([0.4 + 0.1 * np.sin(t), 0.1 * np.cos(t), 0.3 + 0.05 * t], axis=1)
    yaw = 0.8 * t
    quat = np.stack([np.zeros_like(t), np.zeros_like(t), np.sin(yaw / 2), np.cos(yaw / 2)], axis=1)
    return pos, quat


def frame(i: int, size: tuple[int, int]) -> np.ndarray:
    h, w = size
    img = np.zeros((h, w, 3), dtype=np.uint8)
    img[..., 0] = i % 256
    img[..., 1] = i // 256
    img[: h // 2, :, 2] = 200
    img[h // 2 :, :, 2] = 50
    return img


@dataclass
class TeleopSpec:
    duration_s: float = 3.0
    joint_hz: float = 100.0
    cam_hz: float = 30.0
    ccam_hz: float = 15.0
    cmd_hz: float = 50.0
    pose_hz: float = 50.0
    size: tuple[int, int] = (32, 32)
    jitter_s: float = 0.002
    latency_s: float = 0.004
    dropout: tuple[float, float] | None = (1.2, 1.45)  # no joint states in [a, b)
    gap: tuple[float, float] | None = None  # no messages at all in [a, b)
    command: bool = True
    pose: bool = True
    raw_camera: bool = True
    compressed_format: str = "png"
    header_offset_s: float = 0.0  # joint-state header = true time + this (another clock)
    nan_at: int | None = None  # joint-state message index carrying a NaN
    seed: int = 0
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)


def _stamp(t_ns: int) -> dict[str, int]:
    return {"sec": int(t_ns // 1_000_000_000), "nanosec": int(t_ns % 1_000_000_000)}


def _times(hz: float, spec: TeleopSpec, rng: np.random.Generator) -> np.ndarray:
    n = int(spec.duration_s * hz) + 1
    t = np.arange(n) / hz + rng.uniform(-spec.jitter_s, spec.jitter_s, n) * (hz >= 50)
    t = np.clip(t, 0, None)
    if spec.gap:
        t = t[(t < spec.gap[0]) | (t >= spec.gap[1])]
    return t


def encode_png_or_jpeg(img: np.ndarray, fmt: str) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(img).save(buf, format="PNG" if fmt == "png" else "JPEG", quality=95)
    return buf.getvalue()


def teleop_messages(spec: TeleopSpec) -> list[tuple[str, str, int, int, dict[str, Any]]]:
    """(topic, msgtype, log_ns, publish_ns, message as a dict) sorted by log time."""
    rng = np.random.default_rng(spec.seed)
    out: list[tuple[str, str, int, int, dict[str, Any]]] = []

    def add(topic: str, msgtype: str, t: float, msg: dict[str, Any], latency: float) -> None:
        true_ns = T0_NS + int(round(t * 1e9))
        log_ns = true_ns + int(round(latency * 1e9))
        out.append((topic, msgtype, log_ns, true_ns, msg))

    tj = _times(spec.joint_hz, spec, rng)
    if spec.dropout:
        tj = tj[(tj < spec.dropout[0]) | (tj >= spec.dropout[1])]
    q = q_true(tj)
    for k, t in enumerate(tj):
        names = [*JOINTS, GRIPPER]
        pos = [*q[k].tolist(), 0.04]
        if k % 2 == 1:  # reordered names (and values with them)
            perm = [7, 3, 0, 6, 1, 5, 2, 4]
            names = [names[i] for i in perm]
            pos = [pos[i] for i in perm]
        if spec.nan_at is not None and k == spec.nan_at:
            pos[names.index("panda_joint3")] = float("nan")
        hdr_ns = T0_NS + int(round((t + spec.header_offset_s) * 1e9))
        msg = {"header": {"stamp": _stamp(hdr_ns), "frame_id": "base"}, "name": names, "position": pos,
               "velocity": [], "effort": []}
        add("/joint_states", "sensor_msgs/msg/JointState", t, msg, spec.latency_s + rng.uniform(0, 0.002))
    if spec.command:
        tc = _times(spec.cmd_hz, spec, rng)
        c = cmd_true(tc)
        for k, t in enumerate(tc):
            msg = {"header": {"stamp": _stamp(T0_NS + int(round(t * 1e9))), "frame_id": ""}, "name": list(reversed(JOINTS)),
                   "position": list(reversed(c[k].tolist())), "velocity": [], "effort": []}
            add("/leader/joint_states", "sensor_msgs/msg/JointState", t, msg, 0.001)
    if spec.pose:
        tp = _times(spec.pose_hz, spec, rng)
        pos, quat = pose_true(tp)
        for k, t in enumerate(tp):
            msg = {"header": {"stamp": _stamp(T0_NS + int(round(t * 1e9))), "frame_id": "base"},
                   "pose": {"position": dict(zip("xyz", pos[k].tolist(), strict=True)),
                            "orientation": dict(zip("xyzw", quat[k].tolist(), strict=True))}}
            add("/ee_pose", "geometry_msgs/msg/PoseStamped", t, msg, 0.002)
    h, w = spec.size
    if spec.raw_camera:
        tcam = _times(spec.cam_hz, spec, rng)
        for t in tcam:
            i = int(round(t * spec.cam_hz))
            img = frame(i, spec.size)
            step = w * 3 + 4  # padded rows
            data = np.zeros((h, step), dtype=np.uint8)
            data[:, : w * 3] = img.reshape(h, w * 3)
            msg = {"header": {"stamp": _stamp(T0_NS + int(round(t * 1e9))), "frame_id": "wrist"}, "height": h, "width": w,
                   "encoding": "rgb8", "is_bigendian": 0, "step": step, "data": data.tobytes()}
            add("/camera/wrist/image_raw", "sensor_msgs/msg/Image", t, msg, 0.010)
    tcc = _times(spec.ccam_hz, spec, rng)
    for t in tcc:
        i = int(round(t * spec.ccam_hz))
        msg = {"header": {"stamp": _stamp(T0_NS + int(round(t * 1e9))), "frame_id": "front"},
               "format": spec.compressed_format, "data": encode_png_or_jpeg(frame(i, spec.size), spec.compressed_format)}
        add("/camera/front/compressed", "sensor_msgs/msg/CompressedImage", t, msg, 0.015)
    out.sort(key=lambda m: m[2])
    return out


def _typestore(ros1: bool = False):
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)


def msgdef(msgtype: str) -> str:
    return _typestore().generate_msgdef(msgtype, ros_version=2)[0]


def to_rosbags(ts: Any, msgtype: str, d: dict[str, Any]) -> Any:
    """A rosbags message instance from a plain dict (missing fields get defaults)."""
    from rosbags.typesys.store import Nodetype  # type: ignore[attr-defined]

    _consts, fields = ts.fielddefs[msgtype]
    kw: dict[str, Any] = {}
    for name, (node, detail) in fields:
        val = d.get(name)
        if node == Nodetype.NAME:
            kw[name] = to_rosbags(ts, detail, val or {})
        elif node == Nodetype.BASE:
            base = detail[0]
            kw[name] = val if val is not None else ("" if base == "string" else 0)
            if base in ("float32", "float64"):
                kw[name] = float(kw[name])
        else:
            (inner_node, inner), _n = detail
            if inner_node == Nodetype.BASE and inner[0] != "string":
                dt = np.uint8 if inner[0] in ("uint8", "byte", "char") else np.dtype(inner[0].replace("bool", "bool_"))
                if isinstance(val, (bytes, bytearray)):
                    kw[name] = np.frombuffer(val, dtype=np.uint8).copy()
                else:
                    kw[name] = np.asarray(val if val is not None else [], dtype=dt)
            elif inner_node == Nodetype.BASE:
                kw[name] = list(val or [])
            else:
                kw[name] = [to_rosbags(ts, inner, x) for x in (val or [])]
    if msgtype.endswith("/Header") and "seq" in dict(fields):
        kw["seq"] = 0
    return ts.types[msgtype](**kw)


def write_mcap(path: Path, spec: TeleopSpec, *, chunk_size: int = 64 * 1024) -> Path:
    """The recording as a ROS 2 MCAP via mcap-ros2-support's writer (plus MCAP metadata records)."""
    from mcap_ros2.writer import Writer

    msgs = teleop_messages(spec)
    with open(path, "wb") as f:
        w = Writer(f, chunk_size=chunk_size)
        schemas: dict[str, Any] = {}
        for topic, msgtype, log_ns, pub_ns, msg in msgs:
            if msgtype not in schemas:
                schemas[msgtype] = w.register_msgdef(msgtype, msgdef(msgtype))
            w.write_message(topic, schemas[msgtype], msg, log_time=log_ns, publish_time=pub_ns)
        for name, md in spec.metadata.items():
            w._writer.add_metadata(name, md)  # noqa: SLF001 - the wrapper exposes no metadata call
        w.finish()
    return path


def write_mcap_raw(
    path: Path, spec: TeleopSpec, *, broken_topic: bool = False, statistics: bool = True, extra: list[tuple] | None = None
) -> Path:
    """The recording through the plain ``mcap`` writer with rosbags-serialised CDR payloads.

    ``broken_topic`` adds an unmapped ``/diagnostics/broken`` channel whose schema cannot be parsed.
    ``statistics=False`` writes no Statistics record, no indexes and no summary offsets.
    ``extra``: more (topic, msgtype, log_ns, dict) messages, e.g. a marker topic.
    """
    from mcap.writer import IndexType, Writer

    ts = _typestore()
    msgs = [(t, mt, lg, pb, m) for t, mt, lg, pb, m in teleop_messages(spec)]
    for topic, mt, lg, m in extra or []:
        msgs.append((topic, mt, lg, lg, m))
    msgs.sort(key=lambda x: x[2])
    with open(path, "wb") as f:
        w = Writer(f, chunk_size=64 * 1024, use_statistics=statistics, use_summary_offsets=statistics,
                   index_types=IndexType.ALL if statistics else IndexType.NONE)
        w.start(profile="ros2", library="ldp-data tests")
        chans: dict[str, int] = {}
        for topic, mt, lg, pb, m in msgs:
            if topic not in chans:
                sid = w.register_schema(mt, "ros2msg", msgdef(mt).encode())
                chans[topic] = w.register_channel(topic, "cdr", sid)
            w.add_message(chans[topic], lg, bytes(ts.serialize_cdr(to_rosbags(ts, mt, m), mt)), pb)
        if broken_topic:
            sid = w.register_schema("acme_msgs/msg/Broken", "ros2msg", b"int32 x\n---\nthis is %% not [a definition\n")
            cid = w.register_channel("/diagnostics/broken", "cdr", sid)
            for k in range(5):
                w.add_message(cid, msgs[0][2] + k * 10_000_000, b"\x00\x01\x00\x00\xde\xad", msgs[0][2])
        for name, md in spec.metadata.items():
            w.add_metadata(name, md)
        w.finish()
    return path


def write_mcap_json(path: Path, spec: TeleopSpec) -> Path:
    """JSON-encoded MCAP in the Foxglove convention: joint states and base64 compressed images."""
    from mcap.writer import Writer

    img_schema = {"type": "object", "properties": {
        "timestamp": {"type": "object"}, "frame_id": {"type": "string"},
        "data": {"type": "string", "contentEncoding": "base64"}, "format": {"type": "string"}}}
    js_schema = {"type": "object", "properties": {"timestamp": {"type": "object"}, "name": {"type": "array"},
                                                  "position": {"type": "array"}}}
    with open(path, "wb") as f:
        w = Writer(f)
        w.start(profile="", library="ldp-data tests")
        s_img = w.register_schema("foxglove.CompressedImage", "jsonschema", json.dumps(img_schema).encode())
        s_js = w.register_schema("acme.JointState", "jsonschema", json.dumps(js_schema).encode())
        c_img = w.register_channel("/camera/front/compressed", "json", s_img)
        c_js = w.register_channel("/robot_state", "json", s_js)
        for topic, _mt, lg, pb, m in teleop_messages(spec):
            st = m["header"]["stamp"]
            ts = {"sec": st["sec"], "nsec": st["nanosec"]}
            if topic == "/joint_states":
                doc = {"timestamp": ts, "name": m["name"], "position": m["position"]}
                w.add_message(c_js, lg, json.dumps(doc).encode(), pb)
            elif topic == "/camera/front/compressed":
                doc = {"timestamp": ts, "frame_id": "front", "format": m["format"],
                       "data": base64.b64encode(m["data"]).decode()}
                w.add_message(c_img, lg, json.dumps(doc).encode(), pb)
        w.finish()
    return path


def write_rosbag2(path: Path, spec: TeleopSpec, *, storage: str = "mcap", split_bytes: int | None = None) -> Path:
    """The recording as a rosbag2 directory (MCAP or sqlite3 storage) through rosbags."""
    from rosbags.rosbag2 import StoragePlugin, Writer

    ts = _typestore()
    plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
    w = Writer(path, version=9, storage_plugin=plugin)
    if split_bytes:
        w.set_max_bagfile_size(split_bytes) if hasattr(w, "set_max_bagfile_size") else None
    with w:
        conns: dict[str, Any] = {}
        for topic, mt, lg, _pb, m in teleop_messages(spec):
            if topic not in conns:
                conns[topic] = w.add_connection(topic, mt, typestore=ts)
            w.write(conns[topic], lg, ts.serialize_cdr(to_rosbags(ts, mt, m), mt))
    return path


def write_rosbag1(path: Path, spec: TeleopSpec) -> Path:
    """The recording as a ROS 1 bag through rosbags."""
    from rosbags.rosbag1 import Writer

    ts = _typestore(ros1=True)
    with Writer(path) as w:
        conns: dict[str, Any] = {}
        for topic, mt, lg, _pb, m in teleop_messages(spec):
            if topic not in conns:
                conns[topic] = w.add_connection(topic, mt, typestore=ts)
            w.write(conns[topic], lg, ts.serialize_ros1(to_rosbags(ts, mt, m), mt))
    return path


def base_mapping(**over: Any) -> dict[str, Any]:
    """A mapping for these recordings (a dict; tests tweak it and pass it to parse_mapping)."""
    m: dict[str, Any] = {
        "rate_hz": 20,
        "streams": {
            "obs/joint_pos": {"topic": "/joint_states", "type": "sensor_msgs/msg/JointState", "field": "position",
                              "joints": JOINTS, "units": "rad", "interp": "linear", "max_age_s": 0.05,
                              "time_source": "header"},
            "obs/wrist_image": {"topic": "/camera/wrist/image_raw", "size": [16, 16], "max_age_s": 0.07},
            "obs/front_image": {"topic": "/camera/front/compressed", "size": [16, 16], "max_age_s": 0.14},
            "obs/ee_pose": {"topic": "/ee_pose", "field": "pose", "interp": "slerp", "max_age_s": 0.05,
                            "time_source": "header", "units": "m, quaternion xyzw"},
        },
        "action": {"source": "topic", "stream": {"topic": "/leader/joint_states", "field": "position", "joints": JOINTS,
                                                 "interp": "hold", "max_age_s": 0.05, "units": "rad"}},
        "segmentation": {"mode": "gap", "max_gap_s": 0.5},
        "task": "scripted reach",
    }
    m.update(over)
    return m
