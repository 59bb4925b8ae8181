"""Task definitions the recipes build on: what a policy for a task observes and outputs.

One :class:`TaskSpec` per task names the store streams a model reads (low-dimensional
observation keys and the camera), the action's size and bounds, the evaluation horizon, the
control rate, and how success is decided. Entries are plain data; recipes look them up with
:func:`get_task`.

Sources: ``shared/reference/formats.md`` §1.3 (robomimic keys, dimensions, horizons, cameras),
§2 and §4 (ALOHA sim: 14-d joint state and action, 50 Hz, 400 steps, reward 4 = success), and
the ALOHA joint scene's actuator ranges for the action bounds.
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from ldp_data.errors import ConfigError
from ldp_data.store._prepare import canonical_name


class ObsKey(BaseModel):
    """One low-dimensional observation stream and its size."""

    model_config = ConfigDict(extra="forbid")

    stream: str  # store stream name, e.g. "obs/qpos"
    dim: int = Field(ge=1)


class TaskSpec(BaseModel):
    """What a policy for one task sees and does."""

    model_config = ConfigDict(extra="forbid")

    name: str
    simulator: Literal["robosuite", "aloha-sim"]
    env_name: str  # the simulator's environment name (robosuite env, or the ALOHA scene)
    lowdim_obs: list[ObsKey]  # the proprio keys a policy reads, in concatenation order
    camera: str  # the camera the policy uses (its stream is obs/<camera>_image)
    other_cameras: list[str] = Field(default_factory=list)  # also rendered/recorded, unused by default
    image_size: tuple[int, int] = (64, 64)  # (H, W) the models train at
    action_dim: int = Field(ge=1)
    action_low: list[float]
    action_high: list[float]
    action_names: list[str] | None = None
    action_kind: str  # e.g. "osc_pose_delta+gripper", "joint_position"
    horizon: int = Field(ge=1)  # evaluation episode length (steps)
    rate_hz: float = Field(gt=0)
    success: str  # how success is decided, in words
    max_reward: float | None = None

    @property
    def image_stream(self) -> str:
        return f"obs/{self.camera}_image"

    @property
    def lowdim_dim(self) -> int:
        return sum(k.dim for k in self.lowdim_obs)

    @model_validator(mode="after")
    def _check(self) -> TaskSpec:
        if len(self.action_low) != self.action_dim or len(self.action_high) != self.action_dim:
            raise ValueError(
                f"{self.name}: action_low/high need {self.action_dim} values, got "
                f"{len(self.action_low)}/{len(self.action_high)}"
            )
        if any(lo >= hi for lo, hi in zip(self.action_low, self.action_high, strict=True)):
            raise ValueError(f"{self.name}: every action_low must be below its action_high")
        if self.action_names is not None and len(self.action_names) != self.action_dim:
            raise ValueError(f"{self.name}: {len(self.action_names)} action_names for {self.action_dim} dims")
        return self


# -- robomimic (robosuite, Panda, OSC_POSE delta actions in [-1, 1]) ------------------------------
_ROBOMIMIC_OBS = [
    ObsKey(stream="obs/robot0_eef_pos", dim=3),
    ObsKey(stream="obs/robot0_eef_quat", dim=4),
    ObsKey(stream="obs/robot0_gripper_qpos", dim=2),
]


def _robomimic(name: str, env_name: str) -> TaskSpec:
    return TaskSpec(
        name=name,
        simulator="robosuite",
        env_name=env_name,
        lowdim_obs=list(_ROBOMIMIC_OBS),
        camera="agentview",
        other_cameras=["robot0_eye_in_hand"],
        image_size=(64, 64),
        action_dim=7,
        action_low=[-1.0] * 7,
        action_high=[1.0] * 7,
        action_names=["dx", "dy", "dz", "drx", "dry", "drz", "gripper"],
        action_kind="osc_pose_delta+gripper",
        horizon=400,
        rate_hz=20.0,
        success="the environment's _check_success() at any step",
    )


# -- ALOHA sim transfer-cube (bimanual ViperX, 14-d absolute joint targets) -----------------------
ALOHA_JOINTS = [
    "left_waist", "left_shoulder", "left_elbow", "left_forearm_roll", "left_wrist_angle",
    "left_wrist_rotate", "left_gripper",
    "right_waist", "right_shoulder", "right_elbow", "right_forearm_roll", "right_wrist_angle",
    "right_wrist_rotate", "right_gripper",
]  # fmt: skip
# Position-actuator ctrlrange of each arm joint in bimanual_viperx_transfer_cube.xml (rad);
# grippers are normalised openings in [0, 1].
_ARM_LOW = [-3.14158, -1.85005, -1.76278, -3.14158, -1.8675, -3.14158, 0.0]
_ARM_HIGH = [3.14158, 1.25664, 1.6057, 3.14158, 2.23402, 3.14158, 1.0]

TASKS: dict[str, TaskSpec] = {
    "lift": _robomimic("lift", "Lift"),
    "can": _robomimic("can", "PickPlaceCan"),
    "square": _robomimic("square", "NutAssemblySquare"),
    "aloha_cube": TaskSpec(
        name="aloha_cube",
        simulator="aloha-sim",
        env_name="bimanual_viperx_transfer_cube",
        lowdim_obs=[ObsKey(stream="obs/qpos", dim=14)],
        camera="right_wrist",
        other_cameras=["left_wrist", "top"],
        image_size=(64, 64),
        action_dim=14,
        action_low=_ARM_LOW * 2,
        action_high=_ARM_HIGH * 2,
        action_names=list(ALOHA_JOINTS),
        action_kind="joint_position",
        horizon=400,
        rate_hz=50.0,
        success="max reward over the episode reaches 4 (left gripper holds the cube off the table)",
        max_reward=4.0,
    ),
}


# other spellings sources use for the known tasks (compared case-insensitively)
TASK_ALIASES: dict[str, str] = {
    "pickplacecan": "can", "nutassemblysquare": "square", "bimanual_viperx_transfer_cube": "aloha_cube",
    "aloha-transfer-cube": "aloha_cube", "transfer_cube": "aloha_cube", "sim_transfer_cube": "aloha_cube",
    "sim_transfer_cube_scripted": "aloha_cube", "sim_transfer_cube_human": "aloha_cube",
}


def _spellings() -> dict[str, str]:
    """Every spelling :func:`canonical_task` knows, lower-cased, to its task: a task's own name
    first, then the simulator's env name (the first task's that has it), then the aliases."""
    out = dict(TASK_ALIASES)
    for spec in reversed(TASKS.values()):
        out[spec.env_name.lower()] = spec.name
    out.update({k: k for k in TASKS})
    return out


TASK_SPELLINGS: dict[str, str] = _spellings()
"""What :func:`canonical_task` looks names up in: a plain dict, which ingest worker processes are
handed (:func:`ldp_data.store._prepare.canonical_name`) instead of importing this module (its
pydantic models cost ~0.12 s of each ingest's worker start)."""


def canonical_task(name: str) -> str:
    """The one name a known task goes by in a store, for any spelling a source uses (``Lift``
    from robomimic files, ``lift`` from rollouts, ``PickPlaceCan``, ``sim_transfer_cube_scripted``);
    a name of no known task is returned as given."""
    return canonical_name(name, TASK_SPELLINGS)


def get_task(name: str) -> TaskSpec:
    """The task called ``name`` (error lists the known ones)."""
    try:
        return TASKS[name]
    except KeyError:
        raise ConfigError(f"unknown task '{name}'; known tasks: {', '.join(sorted(TASKS))}") from None
