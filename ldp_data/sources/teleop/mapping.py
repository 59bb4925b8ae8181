"""The topic mapping: how one rig's recordings become fixed-rate episodes.

A mapping is a YAML file validated by :class:`TeleopMapping` (JSON Schema:
``schemas/teleop-mapping.schema.json``). Example::

    rate_hz: 30
    reference: grid                  # or: {topic: /cam/front/image_raw}
    streams:
      obs/joint_pos:
        topic: /joint_states
        field: position
        joints: [panda_joint1, panda_joint2]   # picked by name in every message
        units: rad
        interp: linear
        max_age_s: 0.05
      obs/front_image:
        topic: /cam/front/compressed
        size: [64, 64]
        max_age_s: 0.07
    action:
      source: topic                  # topic | next_state | none
      stream: {topic: /leader/joint_states, field: position, joints: [...]}
    segmentation: {mode: gap, max_gap_s: 0.5}
    optimal: {rule: path, pattern: ".*success.*"}
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from ldp_data.errors import ConfigError

TimeSource = Literal["log", "header", "publish"]
Interp = Literal["hold", "nearest", "linear", "slerp"]


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid")


class StreamMap(_Model):
    """One output stream taken from one topic."""

    topic: str = Field(description="Topic name, e.g. /joint_states.")
    type: str | None = Field(
        default=None,
        description="Expected message type (pkg/msg/Type); a file whose topic has another type is an error.",
    )
    field: str | None = Field(
        default=None,
        description="Field path inside the message, e.g. position, pose, twist.linear, data[0:7]. "
        "Images ignore it; low-dim streams default to the whole message.",
    )
    joints: list[str] | None = Field(
        default=None,
        description="For messages with a parallel `name` list (JointState): the joints to take, by name, in this order.",
    )
    names: list[str] | None = Field(
        default=None, description="Labels of the output elements (default: joints, or derived from the field)."
    )
    units: str | None = Field(default=None, description="Units recorded in the stream spec, e.g. rad, m, m/s.")
    time_source: TimeSource | None = Field(
        default=None, description="log (receive time), header (header.stamp) or publish time; default: the mapping's."
    )
    interp: Interp | None = Field(
        default=None,
        description="hold (latest sample <= t, never from the future), nearest, linear, or slerp "
        "(linear plus slerp on quaternion parts). Default: linear for low-dim, hold for images.",
    )
    max_age_s: float = Field(default=0.1, gt=0, description="A sample further than this from the step is stale.")
    required: bool = Field(
        default=True, description="A step without a fresh valid sample of a required stream is dropped."
    )
    on_stale: Literal["missing", "zero"] = Field(
        default="missing",
        description="What a stale optional stream gives: missing (NaN, invalid) or zero (for velocity commands).",
    )
    size: tuple[int, int] | None = Field(
        default=None, description="Images: output (height, width); default the native size."
    )
    resize: Literal["area", "bilinear", "nearest"] = Field(default="area", description="Images: resize filter.")

    @field_validator("topic")
    @classmethod
    def _topic(cls, v: str) -> str:
        if not v.strip():
            raise ValueError("topic must not be empty")
        return v

    @field_validator("joints")
    @classmethod
    def _joints(cls, v: list[str] | None) -> list[str] | None:
        if v is not None:
            if not v:
                raise ValueError("joints must name at least one joint")
            dup = sorted({j for j in v if v.count(j) > 1})
            if dup:
                raise ValueError(f"joints listed twice: {dup}")
        return v


class ActionMap(_Model):
    """Where actions come from."""

    source: Literal["topic", "next_state", "none"] = Field(
        default="none",
        description="topic: a command topic (leader arm joints, a Twist, a pose target); "
        "next_state: derived from the next step's state (recorded as such); none: action-free episodes.",
    )
    stream: StreamMap | None = Field(default=None, description="For source=topic: the command stream.")
    align: Literal["current", "next"] = Field(
        default="current",
        description="For source=topic: a_t is the command as of t_k (current) or as of t_{k+1} (next).",
    )
    from_stream: str | None = Field(
        default=None, description="For source=next_state: the obs stream to derive from, e.g. obs/joint_pos."
    )
    mode: Literal["absolute", "delta"] = Field(
        default="absolute", description="For source=next_state: a_t = s_{t+1} (absolute) or s_{t+1} - s_t (delta)."
    )

    @model_validator(mode="after")
    def _check(self) -> ActionMap:
        if self.source == "topic" and self.stream is None:
            raise ValueError("action.source is 'topic' but action.stream is not given")
        if self.source != "topic" and self.stream is not None:
            raise ValueError(f"action.stream is given but action.source is '{self.source}' (use 'topic')")
        if self.source == "next_state" and not self.from_stream:
            raise ValueError("action.source is 'next_state' but action.from_stream is not given")
        return self


class ReferenceTopic(_Model):
    topic: str = Field(description="One step per message of this topic (typically a camera).")
    time_source: TimeSource | None = None


class Segmentation(_Model):
    mode: Literal["file", "gap", "marker"] = Field(
        default="gap",
        description="file: one file = one episode; gap: split where no step survives for longer than max_gap_s; "
        "marker: split at messages of marker_topic (a bool field gives start/stop).",
    )
    max_gap_s: float = Field(default=0.5, gt=0, description="Gap bound for mode=gap.")
    marker_topic: str | None = None
    marker_field: str | None = Field(default=None, description="Bool field for start(true)/stop(false) markers.")
    min_steps: int = Field(default=2, ge=1, description="Shorter segments are discarded (and reported).")

    @model_validator(mode="after")
    def _check(self) -> Segmentation:
        if self.mode == "marker" and not self.marker_topic:
            raise ValueError("segmentation.mode is 'marker' but marker_topic is not given")
        return self


class OptimalRule(_Model):
    rule: Literal["flag", "path", "metadata", "sidecar"] = Field(
        default="flag",
        description="flag: from the CLI --optimal option (unknown without it); path: regex on the file path; "
        "metadata: an MCAP Metadata record; sidecar: a JSON/YAML file next to the recording.",
    )
    pattern: str | None = Field(default=None, description="rule=path: regex searched in the path.")
    metadata_name: str | None = Field(default=None, description="rule=metadata: record name (any if unset).")
    key: str = Field(default="optimal", description="rule=metadata/sidecar: the key holding true/false.")
    sidecar: str = Field(default="{stem}.json", description="rule=sidecar: file name; {stem} and {name} expand.")
    otherwise: bool | None = Field(default=None, description="Value when the rule finds nothing (None = unknown).")

    @model_validator(mode="after")
    def _check(self) -> OptimalRule:
        if self.rule == "path":
            if not self.pattern:
                raise ValueError("optimal.rule is 'path' but optimal.pattern is not given")
            try:
                re.compile(self.pattern)
            except re.error as exc:
                raise ValueError(f"optimal.pattern is not a valid regex: {exc}") from None
        return self


class TeleopMapping(_Model):
    """A rig's topic mapping (see docs/teleop.md)."""

    version: Literal[1] = 1
    rate_hz: float = Field(default=30.0, gt=0, le=10_000, description="Output rate of the fixed grid.")
    reference: Literal["grid"] | ReferenceTopic = Field(
        default="grid", description="'grid' (t0 + k/rate) or {topic: ...} for one step per message."
    )
    time_source: TimeSource = Field(default="log", description="Default time source of every stream.")
    clock_tolerance_s: float = Field(
        default=1.0, gt=0, description="|median(log - header)| above this means the header is on another clock."
    )
    on_clock_mismatch: Literal["fallback", "error"] = Field(
        default="fallback", description="fallback: use log time for that topic and report it; error: stop."
    )
    streams: dict[str, StreamMap] = Field(description="Output stream name (obs/...) -> source.")
    action: ActionMap = Field(default_factory=ActionMap)
    segmentation: Segmentation = Field(default_factory=Segmentation)
    optimal: OptimalRule = Field(default_factory=OptimalRule)
    bad_data: Literal["skip", "fail"] = Field(
        default="skip",
        description="A malformed message (bad image, NaN, missing joint): skip the steps that use it "
        "and report, or fail the episode.",
    )
    min_kept_fraction: float = Field(
        default=0.0, ge=0, le=1, description="Reject an episode keeping less than this fraction of its grid steps."
    )
    task: str = Field(default="", description="Task string given to every episode.")
    tags: list[str] = Field(default_factory=list)

    @field_validator("streams")
    @classmethod
    def _streams(cls, v: dict[str, StreamMap]) -> dict[str, StreamMap]:
        if not v:
            raise ValueError("streams must name at least one stream")
        for name in v:
            if not re.fullmatch(r"obs/[A-Za-z0-9_./-]+", name):
                raise ValueError(f"stream name {name!r} must look like obs/<key> (actions go under action:)")
            if name.endswith("_valid"):
                raise ValueError(f"stream name {name!r} must not end in _valid (reserved for masks)")
        return v

    @model_validator(mode="after")
    def _check(self) -> TeleopMapping:
        if self.action.source == "next_state":
            src = self.action.from_stream
            if src not in self.streams:
                raise ValueError(f"action.from_stream {src!r} is not one of the streams {sorted(self.streams)}")
            if src is not None and src.endswith("_image"):
                raise ValueError(f"action.from_stream {src!r} is an image stream")
        return self

    def all_streams(self) -> dict[str, StreamMap]:
        """Obs streams plus ``action`` (when from a topic)."""
        out = dict(self.streams)
        if self.action.source == "topic" and self.action.stream is not None:
            out["action"] = self.action.stream
        return out

    def stream_time_source(self, s: StreamMap) -> TimeSource:
        return s.time_source or self.time_source


def load_mapping(path: str | Path) -> TeleopMapping:
    """Read and validate a mapping file (YAML or JSON); errors name the file and the field."""
    import yaml

    p = Path(path)
    try:
        raw = yaml.safe_load(p.read_text())
    except FileNotFoundError:
        raise ConfigError(f"{p}: mapping file not found") from None
    except yaml.YAMLError as exc:
        line = getattr(getattr(exc, "problem_mark", None), "line", None)
        where = f" (line {line + 1})" if line is not None else ""
        raise ConfigError(f"{p}: not valid YAML{where}") from None
    return parse_mapping(raw, str(p))


def parse_mapping(raw: object, where: str = "mapping") -> TeleopMapping:
    if not isinstance(raw, dict):
        raise ConfigError(f"{where}: expected a mapping (key: value) at the top level")
    try:
        return TeleopMapping.model_validate(raw)
    except ValidationError as exc:
        # a misspelled key shows up as an unknown one plus a missing one: name the unknown first
        errs = sorted(exc.errors(), key=lambda e: e["type"] != "extra_forbidden")
        parts = [f"{'.'.join(str(x) for x in e['loc']) or '(top)'}: {e['msg']}" for e in errs[:2]]
        more = f" (+{len(errs) - 2} more)" if len(errs) > 2 else ""
        raise ConfigError(f"{where}: {'; '.join(parts)}{more}") from None
