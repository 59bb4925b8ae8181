"""Pydantic models of the store's metadata: the contract behind ``schemas/`` and
``docs/store-format.md``.

* :class:`StoreInfo` — the root group's ``ldp_data`` attribute (format version, stream specs,
  commit counters).
* :class:`StreamSpec` — one per concatenated stream under ``data/``.
* :class:`EpisodeRecord` — one row of the episode table (``meta/episodes/*`` columns).
* :class:`ProvenanceRecord` — one entry of ``meta/provenance``.
* :class:`TextColumnAttrs` — the attribute of every text group (a text or JSON column of the
  episode table, ``meta/provenance``): UTF-8 bytes plus int64 offsets, core zarr v3 types only.
"""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field

SCHEMA_VERSION = 2
"""The store format version this code writes (and reads; version 1 it reads only)."""

READABLE_VERSIONS = (1, 2)
"""Versions this code opens: 1 (text in zarr-python's ``string`` type) read-only until migrated."""

DEFAULT_IMAGE_CODEC = "zstd-dict:3"
DEFAULT_FRAMES_PER_CHUNK = 1
"""Image layout of new stores: one frame per inner chunk, zstd-3 with a dictionary per camera
made of frames of its first episode (``store/zstd_dict.py``). Measured on real 84x84 robosuite renders
(``bench/bench_layout.py``, docs/store-format.md#choosing-an-image-layout) it is the only layout
both near the PNG-per-frame size goal and fast at random frames: 0.62-0.66x PNG (plain one-frame
zstd-3: 1.14-1.16x), random frames as fast or faster. Its codec is not a zarr core codec:
zarr-python reads it once ldp-data is installed (``zarr.codecs`` entry point); ``zstd:3`` is the
layout any zarr v3 reader opens (e.g. tensorstore)."""


class StreamSpec(BaseModel):
    """A concatenated per-step stream ``data/<name>`` with shape ``(total_steps, *shape)``."""

    model_config = ConfigDict(extra="forbid")

    dtype: str = Field(description="numpy dtype string, e.g. 'uint8', 'float32'")
    shape: list[int] = Field(description="per-step shape, e.g. [64, 64, 3] or [7]")
    kind: Literal["image", "lowdim", "action", "mask", "scalar", "latent"] = "lowdim"
    names: list[str] | None = Field(default=None, description="element names along the last axis")
    units: str | None = None
    rate_hz: float | None = None
    source: str | None = Field(default=None, description="where the first episode's stream came from")
    resize: str | None = Field(default=None, description="resize filter applied on ingest, if any")
    codec: str = Field(description="compression codec, e.g. 'zstd-dict:3' (images' default: zstd with a dictionary "
                                   "in the array's metadata, the codec ldp_data.zstd_dict), 'zstd:3', 'none', "
                                   "'blosc-lz4:5'; an image stream created under 'zstd-dict:N' whose first "
                                   "episode the dictionary shrinks by less than 10 % is 'zstd:N'")
    frames_per_chunk: int = Field(default=1, description="steps per inner chunk")
    steps_per_shard: int | None = Field(default=None, description="steps per shard file (images)")
    derived_from: dict[str, Any] | None = Field(
        default=None, description="for derived streams: the producer, e.g. {'vae_checkpoint': sha}"
    )


class CommitState(BaseModel):
    """What has been committed: readers ignore rows past these counts."""

    model_config = ConfigDict(extra="forbid")

    n_episodes: int = 0
    n_steps: int = 0
    revision: int = 0
    table_rows: int = Field(default=0, description="episode-table rows already in the column arrays")


class StoreInfo(BaseModel):
    """Root attribute ``ldp_data`` of the store's zarr group."""

    model_config = ConfigDict(extra="forbid")

    format: Literal["ldp-data-store"] = "ldp-data-store"
    schema_version: int = Field(
        default=SCHEMA_VERSION,
        description="store format version; 2 keeps every array in core zarr v3 data types (text as "
        "UTF-8 bytes + int64 offsets, see TextColumnAttrs); 1 used zarr-python's 'string' type",
    )
    created: str
    tool_version: str
    streams: dict[str, StreamSpec] = Field(default_factory=dict)
    commit: CommitState = Field(default_factory=CommitState)
    pending_rows: list[dict[str, Any]] = Field(
        default_factory=list,
        description="episode-table rows table_rows..n_episodes-1 (small columns), not yet in the column arrays",
    )
    image_codec: str = Field(default=DEFAULT_IMAGE_CODEC,
                             description="the codec asked for new image streams; each stream's own is its spec's codec")
    frames_per_chunk: int = DEFAULT_FRAMES_PER_CHUNK
    steps_per_shard: int = 256


class EpisodeRecord(BaseModel):
    """One episode-table row."""

    model_config = ConfigDict(extra="forbid")

    id: int = Field(description="row number; stable, never reused")
    start: int = Field(description="first global step of the episode in every stream")
    length: int
    source_kind: str
    source_uri: str
    source_key: str
    content_hash: str
    task: str = ""
    optimal: bool | None = Field(description="true / false / null (unknown)")
    has_actions: bool = Field(description="effective: some action rows valid and not stripped")
    actions_stripped: bool = Field(default=False, description="actions hidden by `label --strip-actions`")
    success: bool | None = None
    quality: str | None = None
    tags: list[str] = Field(default_factory=list)
    splits: dict[str, str] = Field(default_factory=dict, description="split name -> part, e.g. {'default': 'train'}")
    streams: list[str] = Field(default_factory=list, description="streams this episode has")
    terminal_obs: bool = Field(default=False, description="last row is a final observation, no action")
    ingest: int = Field(default=-1, description="index of the provenance record that added it")
    scores: dict[str, float] = Field(
        default_factory=dict, description="derived quality scores, column name -> value, e.g. {'score.mi': 0.41}"
                                          " (only the episode's scored columns; `ldp-data score`)")
    trim_head: int = Field(default=0, description="steps hidden at the start by `ldp-data trim` (start/length"
                                                  " describe the kept steps)")
    trim_tail: int = Field(default=0, description="steps hidden at the end by `ldp-data trim`")

    @property
    def stop(self) -> int:
        return self.start + self.length


class ProvenanceRecord(BaseModel):
    """One command that changed the store."""

    model_config = ConfigDict(extra="forbid")

    index: int
    command: str
    args: dict[str, Any] = Field(default_factory=dict)
    tool_version: str
    started: str
    finished: str | None = None
    status: Literal["running", "ok", "failed"] = "running"
    summary: dict[str, Any] = Field(default_factory=dict)


class TextColumnAttrs(BaseModel):
    """Attribute ``ldp_data_text`` of a text group: a column of variable-length UTF-8 strings kept
    in two core-type arrays, ``bytes`` (uint8, the encoded values back to back) and ``offsets``
    (int64, shape ``(rows, 2)``): value ``i`` is ``bytes[offsets[i, 0]:offsets[i, 1]]`` decoded as
    UTF-8. Bytes no row points at are not data (an edited value is written anew at the end)."""

    model_config = ConfigDict(extra="forbid")

    encoding: Literal["utf-8"] = "utf-8"
    layout: Literal["bytes+offsets"] = Field(
        default="bytes+offsets", description="value i = bytes[offsets[i, 0] : offsets[i, 1]]"
    )
    values: Literal["text", "json"] = Field(
        default="text", description="json: every non-empty value is one JSON document ('' = none)"
    )
