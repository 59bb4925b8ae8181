"""Pulling float vectors out of decoded messages: field paths, joints by name, flattening.

Decoded messages are rosbags dataclasses, ``mcap_ros2`` objects or JSON dicts; all are read
through :func:`get`. A plan is built from the first message of a topic and reused for the rest.
"""

from __future__ import annotations

import re
from collections.abc import Callable
from typing import Any

import numpy as np

_SEG = re.compile(r"^([A-Za-z_][A-Za-z0-9_]*)(?:\[(-?\d*)(?::(-?\d*))?\])?$")
_JOINT_FIELDS = ("position", "velocity", "effort")


class StructuralError(ValueError):
    """The message type does not have the mapped field (a mapping/type mismatch)."""


class BadMessage(ValueError):
    """This one message is malformed (missing joint, NaN, wrong length)."""


def get(obj: Any, name: str) -> Any:
    if isinstance(obj, dict):
        if name not in obj:
            raise StructuralError(f"no field {name!r} (has: {sorted(obj)[:12]})")
        return obj[name]
    try:
        return getattr(obj, name)
    except AttributeError:
        raise StructuralError(f"no field {name!r} (has: {field_names(obj)[:12]})") from None


def field_names(obj: Any) -> list[str]:
    if isinstance(obj, dict):
        return list(obj)
    fields = getattr(obj, "__dataclass_fields__", None)
    if fields is not None:
        return [f for f in fields if not f.startswith("_")]
    slots = getattr(type(obj), "__slots__", None)
    if slots:
        return [s for s in slots if not s.startswith("_")]
    return [k for k in vars(obj) if not k.startswith("_")] if hasattr(obj, "__dict__") else []


def is_struct(obj: Any) -> bool:
    return not isinstance(obj, (str, bytes, bytearray, memoryview, np.ndarray, list, tuple, int, float, bool)) and bool(
        field_names(obj)
    )


def resolve(msg: Any, path: str | None) -> Any:
    """Follow ``a.b[1:3].c``; a slice applies to the array at that segment."""
    obj = msg
    if not path:
        return obj
    for seg in path.split("."):
        m = _SEG.match(seg)
        if not m:
            raise StructuralError(f"bad field path segment {seg!r}")
        obj = get(obj, m.group(1))
        if seg.endswith("]"):
            lo, hi = m.group(2), m.group(3)
            arr = obj
            if ":" in seg:
                obj = arr[int(lo) if lo else None : int(hi) if hi else None]
            else:
                obj = arr[int(lo)]
    return obj


def _is_quat(obj: Any) -> bool:
    return is_struct(obj) and set(field_names(obj)) == {"x", "y", "z", "w"}


def _leaves(obj: Any, prefix: str, out: list[tuple[str, str]], quats: list[int], size: list[int]) -> None:
    """Numeric leaves of a struct (headers and strings skipped); records quaternion slots."""
    if _is_quat(obj):
        quats.append(size[0])
    for name in field_names(obj):
        if name == "header":
            continue
        val = get(obj, name)
        path = f"{prefix}{name}"
        if isinstance(val, (bool, int, float, np.number)):
            out.append((path, "scalar"))
            size[0] += 1
        elif isinstance(val, (list, tuple, np.ndarray, bytes)) and not isinstance(val, str):
            arr = np.asarray(val if not isinstance(val, bytes) else np.frombuffer(val, np.uint8))
            if arr.dtype.kind in "biuf":
                out.append((path, f"array:{arr.size}"))
                size[0] += arr.size
        elif is_struct(val):
            _leaves(val, path + ".", out, quats, size)


class Extractor:
    """Turns one decoded message into a float64 vector for one stream."""

    def __init__(self, first: Any, field: str | None, joints: list[str] | None, topic: str, msgtype: str) -> None:
        self.field = field
        self.joints = joints
        self.quat_slots: list[int] = []
        self._cache: dict[tuple[str, ...], np.ndarray] = {}
        has_names = not isinstance(first, dict) and hasattr(first, "name") or isinstance(first, dict) and "name" in first
        leaf = field.split(".")[-1].split("[")[0] if field else None
        if joints is not None:
            if not has_names:
                raise StructuralError(f"joints are given but {msgtype} has no `name` list to pick them from")
            if not field:
                raise StructuralError("joints are given but no field (position / velocity / effort)")
            self.kind = "joints"
            self.names = list(joints)
        elif has_names and (field in _JOINT_FIELDS or field is None) and isinstance(get(first, "name"), (list, tuple)):
            avail = list(get(first, "name"))
            raise StructuralError(
                f"{msgtype} carries joint names; list the joints to take under `joints` (the first message has {avail})"
            )
        else:
            val = resolve(first, field)
            if isinstance(val, (bool, int, float, np.number)):
                self.kind = "scalar"
                self.names = [field or "value"]
            elif isinstance(val, (list, tuple, np.ndarray, bytes, bytearray, memoryview)):
                arr = np.asarray(val if not isinstance(val, (bytes, bytearray, memoryview)) else np.frombuffer(val, np.uint8))
                if arr.dtype.kind not in "biuf":
                    raise StructuralError(f"field {field!r} is not numeric ({arr.dtype})")
                self.kind = "array"
                self.width = int(arr.size)
                self.names = [f"{leaf or 'value'}[{i}]" for i in range(self.width)]
            elif is_struct(val):
                leaves: list[tuple[str, str]] = []
                size = [0]
                _leaves(val, "", leaves, self.quat_slots, size)
                if not leaves:
                    raise StructuralError(f"field {field!r} of {msgtype} has no numeric content")
                self.kind = "struct"
                self._leaves = leaves
                self.names = []
                for p, k in leaves:
                    if k == "scalar":
                        self.names.append(p)
                    else:
                        self.names.extend(f"{p}[{i}]" for i in range(int(k.split(":")[1])))
            else:
                raise StructuralError(f"field {field!r} of {msgtype} is {type(val).__name__}, not numeric")
        self.width = len(self.names)

    def __call__(self, msg: Any) -> np.ndarray:
        if self.kind == "joints":
            names = tuple(get(msg, "name"))
            idx = self._cache.get(names)
            if idx is None:
                pos = {n: i for i, n in enumerate(names)}
                missing = [j for j in self.names if j not in pos]
                if missing:
                    raise BadMessage(f"joints {missing} missing from this message (it has {list(names)})")
                idx = np.array([pos[j] for j in self.names], dtype=np.int64)
                self._cache[names] = idx
            vals = np.asarray(resolve(msg, self.field), dtype=np.float64)
            if vals.shape[0] != len(names):
                raise BadMessage(f"{self.field} has {vals.shape[0]} values for {len(names)} joint names")
            out = vals[idx]
        elif self.kind == "scalar":
            out = np.array([float(resolve(msg, self.field))])
        elif self.kind == "array":
            val = resolve(msg, self.field)
            if isinstance(val, (bytes, bytearray, memoryview)):
                val = np.frombuffer(val, np.uint8)
            out = np.asarray(val, dtype=np.float64).reshape(-1)
            if out.size != self.width:
                raise BadMessage(f"{self.field} has {out.size} values, the first message had {self.width}")
        else:
            base = resolve(msg, self.field)
            parts = []
            for p, _k in self._leaves:
                parts.append(np.asarray(resolve(base, p), dtype=np.float64).reshape(-1))
            out = np.concatenate(parts)
            if out.size != self.width:
                raise BadMessage(f"message has {out.size} values, the first had {self.width}")
        if not np.isfinite(out).all():
            bad = [self.names[i] for i in np.flatnonzero(~np.isfinite(out))[:4]]
            raise BadMessage(f"non-finite values (NaN/inf) in {bad}")
        return out


def header_stamp_ns(msg: Any) -> int | None:
    """``header.stamp`` (ROS) or ``timestamp`` (foxglove JSON) in ns, or None."""
    try:
        if isinstance(msg, dict):
            st = msg.get("timestamp") or (msg.get("header") or {}).get("stamp")
            if not isinstance(st, dict):
                return None
            return int(st.get("sec", 0)) * 1_000_000_000 + int(st.get("nsec", st.get("nanosec", 0)))
        h = getattr(msg, "header", None)
        st = getattr(h, "stamp", None) if h is not None else None
        if st is None:
            return None
        return int(st.sec) * 1_000_000_000 + int(getattr(st, "nanosec", getattr(st, "nsec", 0)))
    except (TypeError, ValueError, AttributeError):
        return None


def value_fn(field: str | None) -> Callable[[Any], Any]:
    return lambda msg: resolve(msg, field)
