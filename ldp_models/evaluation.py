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
        self.image_key = _short(self.recipe.data.image_key)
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
        missing = [k for k in [self.image_key, *self.proprio_keys] if k not in obs]
        if missing:
            raise ConfigError(f"LDP policy: the env's observation lacks {missing} (has {sorted(obs)})")
        dev = self.policy.device
        img = torch.as_tensor(np.ascontiguousarray(obs[self.image_key]), device=dev).unsqueeze(0)
        z = self.policy.vae.latent_vector(img)  # type: ignore[union-attr]
        prop = [torch.as_tensor(np.asarray(obs[k], np.float32), device=dev).reshape(1, -1) for k in self.proprio_keys]
        return torch.cat([z, *prop], dim=1)[0]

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
        if plan is None:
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
        self.image_key = _short(self.recipe.data.image_key)
        self.proprio_keys = [_short(k) for k in self.recipe.data.proprio_keys]
        self._gen: torch.Generator | None = None

    def seed(self, seed: int) -> None:
        self._gen = torch.Generator(device=next(self.model.parameters()).device).manual_seed(seed)

    def reset(self) -> None:
        self.model.reset()

    @torch.no_grad()
    def act(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        prop = np.concatenate([np.asarray(obs[k], np.float32).reshape(-1) for k in self.proprio_keys])
        r = self.recipe.eval
        out = self.model.act({self.image_key: np.ascontiguousarray(obs[self.image_key]), "proprio": prop},
                             sampler=r.sampler, num_inference_steps=r.ddim_steps, generator=self._gen)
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

    def as_dict(self) -> dict[str, Any]:
        return {"env": self.env, "episodes": self.episodes, "successes": self.successes,
                "success_rate": round(self.success_rate, 4), "ci95": [round(x, 4) for x in self.ci95],
                "steps_to_success": self.steps_to_success, "seconds": round(self.seconds, 1),
                "written_to_store": self.written_to_store, "per_episode": self.per_episode}


def evaluate(
    run_dir: str | Path, *, env: str | None = None, episodes: int | None = None, horizon: int | None = None,
    seed: int | None = None, workers: int = 1, store: Any = None, keep: str = "failures",
    video_dir: str | Path | None = None, plan_dir: str | Path | None = None,
    on_attempt: Any = None,
) -> EvalResult:
    """Roll the run's policy out in its env; with ``store``, append the ``keep`` episodes."""
    import os
    import time

    import yaml

    from ldp_data.recipes import Recipe
    from ldp_data.sim.rollout import RolloutOptions, iter_attempts

    run = run_dir_of(run_dir)
    if not (run / "recipe.yaml").exists():
        raise ConfigError(f"{run}: not a training run directory (no recipe.yaml)")
    recipe = Recipe.model_validate(yaml.safe_load((run / "recipe.yaml").read_text()))
    env_name = env or recipe.eval.env
    if not env_name:
        raise ConfigError(f"{run}: the recipe names no eval.env; pass --env")
    camera = _short(recipe.data.image_key).removesuffix("_image")
    os.environ["LDP_DATA_PLAN_DIR"] = str(plan_dir) if plan_dir else ""
    opts = RolloutOptions(env=env_name, policy=f"run:{run.resolve()}", episodes=episodes or recipe.eval.episodes,
                          horizon=horizon or recipe.eval.horizon, seed=recipe.eval.seed if seed is None else seed,
                          keep="all" if video_dir else keep,  # type: ignore[arg-type]
                          cameras=[camera], image_size=recipe.data.image_size, success_optimal=False,
                          tags=("eval", f"run:{run.name}"))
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
                if video_dir:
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
                        seconds=time.perf_counter() - t0, written_to_store=written, per_episode=per)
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
