"""Building robosuite environments from file metadata and reading observations from them.

Three ways in, one way out:

* :func:`make_env` — by task name (``Lift``, ``PickPlaceCan``, ``NutAssemblySquare``, or any
  robosuite environment), with the OSC_POSE delta controller robomimic's datasets use;
* :func:`env_spec_from_robomimic` — from a robomimic file's ``data.attrs['env_args']`` JSON;
* :func:`env_spec_from_robosuite` — from a raw robosuite demo file's ``env`` / ``env_info``.

All three produce an :class:`EnvSpec` (JSON-able, picklable to worker processes) that
:func:`build_env` turns into a live :class:`SimEnv`: a thin wrapper over the robosuite env that
knows which cameras it renders, at what size, and reads observations in the store's
conventions (images upright uint8 HWC; robosuite's ``object-state`` called ``object``).
"""

from __future__ import annotations

import copy
import inspect
import json
import os
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ldp_data.errors import SimError, require

# Task aliases accepted on the command line -> robosuite environment names.
ENV_ALIASES = {
    "lift": "Lift",
    "can": "PickPlaceCan",
    "pickplacecan": "PickPlaceCan",
    "square": "NutAssemblySquare",
    "nutassemblysquare": "NutAssemblySquare",
}

# robomimic's standard low-dim observation keys (formats.md §1.3), plus joint positions.
DEFAULT_LOW_DIM_KEYS = (
    "robot0_eef_pos",
    "robot0_eef_quat",
    "robot0_gripper_qpos",
    "robot0_joint_pos",
    "object",
)

# The controller robomimic's datasets and robosuite's demos were recorded with (formats.md §1.7).
OSC_POSE_DELTA = {
    "type": "OSC_POSE",
    "input_max": 1,
    "input_min": -1,
    "output_max": [0.05, 0.05, 0.05, 0.5, 0.5, 0.5],
    "output_min": [-0.05, -0.05, -0.05, -0.5, -0.5, -0.5],
    "kp": 150,
    "damping_ratio": 1,
    "impedance_mode": "fixed",
    "kp_limits": [0, 300],
    "damping_ratio_limits": [0, 10],
    "position_limits": None,
    "orientation_limits": None,
    "uncouple_pos_ori": True,
    "control_delta": True,
    "interpolation": None,
    "ramp_ratio": 0.2,
}

# Keyword arguments this module decides itself; a file's values for them are replaced.
_OVERRIDDEN = {
    "has_renderer",
    "has_offscreen_renderer",
    "use_camera_obs",
    "camera_names",
    "camera_heights",
    "camera_widths",
    "camera_depths",
    "camera_segmentations",
    "render_gpu_device_id",
    "ignore_done",
    "renderer",
    "renderer_config",
}


def _robosuite() -> Any:
    """Import robosuite quietly: its import-time set-up warnings (no private macro file, no
    robosuite_models, no mink) would otherwise clutter every command's stderr."""
    import contextlib
    import io
    import logging
    import sys

    os.environ.setdefault("MUJOCO_GL", "egl")
    if "robosuite" in sys.modules:
        rs = sys.modules["robosuite"]
    else:
        with contextlib.redirect_stderr(io.StringIO()), contextlib.redirect_stdout(io.StringIO()):
            rs = require("robosuite", "sim")
    logger = logging.getLogger("robosuite_logs")
    logger.setLevel(logging.CRITICAL)
    for h in logger.handlers:
        if isinstance(h, logging.StreamHandler) and not isinstance(h, logging.FileHandler):
            h.setStream(sys.stderr)
    return rs


def known_env_names() -> list[str]:
    rs = _robosuite()
    return sorted(rs.ALL_ENVIRONMENTS)


def resolve_env_name(name: str) -> str:
    """Map an alias (``lift``, ``can``, ``square``) or a robosuite name to the robosuite name;
    the ALOHA transfer-cube env (``aloha-transfer-cube[:options]``) to its own name."""
    from ldp_data.sim.aloha.env import ENV_NAME as ALOHA_ENV
    from ldp_data.sim.aloha.env import is_aloha_env, parse_env_name

    if is_aloha_env(name):
        parse_env_name(name)  # an unknown option fails here
        return ALOHA_ENV
    alias = ENV_ALIASES.get(name.lower())
    if alias:
        return alias
    names = known_env_names()
    if name in names:
        return name
    lowered = {n.lower(): n for n in names}
    if name.lower() in lowered:
        return lowered[name.lower()]
    raise SimError(
        f"unknown env '{name}': use Lift, PickPlaceCan, NutAssemblySquare (or lift/can/square),"
        f" aloha-transfer-cube, or another robosuite env ({len(names)} known)"
    )


@dataclass
class EnvSpec:
    """Everything needed to rebuild an env in another process."""

    env_name: str
    env_kwargs: dict[str, Any] = field(default_factory=dict)
    cameras: list[str] = field(default_factory=list)
    image_size: tuple[int, int] = (64, 64)  # (height, width)
    dropped_kwargs: list[str] = field(default_factory=list)  # file kwargs robosuite 1.5 lacks

    def env_args(self) -> dict[str, Any]:
        """robomimic's ``env_args`` for this env (``type`` 1 = robosuite)."""
        kwargs = copy.deepcopy(self.env_kwargs)
        h, w = self.image_size
        kwargs.update(
            has_renderer=False,
            has_offscreen_renderer=bool(self.cameras),
            use_camera_obs=bool(self.cameras),
            camera_names=list(self.cameras),
            camera_heights=h,
            camera_widths=w,
            camera_depths=False,
            ignore_done=True,
        )
        return {"env_name": self.env_name, "type": 1, "env_kwargs": kwargs, "env_version": _version()}


def _version() -> str:
    rs = _robosuite()
    return str(getattr(rs, "__version__", "unknown"))


def default_env_kwargs(env_name: str) -> dict[str, Any]:
    return {
        "robots": "Panda",
        "controller_configs": copy.deepcopy(OSC_POSE_DELTA),
        "control_freq": 20,
        "reward_shaping": False,
        "use_object_obs": True,
    }


def env_spec(
    env_name: str,
    cameras: list[str] | None = None,
    image_size: int | tuple[int, int] = 64,
    env_kwargs: dict[str, Any] | None = None,
) -> EnvSpec:
    """The spec of a robosuite env, or of the ALOHA transfer-cube env when ``env_name`` names it
    (an :class:`~ldp_data.sim.aloha.env.AlohaEnvSpec`, same fields)."""
    from ldp_data.sim.aloha.env import aloha_env_spec, is_aloha_env

    if is_aloha_env(env_name):
        return aloha_env_spec(env_name, cameras, image_size, env_kwargs)  # type: ignore[return-value]
    name = resolve_env_name(env_name)
    kwargs = default_env_kwargs(name)
    kwargs.update(env_kwargs or {})
    return EnvSpec(name, kwargs, list(cameras or []), _size(image_size))


def _size(image_size: int | tuple[int, int] | list[int]) -> tuple[int, int]:
    if isinstance(image_size, int):
        hw = (image_size, image_size)
    else:
        hw = (int(image_size[0]), int(image_size[1]))
    if min(hw) < 8 or max(hw) > 1024:
        raise SimError(f"image size {hw[0]}x{hw[1]}: must be between 8 and 1024 pixels")
    return hw


def env_spec_from_robomimic(
    file: str, env_args_json: str, cameras: list[str], image_size: int | tuple[int, int]
) -> EnvSpec:
    """An :class:`EnvSpec` from robomimic ``env_args`` (``{env_name, type, env_kwargs}``)."""
    try:
        env_args = json.loads(env_args_json)
    except (TypeError, json.JSONDecodeError) as exc:
        raise SimError(f"{file}: data.attrs['env_args']: not JSON ({exc})") from None
    if not isinstance(env_args, dict) or "env_name" not in env_args:
        raise SimError(f"{file}: data.attrs['env_args']: has no env_name")
    if env_args.get("type", 1) != 1:
        raise SimError(f"{file}: data.attrs['env_args']: type {env_args.get('type')} is not robosuite (1)")
    try:
        name = resolve_env_name(str(env_args["env_name"]))
    except SimError as exc:
        raise SimError(f"{file}: data.attrs['env_args']: env_name: {exc}") from None
    kwargs = dict(env_args.get("env_kwargs") or {})
    return EnvSpec(name, kwargs, list(cameras), _size(image_size))


def env_spec_from_robosuite(
    file: str, env: str | None, env_info_json: str, cameras: list[str], image_size: int | tuple[int, int]
) -> EnvSpec:
    """An :class:`EnvSpec` from a raw robosuite demo file (``env`` and ``env_info`` attrs)."""
    try:
        info = json.loads(env_info_json)
    except (TypeError, json.JSONDecodeError) as exc:
        raise SimError(f"{file}: data.attrs['env_info']: not JSON ({exc})") from None
    if not isinstance(info, dict):
        raise SimError(f"{file}: data.attrs['env_info']: expected a JSON object")
    info = dict(info)
    name = info.pop("env_name", None) or env
    if not name:
        raise SimError(f"{file}: data.attrs: neither 'env' nor env_info.env_name names the env")
    name = resolve_env_name(str(name))
    # robosuite's own playback script adds these (scripts/playback_demonstrations_from_hdf5.py)
    info.setdefault("control_freq", 20)
    info.setdefault("reward_shaping", False)
    info.setdefault("use_object_obs", True)
    return EnvSpec(name, info, list(cameras), _size(image_size))


def _controller_config(kwargs: dict[str, Any], robots: Any) -> Any:
    """Convert a robosuite <= 1.4 part-controller config to 1.5's composite format."""
    cfg = kwargs.get("controller_configs")
    if cfg is None:
        return None
    from robosuite.controllers.composite.composite_controller_factory import (
        refactor_composite_controller_config,
    )

    robot = robots[0] if isinstance(robots, (list, tuple)) else robots
    return refactor_composite_controller_config(copy.deepcopy(cfg), str(robot), ["right"])


class SimEnv:
    """A live robosuite env plus the conventions ldp-data reads it with."""

    def __init__(self, spec: EnvSpec, seed: int | None = None) -> None:
        rs = _robosuite()
        self.spec = spec
        env_cls = rs.environments.base.REGISTERED_ENVS.get(spec.env_name)
        if env_cls is None:
            raise SimError(f"unknown env '{spec.env_name}'")
        accepted = set(inspect.signature(env_cls.__init__).parameters) | set(
            inspect.signature(rs.environments.manipulation.manipulation_env.ManipulationEnv.__init__).parameters
        )
        kwargs: dict[str, Any] = {}
        dropped = []
        for k, v in spec.env_kwargs.items():
            if k in _OVERRIDDEN:
                continue
            if k not in accepted:
                dropped.append(k)
                continue
            kwargs[k] = v
        spec.dropped_kwargs = sorted(dropped)
        kwargs.setdefault("robots", "Panda")
        if "controller_configs" in kwargs:
            kwargs["controller_configs"] = _controller_config(kwargs, kwargs["robots"])
        h, w = spec.image_size
        cams = list(spec.cameras)
        kwargs.update(
            has_renderer=False,
            has_offscreen_renderer=bool(cams),
            use_camera_obs=bool(cams),
            camera_names=cams if cams else "agentview",
            camera_heights=h,
            camera_widths=w,
            ignore_done=True,
            hard_reset=False,
        )
        if seed is not None:
            # robosuite draws some model properties (e.g. Lift's cube size) from the global numpy
            # RNG when it builds the model; with soft resets they stay fixed for the env's life.
            # Seeding here makes every worker's env the same model.
            np.random.seed(seed % (2**32))
        try:
            self.env = rs.make(spec.env_name, **kwargs)
        except SimError:
            raise
        except Exception as exc:
            missing = self._missing_cameras(cams, exc)
            if missing:
                raise SimError(missing) from None
            msg = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            raise SimError(f"env {spec.env_name}: robosuite could not build it: {msg}") from None
        model_cams = list(self.env.sim.model.camera_names)
        bad = [c for c in cams if c not in model_cams]
        if bad:
            raise SimError(f"unknown camera '{bad[0]}' for env {spec.env_name}: cameras are {', '.join(model_cams)}")
        self._flip = _image_convention_is_opengl()

    def _missing_cameras(self, cams: list[str], exc: Exception) -> str | None:
        if not cams:
            return None
        known = camera_names(self.spec.env_name)
        bad = [c for c in cams if c not in known]
        if bad:
            return f"unknown camera '{bad[0]}' for env {self.spec.env_name}: cameras are {', '.join(known)}"
        return None

    # -- model / state ---------------------------------------------------------------------
    @property
    def sim(self) -> Any:
        return self.env.sim

    @property
    def state_dim(self) -> int:
        return int(self.env.sim.get_state().flatten().shape[0])

    @property
    def action_dim(self) -> int:
        return int(self.env.action_dim)

    def get_state(self) -> np.ndarray:
        return np.asarray(self.env.sim.get_state().flatten(), dtype=np.float64)

    def load_model_xml(self, xml: str) -> None:
        """Reload the sim from a stored MJCF string (robosuite's own playback procedure)."""
        fixed = self.env.edit_model_xml(xml)
        self.env.reset_from_xml_string(fixed)
        self.env.sim.reset()

    def set_state(self, state: np.ndarray) -> None:
        """Set the flattened MuJoCo state and recompute derived quantities (no physics step)."""
        self.env.sim.set_state_from_flattened(np.asarray(state, dtype=np.float64))
        self.env.sim.forward()

    def reset(self, seed: int | None = None) -> dict[str, np.ndarray]:
        if seed is not None:
            np.random.seed(seed % (2**32))
            self.env.rng = np.random.default_rng(seed)
        raw = self.env.reset()
        return self.convert_obs(raw)

    def step(self, action: np.ndarray) -> tuple[dict[str, np.ndarray], float, bool]:
        raw, reward, _done, _info = self.env.step(np.asarray(action, dtype=np.float64))
        return self.convert_obs(raw), float(reward), bool(self.env._check_success())

    def observe(self) -> dict[str, np.ndarray]:
        """Observations at the current sim state (renders the cameras)."""
        return self.convert_obs(self.env._get_observations(force_update=True))

    def success(self) -> bool:
        return bool(self.env._check_success())

    def reward(self) -> float:
        return float(self.env.reward(None))

    def convert_obs(self, raw: dict[str, Any]) -> dict[str, np.ndarray]:
        """robosuite's obs dict in store conventions: upright images, ``object`` key."""
        obs: dict[str, np.ndarray] = {}
        for key, val in raw.items():
            arr = np.asarray(val)
            if key.endswith("_image"):
                if self._flip:
                    arr = arr[::-1]
                obs[key] = np.ascontiguousarray(arr, dtype=np.uint8)
            elif key == "object-state":
                obs["object"] = arr.astype(np.float64)
            else:
                obs[key] = arr.astype(np.float64) if arr.dtype != np.bool_ else arr
        return obs

    def close(self) -> None:
        try:
            self.env.close()
        except Exception:  # closing a half-built renderer must not mask the real error
            pass


def _image_convention_is_opengl() -> bool:
    from robosuite import macros

    return str(getattr(macros, "IMAGE_CONVENTION", "opengl")) == "opengl"


_CAMERA_CACHE: dict[str, list[str]] = {}


def camera_names(env_name: str) -> list[str]:
    """The cameras an env's model defines (built once without rendering, then cached)."""
    name = resolve_env_name(env_name)
    if name not in _CAMERA_CACHE:
        env = SimEnv(EnvSpec(name, default_env_kwargs(name), [], (64, 64)))
        _CAMERA_CACHE[name] = list(env.sim.model.camera_names)
        env.close()
    return _CAMERA_CACHE[name]


def build_env(spec: EnvSpec, seed: int | None = None) -> SimEnv:
    """A live env for ``spec``: robosuite's :class:`SimEnv`, or the ALOHA transfer-cube env."""
    from ldp_data.sim.aloha.env import AlohaEnv, AlohaEnvSpec

    if isinstance(spec, AlohaEnvSpec):
        return AlohaEnv(spec, seed=seed)  # type: ignore[return-value]
    return SimEnv(spec, seed=seed)
