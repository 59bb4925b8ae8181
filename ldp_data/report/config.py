"""What a coverage report looks at: which streams play which part, and its thresholds.

Keys default to ``auto``: the first of the preset's candidates that the store has. The presets
name the streams the ingesters write:

* robomimic — ``obs/robot0_eef_pos``, ``obs/object`` (its first 3 values are the object's
  position), ``obs/robot0_joint_pos``;
* ALOHA — ``obs/qpos`` (14 joints; no end-effector or object stream);
* teleop (mapped MCAP / ROS bags) — ``obs/ee_pose`` (first 3 values = position), ``obs/joint_pos``.
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

from ldp_data.errors import ConfigError

AUTO = "auto"

PRESETS: dict[str, dict[str, list[str]]] = {
    "robomimic": {"eef": ["obs/robot0_eef_pos"], "object": ["obs/object"], "joint": ["obs/robot0_joint_pos"]},
    "aloha": {"eef": [], "object": [], "joint": ["obs/qpos"]},
    "teleop": {"eef": ["obs/ee_pose", "obs/ee_pos", "obs/eef_pos"], "object": ["obs/object_pos", "obs/object"],
               "joint": ["obs/joint_pos", "obs/joint_positions"]},
}
PRESETS["auto"] = {k: [c for p in ("robomimic", "teleop", "aloha") for c in PRESETS[p][k]]
                   for k in ("eef", "object", "joint")}


class ReportConfig(BaseModel):
    """Options of ``ldp-data inspect --report`` (all have defaults)."""

    model_config = ConfigDict(extra="forbid")

    preset: Literal["auto", "robomimic", "aloha", "teleop"] = "auto"
    eef_key: str | None = Field(AUTO, description="end-effector position stream (first 3 values: x, y, z); None: off")
    object_key: str | None = Field(AUTO, description="object stream (first 3 values: position); None: off")
    joint_key: str | None = Field(AUTO, description="joint-position stream; None: off")
    image_keys: list[str] | None = Field(None, description="cameras to show (None: every image stream)")
    latent_keys: list[str] | None = Field(None, description="latent streams to project (None: every latent/*)")
    max_cameras: int = Field(4, ge=0)
    max_latents: int = Field(4, ge=0)
    max_pca_dims: int = Field(1024, ge=2, description="PCA is skipped for wider streams (covariance D×D)")
    cells: int = Field(4, ge=1, le=32, description="coverage cells per axis of the end-effector box")
    bins: int = Field(48, ge=4, le=512, description="bins per axis of density plots and histograms")
    block_steps: int = Field(1024, ge=16, description="steps read at a time (memory bound)")
    image_every: int = Field(1, ge=1, description="scan every k-th frame for brightness (frozen needs 1)")
    grid_episodes: int = Field(3, ge=0, description="episodes per role in the image grid")
    action_limit: float | None = Field(
        1.0, description="actions are expected in [-L, L] (robomimic: 1); None: the observed range is the limit")
    length_z: float = Field(5.0, gt=0, description="length outlier: |length - median| > z · 1.4826 · MAD")
    jump_factor: float = Field(10.0, gt=1, description="jump outlier: a step > factor × the 99th-percentile step")
    frozen_steps: int = Field(10, ge=2, description="frozen: this many identical consecutive frames ...")
    frozen_motion: float = Field(0.05, ge=0, description="... while the position moves > this share of its span in that episode")
    seed: int = 0

    def with_preset(self) -> ReportConfig:
        """Apply preset defaults that differ from robomimic's (ALOHA's actions are not in [-1, 1])."""
        if self.preset == "aloha" and "action_limit" not in self.model_fields_set:
            return self.model_copy(update={"action_limit": None})
        return self

    def resolve_key(self, what: Literal["eef", "object", "joint"], streams: dict[str, object]) -> tuple[str | None, str | None]:
        """``(key, note)``: the stream to use (or None) and, when there is none, why."""
        value = getattr(self, f"{what}_key")
        if value is None:
            return None, f"{what} stream: turned off"
        if value != AUTO:
            if value in streams:
                return value, None
            return None, f"{what} stream '{value}' is not in the store (streams: {', '.join(sorted(streams)) or 'none'})"
        for cand in PRESETS[self.preset][what]:
            if cand in streams:
                return cand, None
        cands = PRESETS[self.preset][what]
        if not cands:
            return None, f"{what} stream: the {self.preset} preset has none (set --{what}-key)"
        return None, f"{what} stream: none of {', '.join(cands)} is in the store (set --{what}-key)"


def parse_keys(value: str | None) -> list[str] | None:
    if value is None:
        return None
    keys = [k.strip() for k in value.split(",") if k.strip()]
    if not keys:
        raise ConfigError("expected a comma-separated list of stream names")
    return keys
