"""The ALOHA sim transfer-cube task as a closed-loop env, driven like :class:`ldp_data.sim.env.SimEnv`.

The env is the generator's *joint scene* (``bimanual_viperx_transfer_cube.xml``, 16 position
actuators): ``step(action)`` sends a 14-d joint target (arms in rad, grippers as normalised
openings, ACT's order), advances one 20 ms control period, and reads the contact reward level
0-4. Success is the reward reaching 4 (the left gripper holds the cube off the table), as in the
ACT paper and the generator.

Observations use the keys the generator writes into the store (without the ``obs/`` prefix):
``qpos`` and ``qvel`` (14-d each), and ``<camera>_image`` (upright uint8 HWC) for each camera
asked for, rendered at the requested size.

**Seeds.** ``reset(seed=s)`` places the cube where the generator places it in episode ``s`` of a
run with ``--seed generator_seed`` (default 0): the pose comes from
``SeedSequence([generator_seed, s])`` exactly as :meth:`TransferCubeGenerator.episode` draws it.
So ``reset(seed=i)`` replays the starting state of the generator's episode ``i``, and eval seeds
past the generated range (the recipes evaluate from seed 100000) are cube poses no training
episode had.

The env is named ``aloha-transfer-cube`` (also ``aloha_cube``, ``aloha-cube``,
``aloha_transfer_cube``); options follow a colon, ``aloha-transfer-cube:generator_seed=3``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, ValidationError

from ldp_data.errors import SimError
from ldp_data.sim.aloha.scene import CAMERAS, JOINT_NAMES, JOINT_SCENE, RATE_HZ, AlohaScene
from ldp_data.sources.aloha import UNITS

ENV_NAME = "aloha-transfer-cube"
ALIASES = frozenset({"aloha-transfer-cube", "aloha_transfer_cube", "aloha_cube", "aloha-cube"})
TASK = "aloha_cube"
MAX_REWARD = 4
LOW_DIM_KEYS = ("qpos", "qvel")


class AlohaEnvOptions(BaseModel):
    """Options of the transfer-cube env (``aloha-transfer-cube:NAME=VALUE,...``)."""

    model_config = ConfigDict(extra="forbid")

    generator_seed: int = 0  # reset(seed=s) draws the cube pose of the generator's episode (generator_seed, s)


def is_aloha_env(name: str) -> bool:
    """Whether ``name`` (with or without ``:options``) names the ALOHA transfer-cube env."""
    return name.partition(":")[0].strip().lower() in ALIASES


def parse_env_name(name: str) -> dict[str, Any]:
    """``aloha-transfer-cube:generator_seed=3`` -> ``{"generator_seed": 3}`` (validated)."""
    base, _, text = name.partition(":")
    values: dict[str, str] = {}
    for part in text.split(","):
        part = part.strip()
        if not part:
            continue
        key, sep, val = part.partition("=")
        if not sep:
            raise SimError(f"env '{name}': option '{part}' is not NAME=VALUE")
        values[key.strip()] = val.strip()
    return check_options(values, where=f"env '{name}'")


def check_options(values: dict[str, Any], where: str = f"env '{ENV_NAME}'") -> dict[str, Any]:
    """Validate env options; an unknown or malformed one is a one-line :class:`SimError`."""
    known = list(AlohaEnvOptions.model_fields)
    bad = [k for k in values if k not in known]
    if bad:
        raise SimError(f"{where}: unknown option '{bad[0]}'; the ALOHA env's options are {', '.join(known)}")
    try:
        return AlohaEnvOptions(**values).model_dump()
    except ValidationError as exc:
        err = exc.errors()[0]
        loc = ".".join(str(x) for x in err["loc"])
        raise SimError(f"{where}: option {loc}: {err['msg']} (got {err.get('input')!r})") from None


@dataclass
class AlohaEnvSpec:
    """Everything needed to rebuild the ALOHA env in another process (mirrors ``EnvSpec``)."""

    env_name: str = ENV_NAME
    env_kwargs: dict[str, Any] = field(default_factory=dict)  # AlohaEnvOptions fields
    cameras: list[str] = field(default_factory=list)
    image_size: tuple[int, int] = (64, 64)  # (height, width)
    dropped_kwargs: list[str] = field(default_factory=list)  # always empty: unknown options are errors

    def __post_init__(self) -> None:
        self.env_kwargs = check_options(dict(self.env_kwargs))
        bad = [c for c in self.cameras if c not in CAMERAS]
        if bad:
            raise SimError(f"unknown camera '{bad[0]}' for env {ENV_NAME}: cameras are {', '.join(CAMERAS)}")

    def env_args(self) -> dict[str, Any]:
        """What an episode records about the env it ran in (robomimic's ``env_args`` shape)."""
        h, w = self.image_size
        kwargs = dict(self.env_kwargs, cameras=list(self.cameras), image_height=h, image_width=w,
                      scene=JOINT_SCENE)  # fmt: skip
        return {"env_name": self.env_name, "type": "aloha-sim", "env_kwargs": kwargs, "env_version": _version()}


def _version() -> str:
    try:
        import mujoco

        return f"mujoco {mujoco.__version__}"
    except ImportError:
        return "unknown"


def aloha_env_spec(name: str = ENV_NAME, cameras: list[str] | None = None,
                   image_size: int | tuple[int, int] = 64, env_kwargs: dict[str, Any] | None = None) -> AlohaEnvSpec:  # fmt: skip
    """The spec for ``name`` (options after a colon) with ``cameras`` rendered at ``image_size``."""
    opts = parse_env_name(name) if ":" in name else {}
    opts.update(env_kwargs or {})
    from ldp_data.sim.env import _size  # the image-size rule every env shares

    return AlohaEnvSpec(ENV_NAME, opts, list(cameras or []), _size(image_size))


def box_pose_for_seed(generator_seed: int, seed: int) -> np.ndarray:
    """The cube pose the generator gives episode ``seed`` of a run with ``--seed generator_seed``."""
    from ldp_data.sim.aloha.generate import sample_box_pose

    if seed < 0 or generator_seed < 0:
        raise SimError(f"env {ENV_NAME}: seeds must be non-negative, got ({generator_seed}, {seed})")
    box_rng, _noise_rng = (np.random.default_rng(s) for s in np.random.SeedSequence([generator_seed, seed]).spawn(2))
    return sample_box_pose(box_rng)


class AlohaEnv:
    """A live transfer-cube env: ``reset(seed) -> obs``, ``step(a) -> (obs, reward, success)``."""

    # How episodes recorded from this env are labelled (read by ldp_data.sim.rollout).
    default_obs_keys = LOW_DIM_KEYS
    rate_hz = RATE_HZ
    task = TASK
    action_names = list(JOINT_NAMES)
    action_units = UNITS["action"]
    max_reward = MAX_REWARD

    def __init__(self, spec: AlohaEnvSpec, seed: int | None = None) -> None:
        self.spec = spec
        self.scene = AlohaScene(JOINT_SCENE)
        self._rng = np.random.default_rng(seed)
        self._reward = 0
        self.box_pose = np.zeros(7)

    # -- model / state ---------------------------------------------------------------------
    @property
    def action_dim(self) -> int:
        return len(JOINT_NAMES)

    @property
    def state_dim(self) -> int:
        return 1 + int(self.scene.model.nq) + int(self.scene.model.nv)

    def get_state(self) -> np.ndarray:
        """``[time, qpos (all joints and the cube), qvel]`` of the MuJoCo model (robosuite's layout)."""
        d = self.scene.data
        return np.concatenate([[d.time], d.qpos, d.qvel]).astype(np.float64)

    def set_state(self, state: np.ndarray) -> None:
        import mujoco

        m, d = self.scene.model, self.scene.data
        s = np.asarray(state, dtype=np.float64)
        if s.shape != (self.state_dim,):
            raise SimError(f"env {ENV_NAME}: state has shape {s.shape}; expected ({self.state_dim},)")
        d.time = s[0]
        d.qpos[:] = s[1 : 1 + m.nq]
        d.qvel[:] = s[1 + m.nq :]
        mujoco.mj_forward(m, d)

    # -- episode ---------------------------------------------------------------------------
    def reset(self, seed: int | None = None) -> dict[str, np.ndarray]:
        """Arms at the start pose, the cube where the generator puts it for ``seed``."""
        if seed is None:
            seed = int(self._rng.integers(0, 2**31 - 1))
        self.box_pose = box_pose_for_seed(int(self.spec.env_kwargs["generator_seed"]), int(seed))
        self.scene.reset(self.box_pose)
        self._reward = self.scene.reward()
        return self.observe()

    def step(self, action: np.ndarray) -> tuple[dict[str, np.ndarray], float, bool]:
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        if a.shape != (self.action_dim,):
            raise SimError(f"env {ENV_NAME}: action has {a.size} values; expected {self.action_dim}")
        self.scene.set_joint_command(a)
        self.scene.step()
        if not np.isfinite(self.scene.data.qpos).all():
            raise SimError(f"env {ENV_NAME}: the simulation diverged (non-finite joint positions)")
        self._reward = self.scene.reward()
        return self.observe(), float(self._reward), self._reward >= MAX_REWARD

    def observe(self) -> dict[str, np.ndarray]:
        """The observation at the current state: qpos, qvel and the requested camera frames."""
        obs: dict[str, np.ndarray] = {"qpos": self.scene.qpos14(), "qvel": self.scene.qvel14()}
        h, w = self.spec.image_size
        for cam in self.spec.cameras:
            obs[f"{cam}_image"] = self.scene.render(cam, h, w)
        return obs

    def reward(self) -> float:
        return float(self._reward)

    def success(self) -> bool:
        return self._reward >= MAX_REWARD

    def versions(self) -> dict[str, str]:
        import mujoco

        return {"mujoco": str(mujoco.__version__)}

    def close(self) -> None:
        self.scene.close()
