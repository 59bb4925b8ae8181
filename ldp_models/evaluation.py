"""Closed-loop evaluation of a trained run in simulation, and its failures back into the store.

A run directory (from ``ldp-data train``) becomes a rollout policy (``reset()``,
``act(obs) -> (k, A)``, the protocol of :mod:`ldp_data.sim.policy`) with :func:`policy_from_run`;
``ldp-data rollout --policy run:DIR`` and ``ldp-data eval DIR`` both use it. :func:`evaluate`
runs N episodes (optionally in parallel worker processes, one env and one policy copy each),
reports the success rate with a 95 % Wilson interval and the steps to success, writes failed
episodes into a store as suboptimal data when asked (the loop the paper's data came from),
and can save videos and decoded plan strips.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ldp_data.errors import ConfigError
from ldp_data.sim.policy import register_policy_scheme


def _short(key: str) -> str:
    return key.rsplit("/", 1)[-1]


class LDPRunPolicy:
    """An LDP run as a rollout policy: image → VAE latent, + proprio → plan → H_a actions."""

    def __init__(self, run_dir: str | Path, device: str = "cpu", plan_dir: str | Path | None = None) -> None:
        from ldp_models.training.pipeline import load_policy

        self.policy, self.recipe, self.stats = load_policy(run_dir, device=device)
        self.image_key = _short(self.recipe.data.image_key) if self.recipe.data.image_key else None
        self.proprio_keys = [_short(k) for k in self.recipe.data.proprio_keys]
        self.plan_dir = Path(plan_dir) if plan_dir else None
        self._episode = -1
        self._chunk = 0

    def seed(self, seed: int) -> None:
        self.policy.reset(seed=seed)
        self._episode = seed

    def reset(self) -> None:
        self._chunk = 0

    def _vector(self, obs: dict[str, np.ndarray]) -> torch.Tensor:
        return self._vectors([obs])[0]

    def _vectors(self, batch: list[dict[str, np.ndarray]]) -> torch.Tensor:
        """Raw observation vectors ``(B, D)``: VAE latent (image recipes) then the low-dim keys."""
        keys = ([self.image_key] if self.image_key else []) + self.proprio_keys
        for obs in batch:
            missing = [k for k in keys if k not in obs]
            if missing:
                raise ConfigError(f"LDP policy: the env's observation lacks {missing} (has {sorted(obs)})")
        dev = self.policy.device
        parts = []
        if self.image_key:
            img = torch.as_tensor(np.stack([np.ascontiguousarray(o[self.image_key]) for o in batch]), device=dev)
            parts.append(self.policy.vae.latent_vector(img))  # type: ignore[union-attr]
        for k in self.proprio_keys:
            parts.append(torch.as_tensor(np.stack([np.asarray(o[k], np.float32).reshape(-1) for o in batch]),
                                         device=dev))
        return torch.cat(parts, dim=1)

    @torch.no_grad()
    def act_batch(self, batch: list[dict[str, np.ndarray]]) -> np.ndarray:
        """Action chunks ``(B, H_a, A)`` for the observations of ``B`` envs at once."""
        return self.policy.act(self._vectors(batch)).cpu().numpy()

    @torch.no_grad()
    def act(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        actions = self.policy.act(self._vector(obs)).cpu().numpy()
        if self.plan_dir is not None and self._chunk < 4:
            self._save_plan_strip(obs)
        self._chunk += 1
        return actions

    def _save_plan_strip(self, obs: dict[str, np.ndarray]) -> None:
        """The current frame, then the plan's latents decoded by the VAE, as one PNG row."""
        from PIL import Image

        plan = self.policy.last_plan  # (1, H_p, D), normalised
        if plan is None or self.policy.vae is None or self.image_key is None:
            return
        lat_dim = self.policy.vae.config.latent_dim  # type: ignore[union-attr]
        lo = torch.as_tensor(self.stats.obs_min[:lat_dim], device=plan.device)
        hi = torch.as_tensor(self.stats.obs_max[:lat_dim], device=plan.device)
        z = (plan[0, :, :lat_dim] + 1) / 2 * (hi - lo) + lo
        imgs = self.policy.vae.decode_vector(z)  # type: ignore[union-attr]
        frames = ((imgs.clamp(-1, 1) + 1) * 127.5).byte().permute(0, 2, 3, 1).cpu().numpy()
        row = np.concatenate([np.asarray(obs[self.image_key]), *frames], axis=1)
        self.plan_dir.mkdir(parents=True, exist_ok=True)  # type: ignore[union-attr]
        Image.fromarray(row).save(self.plan_dir / f"plan_ep{self._episode:05d}_chunk{self._chunk:03d}.png")  # type: ignore[operator]


class DPRunPolicy:
    """A Diffusion Policy run as a rollout policy."""

    def __init__(self, run_dir: str | Path, device: str = "cpu") -> None:
        from ldp_models.training.pipeline import load_dp_policy

        self.model, self.recipe, self.stats = load_dp_policy(run_dir, device=device)
        self.image_key = _short(self.recipe.data.image_key) if self.recipe.data.image_key else None
        self.proprio_keys = [_short(k) for k in self.recipe.data.proprio_keys]
        self._gen: torch.Generator | None = None

    def seed(self, seed: int) -> None:
        self._gen = torch.Generator(device=next(self.model.parameters()).device).manual_seed(seed)

    def reset(self) -> None:
        self.model.reset()

    @torch.no_grad()
    def act(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        return self.act_batch([obs])[0]

    @torch.no_grad()
    def act_batch(self, batch: list[dict[str, np.ndarray]]) -> np.ndarray:
        """Action chunks ``(B, n_action_steps, A)`` for the observations of ``B`` envs at once."""
        dev = next(self.model.parameters()).device
        prop = torch.as_tensor(np.stack([np.concatenate([np.asarray(o[k], np.float32).reshape(-1)
                                                         for k in self.proprio_keys]) for o in batch]), device=dev)
        prop = self.model.normalizer.normalize("proprio", prop)
        image = None
        if self.image_key:
            image = torch.as_tensor(np.stack([np.ascontiguousarray(o[self.image_key]) for o in batch]), device=dev)
        r = self.recipe.eval
        c = self.model.config
        out = self.model.sample(image, prop, sampler=r.sampler, num_inference_steps=r.ddim_steps, eta=r.ddim_eta,
                                generator=self._gen)[:, : c.n_action_steps]
        out = self.model.normalizer.unnormalize(c.action_key, out)
        return out.cpu().numpy()


def run_dir_of(path: str | Path) -> Path:
    """A run directory, or a checkpoint inside one (``RUN/ldp/latest.pt``) → the run directory."""
    p = Path(path)
    return p.parent.parent if p.suffix == ".pt" else p


def policy_from_run(run_dir: str | Path, device: str = "cpu", plan_dir: str | Path | None = None) -> Any:
    run = run_dir_of(run_dir)
    if (run / "ldp" / "latest.pt").exists():
        return LDPRunPolicy(run, device=device, plan_dir=plan_dir)
    if (run / "dp" / "latest.pt").exists():
        return DPRunPolicy(run, device=device)
    raise ConfigError(f"{run}: not a training run directory (no ldp/latest.pt or dp/latest.pt)")


def run_policy(arg: str, spec: Any = None) -> Any:
    """The ``run:DIR`` policy scheme of ``--policy`` (registered with ldp_data.sim.policy)."""
    import os

    return policy_from_run(arg, plan_dir=os.environ.get("LDP_DATA_PLAN_DIR") or None)


register_policy_scheme("run", run_policy)


def wilson(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """95 % Wilson score interval of a success rate."""
    if n == 0:
        return (0.0, 1.0)
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return (max(0.0, centre - half), min(1.0, centre + half))


@dataclass
class EvalResult:
    env: str
    episodes: int
    successes: int
    success_rate: float
    ci95: tuple[float, float]
    steps_to_success: float | None
    seconds: float
    written_to_store: int = 0
    per_episode: list[dict[str, Any]] = field(default_factory=list)
    training_seeds: list[int] = field(default_factory=list)
    """Eval seeds that a rollout in the run's store was recorded from: not held-out episodes."""

    def as_dict(self) -> dict[str, Any]:
        return {"env": self.env, "episodes": self.episodes, "successes": self.successes,
                "success_rate": round(self.success_rate, 4), "ci95": [round(x, 4) for x in self.ci95],
                "steps_to_success": self.steps_to_success, "seconds": round(self.seconds, 1),
                "written_to_store": self.written_to_store, "per_episode": self.per_episode,
                "training_seeds": self.training_seeds}


def stored_rollout_seeds(store_path: str | Path, env_name: str, seeds: Any) -> list[int]:
    """Those of ``seeds`` that a rollout episode of ``env_name`` in the store was recorded from
    (its initial state): evaluating on them is not evaluating on held-out episodes. A store
    that does not exist holds none."""
    from ldp_data.store import Store

    wanted = set(seeds)
    if not Path(store_path).exists():
        return []
    clash = set()
    with Store.open(store_path) as st:
        for r in st.episodes("source=rollout"):
            attrs = st.episode_attrs(r.id)
            seed = attrs.get("seed")
            if isinstance(seed, int) and seed in wanted and (attrs.get("env_args") or {}).get("env_name") == env_name:
                clash.add(seed)
    return sorted(clash)


def evaluate(
    run_dir: str | Path, *, env: str | None = None, episodes: int | None = None, horizon: int | None = None,
    seed: int | None = None, workers: int = 1, store: Any = None, keep: str = "failures",
    video_dir: str | Path | None = None, plan_dir: str | Path | None = None,
    on_attempt: Any = None,
) -> EvalResult:
    """Roll the run's policy out in its env; with ``store``, append the ``keep`` episodes."""
    import os
    import time

    from ldp_data.sim.rollout import RolloutOptions, iter_attempts
    from ldp_models.training.pipeline import read_run_recipe

    run = run_dir_of(run_dir)
    recipe = read_run_recipe(run)
    env_name = env or recipe.eval.env
    if not env_name:
        raise ConfigError(f"{run}: the recipe names no eval.env; pass --env")
    camera = _short(recipe.data.image_key).removesuffix("_image") if recipe.data.image_key else None
    os.environ["LDP_DATA_PLAN_DIR"] = str(plan_dir) if plan_dir else ""
    opts = RolloutOptions(env=env_name, policy=f"run:{run.resolve()}", episodes=episodes or recipe.eval.episodes,
                          horizon=horizon or recipe.eval.horizon, seed=recipe.eval.seed if seed is None else seed,
                          keep="all" if video_dir else keep,  # type: ignore[arg-type]
                          cameras=[camera] if camera else [], image_size=recipe.data.image_size, success_optimal=False,
                          tags=("eval", f"run:{run.name}"))
    # before any rollout: the failures this eval may write back into that store are not training seeds
    seen = stored_rollout_seeds(recipe.store, env_name, range(opts.seed, opts.seed + opts.episodes))
    t0 = time.perf_counter()
    per: list[dict[str, Any]] = []
    written = 0
    before = store.snapshot() if store is not None else None
    try:
        op = store.operation("eval", {"run": str(run), "env": env_name, "episodes": opts.episodes}) if store else None
        ctx = op if op is not None else _Null()
        with ctx as rec:
            for att in iter_attempts(opts, workers):
                per.append({"seed": att.seed, "success": bool(att.success), "steps": att.length})
                if on_attempt:
                    on_attempt(att)
                ep = att.episode
                if ep is None:
                    continue
                if video_dir and camera:
                    _save_video(Path(video_dir), att.seed, att.success, ep.streams[f"obs/{camera}_image"])
                if store is not None and (keep == "all" or (keep == "failures") != att.success):
                    ep.optimal = False if not att.success else ep.optimal
                    res = store.append_episode(ep)
                    written += 0 if res.duplicate else 1
            if rec is not None:
                rec.summary.update({"episodes": len(per), "successes": sum(p["success"] for p in per),
                                    "written": written})
    except BaseException:
        if store is not None and before is not None:
            store.rollback(before)
        raise
    n = len(per)
    succ = sum(p["success"] for p in per)
    steps = [p["steps"] for p in per if p["success"]]
    result = EvalResult(env=env_name, episodes=n, successes=succ, success_rate=succ / n if n else 0.0,
                        ci95=wilson(succ, n), steps_to_success=float(np.mean(steps)) if steps else None,
                        seconds=time.perf_counter() - t0, written_to_store=written, per_episode=per,
                        training_seeds=seen)
    (run / "eval").mkdir(exist_ok=True)
    (run / "eval" / f"{env_name}_seed{opts.seed}_n{n}.json").write_text(json.dumps(result.as_dict(), indent=1))
    return result


class _Null:
    def __enter__(self) -> None:
        return None

    def __exit__(self, *exc: object) -> None:
        return None


def _save_video(directory: Path, seed: int, success: bool, frames: np.ndarray) -> None:
    import imageio.v2 as imageio

    directory.mkdir(parents=True, exist_ok=True)
    name = directory / f"seed{seed:05d}_{'success' if success else 'failure'}.gif"
    imageio.mimsave(name, list(frames), duration=0.05)


# -- batched (lockstep) evaluation --------------------------------------------------------------

@dataclass
class SamplerChoice:
    """How a policy samples at eval time: ``ddpm`` (every training step) or ``ddim`` with
    ``steps`` and noise ``eta`` (0: deterministic; 1: DDPM-like noise at DDIM cost)."""

    sampler: str = "ddim"
    steps: int = 10
    eta: float = 0.0

    @property
    def label(self) -> str:
        return "ddpm100" if self.sampler == "ddpm" else f"ddim{self.steps}-eta{self.eta:g}"


def apply_sampler(run_policy: Any, choice: SamplerChoice) -> None:
    """Switch a loaded run policy (LDP or DP) to ``choice``."""
    if choice.sampler not in ("ddpm", "ddim"):
        raise ConfigError(f"sampler: expected ddpm or ddim, got '{choice.sampler}'")
    if isinstance(run_policy, LDPRunPolicy):
        c = run_policy.policy.config
        c.planner_sampler = c.idm_sampler = choice.sampler
        c.planner_steps = c.idm_steps = choice.steps
        c.planner_eta = c.idm_eta = choice.eta
    elif isinstance(run_policy, DPRunPolicy):
        run_policy.recipe.eval.sampler = choice.sampler  # type: ignore[assignment]
        run_policy.recipe.eval.ddim_steps = choice.steps
        run_policy.recipe.eval.ddim_eta = choice.eta
    else:
        raise ConfigError(f"apply_sampler: not a run policy: {type(run_policy).__name__}")


_ENV_POOL: dict[str, list[Any]] = {}


def _env_pool(env_name: str, cameras: list[str], image_size: int, n: int) -> tuple[Any, list[Any]]:
    """``n`` live envs of one spec, built once per process and reused (building costs seconds)."""
    from ldp_data.sim.env import build_env, env_spec
    from ldp_data.sim.rollout import MODEL_SEED

    spec = env_spec(env_name, cameras, image_size)
    key = f"{spec.env_name}|{env_name.partition(':')[2]}|{','.join(cameras)}|{image_size}"  # ':' = ALOHA options
    pool = _ENV_POOL.setdefault(key, [])
    while len(pool) < n:
        pool.append(build_env(spec, seed=MODEL_SEED))  # robosuite's SimEnv, or the ALOHA env by name
    return spec, pool[:n]


def close_env_pool() -> None:
    for pool in _ENV_POOL.values():
        for env in pool:
            env.close()
    _ENV_POOL.clear()


def evaluate_batched(
    run_dir: str | Path, *, seeds: list[int], env: str | None = None, horizon: int | None = None,
    sampler: SamplerChoice | None = None, parallel: int = 25, sample_seed: int = 0, store: Any = None,
    keep: str = "failures", on_episode: Any = None,
) -> EvalResult:
    """Evaluate a run on the episodes ``seeds`` (env reset with each seed) with ``parallel`` envs
    stepped in lockstep and ONE batched policy call per action chunk for all of them.

    Same protocol as :func:`evaluate` (stop at the first successful step or the horizon; success
    = any successful step), so the figures compare; the policy's sampling noise comes from one
    generator seeded with ``sample_seed``, so a rerun gives the same result. With ``store`` the
    ``keep`` episodes are appended (failures as suboptimal data).
    """
    import time

    from ldp_data.sim.policy import check_chunk
    from ldp_data.sim.rollout import RolloutOptions, _episode
    from ldp_models.training.pipeline import read_run_recipe

    run = run_dir_of(run_dir)
    if not seeds:
        raise ConfigError("evaluate: no episode seeds")
    if keep not in ("failures", "successes", "all"):
        raise ConfigError(f"--keep: expected failures, successes or all, got '{keep}'")
    recipe = read_run_recipe(run)
    env_name = env or recipe.eval.env
    if not env_name:
        raise ConfigError(f"{run}: the recipe names no eval.env; pass --env")
    horizon = horizon or recipe.eval.horizon
    camera = _short(recipe.data.image_key).removesuffix("_image") if recipe.data.image_key else None
    cameras = [camera] if camera else []
    policy = policy_from_run(run)
    choice = sampler or SamplerChoice(recipe.eval.sampler, recipe.eval.ddim_steps, recipe.eval.ddim_eta)
    apply_sampler(policy, choice)
    policy.seed(sample_seed)  # one sampling generator for the whole batched run
    spec, envs = _env_pool(env_name, cameras, recipe.data.image_size, min(parallel, len(seeds)))
    opts = RolloutOptions(env=env_name, policy=f"run:{run.name}", episodes=len(seeds), horizon=horizon,
                          keep=keep, cameras=cameras, image_size=recipe.data.image_size,  # type: ignore[arg-type]
                          success_optimal=False, tags=("eval", f"run:{run.name}", f"sampler:{choice.label}"))
    record = store is not None
    seen = stored_rollout_seeds(recipe.store, spec.env_name, seeds)  # before any rollout (see evaluate)
    t0 = time.perf_counter()
    todo = list(enumerate(seeds))[::-1]
    slots: list[dict[str, Any] | None] = [None] * len(envs)
    results: dict[int, dict[str, Any]] = {}
    written = 0
    before = store.snapshot() if store is not None else None

    def start(k: int) -> None:
        if not todo:
            slots[k] = None
            return
        index, seed = todo.pop()
        e = envs[k]
        obs = e.reset(seed=seed)
        slot: dict[str, Any] = {"index": index, "seed": seed, "obs": obs, "t": 0, "success": [e.success()]}
        if record:
            slot.update(rows=[obs], states=[e.get_state()], actions=[], rewards=[])
        slots[k] = slot

    op = (store.operation("eval", {"run": run.name, "env": env_name, "episodes": len(seeds), "sampler": choice.label})
          if store is not None else _Null())
    try:
        with op as rec:
            for k in range(len(envs)):
                start(k)
            while any(s is not None for s in slots):
                live = [k for k, s in enumerate(slots) if s is not None]
                chunks = policy.act_batch([slots[k]["obs"] for k in live])  # type: ignore[index]
                for k, chunk in zip(live, chunks, strict=True):
                    s, e = slots[k], envs[k]
                    assert s is not None
                    done = False
                    for a in check_chunk(chunk, e.action_dim, opts.policy, s["index"], s["t"]):
                        obs, r, ok = e.step(a)
                        s["obs"] = obs
                        s["success"].append(ok)
                        s["t"] += 1
                        if record:
                            s["actions"].append(a)
                            s["rewards"].append(r)
                            s["rows"].append(obs)
                            s["states"].append(e.get_state())
                        if ok or s["t"] >= horizon:
                            done = True
                            break
                    if not done:
                        continue
                    success = bool(any(s["success"]))
                    results[s["index"]] = {"seed": s["seed"], "success": success, "steps": s["t"]}
                    if on_episode:
                        on_episode(results[s["index"]])
                    if record and (keep == "all" or (keep == "failures") != success):
                        ep = _episode(opts, spec, s["index"], s["seed"], s["rows"], s["states"], s["actions"],
                                      s["rewards"], s["success"], e)
                        ep.optimal = False if not success else None
                        res = store.append_episode(ep)
                        written += 0 if res.duplicate else 1
                    start(k)
            if rec is not None:
                rec.summary.update({"episodes": len(results), "successes": sum(r["success"] for r in results.values()),
                                    "written": written})
    except BaseException:
        if store is not None and before is not None:
            store.rollback(before)
        raise
    per = [results[i] for i in range(len(seeds))]
    n = len(per)
    succ = sum(p["success"] for p in per)
    steps = [p["steps"] for p in per if p["success"]]
    return EvalResult(env=spec.env_name, episodes=n, successes=succ, success_rate=succ / n,
                      ci95=wilson(succ, n), steps_to_success=float(np.mean(steps)) if steps else None,
                      seconds=time.perf_counter() - t0, written_to_store=written, per_episode=per,
                      training_seeds=seen)
