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

Packages above this one plug in policy *schemes* (``--policy SCHEME:ARG``) without this package
importing them: :func:`register_policy_scheme` at import time, found through the
``ldp_data.policies`` entry point group, or a module named in ``LDP_DATA_POLICY_PLUGINS``
(comma-separated; spawned rollout workers inherit it). ``ldp_models`` registers ``run:DIR``
(a trained run directory) this way.
"""

from __future__ import annotations

import importlib
import os
from collections.abc import Callable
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
PLUGIN_ENV = "LDP_DATA_POLICY_PLUGINS"
ENTRY_POINT_GROUP = "ldp_data.policies"
PolicyFactory = Callable[[str, Any], Any]  # (the text after 'SCHEME:', the EnvSpec) -> policy
_SCHEMES: dict[str, PolicyFactory] = {}


def register_policy_scheme(scheme: str, factory: PolicyFactory) -> None:
    """Make ``--policy SCHEME:ARG`` build ``factory(ARG, spec)``. The factory's module is added
    to ``LDP_DATA_POLICY_PLUGINS`` so rollout worker processes register it too."""
    _SCHEMES[scheme] = factory
    mod = getattr(factory, "__module__", None)
    if mod and mod != "__main__":
        mods = [m for m in os.environ.get(PLUGIN_ENV, "").split(",") if m]
        if mod not in mods:
            os.environ[PLUGIN_ENV] = ",".join([*mods, mod])


def policy_scheme(scheme: str) -> PolicyFactory | None:
    """The factory registered for ``scheme``: already registered, from a module named in
    ``LDP_DATA_POLICY_PLUGINS``, or from an ``ldp_data.policies`` entry point; else None."""
    if scheme in _SCHEMES:
        return _SCHEMES[scheme]
    for mod in [m.strip() for m in os.environ.get(PLUGIN_ENV, "").split(",") if m.strip()]:
        try:
            importlib.import_module(mod)
        except ImportError:
            continue  # not installed here: the entry points or the error below say so
        if scheme in _SCHEMES:
            return _SCHEMES[scheme]
    from importlib.metadata import entry_points

    for ep in entry_points(group=ENTRY_POINT_GROUP):
        if ep.name == scheme:
            try:
                factory = ep.load()
            except ImportError as exc:
                raise ConfigError(f"--policy {scheme}:...: its plugin {ep.value} cannot be imported: {exc}") from None
            _SCHEMES.setdefault(scheme, factory)
            return _SCHEMES[scheme]
    return None


def make_policy(name: str, env_name: str, perturbation: Perturbation | None = None, spec: Any = None) -> Any:
    """A policy by name: ``scripted``, ``scripted-noisy``, ``random`` or ``module:Class``."""
    if name == "scripted":
        return expert_for(env_name, perturbation)
    if name == "scripted-noisy":
        return expert_for(env_name, perturbation if perturbation is not None else Perturbation.noisy_default())
    if name == "random":
        return RandomPolicy()
    if ":" not in name:
        raise ConfigError(f"--policy: expected scripted, scripted-noisy, random or module:Class, got '{name}'")
    mod_name, _, cls_name = name.partition(":")
    factory = policy_scheme(mod_name)
    if factory is not None:  # a plugged-in scheme, e.g. run:DIR from ldp_models
        return factory(cls_name, spec)
    try:
        mod = importlib.import_module(mod_name)
    except ImportError as exc:
        hint = (" (run:DIR needs the ldp_models package: its 'ldp_data.policies' entry point, or "
                f"{PLUGIN_ENV}=ldp_models.evaluation)") if mod_name == "run" else ""
        raise ConfigError(f"--policy {name}: no policy scheme '{mod_name}' is registered and no module "
                          f"'{mod_name}' can be imported: {exc}{hint}") from None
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
