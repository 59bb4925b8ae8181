"""The rollout loop: run a policy in a robosuite env and turn each attempt into an Episode.

Episode ``i`` of a run with ``seed=S`` resets the env with seed ``S + i`` (the env's own
initial-state sampling draws the object placement from it) and seeds the policy with it, so a
run is reproducible and a rerun of the same attempts is recognised by content hash.

Rows follow the robomimic-ingest convention: one row per observation; ``action[t]`` was taken
from row ``t``; the last row is the observation after the last action (``terminal_obs``: NaN
action and reward, done True). ``reward[t]`` is the env's reward for the step from row ``t``,
``done[t]`` robomimic's done_mode 2 (the next state succeeds, or the episode ends),
``success[t]`` the task success at row ``t``. An attempt stops at the horizon, or at the first
successful state when ``stop_on_success`` (the default, as in robomimic's rollouts).

Flags: ``success`` = the task succeeded at some step; ``optimal`` = ``success`` (a failed
rollout is suboptimal data; pass ``success_optimal=False`` to leave successes unknown);
``has_actions`` is always true.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Iterator
from concurrent.futures import Future, ProcessPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from ldp_data.episode import Episode, StreamInfo
from ldp_data.errors import ConfigError, SimError
from ldp_data.sim.env import DEFAULT_LOW_DIM_KEYS, EnvSpec, SimEnv, build_env, env_spec
from ldp_data.sim.experts import Perturbation
from ldp_data.sim.policy import check_chunk, make_policy
from ldp_data.sim.replay import _render_attrs, _versions, check_frames, task_name

SOURCE_KIND = "rollout"
# Model properties robosuite draws once per env build (Lift's cube size, ...) come from this seed,
# so attempt i is the same episode whichever worker runs it and whatever the run's --seed.
MODEL_SEED = 0
Keep = Literal["all", "failures", "successes"]
ACTION_NAMES = ["dx", "dy", "dz", "drx", "dry", "drz", "gripper"]


@dataclass
class RolloutOptions:
    env: str = "Lift"
    policy: str = "scripted"
    episodes: int = 10  # attempts (the cap on attempts when until_kept is set: max_attempts)
    horizon: int = 400
    seed: int = 0
    keep: Keep = "all"
    until_kept: int | None = None  # keep attempting until this many are kept
    max_attempts: int | None = None  # cap with until_kept (default 20 x until_kept)
    cameras: list[str] = field(default_factory=list)
    image_size: int | tuple[int, int] = 64
    obs_keys: tuple[str, ...] = DEFAULT_LOW_DIM_KEYS
    stop_on_success: bool = True
    success_optimal: bool = True
    perturbation: Perturbation | None = None  # for scripted / scripted-noisy
    tags: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if self.keep not in ("all", "failures", "successes"):
            raise ConfigError(f"--keep: expected all, failures or successes, got '{self.keep}'")
        if self.horizon < 1:
            raise ConfigError(f"--horizon: must be at least 1, got {self.horizon}")
        if self.episodes < 1 and self.until_kept is None:
            raise ConfigError(f"--episodes: must be at least 1, got {self.episodes}")
        if self.until_kept is not None and self.until_kept < 1:
            raise ConfigError(f"--until-kept: must be at least 1, got {self.until_kept}")

    def attempt_cap(self) -> int:
        if self.until_kept is None:
            return self.episodes
        return self.max_attempts if self.max_attempts is not None else 20 * self.until_kept

    def wants(self, success: bool) -> bool:
        return self.keep == "all" or (self.keep == "successes") == success


@dataclass
class Attempt:
    index: int
    seed: int
    success: bool
    length: int  # actions taken
    kept: bool
    episode: Episode | None  # only for kept attempts (discarded ones never leave the worker)
    seconds: float
    model_xml: str | None = None  # the MJCF the attempt ran in (kept attempts, for --out)


# -- one attempt --------------------------------------------------------------------------------

_WORKER: dict[str, Any] = {}


def _setup(opts: RolloutOptions) -> tuple[SimEnv, Any, EnvSpec]:
    key = repr(opts)
    if _WORKER.get("key") != key:
        if "env" in _WORKER:
            _WORKER["env"].close()
        spec = env_spec(opts.env, opts.cameras, opts.image_size)
        env = build_env(spec, seed=MODEL_SEED)
        policy = make_policy(opts.policy, spec.env_name, opts.perturbation, spec)
        _WORKER.update(key=key, env=env, policy=policy, spec=spec)
    return _WORKER["env"], _WORKER["policy"], _WORKER["spec"]


def close_worker() -> None:
    env = _WORKER.pop("env", None)
    if env is not None:
        env.close()
    _WORKER.clear()


def run_attempt(opts: RolloutOptions, index: int) -> Attempt:
    """Run attempt ``index``; build its Episode only if ``opts.keep`` keeps it."""
    t0 = time.perf_counter()
    env, policy, spec = _setup(opts)
    seed = opts.seed + index
    if hasattr(policy, "seed"):
        policy.seed(seed)
    obs = env.reset(seed=seed)
    policy.reset()
    if hasattr(policy, "bind"):
        policy.bind(env)
    rows = [obs]
    states = [env.get_state()]
    success = [env.success()]
    actions: list[np.ndarray] = []
    rewards: list[float] = []
    t = 0
    done = False
    while t < opts.horizon and not done:
        chunk = check_chunk(policy.act(obs), env.action_dim, opts.policy, index, t)
        for a in chunk:
            obs, r, ok = env.step(a)
            actions.append(a)
            rewards.append(r)
            rows.append(obs)
            states.append(env.get_state())
            success.append(ok)
            t += 1
            if (ok and opts.stop_on_success) or t >= opts.horizon:
                done = True
                break
    succeeded = bool(any(success))
    kept = opts.wants(succeeded)
    ep = _episode(opts, spec, index, seed, rows, states, actions, rewards, success, env) if kept else None
    xml = _model_xml(env) if kept else None
    return Attempt(index, seed, succeeded, len(actions), kept, ep, time.perf_counter() - t0, xml)


def _model_xml(env: SimEnv) -> str | None:
    try:
        return str(env.sim.model.get_xml())
    except Exception:  # an env without an XML round trip: the HDF5 simply has no model_file
        return None


def _episode(opts: RolloutOptions, spec: EnvSpec, index: int, seed: int, rows: list[dict[str, np.ndarray]],
             states: list[np.ndarray], actions: list[np.ndarray], rewards: list[float], success: list[bool],
             env: SimEnv) -> Episode:
    n = len(actions)
    where = f"rollout {spec.env_name} seed {seed}"
    streams: dict[str, np.ndarray] = {}
    # A non-robosuite env (the ALOHA transfer-cube env) says how its episodes are labelled: its
    # own low-dim keys (unless the caller chose some), rate, action names and units, task.
    obs_keys = opts.obs_keys
    if obs_keys == DEFAULT_LOW_DIM_KEYS and hasattr(env, "default_obs_keys"):
        obs_keys = env.default_obs_keys
    rate = float(getattr(env, "rate_hz", 20.0))
    for key in obs_keys:
        if key not in rows[0]:
            lowdim = sorted(k for k, v in rows[0].items() if not k.endswith("_image"))
            raise SimError(f"{where}: obs/{key}: the {spec.env_name} env has no such observation"
                           f" (it has {', '.join(lowdim)})")
        streams[f"obs/{key}"] = np.stack([r[key] for r in rows]).astype(np.float32)
    for cam in spec.cameras:
        frames = np.stack([r[f"{cam}_image"] for r in rows])
        check_frames(frames, n + 1, where, f"obs/{cam}_image")
        streams[f"obs/{cam}_image"] = frames
    a = np.full((n + 1, env.action_dim), np.nan, dtype=np.float32)
    a[:n] = np.asarray(actions, dtype=np.float32)
    reward = np.full(n + 1, np.nan, dtype=np.float32)
    reward[:n] = rewards
    succ = np.asarray(success, dtype=bool)
    done = np.ones(n + 1, dtype=bool)
    done[:n] = succ[1:]
    done[n - 1] = True
    streams.update(action=a, reward=reward, done=done, success=succ, state=np.stack(states))
    info = {f"obs/{cam}_image": StreamInfo(source=f"render:{cam}", rate_hz=rate, extra={"upright": True})
            for cam in spec.cameras}
    names = getattr(env, "action_names", None) or (ACTION_NAMES if env.action_dim == 7 else None)
    info["action"] = StreamInfo(source="policy", units=getattr(env, "action_units", "normalized"),
                                names=names, rate_hz=rate)
    info["state"] = StreamInfo(source="sim", units="mujoco flattened state")
    succeeded = bool(succ.any())
    attrs = {
        "env_args": spec.env_args(),
        "policy": opts.policy,
        "perturbation": asdict(opts.perturbation) if opts.perturbation else None,
        "seed": seed,
        "attempt": index,
        "horizon": opts.horizon,
        "stop_on_success": opts.stop_on_success,
        "render": _render_attrs_for(spec),
        "versions": env.versions() if hasattr(env, "versions") else _versions(),
    }
    return Episode(
        streams=streams,
        source_kind=SOURCE_KIND,
        source_uri=f"rollout://{spec.env_name}/{opts.policy}",
        source_key=f"seed_{seed}",
        task=getattr(env, "task", None) or task_name(spec.env_name),
        optimal=succeeded if (opts.success_optimal or not succeeded) else None,
        success=succeeded,
        tags=sorted({"rollout", f"policy:{_policy_label(opts.policy)}", *opts.tags}),
        attrs=attrs,
        stream_info=info,
        terminal_obs=True,
    )


def _policy_label(policy: str) -> str:
    """``run:/some/dir/runs/x`` → ``run:x``: tags name the run, not this machine's paths."""
    return f"run:{Path(policy[4:]).name}" if policy.startswith("run:") else policy


def _render_attrs_for(spec: EnvSpec) -> dict[str, Any]:
    from ldp_data.sim.replay import RenderOptions

    return _render_attrs(RenderOptions(cameras=list(spec.cameras), image_size=spec.image_size))


# -- many attempts ------------------------------------------------------------------------------


def _worker_init() -> None:
    os.environ.setdefault("MUJOCO_GL", "egl")


def iter_attempts(opts: RolloutOptions, workers: int = 1) -> Iterator[Attempt]:
    """Attempts in index order until the cap, or until ``until_kept`` are kept."""
    cap = opts.attempt_cap()
    target = opts.until_kept
    if workers <= 1:
        kept = 0
        try:
            for i in range(cap):
                att = run_attempt(opts, i)
                kept += att.kept
                yield att
                if target is not None and kept >= target:
                    return
        finally:
            close_worker()
        return
    import multiprocessing as mp

    ctx = mp.get_context("spawn")
    with ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=_worker_init) as pool:
        pending: dict[int, Future[Attempt]] = {}
        nxt = 0
        kept = 0
        ahead = 2 * workers
        try:
            for i in range(cap):
                while nxt < cap and len(pending) < ahead:
                    pending[nxt] = pool.submit(run_attempt, opts, nxt)
                    nxt += 1
                att = pending.pop(i).result()
                kept += att.kept
                yield att
                if target is not None and kept >= target:
                    return
        finally:
            for fut in pending.values():
                fut.cancel()


@dataclass
class RolloutSummary:
    env: str
    policy: str
    attempts: int = 0
    successes: int = 0
    kept: int = 0
    added: list[int] = field(default_factory=list)
    duplicates: int = 0
    steps: int = 0
    seconds: float = 0.0
    out: str | None = None
    reached_target: bool | None = None

    def as_dict(self) -> dict[str, Any]:
        return {
            "env": self.env,
            "policy": self.policy,
            "attempts": self.attempts,
            "successes": self.successes,
            "success_rate": round(self.successes / self.attempts, 4) if self.attempts else None,
            "kept": self.kept,
            "added": len(self.added),
            "added_ids": self.added,
            "duplicates": self.duplicates,
            "steps": self.steps,
            "seconds": round(self.seconds, 2),
            "steps_per_s": round(self.steps / self.seconds, 1) if self.seconds else None,
            "out": self.out,
            "reached_target": self.reached_target,
        }


def run_rollouts(
    opts: RolloutOptions,
    *,
    store: Any = None,
    out: str | None = None,
    out_flip_images: bool = False,
    workers: int = 1,
    on_attempt: Callable[[Attempt], None] | None = None,
) -> RolloutSummary:
    """Run the attempts; append kept episodes to ``store`` and/or write them to ``out`` (HDF5).

    Any error (a policy returning a wrongly shaped chunk, an unknown camera, ...) undoes every
    append this call made and removes a partly written ``out`` file.
    """
    from ldp_data.sources.robomimic_write import RobomimicWriter

    spec = env_spec(opts.env, opts.cameras, opts.image_size)  # unknown env: fails here, before any work
    if opts.policy in ("scripted", "scripted-noisy"):
        from ldp_data.sim.experts import EXPERTS

        if spec.env_name not in EXPERTS:
            raise SimError(f"no scripted expert for env {spec.env_name}: experts exist for {', '.join(EXPERTS)}")
    if store is None and out is None:
        raise ConfigError("rollout: give --store and/or --out, or the episodes go nowhere")
    summary = RolloutSummary(env=spec.env_name, policy=opts.policy, out=out)
    before = store.snapshot() if store is not None else None
    writer = RobomimicWriter(out, spec.env_args(), flip_images=out_flip_images) if out else None
    t0 = time.perf_counter()
    args = {k: v for k, v in asdict(opts).items()}
    args.update(workers=workers, out=out)
    op = store.operation("rollout", args) if store is not None else _null()
    try:
        with op as rec:
            for att in iter_attempts(opts, workers):
                summary.attempts += 1
                summary.successes += att.success
                summary.steps += att.length
                if att.kept and att.episode is not None:
                    summary.kept += 1
                    if store is not None:
                        res = store.append_episode(att.episode)
                        if res.duplicate:
                            summary.duplicates += 1
                        else:
                            summary.added.append(int(res.id))
                    if writer is not None:
                        writer.add(att.episode, model_xml=att.model_xml)
                if on_attempt:
                    on_attempt(att)
            summary.seconds = time.perf_counter() - t0
            if opts.until_kept is not None:
                summary.reached_target = summary.kept >= opts.until_kept
            if writer is not None:
                writer.close()
            if rec is not None:
                rec.summary.update({k: v for k, v in summary.as_dict().items() if k != "added_ids"})
    except KeyboardInterrupt:
        # interrupted, not wrong: whole episodes appended so far stay; the file stays valid
        if writer is not None:
            writer.close()
        raise
    except BaseException:
        if store is not None and before is not None:
            store.rollback(before)
        if writer is not None:
            writer.abort()
        raise
    return summary


class _null:
    def __enter__(self) -> None:
        return None

    def __exit__(self, *exc: object) -> None:
        return None
