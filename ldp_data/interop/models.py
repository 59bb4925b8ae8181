"""The metadata ldp-data writes beside an export so that an import can restore what the target
format has no field for (JSON Schemas in ``schemas/interop-*.schema.json``)."""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field

from ldp_data.models import StreamSpec


class ExportedEpisode(BaseModel):
    """One exported episode's facts (the store's episode-table row, plus where its rows are)."""

    model_config = ConfigDict(extra="forbid")

    episode_index: int = Field(description="position in the export (0..E-1)")
    id: int = Field(description="episode id in the source store")
    length: int
    source_kind: str
    source_uri: str
    source_key: str
    content_hash: str
    task: str = ""
    optimal: bool | None
    success: bool | None
    has_actions: bool
    actions_stripped: bool = False
    terminal_obs: bool = False
    quality: str | None = None
    tags: list[str] = Field(default_factory=list)
    splits: dict[str, str] = Field(default_factory=dict)
    streams: list[str] = Field(description="streams the episode has (an action-free one has no 'action')")
    attrs: dict[str, Any] = Field(default_factory=dict)
    report: dict[str, Any] | None = None
    from_index: int = Field(description="first row of the episode in the export")
    to_index: int = Field(description="row after its last")


class HFSidecar(BaseModel):
    """``ldp_data.json`` beside a ``datasets.save_to_disk`` export."""

    model_config = ConfigDict(extra="forbid")

    format: Literal["ldp-data-hf"] = "ldp-data-hf"
    version: int
    n_episodes: int
    n_frames: int
    streams: dict[str, StreamSpec] = Field(description="the store's spec of every exported stream (= column)")
    split_names: list[str] = Field(default_factory=list, description="one split/<name> column each")
    episodes: list[ExportedEpisode]


class LeRobotSidecar(BaseModel):
    """``meta/ldp_data.json`` of a LeRobot export (episode facts are in ``meta/ldp_episodes.parquet``)."""

    model_config = ConfigDict(extra="forbid")

    format: Literal["ldp-data-lerobot"] = "ldp-data-lerobot"
    version: int
    feature_to_stream: dict[str, str] = Field(description="LeRobot feature key -> store stream name")
    streams: dict[str, StreamSpec]
    state_streams: list[str] = Field(
        default_factory=list, description="store streams concatenated (flattened, float32) into observation.state, in order")
    valid_feature: str = Field(
        default="action_is_valid", description="per-frame bool column: the action row is real (not held)")
    final_obs: str | None = Field(
        default=None, description="file holding each episode's final observation (left out of the frame table)")


class DPZarrAttrs(BaseModel):
    """Root attribute ``ldp_data`` of a Diffusion Policy replay-buffer export."""

    model_config = ConfigDict(extra="forbid")

    format: Literal["ldp-data-dp-zarr"] = "ldp-data-dp-zarr"
    version: int
    key_to_stream: dict[str, str] = Field(description="data/<key> -> store stream name")
    codecs: dict[str, str]
    streams: dict[str, StreamSpec]
    per_episode: list[str] = Field(description="the flat per-episode arrays under meta/")
    tristate: dict[str, bool | None] = Field(description="int8 code -> value for is_optimal / success")
    env_args: Any = Field(default=None, description="robomimic env_args of the first episode's file, if known")


class RobomimicAttrs(BaseModel):
    """``data.attrs['ldp_data']`` (JSON text) of a robomimic export."""

    model_config = ConfigDict(extra="forbid")

    format: Literal["ldp-data-robomimic"] = "ldp-data-robomimic"
    version: int
    streams: dict[str, StreamSpec] = Field(description="the store's spec of every selected stream")
    derived_masks: list[str] = Field(
        default_factory=list, description="mask/* keys made from splits, flags and quality (not tags)")
    split_names: list[str] = Field(default_factory=list, description="one mask/<name>_<part> per part")
    not_written: list[str] = Field(default_factory=list, description="selected streams robomimic has no place for")
    env_args_from_source: bool = Field(description="env_args came from the source file (else a minimal one)")
