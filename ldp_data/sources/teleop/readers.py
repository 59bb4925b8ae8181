"""Readers: one interface over MCAP files, split rosbag2 directories and ROS 1 bags.

A :class:`Recording` lists its topics (type, encoding, the message count the file itself states)
and yields raw messages of the topics asked for; :meth:`Recording.decoder` builds a decoder for
one topic only, so a broken definition in an unmapped topic is never parsed.

Backends:

* MCAP of any profile (and rosbag2 directories with MCAP storage, files in ``metadata.yaml``
  order or sorted when there is none) through ``mcap``; CDR payloads are decoded with a
  ``rosbags`` type store built from the channel's own schema (``mcap_ros2`` as a fallback),
  JSON payloads with ``json`` (base64 fields per the JSON schema), ``ros1`` with rosbags.
* ROS 1 ``.bag`` and rosbag2 sqlite3 storage through ``rosbags``' low-level readers, registering
  only the mapped connections' definitions.
"""

from __future__ import annotations

import base64
import contextlib
import io
import json
import re
from abc import ABC, abstractmethod
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

from ldp_data.errors import SourceError, require


class RawMessage(NamedTuple):
    topic: str
    log_ns: int
    publish_ns: int
    data: bytes


@dataclass
class TopicInfo:
    topic: str
    msgtype: str  # normalised pkg/msg/Type
    encoding: str  # cdr | json | ros1 | ...
    schema_encoding: str
    schema_text: str = ""
    count: int | None = None  # what the file's own statistics / index / metadata says
    count_source: str | None = None
    extra: dict[str, Any] = field(default_factory=dict)


def normalise_type(name: str) -> str:
    """``sensor_msgs/JointState`` -> ``sensor_msgs/msg/JointState`` (other names unchanged)."""
    parts = name.split("/")
    if len(parts) == 2 and all(parts):
        return f"{parts[0]}/msg/{parts[1]}"
    return name


class Recording(ABC):
    """One recording (a file, or a split bag read whole)."""

    uri: str
    kind: str  # "mcap" | "rosbag2" | "rosbag1"
    topics: dict[str, TopicInfo]
    metadata: dict[str, dict[str, str]]
    truncated: bool = False
    notes: list[str]

    @abstractmethod
    def iter_raw(self, topics: Iterable[str]) -> Iterator[RawMessage]:
        """Messages of ``topics`` (not decoded), in a deterministic order (log time where indexed)."""

    @abstractmethod
    def decoder(self, topic: str) -> Callable[[bytes], Any]:
        """A decoder for one topic; raises :class:`SourceError` if its definition cannot be parsed."""

    def close(self) -> None:  # noqa: B027 - optional hook
        pass

    def __enter__(self) -> Recording:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# ---------------------------------------------------------------------------------------------
# decoders


def _rosbags_decoder(uri: str, topic: str, msgtype: str, text: str, schema_encoding: str, wire: str):
    from rosbags.typesys import Stores, get_types_from_idl, get_types_from_msg, get_typestore

    ts = get_typestore(Stores.EMPTY)
    if text.strip():
        if schema_encoding in ("ros2idl", "omgidl"):
            ts.register(get_types_from_idl(text))
        else:
            ts.register(get_types_from_msg(text, msgtype))
    else:  # no embedded definition (old sqlite3 bags): the newest standard store
        ts = get_typestore(Stores.LATEST)
    if msgtype not in ts.types:
        raise SourceError(uri, f"topic {topic}: definition does not define {msgtype}")
    if wire == "ros1":
        return lambda data: ts.deserialize_ros1(data, msgtype)
    return lambda data: ts.deserialize_cdr(data, msgtype)


def _base64_paths(schema: Any, prefix: tuple[str, ...] = ()) -> list[tuple[str, ...]]:
    out: list[tuple[str, ...]] = []
    if isinstance(schema, dict):
        if schema.get("contentEncoding") == "base64" and prefix:
            out.append(prefix)
        for k, sub in (schema.get("properties") or {}).items():
            out.extend(_base64_paths(sub, (*prefix, k)))
    return out


def _json_decoder(text: str) -> Callable[[bytes], Any]:
    try:
        paths = _base64_paths(json.loads(text)) if text.strip() else []
    except json.JSONDecodeError:
        paths = []
    if not paths:  # foxglove convention: images carry base64 `data`
        paths = [("data",)]

    def decode(data: bytes) -> Any:
        obj = json.loads(data)
        for p in paths:
            node = obj
            for k in p[:-1]:
                node = node.get(k) if isinstance(node, dict) else None
            if isinstance(node, dict) and isinstance(node.get(p[-1]), str):
                node[p[-1]] = base64.b64decode(node[p[-1]])
        return obj

    return decode


# the schema encodings that can describe each message encoding (MCAP's well-known values)
SCHEMA_ENCODINGS = {"cdr": ("ros2msg", "ros2idl", "omgidl"), "ros1": ("ros1msg",), "json": ("jsonschema",)}


def make_decoder(uri: str, info: TopicInfo) -> Callable[[bytes], Any]:
    enc = info.encoding
    fits = SCHEMA_ENCODINGS.get(enc)
    if fits is not None and info.schema_encoding and info.schema_encoding not in fits:
        raise SourceError(
            uri, f"topic {info.topic}: schema encoding {info.schema_encoding!r} cannot describe {enc!r} messages "
            f"(expected {' or '.join(fits)}); the channel's schema and message encodings disagree")
    try:
        if enc == "json":
            return _json_decoder(info.schema_text)
        if enc in ("cdr", "ros1"):
            try:
                return _rosbags_decoder(uri, info.topic, info.msgtype, info.schema_text, info.schema_encoding, enc)
            except SourceError:
                raise
            except Exception as first:
                if enc != "cdr" or info.schema_encoding != "ros2msg":
                    raise first
                from mcap.records import Schema
                from mcap_ros2.decoder import DecoderFactory

                sch = Schema(id=1, name=info.msgtype, encoding="ros2msg", data=info.schema_text.encode())
                with contextlib.redirect_stderr(io.StringIO()):  # its parser prints "Error with: ..."
                    fn = DecoderFactory().decoder_for("cdr", sch)
                if fn is None:
                    raise first from None
                return fn
    except SourceError:
        raise
    except Exception as exc:
        msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise SourceError(
            uri, f"topic {info.topic}: cannot parse the message definition of {info.msgtype}: {msg}"
        ) from None
    raise SourceError(uri, f"topic {info.topic}: message encoding {enc!r} is not supported (cdr, json, ros1)")


# ---------------------------------------------------------------------------------------------
# MCAP


_READ_ERRORS: tuple[type[BaseException], ...] = (EOFError, ValueError, OSError, KeyError, IndexError)


def _mcap_errors() -> tuple[type[BaseException], ...]:
    import struct

    from mcap.exceptions import McapError

    return (McapError, struct.error, *_READ_ERRORS)


class McapRecording(Recording):
    """One MCAP file, or several read as one (a split rosbag2 directory)."""

    def __init__(
        self,
        files: list[Path],
        uri: str | None = None,
        *,
        salvage: bool = False,
        kind: str = "mcap",
        stated_counts: dict[str, int] | None = None,
        count_source: str | None = None,
    ) -> None:
        require("mcap", "ros")
        self.files = [Path(f) for f in files]
        self.uri = uri or str(self.files[0])
        self.kind = kind
        self.salvage = salvage
        self.topics = {}
        self.metadata = {}
        self.notes = []
        self.truncated = False
        self.profile = ""
        self._file_truncated: dict[Path, str] = {}
        for f in self.files:
            self._scan_summary(f)
        if stated_counts is not None:
            for topic, n in stated_counts.items():
                if topic in self.topics:
                    ti = self.topics[topic]
                    if ti.count is not None and ti.count != n:
                        self.notes.append(
                            f"{topic}: metadata.yaml says {n} messages, the MCAP statistics {ti.count}"
                        )
                        n = max(n, ti.count)
                    ti.count, ti.count_source = n, count_source or "metadata.yaml"

    def _scan_summary(self, f: Path) -> None:
        from mcap.exceptions import InvalidMagic
        from mcap.reader import make_reader

        errors = _mcap_errors()
        try:
            fh = open(f, "rb")
        except OSError as exc:
            raise SourceError(str(f), f"cannot open: {exc.strerror}") from None
        with fh:
            try:
                reader = make_reader(fh)
                header = reader.get_header()
            except InvalidMagic:
                raise SourceError(str(f), "not an MCAP file (bad magic)") from None
            except errors as exc:
                raise SourceError(str(f), f"not a readable MCAP file ({type(exc).__name__})") from None
            self.profile = self.profile or header.profile
            try:
                summary = reader.get_summary()
            except errors as exc:
                if not self.salvage:
                    raise SourceError(
                        str(f),
                        f"MCAP is truncated or its summary is corrupt ({type(exc).__name__}: {exc}); "
                        "pass --salvage to keep the messages of its complete chunks",
                    ) from None
                self._file_truncated[f] = f"{type(exc).__name__}: {exc}"
                self.truncated = True
                summary = None
            if summary is not None:
                counts: dict[int, int] | None = None
                if summary.statistics is not None:
                    counts = dict(summary.statistics.channel_message_counts)
                for cid, ch in summary.channels.items():
                    sch = summary.schemas.get(ch.schema_id)
                    self._add_channel(ch, sch, counts.get(cid, 0) if counts is not None else None, "statistics")
                try:
                    for md in reader.iter_metadata():
                        self.metadata.setdefault(md.name, {}).update(md.metadata)
                except errors:
                    pass
                return
        # No summary (recorder wrote none, or truncated): scan without decoding.
        self._scan_linear(f)

    def _add_channel(self, ch: Any, sch: Any, count: int | None, source: str) -> None:
        name = normalise_type(sch.name) if sch is not None else ""
        text = sch.data.decode("utf-8", "replace") if sch is not None else ""
        ti = self.topics.get(ch.topic)
        if ti is None:
            self.topics[ch.topic] = TopicInfo(
                ch.topic, name, ch.message_encoding, sch.encoding if sch else "", text, count,
                source if count is not None else None,
            )
        else:
            if name and ti.msgtype and name != ti.msgtype:
                ti.extra.setdefault("other_types", []).append(name)
            if count is not None:
                ti.count = (ti.count or 0) + count
                ti.count_source = ti.count_source or source
            else:
                ti.count, ti.count_source = None, None

    def _scan_linear(self, f: Path) -> None:
        from mcap.reader import NonSeekingReader

        seen: dict[int, int] = {}
        chans: dict[int, tuple[Any, Any]] = {}
        with open(f, "rb") as fh:
            reader = NonSeekingReader(fh)
            try:
                for sch, ch, _msg in reader.iter_messages(log_time_order=False):
                    chans.setdefault(ch.id, (ch, sch))
                    seen[ch.id] = seen.get(ch.id, 0) + 1
            except _mcap_errors() as exc:
                if f not in self._file_truncated:
                    if not self.salvage:
                        raise SourceError(
                            str(f), f"MCAP is truncated ({type(exc).__name__}); pass --salvage to keep its complete chunks"
                        ) from None
                    self._file_truncated[f] = f"{type(exc).__name__}: {exc}"
                    self.truncated = True
        for cid, (ch, sch) in chans.items():
            # counted by scanning, not stated by the file: no cross-check possible
            self._add_channel(ch, sch, None, "scan")
            self.topics[ch.topic].extra["scanned_count"] = self.topics[ch.topic].extra.get("scanned_count", 0) + seen[cid]
        if f in self._file_truncated:
            self.notes.append(f"{f.name}: truncated; salvaged {sum(seen.values())} messages from complete chunks")

    def iter_raw(self, topics: Iterable[str]) -> Iterator[RawMessage]:
        from mcap.reader import NonSeekingReader, make_reader

        wanted = sorted(set(topics))
        for f in self.files:
            with open(f, "rb") as fh:
                if f in self._file_truncated:
                    it = NonSeekingReader(fh).iter_messages(topics=wanted, log_time_order=False)
                    try:
                        for _s, ch, m in it:
                            yield RawMessage(ch.topic, m.log_time, m.publish_time, m.data)
                    except _mcap_errors():
                        continue  # the salvage stops at the first incomplete record
                else:
                    reader = make_reader(fh)
                    try:
                        # log-time order streams chunk by chunk; file order (log_time_order=False)
                        # makes mcap 1.6's seeking reader hold the whole file in memory.
                        for _s, ch, m in reader.iter_messages(topics=wanted):
                            yield RawMessage(ch.topic, m.log_time, m.publish_time, m.data)
                    except _mcap_errors() as exc:
                        raise SourceError(str(f), f"read failed mid-file ({type(exc).__name__}: {exc})") from None

    def decoder(self, topic: str) -> Callable[[bytes], Any]:
        return make_decoder(self.uri, self.topics[topic])


# ---------------------------------------------------------------------------------------------
# rosbags (ROS 1 .bag, rosbag2 sqlite3)


class RosbagsRecording(Recording):
    """A ROS 1 bag, or a rosbag2 sqlite3 bag, read with rosbags' low-level readers."""

    def __init__(self, path: Path, kind: str) -> None:
        require("rosbags", "ros")
        self.uri = str(path)
        self.kind = kind
        self.metadata = {}
        self.notes = []
        self.topics = {}
        try:
            if kind == "rosbag1":
                from rosbags.rosbag1 import Reader as Reader1

                self._reader: Any = Reader1(path)
            else:
                from rosbags.rosbag2 import Reader as Reader2

                self._reader = Reader2(path)
            self._reader.open()
        except Exception as exc:  # rosbags raises its own ReaderError classes
            msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
            raise SourceError(self.uri, f"cannot open as a {kind} bag: {msg}") from None
        self._conns: dict[str, list[Any]] = {}
        for c in self._reader.connections:
            self._conns.setdefault(c.topic, []).append(c)
            wire = "ros1" if kind == "rosbag1" else getattr(c.ext, "serialization_format", "cdr")
            ti = self.topics.get(c.topic)
            text = c.msgdef.data if c.msgdef is not None else ""
            if ti is None:
                self.topics[c.topic] = TopicInfo(
                    c.topic, c.msgtype, wire, "ros1msg" if kind == "rosbag1" else "ros2msg", text,
                    int(c.msgcount), "bag index" if kind == "rosbag1" else "metadata.yaml",
                )
            else:
                ti.count = (ti.count or 0) + int(c.msgcount)

    def iter_raw(self, topics: Iterable[str]) -> Iterator[RawMessage]:
        conns = [c for t in sorted(set(topics)) for c in self._conns.get(t, [])]
        if not conns:
            return
        try:
            for c, ts, raw in self._reader.messages(connections=conns):
                yield RawMessage(c.topic, int(ts), int(ts), bytes(raw))
        except Exception as exc:
            msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
            raise SourceError(self.uri, f"read failed: {msg}") from None

    def decoder(self, topic: str) -> Callable[[bytes], Any]:
        return make_decoder(self.uri, self.topics[topic])

    def close(self) -> None:
        try:
            self._reader.close()
        except Exception:
            pass


# ---------------------------------------------------------------------------------------------
# opening


def _natural_key(p: Path) -> list[Any]:
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", p.name)]


def _rosbag2_metadata(d: Path) -> dict[str, Any] | None:
    import yaml

    mp = d / "metadata.yaml"
    if not mp.exists():
        return None
    try:
        doc = yaml.safe_load(mp.read_text())
        return doc["rosbag2_bagfile_information"]
    except Exception:
        raise SourceError(str(mp), "not a rosbag2 metadata.yaml (no rosbag2_bagfile_information)") from None


def open_mcap(path: str | Path, *, salvage: bool = False) -> Recording:
    p = Path(path)
    if p.is_dir():
        return open_rosbag(p, salvage=salvage)
    if not p.exists():
        raise SourceError(str(p), "no such file")
    return McapRecording([p], salvage=salvage)


def open_rosbag(path: str | Path, *, salvage: bool = False) -> Recording:
    """A ROS 1 ``.bag``, a rosbag2 directory (MCAP or sqlite3 storage, split or not), or a bare file."""
    p = Path(path)
    if not p.exists():
        raise SourceError(str(p), "no such file or directory")
    if p.is_file():
        if p.suffix == ".bag":
            return RosbagsRecording(p, "rosbag1")
        if p.suffix == ".mcap":
            return McapRecording([p], salvage=salvage, kind="rosbag2")
        if p.suffix == ".db3":
            return RosbagsRecording(p, "rosbag2")
        raise SourceError(str(p), "not a bag (expected a .bag, .mcap or .db3 file, or a rosbag2 directory)")
    meta = _rosbag2_metadata(p)
    if meta is not None:
        storage = meta.get("storage_identifier", "")
        rel = meta.get("relative_file_paths") or []
        if storage == "mcap":
            files = [p / r for r in rel] if rel else sorted(p.glob("*.mcap"), key=_natural_key)
            missing = [str(f.name) for f in files if not f.exists()]
            if missing:
                raise SourceError(str(p), f"metadata.yaml lists files that are missing: {missing}")
            counts: dict[str, int] = {}
            for entry in meta.get("topics_with_message_count") or []:
                name = entry["topic_metadata"]["name"]
                counts[name] = counts.get(name, 0) + int(entry.get("message_count", 0))
            rec = McapRecording(files, str(p), salvage=salvage, kind="rosbag2", stated_counts=counts)
            return rec
        if storage == "sqlite3":
            return RosbagsRecording(p, "rosbag2")
        raise SourceError(str(p), f"rosbag2 storage {storage!r} is not supported (mcap, sqlite3)")
    mcaps = sorted(p.glob("*.mcap"), key=_natural_key)
    if mcaps:  # a split bag without metadata: read its files in name order
        return McapRecording(mcaps, str(p), salvage=salvage, kind="rosbag2")
    if sorted(p.glob("*.db3")):
        raise SourceError(str(p), "sqlite3 bag without metadata.yaml; run `ros2 bag reindex` first")
    raise SourceError(str(p), "no metadata.yaml, .mcap or .db3 files: not a rosbag2 directory")
