"""Recordings -> :class:`~ldp_data.episode.Episode` objects, with an honest sync report.

Pipeline per recording. Steps 1-4 are whole-file but cheap (timestamps and low-dim vectors,
8 bytes a number); steps 5-6 stream, so memory holds one episode's frames, not the file's:

1. check the mapping against the file: every mapped topic present, of the expected type;
2. pass 1 reads the mapped topics only, decodes low-dim messages into vectors and notes image
   message times; a malformed message is marked bad (or, with ``bad_data: fail``, fails);
3. accounting: messages read per mapped topic vs the count the file states (an error if fewer
   or zero); time sources chosen (header stamps on another clock fall back to log time);
4. steps: a fixed grid over the span where every required stream has data, or one step per
   reference-topic message; every stream resampled (:mod:`.sync`); steps where a required
   stream is missing, stale or bad are dropped and the rest split into provisional episodes
   (whole file, at gaps, or at marker messages);
5. pass 2 reads the image topics once, in file order, one provisional episode at a time,
   decoding only the image messages that kept steps use, resized to the mapped size; a frame
   that fails to decode drops its steps, which may split or discard that episode;
6. each final episode is built (actions from a command topic, from the next state, or none
   (action-free)), handed out, and its frames freed before the next group is decoded.

A failure mid-file raises after earlier episodes were handed out: the ingest driver
(:func:`~ldp_data.sources.base.ingest_sources`) rolls the whole command back.
"""

from __future__ import annotations

import json
import re
from array import array
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ldp_data.episode import Episode, StreamInfo
from ldp_data.errors import ConfigError, SourceError, SourceFieldError
from ldp_data.sources.base import EpisodeSource
from ldp_data.sources.teleop import sync
from ldp_data.sources.teleop.fields import BadMessage, Extractor, StructuralError, header_stamp_ns, resolve
from ldp_data.sources.teleop.images import BadImage, decode_image
from ldp_data.sources.teleop.mapping import StreamMap, TeleopMapping
from ldp_data.sources.teleop.readers import Recording, normalise_type, open_mcap, open_rosbag

IMAGE_TYPES = {
    "sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage", "foxglove.RawImage", "foxglove.CompressedImage",
    "foxglove_msgs/msg/RawImage", "foxglove_msgs/msg/CompressedImage",
}
MAX_LISTED = 20
NO_STAMP = np.iinfo(np.int64).min


@dataclass
class _Stream:
    name: str
    spec: StreamMap
    topic: str
    msgtype: str
    image: bool
    # Pass 1 keeps 8 bytes per number (array('q' / 'd')), not a Python object per message, and
    # only the times it will use: log time always, publish / header time when the stream uses it.
    # A stream's k-th sample is its topic's k-th message (its ordinal).
    log: array = field(default_factory=lambda: array("q"))
    pub: array = field(default_factory=lambda: array("q"))
    hdr: array = field(default_factory=lambda: array("q"))  # NO_STAMP where a message has none
    hdr_missing: int = 0
    vals: array = field(default_factory=lambda: array("d"))  # rows of extractor.width, NaN for a bad message
    lead_bad: int = 0  # bad messages before the first decodable one (the row width is not known yet)
    bad: dict[int, str] = field(default_factory=dict)  # ordinal -> reason
    extractor: Extractor | None = None
    # after pass 1
    times: np.ndarray | None = None
    valid: np.ndarray | None = None
    values: np.ndarray | None = None
    order: np.ndarray | None = None  # sorted position -> ordinal
    time_used: str = "log"
    clock_offset_s: float | None = None
    non_monotonic: int = 0
    duplicates: int = 0
    frames: _FrameSlab = field(default_factory=lambda: _FrameSlab())  # decoded frames still needed
    frame_shape: tuple[int, int] | None = None  # of the first frame decoded


class _FrameSlab:
    """Decoded frames by message ordinal, held in one array with reusable slots.

    One large allocation (grown by doubling) instead of one small array per frame: freed slots
    are reused for the next episode's frames, so memory stays at the largest episode's frame
    count instead of creeping up with heap fragmentation over a long recording. Frames of
    another shape (native-size images that change size) are kept aside.
    """

    def __init__(self) -> None:
        self.slab: np.ndarray | None = None
        self.slot: dict[int, int] = {}
        self.free: list[int] = []
        self.odd: dict[int, np.ndarray] = {}

    def __len__(self) -> int:
        return len(self.slot) + len(self.odd)

    def put(self, o: int, img: np.ndarray) -> None:
        if self.slab is None:
            self.slab = np.empty((64, *img.shape), dtype=img.dtype)
            self.free = list(range(63, -1, -1))
        if img.shape != self.slab.shape[1:] or img.dtype != self.slab.dtype:
            self.odd[o] = img
            return
        if not self.free:
            n = len(self.slab)
            grown = np.empty((2 * n, *self.slab.shape[1:]), dtype=self.slab.dtype)
            grown[:n] = self.slab
            self.slab = grown
            self.free = list(range(2 * n - 1, n - 1, -1))
        k = self.free.pop()
        self.slab[k] = img
        self.slot[o] = k

    def get(self, o: int) -> np.ndarray | None:
        k = self.slot.get(o)
        if k is not None:
            assert self.slab is not None
            return self.slab[k]
        return self.odd.get(o)

    def pop(self, o: int) -> None:
        k = self.slot.pop(o, None)
        if k is not None:
            self.free.append(k)
        self.odd.pop(o, None)


def _interp(s: _Stream) -> str:
    if s.spec.interp:
        return s.spec.interp
    return "hold" if s.image else "linear"


def _closest(name: str, options: list[str]) -> str:
    import difflib

    near = difflib.get_close_matches(name, options, n=3, cutoff=0.4)
    return f"; did you mean {near}?" if near else ""


class TeleopIngest:
    """Ingests one recording with one mapping; :meth:`episodes` returns them all, fully built."""

    def __init__(
        self,
        recording: Recording,
        mapping: TeleopMapping,
        *,
        optimal: bool | None = None,
        optimal_given: bool = False,
        bad_data: str | None = None,
    ) -> None:
        self.rec = recording
        self.m = mapping
        self.uri = recording.uri
        self.optimal_flag = optimal
        self.optimal_given = optimal_given
        self.bad_data = bad_data or mapping.bad_data
        self.bad_list: list[dict[str, Any]] = []
        self.notes: list[str] = list(recording.notes)
        self.warnings: list[str] = []  # what the ingest summary prints (the notes stay in the report)

    # -- 1. mapping vs file ------------------------------------------------------------------
    def _check_topics(self) -> dict[str, _Stream]:
        topics = self.rec.topics
        streams: dict[str, _Stream] = {}
        for name, spec in self.m.all_streams().items():
            if spec.topic not in topics:
                raise SourceError(
                    self.uri,
                    f"stream {name}: topic {spec.topic} is not in the recording{_closest(spec.topic, sorted(topics))}",
                )
            info = topics[spec.topic]
            if spec.type and normalise_type(spec.type) != info.msgtype:
                raise SourceError(
                    self.uri, f"stream {name}: topic {spec.topic} is {info.msgtype}, the mapping expects {spec.type}"
                )
            image = info.msgtype in IMAGE_TYPES
            if image and not name.endswith("_image") and name != "action":
                raise ConfigError(f"stream {name}: topic {spec.topic} carries images; name the stream obs/<camera>_image")
            if not image and name.endswith("_image"):
                raise SourceError(self.uri, f"stream {name}: topic {spec.topic} is {info.msgtype}, not an image type")
            if image and _interp_of(spec, True) not in ("hold", "nearest"):
                raise ConfigError(f"stream {name}: images support interp hold or nearest, not {spec.interp}")
            streams[name] = _Stream(name, spec, spec.topic, info.msgtype, image)
        for extra in self._extra_topics():
            if extra not in topics:
                raise SourceError(self.uri, f"topic {extra} (reference/marker) is not in the recording")
        if not any(s.spec.required for s in streams.values() if s.name != "action"):
            raise ConfigError("mapping: at least one obs stream must be required")
        return streams

    def _extra_topics(self) -> list[str]:
        out = []
        if not isinstance(self.m.reference, str):
            out.append(self.m.reference.topic)
        if self.m.segmentation.mode == "marker" and self.m.segmentation.marker_topic:
            out.append(self.m.segmentation.marker_topic)
        return out

    # -- 2. pass 1 -------------------------------------------------------------------------------
    def _pass1(self, streams: dict[str, _Stream]) -> dict[str, Any]:
        by_topic: dict[str, list[_Stream]] = {}
        for s in streams.values():
            by_topic.setdefault(s.topic, []).append(s)
        extra = self._extra_topics()
        wanted = set(by_topic) | set(extra)
        decoders = {t: self.rec.decoder(t) for t in sorted(wanted)}
        counts = dict.fromkeys(wanted, 0)
        ref: dict[str, Any] = {"log": array("q"), "pub": array("q"), "hdr": array("q"), "hdr_missing": 0}
        marker: list[tuple[int, Any]] = []
        ref_topic = None if isinstance(self.m.reference, str) else self.m.reference.topic
        marker_topic = self.m.segmentation.marker_topic if self.m.segmentation.mode == "marker" else None
        need_decode_images = {
            t for t, ss in by_topic.items() if any(s.image and self.m.stream_time_source(s.spec) == "header" for s in ss)
        }
        if ref_topic and self._ref_time_source() == "header":
            need_decode_images.add(ref_topic)
        want_time = {s.name: self.m.stream_time_source(s.spec) for s in streams.values()}
        for raw in self.rec.iter_raw(wanted):
            t = raw.topic
            ordinal = counts[t]
            counts[t] = ordinal + 1
            ss = by_topic.get(t, [])
            lazy = (not ss or all(s.image for s in ss)) and t not in need_decode_images and t != marker_topic
            msg: Any = None
            err: str | None = None
            if not lazy:
                try:
                    msg = decoders[t](raw.data)
                except Exception as exc:
                    err = f"cannot decode: {str(exc).splitlines()[0] if str(exc) else type(exc).__name__}"
            hdr = header_stamp_ns(msg) if msg is not None else None
            if t == ref_topic:
                ref["log"].append(raw.log_ns)
                ref["pub"].append(raw.publish_ns)
                ref["hdr"].append(NO_STAMP if hdr is None else hdr)
                ref["hdr_missing"] += hdr is None
            if t == marker_topic:
                val = None
                if msg is not None and self.m.segmentation.marker_field:
                    try:
                        val = bool(resolve(msg, self.m.segmentation.marker_field))
                    except StructuralError as exc:
                        raise SourceError(self.uri, f"marker topic {t}: {exc}") from None
                marker.append((raw.log_ns, val))
            for s in ss:
                s.log.append(raw.log_ns)
                if want_time[s.name] == "publish":
                    s.pub.append(raw.publish_ns)
                elif want_time[s.name] == "header":
                    s.hdr.append(NO_STAMP if hdr is None else hdr)
                    s.hdr_missing += hdr is None
                if s.image:
                    if err is not None:
                        s.bad[ordinal] = err
                    continue
                if err is not None:
                    self._bad_row(s)
                    s.bad[ordinal] = err
                    continue
                if s.extractor is None:
                    try:
                        s.extractor = Extractor(msg, s.spec.field, s.spec.joints, t, s.msgtype)
                    except StructuralError as exc:
                        raise SourceError(self.uri, f"stream {s.name}: topic {t} ({s.msgtype}): {exc}") from None
                try:
                    s.vals.extend(np.asarray(s.extractor(msg), dtype=np.float64).ravel())
                except BadMessage as exc:
                    self._bad_row(s)
                    s.bad[ordinal] = str(exc)
                except StructuralError as exc:
                    raise SourceError(self.uri, f"stream {s.name}: topic {t} ({s.msgtype}): {exc}") from None
        return {"counts": counts, "ref": ref, "marker": marker}

    @staticmethod
    def _bad_row(s: _Stream) -> None:
        if s.extractor is None:
            s.lead_bad += 1
        else:
            s.vals.extend([np.nan] * s.extractor.width)

    def _ref_time_source(self) -> str:
        ref = self.m.reference
        if isinstance(ref, str):
            return "log"
        return ref.time_source or self.m.time_source

    # -- 3. accounting, time sources ------------------------------------------------------------
    def _accounting(self, counts: dict[str, int]) -> dict[str, Any]:
        acct: dict[str, Any] = {}
        for t in sorted(counts):
            info = self.rec.topics[t]
            read = counts[t]
            stated = info.count
            acct[t] = {"type": info.msgtype, "read": read, "stated": stated, "stated_by": info.count_source}
            if read == 0:
                raise SourceError(
                    self.uri, f"topic {t}: mapped but 0 messages read" + (f" (the file states {stated})" if stated else "")
                )
            if stated is not None and read < stated:
                raise SourceError(
                    self.uri, f"topic {t}: read {read} messages but the file's {info.count_source} states {stated}"
                )
        return acct

    def _times(self, s: _Stream) -> None:
        log = np.asarray(s.log, dtype=np.int64)
        want = self.m.stream_time_source(s.spec)
        t = log
        s.time_used = "log"
        if want == "publish":
            t, s.time_used = np.asarray(s.pub, dtype=np.int64), "publish"
        elif want == "header":
            if s.hdr_missing:
                if s.image and s.hdr_missing == len(s.hdr):
                    raise SourceError(self.uri, f"stream {s.name}: time_source header but {s.topic} messages have no header")
                raise SourceError(self.uri, f"stream {s.name}: time_source header but some {s.topic} messages have no header stamp")
            hdr = np.asarray(s.hdr, dtype=np.int64)
            off = float(np.median(log - hdr)) / 1e9
            s.clock_offset_s = round(off, 6)
            if abs(off) > self.m.clock_tolerance_s:
                msg = (
                    f"stream {s.name}: header stamps of {s.topic} are {off:+.3f} s from log time "
                    f"(another clock; tolerance {self.m.clock_tolerance_s} s)"
                )
                if self.m.on_clock_mismatch == "error":
                    raise SourceError(self.uri, msg)
                self.notes.append(msg + "; using log time")
                self.warnings.append(msg + "; using log time for it")
                s.time_used = "log (header on another clock)"
            else:
                t, s.time_used = hdr, "header"
        s.non_monotonic = int(np.sum(np.diff(t) < 0))
        order = np.argsort(t, kind="stable")
        s.times = t[order]
        s.duplicates = int(np.sum(np.diff(s.times) == 0))
        ords = order  # sorted position -> ordinal (the k-th message of the topic is sample k)
        s.order = ords
        s.valid = np.array([o not in s.bad for o in ords], dtype=bool)
        if not s.image:
            width = s.extractor.width if s.extractor else 0
            rows = np.frombuffer(s.vals, dtype=np.float64).reshape(-1, width) if width else np.zeros((0, 0))
            vals = np.full((len(ords), width), np.nan)
            vals[s.lead_bad:] = rows  # messages in reading order; the first lead_bad were bad (NaN)
            s.values = vals[order]
        s.log, s.pub, s.hdr, s.vals = array("q"), array("q"), array("q"), array("d")  # free

    def _bad(self, s: _Stream, ordinal: int, reason: str, t_ns: int, t0: int) -> None:
        if self.bad_data == "fail":
            raise SourceFieldError(
                self.uri, f"message {ordinal} of {s.topic} (t={(t_ns - t0) / 1e9:.3f}s)", s.name,
                f"{reason} (bad_data: fail; use skip to drop the steps that use it)",
            )
        if len(self.bad_list) < MAX_LISTED:
            self.bad_list.append(
                {"stream": s.name, "topic": s.topic, "message": ordinal, "t_s": round((t_ns - t0) / 1e9, 6), "reason": reason}
            )

    def check(self) -> None:
        """Cheap whole-file checks: topics present and typed as mapped, definitions parse, the
        first message of each low-dim topic has the mapped field / joints."""
        streams = self._check_topics()
        by_topic: dict[str, list[_Stream]] = {}
        for s in streams.values():
            by_topic.setdefault(s.topic, []).append(s)
        for t in sorted(set(by_topic) | set(self._extra_topics())):
            dec = self.rec.decoder(t)
            lowdim = [s for s in by_topic.get(t, []) if not s.image]
            if not lowdim:
                continue
            for raw in self.rec.iter_raw([t]):
                try:
                    msg = dec(raw.data)
                except Exception:
                    break  # a bad first message is a per-message problem, handled by the policy
                for s in lowdim:
                    try:
                        Extractor(msg, s.spec.field, s.spec.joints, t, s.msgtype)
                    except StructuralError as exc:
                        raise SourceError(self.uri, f"stream {s.name}: topic {t} ({s.msgtype}): {exc}") from None
                break
            else:
                raise SourceError(self.uri, f"topic {t}: mapped but the recording has no message on it")

    # -- main --------------------------------------------------------------------------------------
    def episodes(self) -> list[Episode]:
        """Every episode of the recording (a list; :meth:`iter_episodes` streams them)."""
        return list(self.iter_episodes())

    def iter_episodes(self) -> Iterator[Episode]:
        """The recording's episodes, each built and handed out before the next one's frames are
        decoded: memory holds one episode's frames, not the file's.

        Everything that needs the whole file — message accounting, time sources, the step grid,
        the resampling of every stream, provisional episode boundaries — comes from pass 1 over
        timestamps and low-dim messages. Pass 2 then reads the image topics once, in the file's
        order, decoding a *group* of steps at a time (one provisional segment and the steps
        before it); a frame that fails to decode drops the steps that use it, and the group is
        split into its final episodes exactly as a whole-file pass would split it.
        """
        streams = self._check_topics()
        p1 = self._pass1(streams)
        acct = self._accounting(p1["counts"])
        for s in streams.values():
            self._times(s)
        t0 = min(int(s.times[0]) for s in streams.values() if s.times is not None and len(s.times))
        for s in streams.values():
            if not s.image:
                for k in np.flatnonzero(~s.valid):
                    self._bad(s, int(s.order[k]), s.bad[int(s.order[k])], int(s.times[k]), t0)
        required = [s for s in streams.values() if s.spec.required]
        # A stream whose every sample is bad gives no span: that is a clear per-stream error.
        for s in required:
            if not s.valid.any() and not s.image:
                raise SourceError(self.uri, f"stream {s.name}: no valid message in {s.topic} ({next(iter(s.bad.values()))})")
        start = max(int(s.times[0]) for s in required)
        end = min(int(s.times[-1]) for s in required)
        if end < start:
            raise SourceError(self.uri, "the required streams do not overlap in time")
        dt_ns = int(round(1e9 / self.m.rate_hz))
        if isinstance(self.m.reference, str):
            steps = sync.make_grid(start, end, self.m.rate_hz)
        else:
            same = [s for s in streams.values() if s.topic == self.m.reference.topic]
            if same:  # the reference is a mapped stream: use its (clock-checked) times
                rt = np.asarray(same[0].times, dtype=np.int64)
            else:
                key = self._ref_source_key()
                if key == "hdr" and p1["ref"]["hdr_missing"]:
                    raise SourceError(self.uri, f"reference topic {self.m.reference.topic} has no header stamps")
                rt = np.sort(np.asarray(p1["ref"][key], dtype=np.int64))
            steps = rt[(rt >= start) & (rt <= end)]
        if len(steps) == 0:
            raise SourceError(self.uri, "no step falls inside the span covered by every required stream")
        sels: dict[str, sync.Selection] = {}
        for s in streams.values():
            st = steps
            if s.name == "action" and self.m.action.align == "next":
                st = np.append(steps[1:], steps[-1] + dt_ns)
            sels[s.name] = sync.select(s.times, s.valid, st, _interp(s), int(s.spec.max_age_s * 1e9))
        keep = np.ones(len(steps), dtype=bool)
        for s in required:
            keep &= sels[s.name].status == sync.OK
        marker = p1["marker"]
        # Provisional boundaries from the timestamps: frames that fail to decode can only drop
        # steps, so every final episode lies inside one provisional run. Group g = the steps from
        # the end of run g-1 to the end of run g (the last group runs to the last step).
        runs0 = self._runs(steps, keep, marker)
        ends = [hi for _lo, hi in runs0[:-1]] + [len(steps)]
        bounds = list(zip([0, *ends[:-1]], ends, strict=True))
        ahead = [self._discard(runs0[g:g + 1], keep) for g in range(len(runs0))]  # (kept, discarded) per run
        feed = _FrameFeed(self, streams, sels, keep, bounds, runs0, t0)
        n_done = discarded = kept = 0
        try:
            for g, (b0, b1) in enumerate(bounds):
                feed.decode_group(g)
                for s in streams.values():
                    if s.image:
                        sel = sels[s.name]
                        for k in b0 + np.flatnonzero(sel.status[b0:b1] == sync.OK):
                            if int(s.order[sel.i0[k]]) in s.bad:
                                sel.status[k] = sync.BAD
                keep[b0:b1] = True
                for s in required:
                    keep[b0:b1] &= sels[s.name].status[b0:b1] == sync.OK
                in_group = np.zeros(len(steps), dtype=bool)
                in_group[b0:b1] = True
                segments, n_disc = self._discard(self._runs(steps, keep & in_group, marker), keep)
                discarded += n_disc
                later = ahead[g + 1:]
                n_seg = n_done + len(segments) + sum(len(x[0]) for x in later)
                seg_report = {"mode": self.m.segmentation.mode, "segments": n_seg,
                              "discarded": discarded + sum(x[1] for x in later)}
                for lo, hi in segments:
                    kept += int(keep[lo:hi].sum())
                    file_report = {
                        "uri": self.uri, "kind": self.rec.kind, "truncated": self.rec.truncated,
                        "messages": acct, "notes": list(self.notes), "t0_ns": t0,
                        "bad_messages": {"count": sum(len(s.bad) for s in streams.values()),
                                         "first": list(self.bad_list)},
                    }
                    ep = self._build(n_done, n_seg, streams, sels, steps, keep, lo, hi, t0, file_report, seg_report)
                    n_done += 1
                    yield ep
                    del ep
                feed.release(g)
                _trim_heap()
        finally:
            feed.close()
        if not n_done:
            reasons = self._drop_reasons(streams, sels, ~keep)
            raise SourceError(
                self.uri, f"no episode: {int(keep.sum())} of {len(steps)} steps kept ({_fmt_reasons(reasons)})"
                + (f"; {discarded} segment(s) shorter than min_steps" if discarded else "")
            )
        if kept < 0.5 * len(steps):
            self.warnings.append(
                f"kept {kept} of {len(steps)} grid steps ({100 * kept / len(steps):.0f}%) in {n_done} "
                f"episode(s) at rate_hz {self.m.rate_hz:g}: a required topic is slower than the grid, or its "
                "max_age_s is tighter than its message interval (see --describe for each topic's median rate)")

    def _ref_source_key(self) -> str:
        return {"log": "log", "publish": "pub", "header": "hdr"}[self._ref_time_source()]

    def _runs(self, steps: np.ndarray, keep: np.ndarray, marker: list[tuple[int, Any]]) -> list[tuple[int, int]]:
        """Runs of step indices [lo, hi) forming episodes (kept steps inside them only)."""
        seg = self.m.segmentation
        kept = np.flatnonzero(keep)
        runs: list[tuple[int, int]] = []
        if kept.size:
            if seg.mode == "file":
                runs = [(int(kept[0]), int(kept[-1]) + 1)]
            elif seg.mode == "gap":
                gaps = np.flatnonzero(np.diff(steps[kept]) > int(seg.max_gap_s * 1e9))
                bounds = [0, *(gaps + 1).tolist(), kept.size]
                runs = [(int(kept[a]), int(kept[b - 1]) + 1) for a, b in zip(bounds[:-1], bounds[1:], strict=True)]
            else:
                marker = sorted(marker, key=lambda x: x[0])
                if marker and marker[0][1] is not None:  # start/stop markers
                    windows, open_at = [], None
                    for t, v in marker:
                        if v and open_at is None:
                            open_at = t
                        elif not v and open_at is not None:
                            windows.append((open_at, t))
                            open_at = None
                    if open_at is not None:
                        windows.append((open_at, int(steps[-1]) + 1))
                else:
                    cuts = [int(steps[0])] + [t for t, _ in marker] + [int(steps[-1]) + 1]
                    windows = list(zip(cuts[:-1], cuts[1:], strict=True))
                for a, b in windows:
                    inside = kept[(steps[kept] >= a) & (steps[kept] < b)]
                    if inside.size:
                        runs.append((int(inside[0]), int(inside[-1]) + 1))
        return runs

    def _discard(self, runs: list[tuple[int, int]], keep: np.ndarray) -> tuple[list[tuple[int, int]], int]:
        """The runs that make episodes, and how many were discarded (too few or too sparse kept steps)."""
        seg = self.m.segmentation
        out, discarded = [], 0
        for lo, hi in runs:
            n_kept = int(keep[lo:hi].sum())
            frac = n_kept / (hi - lo)
            if n_kept < seg.min_steps or frac < self.m.min_kept_fraction:
                discarded += 1
                continue
            out.append((lo, hi))
        return out, discarded

    def _drop_reasons(self, streams: dict[str, _Stream], sels: dict[str, sync.Selection], mask: np.ndarray) -> dict[str, dict[str, int]]:
        out: dict[str, dict[str, int]] = {}
        for s in streams.values():
            if not s.spec.required:
                continue
            st = sels[s.name].status[mask]
            for code, label in sync.REASONS.items():
                n = int(np.sum(st == code))
                if n:
                    out.setdefault(s.name, {})[label] = n
        return out

    def _build(
        self, i: int, n_seg: int, streams: dict[str, _Stream], sels: dict[str, sync.Selection], steps: np.ndarray,
        keep: np.ndarray, lo: int, hi: int, t0: int, file_report: dict[str, Any], seg_report: dict[str, Any],
    ) -> Episode:
        idx = lo + np.flatnonzero(keep[lo:hi])
        out: dict[str, np.ndarray] = {}
        info: dict[str, StreamInfo] = {}
        rep_streams: dict[str, Any] = {}
        grid_rate = self.m.rate_hz if isinstance(self.m.reference, str) else None
        for s in streams.values():
            sel = sync.Selection(
                sels[s.name].i0[idx], sels[s.name].i1[idx], sels[s.name].w[idx], sels[s.name].age_ns[idx],
                sels[s.name].status[idx].copy(),
            )
            ok = sel.status == sync.OK
            if s.image:
                frames = [s.frames.get(int(s.order[j])) for j in sel.i0[ok]]
                shape = s.spec.size or s.frame_shape
                if shape is None:
                    if s.spec.required:
                        raise SourceError(self.uri, f"stream {s.name}: no decodable frame")
                    self.notes.append(f"stream {s.name}: no decodable frame and no size: stream left out")
                    continue
                arr = np.zeros((len(idx), shape[0], shape[1], 3), dtype=np.uint8)
                for row, frame in zip(np.flatnonzero(ok), frames, strict=True):
                    arr[row] = frame
                out[s.name] = arr
                names = None
            else:
                vals = sync.apply(s.values, sel, _interp(s), s.extractor.quat_slots if s.extractor else None)
                if s.name == "action" and s.spec.on_stale == "zero":
                    vals[sel.status == sync.STALE] = 0.0
                    ok = ok | (sel.status == sync.STALE)
                out[s.name] = vals.astype(np.float32)
                names = s.spec.names or (s.extractor.names if s.extractor else None)
            if not s.spec.required and s.name != "action":
                out[f"{s.name}_valid"] = ok.copy()
            extra = {"type": s.msgtype, "interp": _interp(s), "max_age_s": s.spec.max_age_s, "time_source": s.time_used}
            if s.name == "action":
                extra["alignment"] = "command as of t_k" if self.m.action.align == "current" else "command as of t_{k+1}"
            info[s.name] = StreamInfo(
                names=names, units=s.spec.units, rate_hz=grid_rate, source=f"{s.topic}" + (f":{s.spec.field}" if s.spec.field else ""),
                resize=f"{s.spec.resize} ->{s.spec.size[0]}x{s.spec.size[1]}" if s.image and s.spec.size else None, extra=extra,
            )
            rep_streams[s.name] = {
                "topic": s.topic, "time_source": s.time_used, "clock_offset_s": s.clock_offset_s,
                "staleness": sync.staleness_stats(sels[s.name], np.isin(np.arange(len(steps)), idx)),
                "missing_steps": int(np.sum(~ok)), "non_monotonic": s.non_monotonic, "duplicate_stamps": s.duplicates,
                "bad_messages": len(s.bad),
            }
        terminal = False
        action_source = "none"
        if self.m.action.source == "topic":
            action_source = f"topic:{self.m.action.stream.topic}"  # type: ignore[union-attr]
        elif self.m.action.source == "next_state":
            src = out[self.m.action.from_stream]  # type: ignore[index]
            act = np.full_like(src, np.nan)
            consecutive = np.diff(idx) == 1
            nxt = src[1:]
            act[:-1][consecutive] = (nxt - src[:-1])[consecutive] if self.m.action.mode == "delta" else nxt[consecutive]
            out["action"] = act.astype(np.float32)
            terminal = True
            action_source = f"derived_next_state:{self.m.action.mode}"
            si = info[self.m.action.from_stream]  # type: ignore[index]
            info["action"] = StreamInfo(
                names=si.names, units=si.units, rate_hz=grid_rate, source=f"derived from {self.m.action.from_stream}",
                extra={"derivation": "a_t = s_(t+1)" + (" - s_t" if self.m.action.mode == "delta" else "")},
            )
        dropped = np.flatnonzero(~keep[lo:hi]) + lo
        if isinstance(self.m.reference, str):
            timing: dict[str, Any] = {"grid_t0_ns": int(steps[0]), "rate_hz": self.m.rate_hz,
                                      "kept_ranges": _index_ranges(idx)}
        else:
            timing = {"step_t0_ns": int(steps[idx[0]]), "step_times_rel_ns": (steps[idx] - steps[idx[0]]).tolist()}
        report = {
            "file": file_report,
            "segment": {"index": i, "of": n_seg, **seg_report, "t_start_s": round((int(steps[lo]) - t0) / 1e9, 6),
                        "t_end_s": round((int(steps[hi - 1]) - t0) / 1e9, 6)},
            "steps": {"grid": hi - lo, "kept": len(idx), "dropped": int(len(dropped)),
                      "dropped_by_reason": self._drop_reasons(streams, sels, np.isin(np.arange(len(steps)), dropped)),
                      "dropped_ranges_s": _ranges(steps, dropped, t0), "timing": timing},
            "gaps": _gaps(steps, idx, self.m.rate_hz if grid_rate else None, t0),
            "streams": rep_streams,
            "action_source": action_source,
        }
        key = f"{'file' if n_seg == 1 else f'segment{i}'}@{report['segment']['t_start_s']:.3f}s"
        optimal, success, label_attrs = self._labels()
        tags = list(self.m.tags) + (["truncated"] if self.rec.truncated else [])
        ep = Episode(
            streams=out, source_kind=self.rec.kind, source_uri=self.uri, source_key=key, task=self.m.task,
            optimal=optimal, success=success, tags=tags,
            attrs={"action_source": action_source, "truncated": self.rec.truncated, "metadata": self.rec.metadata,
                   "start_time_ns": int(steps[lo]), **label_attrs},
            stream_info=info, terminal_obs=terminal, report=report,
        )
        ep.validate()
        return ep

    def _labels(self) -> tuple[bool | None, bool | None, dict[str, Any]]:
        rule = self.m.optimal
        success = _parse_bool(_find_key(self.rec.metadata, "success", None))
        if self.optimal_given:
            return self.optimal_flag, success, {"optimal_from": "cli flag"}
        if rule.rule == "flag":
            return None, success, {"optimal_from": "unknown (no --optimal flag)"}
        if rule.rule == "path":
            hit = re.search(rule.pattern or "", self.uri) is not None
            return (True if hit else rule.otherwise), success, {"optimal_from": f"path pattern {rule.pattern}"}
        if rule.rule == "metadata":
            v = _parse_bool(_find_key(self.rec.metadata, rule.key, rule.metadata_name))
            return (rule.otherwise if v is None else v), success, {"optimal_from": f"mcap metadata {rule.key}"}
        p = Path(self.uri)
        side = p.parent / rule.sidecar.format(stem=p.stem, name=p.name)
        if not side.exists():
            return rule.otherwise, success, {"optimal_from": f"sidecar {side.name} (absent)"}
        try:
            import yaml

            doc = yaml.safe_load(side.read_text())
        except Exception:
            raise SourceError(str(side), "sidecar is not valid JSON/YAML") from None
        v = _parse_bool(doc.get(rule.key) if isinstance(doc, dict) else None)
        if success is None and isinstance(doc, dict):
            success = _parse_bool(doc.get("success"))
        return (rule.otherwise if v is None else v), success, {"optimal_from": f"sidecar {side.name}"}


def _trim_heap() -> None:
    """Give freed heap memory back to the OS (glibc), so an episode's freed frames and buffers do
    not stay in the process's RSS as fragments the next episode cannot reuse; a no-op elsewhere."""
    global _MALLOC_TRIM
    if _MALLOC_TRIM is None:
        try:
            import ctypes

            _MALLOC_TRIM = ctypes.CDLL("libc.so.6").malloc_trim
        except (OSError, AttributeError):
            _MALLOC_TRIM = False
    if _MALLOC_TRIM:
        _MALLOC_TRIM(0)


_MALLOC_TRIM: Any = None


class _FrameFeed:
    """Pass 2: the image topics read once, in the file's order, decoding the frames kept steps use.

    ``decode_group(g)`` reads on until every frame that group ``g``'s steps refer to is decoded
    (frames of later groups met on the way are decoded too, so decoding follows the file's order);
    ``release(g)`` frees the frames no later group uses. Which frames are needed (the frames the
    kept steps of pass 1 use), which of them an episode will hold (those of steps inside a
    provisional segment; the others are decoded only to learn whether they are bad, as before
    streaming) and which group uses each last are known before the first read (flat arrays).
    """

    def __init__(
        self, ingest: TeleopIngest, streams: dict[str, _Stream], sels: dict[str, sync.Selection], keep: np.ndarray,
        bounds: list[tuple[int, int]], runs: list[tuple[int, int]], t0: int,
    ) -> None:
        import os
        from concurrent.futures import ThreadPoolExecutor

        self.ingest, self.t0 = ingest, t0
        self.topic_streams: dict[str, list[_Stream]] = {}
        self.need_any: dict[str, np.ndarray] = {}  # topic -> (messages,) bool: decode it
        self.need: dict[str, np.ndarray] = {}  # stream -> (messages,) bool: this stream uses it
        self.hold: dict[str, np.ndarray] = {}  # stream -> (messages,) bool: an episode uses its pixels
        self.upto: list[dict[str, int]] = [{} for _ in bounds]  # group -> topic -> last ordinal its steps refer to
        self.free_at: list[list[tuple[_Stream, np.ndarray]]] = [[] for _ in bounds]
        starts = np.array([b0 for b0, _ in bounds], dtype=np.int64)
        group = np.searchsorted(starts, np.arange(len(keep)), side="right") - 1  # step -> group
        in_run = np.zeros(len(keep), dtype=bool)
        for lo, hi in runs:
            in_run[lo:hi] = True
        for s in streams.values():
            if not s.image:
                continue
            sel = sels[s.name]
            use = (sel.status == sync.OK) & keep
            if not use.any():
                continue
            n = len(s.order)
            ords = s.order[sel.i0]
            need = np.zeros(n, dtype=bool)
            need[ords[use]] = True
            held = use & in_run
            hold = np.zeros(n, dtype=bool)
            hold[ords[held]] = True
            last = np.full(n, -1, dtype=np.int64)  # the last group whose episodes use each held frame
            np.maximum.at(last, ords[held], group[held])
            for g in np.unique(last[last >= 0]).tolist():
                self.free_at[g].append((s, np.flatnonzero(last == g)))
            # every needed frame an OK step of the group refers to (kept or not) is decoded
            # before the group is split: a bad frame marks all of them
            ref = (sel.status == sync.OK) & need[ords]
            for g, (b0, b1) in enumerate(bounds):
                r = ords[b0:b1][ref[b0:b1]]
                if r.size:
                    u = self.upto[g]
                    u[s.topic] = max(u.get(s.topic, -1), int(r.max()))
            self.topic_streams.setdefault(s.topic, []).append(s)
            self.need[s.name], self.hold[s.name] = need, hold
            prev = self.need_any.get(s.topic)
            self.need_any[s.topic] = need if prev is None else prev | need
        self.counts = dict.fromkeys(self.need_any, 0)
        self.decoders = {t: ingest.rec.decoder(t) for t in self.need_any}
        self.it = iter(ingest.rec.iter_raw(self.need_any)) if self.need_any else iter(())
        # JPEG/PNG decoding releases the GIL: decode batches on a few threads.
        self.workers = max(1, min(4, os.cpu_count() or 1))
        self.pool = ThreadPoolExecutor(self.workers) if self.need_any else None
        self.batch: list[tuple[str, int, int, bytes]] = []

    def _users(self, topic: str, o: int) -> list[_Stream]:
        return [s for s in self.topic_streams[topic] if self.need[s.name][o]]

    def _work(self, item: tuple[str, int, int, bytes]) -> list[tuple[_Stream, np.ndarray | None, str]]:
        topic, o, _log, data = item
        try:
            msg = self.decoders[topic](data)
        except Exception as exc:
            reason = f"cannot decode: {str(exc).splitlines()[0] if str(exc) else type(exc).__name__}"
            return [(s, None, reason) for s in self._users(topic, o)]
        res: list[tuple[_Stream, np.ndarray | None, str]] = []
        for s in self._users(topic, o):
            try:
                res.append((s, decode_image(msg, s.spec.size, s.spec.resize), ""))
            except BadImage as exc:
                res.append((s, None, str(exc)))
        return res

    def _flush(self) -> None:
        if not self.batch:
            return
        assert self.pool is not None
        for item, results in zip(self.batch, self.pool.map(self._work, self.batch), strict=True):
            for s, img, reason in results:
                if img is not None:
                    if self.hold[s.name][item[1]]:
                        s.frames.put(item[1], img)
                    if s.frame_shape is None:
                        s.frame_shape = (int(img.shape[0]), int(img.shape[1]))
                else:
                    s.bad[item[1]] = reason
                    self.ingest._bad(s, item[1], reason, item[2], self.t0)
        self.batch.clear()

    def decode_group(self, g: int) -> None:
        want = self.upto[g]
        while any(self.counts[t] <= o for t, o in want.items()):
            raw = next(self.it, None)
            if raw is None:
                break
            o = self.counts[raw.topic]
            self.counts[raw.topic] = o + 1
            if o < len(self.need_any[raw.topic]) and self.need_any[raw.topic][o]:
                self.batch.append((raw.topic, o, raw.log_ns, raw.data))
                if len(self.batch) >= 16 * self.workers:
                    self._flush()
        self._flush()

    def release(self, g: int) -> None:
        for s, ords in self.free_at[g]:
            for o in ords.tolist():
                s.frames.pop(o)
        self.free_at[g] = []

    def close(self) -> None:
        close = getattr(self.it, "close", None)
        if close is not None:
            close()  # the reader's file handle
        if self.pool is not None:
            self.pool.shutdown(wait=True)
            self.pool = None


def _interp_of(spec: StreamMap, image: bool) -> str:
    return spec.interp or ("hold" if image else "linear")


def _find_key(md: dict[str, dict[str, str]], key: str, name: str | None) -> str | None:
    for n, rec in md.items():
        if (name is None or n == name) and key in rec:
            return rec[key]
    return None


def _parse_bool(v: Any) -> bool | None:
    if isinstance(v, bool):
        return v
    if v is None:
        return None
    s = str(v).strip().lower()
    if s in ("1", "true", "yes", "y", "t", "success", "optimal"):
        return True
    if s in ("0", "false", "no", "n", "f", "failure", "fail"):
        return False
    return None


def _fmt_reasons(r: dict[str, dict[str, int]]) -> str:
    if not r:
        return "nothing dropped"
    return "; ".join(f"{k}: " + ", ".join(f"{n} {why}" for why, n in v.items()) for k, v in r.items())


def _ranges(steps: np.ndarray, dropped: np.ndarray, t0: int) -> list[list[float]]:
    if dropped.size == 0:
        return []
    out, start, prev = [], dropped[0], dropped[0]
    for d in dropped[1:]:
        if d != prev + 1:
            out.append([start, prev])
            start = d
        prev = d
    out.append([start, prev])
    return [[round((int(steps[a]) - t0) / 1e9, 4), round((int(steps[b]) - t0) / 1e9, 4)] for a, b in out[:MAX_LISTED]]


def _index_ranges(idx: np.ndarray) -> list[list[int]]:
    """Sorted indices as half-open runs [[a, b), ...]."""
    if idx.size == 0:
        return []
    breaks = np.flatnonzero(np.diff(idx) != 1)
    starts = np.concatenate([[idx[0]], idx[breaks + 1]])
    ends = np.concatenate([idx[breaks], [idx[-1]]]) + 1
    return [[int(a), int(b)] for a, b in zip(starts, ends, strict=True)]


def step_times_ns(report: dict[str, Any]) -> np.ndarray:
    """The time (ns, on the recording's clock) of every step of an ingested episode, from its report."""
    t = report["steps"]["timing"]
    if "grid_t0_ns" in t:
        dt = 1e9 / t["rate_hz"]
        k = np.concatenate([np.arange(a, b) for a, b in t["kept_ranges"]])
        return t["grid_t0_ns"] + np.round(k * dt).astype(np.int64)
    return t["step_t0_ns"] + np.asarray(t["step_times_rel_ns"], dtype=np.int64)


def _gaps(steps: np.ndarray, idx: np.ndarray, rate: float | None, t0: int) -> list[dict[str, float]]:
    if len(idx) < 2:
        return []
    dt = np.diff(steps[idx])
    nominal = 1e9 / rate if rate else float(np.median(dt))
    out = []
    for k in np.flatnonzero(dt > 1.5 * nominal)[:MAX_LISTED]:
        out.append({"after_s": round((int(steps[idx[k]]) - t0) / 1e9, 4), "duration_s": round(float(dt[k]) / 1e9, 4)})
    return out


# ---------------------------------------------------------------------------------------------


class TeleopSource(EpisodeSource):
    """One recording as an :class:`~ldp_data.sources.base.EpisodeSource`.

    ``validate`` runs the cheap checks; ``iter_episodes`` streams: each episode is built, handed
    out and freed before the next one's frames are decoded (:meth:`TeleopIngest.iter_episodes`).
    A failure mid-file raises after some episodes were handed out; the ingest driver rolls the
    whole command back. ``episode_keys`` is one key per file (segments are known only after sync).
    """

    def __init__(
        self, path: str | Path, mapping: TeleopMapping, *, kind: str = "mcap", salvage: bool = False,
        optimal: bool | None = None, optimal_given: bool = False, bad_data: str | None = None,
    ) -> None:
        self.path = str(path)
        self.kind = kind
        self.mapping = mapping
        self.kw = {"optimal": optimal, "optimal_given": optimal_given, "bad_data": bad_data}
        self.rec = open_recording(path, kind, salvage=salvage)

    def episode_keys(self) -> list[str]:
        return [self.path]

    def validate(self) -> None:
        TeleopIngest(self.rec, self.mapping, **self.kw).check()  # type: ignore[arg-type]

    def iter_episodes(self) -> Iterator[Episode]:
        ingest = TeleopIngest(self.rec, self.mapping, **self.kw)  # type: ignore[arg-type]
        yield from ingest.iter_episodes()
        for w in ingest.warnings:
            self.warn(f"{self.path}: {w}")

    def close(self) -> None:
        self.rec.close()


def open_recording(path: str | Path, kind: str, *, salvage: bool = False) -> Recording:
    return open_mcap(path, salvage=salvage) if kind == "mcap" else open_rosbag(path, salvage=salvage)


def ingest_recording(
    path: str | Path, mapping: TeleopMapping, *, kind: str = "mcap", salvage: bool = False,
    optimal: bool | None = None, optimal_given: bool = False, bad_data: str | None = None,
) -> list[Episode]:
    """All episodes of one recording, as a list (:class:`TeleopSource` streams them instead)."""
    with open_recording(path, kind, salvage=salvage) as rec:
        return TeleopIngest(rec, mapping, optimal=optimal, optimal_given=optimal_given, bad_data=bad_data).episodes()


def iter_ingest(
    paths: list[str | Path], mapping: TeleopMapping, *, kind: str = "mcap", **kw: Any
) -> Iterator[tuple[str, list[Episode]]]:
    for p in paths:
        yield str(p), ingest_recording(p, mapping, kind=kind, **kw)


def report_json(ep: Episode) -> str:
    return json.dumps(ep.report, indent=2, default=str)
