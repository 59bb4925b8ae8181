"""``describe``: what a user needs to write a mapping — topics, types, counts, rates, time spans,
header-vs-log clock offsets, joint names and image formats — plus a starter mapping.

Counting reads every message without decoding it; only the first few messages of each topic are
decoded (errors are reported per topic, never fatal).
"""

from __future__ import annotations

import math
from array import array
from typing import Any

import numpy as np

from ldp_data.sources.teleop.fields import _leaves, get, header_stamp_ns, is_struct
from ldp_data.sources.teleop.readers import Recording

IMAGE_RAW = ("sensor_msgs/msg/Image", "foxglove.RawImage", "foxglove_msgs/msg/RawImage")
IMAGE_COMPRESSED = ("sensor_msgs/msg/CompressedImage", "foxglove.CompressedImage", "foxglove_msgs/msg/CompressedImage")
COMMAND_HINTS = ("command", "cmd", "leader", "action", "target", "desired", "teleop")
MIN_SPAN_S = 1e-3  # a topic spanning less than this has no meaningful rate
CLOCK_TOLERANCE_S = 1.0  # the mapping's default clock_tolerance_s
NOT_STREAMS = ("rcl_interfaces/msg/Log", "rosgraph_msgs/Log", "tf2_msgs/msg/TFMessage", "tf2_msgs/TFMessage")
POSE_FIELDS = {  # types whose pose lives one level down
    "nav_msgs/msg/Odometry": "pose.pose", "geometry_msgs/msg/PoseWithCovarianceStamped": "pose.pose",
    "geometry_msgs/msg/PoseWithCovariance": "pose", "geometry_msgs/msg/PoseStamped": "pose",
    "geometry_msgs/msg/Pose": None, "geometry_msgs/msg/TransformStamped": "transform",
}


def _timing(log_ns: np.ndarray, t_start: int) -> dict[str, Any]:
    """Median rate, longest gap (and where) of one topic's log times."""
    n = len(log_ns)
    span = (int(log_ns[-1]) - int(log_ns[0])) / 1e9 if n else 0.0
    out: dict[str, Any] = {"rate_hz": None, "median_interval_s": None, "longest_gap_s": None, "longest_gap_at_s": None}
    if n < 2 or span < MIN_SPAN_S:
        return out
    d = np.diff(np.sort(log_ns))
    med = float(np.median(d)) / 1e9
    k = int(np.argmax(d))
    out["median_interval_s"] = round(med, 6)
    out["rate_hz"] = round(1.0 / med, 3) if med > 0 else None
    out["longest_gap_s"] = round(float(d[k]) / 1e9, 6)
    out["longest_gap_at_s"] = round((int(np.sort(log_ns)[k]) - t_start) / 1e9, 3)
    return out


def numeric_fields(msg: Any) -> list[str]:
    """Every numeric field path of a decoded message (headers skipped), e.g. ``pose.pose.position.x``."""
    if not is_struct(msg) and not isinstance(msg, dict):
        return []
    leaves: list[tuple[str, str]] = []
    try:
        _leaves(msg, "", leaves, [], [0])
    except Exception:
        return []
    return [p if k == "scalar" else f"{p}[0:{k.split(':')[1]}]" for p, k in leaves
            if not p.split(".")[-1].isupper()]  # ALL-CAPS names are message constants (Log.INFO), not data


def describe(rec: Recording, sample: int = 20) -> dict[str, Any]:
    topics = sorted(rec.topics)
    first: dict[str, int] = {}
    last: dict[str, int] = {}
    count: dict[str, int] = dict.fromkeys(topics, 0)
    pub_off: dict[str, list[int]] = {t: [] for t in topics}
    samples: dict[str, list[tuple[int, bytes]]] = {t: [] for t in topics}
    times: dict[str, array] = {t: array("q") for t in topics}
    for raw in rec.iter_raw(topics):
        t = raw.topic
        count[t] += 1
        times[t].append(raw.log_ns)
        first.setdefault(t, raw.log_ns)
        last[t] = raw.log_ns
        if len(samples[t]) < sample:
            samples[t].append((raw.log_ns, raw.data))
            pub_off[t].append(raw.log_ns - raw.publish_ns)
    out_topics = []
    t_start = min(first.values()) if first else 0
    for t in topics:
        info = rec.topics[t]
        n = count[t]
        row: dict[str, Any] = {
            "topic": t, "type": info.msgtype, "encoding": info.encoding, "messages": n,
            "stated": info.count, "stated_by": info.count_source,
            **_timing(np.frombuffer(times[t], dtype=np.int64), t_start),  # median rate, not the mean over the span
            "start_s": round(first[t] / 1e9, 6) if n else None, "end_s": round(last[t] / 1e9, 6) if n else None,
            "log_minus_publish_s": round(float(np.median(pub_off[t])) / 1e9, 6) if pub_off[t] else None,
        }
        times[t] = array("q")  # free as we go
        if info.count is not None and n < info.count:
            row["warning"] = f"read {n} of the {info.count} messages the file states"
        if samples[t]:
            try:
                dec = rec.decoder(t)
                offs = []
                msg = first_msg = None
                for log_ns, data in samples[t]:
                    msg = dec(data)
                    first_msg = msg if first_msg is None else first_msg
                    h = header_stamp_ns(msg)
                    if h is not None:
                        offs.append(log_ns - h)
                if offs:
                    row["log_minus_header_s"] = off = round(float(np.median(offs)) / 1e9, 6)
                    if abs(off) > CLOCK_TOLERANCE_S:
                        row["clock_warning"] = (f"header stamps are {off:+.3f} s from log time: another clock "
                                                "(sim time?); use time_source log for this topic")
                _peek(first_msg, info.msgtype, row)
                row["numeric_fields"] = numeric_fields(first_msg)
            except Exception as exc:
                row["decode_error"] = (str(exc).splitlines()[0] if str(exc) else type(exc).__name__)[:200]
        out_topics.append(row)
    starts = [r["start_s"] for r in out_topics if r["start_s"] is not None]
    ends = [r["end_s"] for r in out_topics if r["end_s"] is not None]
    return {
        "uri": rec.uri, "kind": rec.kind, "profile": getattr(rec, "profile", ""),
        "files": [str(f) for f in getattr(rec, "files", [rec.uri])],
        "truncated": rec.truncated, "notes": list(rec.notes),
        "start_s": min(starts) if starts else None, "end_s": max(ends) if ends else None,
        "duration_s": round(max(ends) - min(starts), 6) if starts else 0.0,
        "messages": sum(count.values()), "metadata": rec.metadata, "topics": out_topics,
    }


def _peek(msg: Any, msgtype: str, row: dict[str, Any]) -> None:
    try:
        if msgtype in IMAGE_RAW:
            row["image"] = {"width": int(get(msg, "width")), "height": int(get(msg, "height")),
                            "encoding": str(get(msg, "encoding")), "step": int(get(msg, "step"))}
        elif msgtype in IMAGE_COMPRESSED:
            row["image"] = {"format": str(get(msg, "format"))}
        names = msg.get("name") if isinstance(msg, dict) else getattr(msg, "name", None)
        if isinstance(names, (list, tuple)) and all(isinstance(n, str) for n in names):
            row["joint_names"] = list(names)
    except Exception:
        pass


def starter_mapping(desc: dict[str, Any], rate_hz: float = 30.0, image_size: int = 64) -> dict[str, Any]:
    """A mapping to edit: every JointState, image and pose-like topic mapped (Odometry and
    PoseWithCovarianceStamped by their inner pose), twists as optional commands; a command-looking
    topic (leader / cmd / target / action) becomes the action, otherwise episodes are action-free.
    Other numeric topics are listed by :func:`starter_comments`, not mapped.

    The grid is no faster than the slowest mapped required topic (``rate_hz`` at most), and each
    stream's ``max_age_s`` is 1.5 of its measured median interval (at least 1.5 grid steps)."""
    streams: dict[str, Any] = {}
    action: dict[str, Any] = {"source": "none"}
    rows = {r["topic"]: r for r in desc["topics"]}

    def key(topic: str, suffix: str = "") -> str:
        base = "_".join(p for p in topic.strip("/").replace("-", "_").split("/") if p not in ("image_raw", "compressed"))
        return f"obs/{base or 'stream'}{suffix}"

    chosen: list[tuple[str, dict[str, Any]]] = []
    for row in desc["topics"]:
        t, ty = row["topic"], row["type"]
        cmd = any(h in t.lower() for h in COMMAND_HINTS)
        entry: dict[str, Any] | None = None
        if ty in IMAGE_RAW or ty in IMAGE_COMPRESSED:
            entry = {"topic": t, "type": ty, "size": [image_size, image_size]}
            streams[key(t, "_image")] = entry
            chosen.append((t, entry))
            continue
        if row.get("joint_names"):
            entry = {"topic": t, "type": ty, "field": "position", "joints": row["joint_names"], "units": "rad",
                     "interp": "hold" if cmd else "linear"}
        elif ty in POSE_FIELDS or ty.endswith("/PoseStamped"):
            entry = {"topic": t, "type": ty, "field": POSE_FIELDS.get(ty, "pose"), "interp": "hold" if cmd else "slerp",
                     "units": "m, quaternion xyzw"}
            entry = {k: v for k, v in entry.items() if v is not None}
        elif ty.endswith("/Twist") or ty.endswith("/TwistStamped"):
            entry = {"topic": t, "type": ty, "field": "twist" if ty.endswith("Stamped") else None, "interp": "hold",
                     "on_stale": "zero", "required": False, "units": "m/s, rad/s"}
            entry = {k: v for k, v in entry.items() if v is not None}
            cmd = True
        if entry is None:
            continue
        if cmd and action["source"] == "none":
            action = {"source": "topic", "stream": entry}
        else:
            streams[key(t)] = entry
        off = row.get("log_minus_header_s")
        if off is not None and abs(off) < CLOCK_TOLERANCE_S and entry is not action.get("stream"):
            entry["time_source"] = "header"
        chosen.append((t, entry))
    # the grid: no faster than the slowest required mapped topic
    slowest = [rows[t]["rate_hz"] for t, e in chosen if e.get("required", True) and rows[t].get("rate_hz")]
    grid = min([rate_hz, *slowest])
    grid = max(math.floor(grid * 10) / 10, 0.1)
    for t, e in chosen:
        interval = rows[t].get("median_interval_s") or 1.0 / grid
        e["max_age_s"] = round(max(1.5 * interval, 1.5 / grid), 3)
    if not streams and action["source"] == "none":
        streams["obs/CHANGE_ME"] = {"topic": "/CHANGE_ME", "field": "data"}
    gap = max(0.5, round(3.0 / grid, 3))
    return {"rate_hz": grid, "reference": "grid", "streams": streams, "action": action,
            "segmentation": {"mode": "gap", "max_gap_s": gap}, "optimal": {"rule": "flag"}, "bad_data": "skip"}


def starter_comments(desc: dict[str, Any], mapping: dict[str, Any]) -> list[str]:
    """Comment lines for the starter YAML: per topic its median rate and clock, and every numeric
    field of topics the starter did not map (candidates for streams)."""
    mapped = {e["topic"] for e in mapping["streams"].values()}
    if mapping["action"].get("stream"):
        mapped.add(mapping["action"]["stream"]["topic"])
    lines = [f"grid rate_hz {mapping['rate_hz']:g}: no faster than the slowest mapped required topic"]
    for r in desc["topics"]:
        rate = f"{r['rate_hz']:.2f} Hz median" if r.get("rate_hz") else "rate n/a"
        gap = f", longest gap {r['longest_gap_s']:.3f} s at {r['longest_gap_at_s']:.2f} s" if r.get("longest_gap_s") else ""
        lines.append(f"{r['topic']} ({r['type']}): {rate}{gap}{'' if r['topic'] not in mapped else ', mapped'}")
        if r.get("clock_warning"):
            lines.append(f"  WARNING: {r['clock_warning']}")
        if r["topic"] not in mapped and r.get("numeric_fields"):
            why = " (log / transforms: usually not a stream)" if r["type"] in NOT_STREAMS else ""
            lines.append(f"  candidate fields{why}: {', '.join(r['numeric_fields'][:40])}")
    return lines


def render_text(desc: dict[str, Any]) -> str:
    lines = [
        f"{desc['uri']}  ({desc['kind']}{', profile ' + desc['profile'] if desc.get('profile') else ''}"
        f"{', TRUNCATED' if desc['truncated'] else ''})",
        f"  {desc['messages']} messages over {desc['duration_s']:.3f} s in {len(desc['files'])} file(s)",
    ]
    for n in desc["notes"]:
        lines.append(f"  note: {n}")
    if desc["metadata"]:
        lines.append(f"  metadata: {desc['metadata']}")
    w = max([len(r["topic"]) for r in desc["topics"]] + [5])
    lines.append(f"  {'topic':<{w}}  {'type':<36} {'msgs':>7} {'stated':>7} {'med Hz':>8} {'max gap s':>9} "
                 f"{'at s':>7}  log-header s")
    for r in desc["topics"]:
        stated = "" if r["stated"] is None else str(r["stated"])
        rate = "n/a" if r["rate_hz"] is None else f"{r['rate_hz']:.2f}"
        gap = "" if r.get("longest_gap_s") is None else f"{r['longest_gap_s']:.3f}"
        at = "" if r.get("longest_gap_at_s") is None else f"{r['longest_gap_at_s']:.2f}"
        off = r.get("log_minus_header_s")
        extra = f"{off:+.4f}" if off is not None else ""
        if "clock_warning" in r:
            extra += f" WARNING: {r['clock_warning']}"
        if "decode_error" in r:
            extra += f" decode error: {r['decode_error'][:60]}"
        if "warning" in r:
            extra += f" WARNING: {r['warning']}"
        lines.append(f"  {r['topic']:<{w}}  {r['type']:<36} {r['messages']:>7} {stated:>7} {rate:>8} {gap:>9} "
                     f"{at:>7}  {extra}")
    return "\n".join(lines)
