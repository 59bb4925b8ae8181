"""``describe``: what a user needs to write a mapping — topics, types, counts, rates, time spans,
header-vs-log clock offsets, joint names and image formats — plus a starter mapping.

Counting reads every message without decoding it; only the first few messages of each topic are
decoded (errors are reported per topic, never fatal).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ldp_data.sources.teleop.fields import get, header_stamp_ns
from ldp_data.sources.teleop.readers import Recording

IMAGE_RAW = ("sensor_msgs/msg/Image", "foxglove.RawImage", "foxglove_msgs/msg/RawImage")
IMAGE_COMPRESSED = ("sensor_msgs/msg/CompressedImage", "foxglove.CompressedImage", "foxglove_msgs/msg/CompressedImage")
COMMAND_HINTS = ("command", "cmd", "leader", "action", "target", "desired", "teleop")


def describe(rec: Recording, sample: int = 20) -> dict[str, Any]:
    topics = sorted(rec.topics)
    first: dict[str, int] = {}
    last: dict[str, int] = {}
    count: dict[str, int] = dict.fromkeys(topics, 0)
    pub_off: dict[str, list[int]] = {t: [] for t in topics}
    samples: dict[str, list[tuple[int, bytes]]] = {t: [] for t in topics}
    for raw in rec.iter_raw(topics):
        t = raw.topic
        count[t] += 1
        first.setdefault(t, raw.log_ns)
        last[t] = raw.log_ns
        if len(samples[t]) < sample:
            samples[t].append((raw.log_ns, raw.data))
            pub_off[t].append(raw.log_ns - raw.publish_ns)
    out_topics = []
    for t in topics:
        info = rec.topics[t]
        n = count[t]
        span = (last[t] - first[t]) / 1e9 if n else 0.0
        row: dict[str, Any] = {
            "topic": t, "type": info.msgtype, "encoding": info.encoding, "messages": n,
            "stated": info.count, "stated_by": info.count_source,
            "rate_hz": round((n - 1) / span, 3) if n > 1 and span > 0 else None,
            "start_s": round(first[t] / 1e9, 6) if n else None, "end_s": round(last[t] / 1e9, 6) if n else None,
            "log_minus_publish_s": round(float(np.median(pub_off[t])) / 1e9, 6) if pub_off[t] else None,
        }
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
                    row["log_minus_header_s"] = round(float(np.median(offs)) / 1e9, 6)
                _peek(first_msg, info.msgtype, row)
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
    """A mapping to edit: every JointState, image, pose and twist topic mapped; a command-looking
    topic (leader / cmd / target / action) becomes the action, otherwise episodes are action-free."""
    streams: dict[str, Any] = {}
    action: dict[str, Any] = {"source": "none"}

    def key(topic: str, suffix: str = "") -> str:
        base = "_".join(p for p in topic.strip("/").replace("-", "_").split("/") if p not in ("image_raw", "compressed"))
        return f"obs/{base or 'stream'}{suffix}"

    for row in desc["topics"]:
        t, ty = row["topic"], row["type"]
        cmd = any(h in t.lower() for h in COMMAND_HINTS)
        entry: dict[str, Any] | None = None
        if ty in IMAGE_RAW or ty in IMAGE_COMPRESSED:
            rate = row.get("rate_hz") or rate_hz
            streams[key(t, "_image")] = {"topic": t, "type": ty, "size": [image_size, image_size],
                                         "max_age_s": round(1.5 / rate, 3)}
            continue
        if row.get("joint_names"):
            entry = {"topic": t, "type": ty, "field": "position", "joints": row["joint_names"], "units": "rad",
                     "interp": "hold" if cmd else "linear", "max_age_s": 0.05}
        elif ty.endswith("/PoseStamped"):
            entry = {"topic": t, "type": ty, "field": "pose", "interp": "hold" if cmd else "slerp", "max_age_s": 0.05,
                     "units": "m, quaternion xyzw"}
        elif ty.endswith("/Twist") or ty.endswith("/TwistStamped"):
            entry = {"topic": t, "type": ty, "field": "twist" if ty.endswith("Stamped") else None, "interp": "hold",
                     "max_age_s": 0.1, "on_stale": "zero", "required": False, "units": "m/s, rad/s"}
            entry = {k: v for k, v in entry.items() if v is not None}
            cmd = True
        if entry is None:
            continue
        if cmd and action["source"] == "none":
            action = {"source": "topic", "stream": entry}
        else:
            streams[key(t)] = entry
        off = row.get("log_minus_header_s")
        if off is not None and abs(off) < 1.0 and entry is not action.get("stream"):
            entry["time_source"] = "header"
    if not streams:
        streams["obs/CHANGE_ME"] = {"topic": "/CHANGE_ME", "field": "data"}
    return {"rate_hz": rate_hz, "reference": "grid", "streams": streams, "action": action,
            "segmentation": {"mode": "gap", "max_gap_s": 0.5}, "optimal": {"rule": "flag"}, "bad_data": "skip"}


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
    lines.append(f"  {'topic':<{w}}  {'type':<36} {'msgs':>7} {'stated':>7} {'rate Hz':>8}  log-header s")
    for r in desc["topics"]:
        stated = "" if r["stated"] is None else str(r["stated"])
        rate = "" if r["rate_hz"] is None else f"{r['rate_hz']:.2f}"
        off = r.get("log_minus_header_s")
        extra = f"{off:+.4f}" if off is not None else ""
        if "decode_error" in r:
            extra += f" decode error: {r['decode_error'][:60]}"
        if "warning" in r:
            extra += f" WARNING: {r['warning']}"
        lines.append(f"  {r['topic']:<{w}}  {r['type']:<36} {r['messages']:>7} {stated:>7} {rate:>8}  {extra}")
    return "\n".join(lines)
