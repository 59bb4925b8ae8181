"""The policy protocol the rollout loop drives, and the built-in policies.

A policy is any object with two methods::

    class MyPolicy:
        def reset(self) -> None: ...                       # a new episode starts
        def act(self, obs: dict[str, np.ndarray]) -> np.ndarray: ...   # (k, A) action chunk

``obs`` is the env's observation in store conventions (``agentview_image`` upright uint8 HWC,
``robot0_eef_pos``, ``object``, ... — the names the store's ``obs/<key>`` streams carry). ``act``
returns a chunk of ``k >= 1`` actions, each of the env's action size ``A`` (7 for the OSC_POSE
robomimic tasks); the loop executes all ``k`` before asking again (a diffusion policy's action
chunk). Two optional hooks: ``bind(env)`` is called after every env reset with the
:class:`~ldp_data.sim.env.SimEnv` (the scripted experts read goal positions there) and
``seed(s)`` before every episode with that episode's seed.

From the command line ``--policy module:Class`` imports ``Class`` and builds it with
``Class.from_env(spec)`` when that classmethod exists (given the :class:`EnvSpec`), else
``Class()``.
"""

from __future__ import annotations

import importlib
from typing import Any, Protocol, runtime_checkable

import numpy as np

from ldp_data.errors import ConfigError, SimError
from ldp_data.sim.experts import Perturbation, expert_for


@runtime_checkable
class Policy(Protocol):
    """What ``ldp-data rollout`` drives: ``reset()`` per episode, ``act(obs) -> (k, A)``."""

    def reset(self) -> None: ...

    def act(self, obs: dict[str, np.ndarray]) -> np.ndarray: ...


class RandomPolicy:
    """Uniform random actions in [-1, 1] (gripper included), one step per chunk."""

    def __init__(self, action_dim: int = 7, seed: int | None = None) -> None:
        self.action_dim = action_dim
        self.rng = np.random.default_rng(seed)

    def seed(self, seed: int) -> None:
        self.rng = np.random.default_rng(seed)

    def bind(self, env: Any) -> None:
        self.action_dim = env.action_dim

    def reset(self) -> None:
        pass

    def act(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        return self.rng.uniform(-1.0, 1.0, size=(1, self.action_dim))


BUILTIN = ("scripted", "scripted-noisy", "random")


def make_policy(name: str, env_name: str, perturbation: Perturbation | None = None, spec: Any = None) -> Any:
    """A policy by name: ``scripted``, ``scripted-noisy``, ``random`` or ``module:Class``."""
    if name == "scripted":
        return expert_for(env_name, perturbation)
    if name == "scripted-noisy":
        return expert_for(env_name, perturbation if perturbation is not None else Perturbation.noisy_default())
    if name == "random":
        return RandomPolicy()
    if name.startswith("run:"):  # a trained ldp-data run directory (LDP or DP)
        import os

        from ldp_models.evaluation import policy_from_run

        return policy_from_run(name[4:], plan_dir=os.environ.get("LDP_DATA_PLAN_DIR") or None)
    if ":" not in name:
        raise ConfigError(f"--policy: expected scripted, scripted-noisy, random or module:Class, got '{name}'")
    mod_name, _, cls_name = name.partition(":")
    try:
        mod = importlib.import_module(mod_name)
    except ImportError as exc:
        raise ConfigError(f"--policy {name}: cannot import module '{mod_name}': {exc}") from None
    cls = getattr(mod, cls_name, None)
    if cls is None:
        raise ConfigError(f"--policy {name}: module '{mod_name}' has no '{cls_name}'")
    try:
        policy = cls.from_env(spec) if hasattr(cls, "from_env") else cls()
    except Exception as exc:
        raise ConfigError(f"--policy {name}: could not be constructed: {type(exc).__name__}: {exc}") from None
    if not isinstance(policy, Policy):
        raise ConfigError(f"--policy {name}: {cls_name} lacks reset() and act(obs) (see ldp_data.sim.Policy)")
    return policy


def check_chunk(chunk: Any, action_dim: int, who: str, episode: int, step: int) -> np.ndarray:
    """``act()``'s return as a float64 ``(k, A)`` array, or a :class:`SimError` saying what is wrong."""
    where = f"policy {who}: episode {episode}, step {step}: act()"
    try:
        arr = np.asarray(chunk, dtype=np.float64)
    except (TypeError, ValueError):
        raise SimError(f"{where} returned {type(chunk).__name__}, not an array of numbers") from None
    if arr.ndim != 2 or arr.shape[0] < 1 or arr.shape[1] != action_dim:
        raise SimError(f"{where} returned shape {tuple(arr.shape)}; expected an action chunk (k, {action_dim})")
    if not np.isfinite(arr).all():
        raise SimError(f"{where} returned NaN/inf actions")
    return arr
