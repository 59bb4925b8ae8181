"""``ldp-data train RECIPE``: VAE → latents in the store → planner + IDM, in one run directory.

Stages (each resumable from its own checkpoints; rerunning a finished run does nothing):

1. **VAE** on every image the recipe's VAE selection holds (:class:`~ldp_data.samplers.FrameSampler`).
2. **Latents**: every frame of every selected episode is encoded once (posterior mean) into the
   derived stream ``latent/<camera>`` of the store, tagged with the VAE checkpoint's hash; a
   later run with the same VAE reuses it, a different VAE re-encodes.
3. **Normalisation** statistics from the training episodes of the planner (observations) and
   the IDM (actions) — never the validation part — saved as ``stats.json`` and in the checkpoint.
4. **Planner + IDM** trained jointly (one loss, as the original), the planner on its windows and
   the IDM on its own transitions with the recipe's optimal:suboptimal quota per batch.
5. **Held-out metrics** (``metrics.json``): VAE reconstruction MSE, planner forecast MSE and IDM
   action MSE on the validation episodes' expert data (normalised units).

The run directory holds ``recipe.yaml`` (resolved), ``selection.json`` (counts and ids),
``stats.json``, ``timings.json``, ``metrics.json``, ``vae/`` and ``ldp/`` (checkpoints, CSV logs).
Under ``torchrun`` every rank trains (samplers shard by rank); rank 0 alone writes to the store.
"""

from __future__ import annotations

import hashlib
import json
import time
import warnings
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
import yaml

from ldp_data.errors import ConfigError
from ldp_data.recipes import Recipe, ResolvedData, resolve
from ldp_data.samplers import (
    ChunkSampler,
    FrameSampler,
    ObsLayout,
    Stats,
    TransitionSampler,
    WindowSampler,
    compute_stats,
)
from ldp_data.store import Store
from ldp_models.dp_baseline import DiffusionPolicy, DPConfig
from ldp_models.idm import IDMConfig, InverseDynamics
from ldp_models.normalizer import Normalizer
from ldp_models.planner import LatentPlanner, PlannerConfig
from ldp_models.policy import LDPPolicy, LDPPolicyConfig
from ldp_models.training.loop import TrainConfig, load_checkpoint, pick_device
from ldp_models.training.loop import train as train_loop
from ldp_models.vae import VAE, VAEConfig

ProgressFn = Callable[[str, int, int], None]  # (stage, step, total)


def latent_key_for(image_key: str) -> str:
    return "latent/" + image_key.rsplit("/", 1)[-1].removesuffix("_image")


def _rank() -> int:
    return dist.get_rank() if dist.is_available() and dist.is_initialized() else 0


def _barrier() -> None:
    if dist.is_available() and dist.is_initialized():
        dist.barrier()


def weights_digest(model: torch.nn.Module) -> str:
    """A hash of the weights alone (not the run's paths or optimiser), so two runs that trained
    the same VAE on the same data share its latents."""
    h = hashlib.sha256()
    for name, t in sorted(model.state_dict().items()):
        h.update(name.encode())
        h.update(t.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()[:16]


def build_vae_config(recipe: Recipe) -> VAEConfig:
    over: dict[str, Any] = {"image_size": recipe.data.image_size}
    if recipe.model.vae_beta is not None:
        over["beta"] = recipe.model.vae_beta
    if recipe.model.vae_channels:
        over["block_out_channels"] = recipe.model.vae_channels
    if recipe.model.vae_norm_groups:
        over["norm_num_groups"] = recipe.model.vae_norm_groups
    return VAEConfig.preset(recipe.model.size, **over)


def build_models(recipe: Recipe, obs_dim: int, action_dim: int) -> tuple[LatentPlanner, InverseDynamics]:
    p_over: dict[str, Any] = {"obs_dim": obs_dim, "horizon": recipe.horizons.window - 1}
    if recipe.model.planner_down_dims:
        p_over["down_dims"] = recipe.model.planner_down_dims
    i_over: dict[str, Any] = {"obs_dim": obs_dim, "action_dim": action_dim}
    if recipe.model.idm_blocks:
        i_over["n_blocks"] = recipe.model.idm_blocks
    if recipe.model.idm_hidden_dim:
        i_over["hidden_dim"] = recipe.model.idm_hidden_dim
    if recipe.model.planner_step_embed_dim:
        p_over["diffusion_step_embed_dim"] = recipe.model.planner_step_embed_dim
    if recipe.model.planner_full_res_skip:
        p_over["full_res_skip"] = True
    if recipe.model.planner_input_skip:
        p_over["input_skip"] = True
    if recipe.model.planner_residual:
        p_over["residual"] = True
    preset = recipe.model.size
    planner = LatentPlanner(PlannerConfig.preset(preset, **p_over))
    width = planner.config.down_dims[0]
    if width < 2 * obs_dim and not planner.config.input_skip:
        warnings.warn(f"recipe {recipe.name}: the planner U-Net's top level has {width} channels for {obs_dim} "
                      "observation values (< 2 per value): it copies its noisy input poorly, and epsilon "
                      "prediction needs that copy at high noise; set model.planner_input_skip: true or widen "
                      "model.planner_down_dims (docs/training.md)", stacklevel=2)
    return planner, InverseDynamics(IDMConfig.preset(preset, **i_over))


def make_normalizer(stats: Stats) -> Normalizer:
    return (Normalizer().set("obs", "minmax", torch.from_numpy(stats.obs_min), torch.from_numpy(stats.obs_max))
            .set("action", "minmax", torch.from_numpy(stats.action_min), torch.from_numpy(stats.action_max)))


class _Joint(torch.nn.Module):
    """Planner + IDM as one module for the shared training loop (one loss, as the original)."""

    def __init__(self, policy: LDPPolicy) -> None:
        super().__init__()
        self.planner = policy.planner
        self.idm = policy.idm
        self._policy = policy

    def compute_loss(self, batch: dict[str, dict[str, torch.Tensor]]) -> tuple[torch.Tensor, dict[str, float]]:
        return self._policy.compute_loss(batch)


@dataclass
class RunResult:
    run_dir: Path
    counts: dict[str, int]
    timings: dict[str, float] = field(default_factory=dict)
    metrics: dict[str, float] = field(default_factory=dict)


def _stream(make: Callable[[int], Iterator[Any]], stage: str, total: int, progress: ProgressFn | None
            ) -> Callable[[int], Iterator[Any]]:
    def gen(start: int) -> Iterator[Any]:
        step = start
        for b in make(start):
            step += 1
            if progress:
                progress(stage, min(step, total), total)
            yield b
    return gen


def encode_latents(recipe: Recipe, store_path: str, vae: VAE, digest: str, episodes: list[int],
                   progress: ProgressFn | None = None, batch: int = 256) -> str:
    """Encode every frame of ``episodes`` into ``latent/<camera>`` unless the store already holds
    it from this very VAE; returns the stream name."""
    key = latent_key_for(recipe.data.image_key)
    with Store.open(store_path) as st:
        spec = st.stream_specs.get(key)
        fresh = (spec is not None and (spec.derived_from or {}).get("vae_checkpoint") == digest
                 and (spec.derived_from or {}).get("image_key") == recipe.data.image_key
                 and all(np.isfinite(st.read_frame(key, st.episode(i).start)).all() for i in episodes))
    if fresh:
        return key
    vae.eval()
    device = next(vae.parameters()).device
    with Store.open(store_path, mode="a", command="train: encode latents") as st:
        recs = [st.episode(i) for i in sorted(set(episodes))]
        total = sum(r.length for r in recs)
        done = 0

        def blocks() -> Iterator[tuple[int, np.ndarray]]:
            nonlocal done
            for r in recs:
                frames = st.read_episode(r.id, streams=[recipe.data.image_key])[recipe.data.image_key]
                out = []
                for lo in range(0, len(frames), batch):
                    x = torch.from_numpy(frames[lo : lo + batch]).to(device)
                    out.append(vae.latent_vector(x).float().cpu().numpy())
                done += r.length
                if progress:
                    progress("latents", done, total)
                yield r.start, np.concatenate(out)

        with st.operation("train: encode latents", {"recipe": recipe.name, "vae_checkpoint": digest}) as op:
            st.write_derived_stream(key, [vae.config.latent_dim], "float32",
                                    {"vae_checkpoint": digest, "image_key": recipe.data.image_key,
                                     "kind": "vae posterior mean"}, blocks())
            op.summary["frames"] = total
    return key


@torch.no_grad()
def heldout_metrics(recipe: Recipe, store_path: str, vae: VAE | None, policy: LDPPolicy, layout: ObsLayout,
                    stats: Stats, data: ResolvedData, seed: int = 0, n: int = 256) -> dict[str, float]:
    """MSEs on the validation episodes (or, with none, on training expert data, marked as such).

    ``planner_repeat_mse`` is the "repeat the current state" baseline on the same windows: a
    planner whose ``planner_forecast_mse`` is not below it has not learned to forecast."""
    out: dict[str, float] = {}
    with Store.open(store_path) as st:
        val_expert = [i for i in data.val if st.episode(i).optimal is True]
    eval_eps = val_expert or data.idm_optimal
    out["heldout"] = float(bool(val_expert))
    rng = np.random.default_rng(seed)
    device = policy.device
    if vae is not None and recipe.data.image_key is not None:
        frames = FrameSampler(store_path, eval_eps, recipe.data.image_key, batch_size=min(n, 128), seed=seed).sample(rng)
        x = frames["image"].to(device)
        mean, _ = vae.encode(x)
        out["vae_recon_mse"] = float(torch.mean((vae.decode(mean) - x) ** 2))
    w = WindowSampler(store_path, eval_eps, layout, stats, recipe.horizons.window, batch_size=n, seed=seed).sample(rng)
    gen = torch.Generator(device=device).manual_seed(seed)
    ev = recipe.eval  # the sampler the policy is evaluated with
    plan = policy.planner.sample(w["obs"].to(device), sampler=ev.sampler, num_inference_steps=ev.ddim_steps,
                                 eta=ev.ddim_eta, generator=gen)
    valid = (~w["pad_mask"]).to(device).unsqueeze(-1).float()
    future = w["future"].to(device)
    err = ((plan - future) ** 2 * valid).sum() / (valid.sum() * plan.shape[-1])
    out["planner_forecast_mse"] = float(err)
    repeat = w["obs"].to(device).unsqueeze(1).expand_as(future)
    out["planner_repeat_mse"] = float(((repeat - future) ** 2 * valid).sum() / (valid.sum() * plan.shape[-1]))
    first = valid[:, 0].squeeze(-1) > 0  # the first planned step alone (what H_a = 1 would execute)
    out["planner_first_step_mse"] = float(((plan[:, 0] - future[:, 0]) ** 2).mean(-1)[first].mean()) if first.any() else float("nan")
    if out["planner_forecast_mse"] >= out["planner_repeat_mse"]:
        warnings.warn(f"recipe {recipe.name}: the planner's held-out forecast MSE {out['planner_forecast_mse']:.4f} is "
                      f"not below the repeat-the-current-state baseline {out['planner_repeat_mse']:.4f}: it has "
                      "not learned to forecast (more steps, a different lr, or see docs/training.md)", stacklevel=2)
    tr = TransitionSampler(store_path, eval_eps, [], layout, stats, batch_size=n, optimal_fraction=1.0,
                           seed=seed).sample(rng)
    act = policy.idm.sample(tr["s"].to(device), tr["s_next"].to(device), sampler=ev.sampler,
                            num_inference_steps=ev.ddim_steps, eta=ev.ddim_eta, generator=gen)
    out["idm_action_mse"] = float(torch.mean((act - tr["action"].to(device)) ** 2))
    return out


def train(recipe: Recipe, run_dir: str | Path, *, progress: ProgressFn | None = None,
          device: str = "auto") -> RunResult:
    """Run every stage of ``recipe``; resumable: rerun with the same ``run_dir`` to continue.

    A state-space recipe (``data.image_key: null``) has no VAE stage: the planner diffuses the
    normalised low-dim observation vectors and the IDM maps pairs of them to actions."""
    if recipe.method == "dp":
        return train_dp(recipe, run_dir, progress=progress, device=device)
    run = Path(run_dir)
    master = _rank() == 0
    state_space = recipe.data.image_key is None
    with Store.open(recipe.store) as st:
        data = resolve(recipe, st)
        layout = ObsLayout(latent_key=None if state_space else latent_key_for(recipe.data.image_key),
                           proprio_keys=list(recipe.data.proprio_keys))
        action_dim = st.stream_specs["action"].shape[0]
    if master:
        run.mkdir(parents=True, exist_ok=True)
        (run / "recipe.yaml").write_text(yaml.safe_dump(recipe.model_dump(mode="json"), sort_keys=False))
        (run / "selection.json").write_text(json.dumps({"counts": data.counts(), "ids": data.__dict__}, indent=1))
    timings: dict[str, float] = {}
    tr = recipe.train
    dev = pick_device(device)

    vae: VAE | None = None
    if not state_space:
        # 1. VAE
        t0 = time.perf_counter()
        torch.manual_seed(tr.seed)  # the same recipe seed gives the same initial weights
        vae = VAE(build_vae_config(recipe))
        frames = FrameSampler(recipe.store, data.vae, recipe.data.image_key, tr.vae_batch_size, seed=tr.seed)

        def vae_batches(start: int) -> Iterator[Any]:
            frames.seed = tr.seed * 1000 + start
            return iter(frames)

        vae_cfg = TrainConfig(out_dir=str(run / "vae"), max_steps=tr.vae_steps, lr=tr.lr,
                              warmup_steps=min(tr.warmup_steps, tr.vae_steps // 10),
                              log_every=tr.log_every, checkpoint_every=tr.checkpoint_every, eval_every=0,
                              seed=tr.seed, device=device, keep_checkpoints=False)
        train_loop(vae, _stream(vae_batches, "vae", tr.vae_steps, progress), vae_cfg)
        timings["vae_s"] = time.perf_counter() - t0
        vae_ck = run / "vae" / "latest.pt"
        _barrier()
        vae.load_state_dict(load_checkpoint(vae_ck, dev)["model"])
        vae.to(dev)
        digest = weights_digest(vae)

        # 2. latents
        t0 = time.perf_counter()
        needed = sorted(set(data.vae) | set(data.planner) | set(data.idm_optimal) | set(data.idm_suboptimal)
                        | set(data.val))
        if master:
            encode_latents(recipe, recipe.store, vae, digest, needed, progress)
        _barrier()
        timings["latents_s"] = time.perf_counter() - t0

    # 3. normalisation from training episodes only
    with Store.open(recipe.store) as st:
        stats = compute_stats(st, layout, data.planner, data.idm_optimal + data.idm_suboptimal,
                              widen=recipe.normalization.widen, latent_bound=recipe.normalization.latent_bound,
                              action_mode=recipe.normalization.action,
                              latent_per_dim=recipe.normalization.latent == "per_dim")
        obs_dim = sum(d for _, d in layout.dims(st))
    if master:
        (run / "stats.json").write_text(json.dumps(stats.to_json(), indent=1))

    # 4. planner + IDM
    t0 = time.perf_counter()
    torch.manual_seed(tr.seed + 1)
    planner, idm = build_models(recipe, obs_dim, action_dim)
    policy = LDPPolicy(planner, idm, vae=vae, normalizer=make_normalizer(stats),
                       config=LDPPolicyConfig(action_horizon=recipe.horizons.action,
                                              obs_keys=["obs"], latent_key="obs", planner_sampler="ddim",
                                              idm_sampler="ddim", seed=tr.seed))
    windows = WindowSampler(recipe.store, data.planner, layout, stats, recipe.horizons.window, tr.batch_size, seed=tr.seed)
    trans = TransitionSampler(recipe.store, data.idm_optimal, data.idm_suboptimal, layout, stats, tr.idm_batch_size,
                              optimal_fraction=recipe.idm.optimal_fraction, mix=recipe.idm.mix, seed=tr.seed)

    def joint_batches(start: int) -> Iterator[Any]:
        rng = np.random.default_rng([tr.seed, start, _rank()])
        while True:
            yield {"planner": windows.sample(rng), "idm": trans.sample(rng)}

    ldp_cfg = TrainConfig(out_dir=str(run / "ldp"), max_steps=tr.steps, lr=tr.lr, warmup_steps=min(tr.warmup_steps, tr.steps // 10),
                          log_every=tr.log_every, checkpoint_every=tr.checkpoint_every, eval_every=0, seed=tr.seed,
                          device=device, keep_checkpoints=False)
    joint = _Joint(policy)
    res = train_loop(joint, _stream(joint_batches, "planner+idm", tr.steps, progress), ldp_cfg)
    _barrier()
    joint.load_state_dict(load_checkpoint(run / "ldp" / "latest.pt", dev)["model"])
    timings["planner_idm_s"] = time.perf_counter() - t0

    # 5. held-out metrics
    metrics: dict[str, float] = {}
    if master:
        policy.to(dev)
        metrics = heldout_metrics(recipe, recipe.store, vae, policy, layout, stats, data, seed=tr.seed)
        metrics["final_loss"] = float(np.mean(res.losses[-10:])) if res.losses else float("nan")
        (run / "metrics.json").write_text(json.dumps(metrics, indent=1))
        prev = json.loads((run / "timings.json").read_text()) if (run / "timings.json").exists() else {}
        (run / "timings.json").write_text(json.dumps({**prev, **{k: v for k, v in timings.items() if v > 0.5 or k not in prev}}, indent=1))
    return RunResult(run_dir=run, counts=data.counts(), timings=timings, metrics=metrics)


def read_run_recipe(run_dir: str | Path) -> Recipe:
    """The resolved recipe a run directory was trained from."""
    f = Path(run_dir) / "recipe.yaml"
    if not f.exists():
        raise ConfigError(f"{run_dir}: not a training run directory (no recipe.yaml)")
    return Recipe.model_validate(yaml.safe_load(f.read_text()))


def load_policy(run_dir: str | Path, device: str = "auto") -> tuple[LDPPolicy, Recipe, Stats]:
    """The trained LDP policy of a run directory (VAE, planner, IDM, normalisation)."""
    run = Path(run_dir)
    recipe = read_run_recipe(run)
    needed = ("stats.json", "ldp/latest.pt") + (() if recipe.data.image_key is None else ("vae/latest.pt",))
    for f in needed:
        if not (run / f).exists():
            raise ConfigError(f"{run}: not a finished training run ({f} is missing)")
    stats = Stats.from_json(json.loads((run / "stats.json").read_text()))
    dev = pick_device(device)
    vae: VAE | None = None
    if recipe.data.image_key is not None:
        vae = VAE(build_vae_config(recipe))
        vae.load_state_dict(load_checkpoint(run / "vae" / "latest.pt", dev)["model"])
    obs_dim = len(stats.obs_min)
    planner, idm = build_models(recipe, obs_dim, len(stats.action_min))
    policy = LDPPolicy(planner, idm, vae=vae, normalizer=make_normalizer(stats),
                       config=LDPPolicyConfig(action_horizon=recipe.horizons.action, obs_keys=["obs"],
                                              latent_key="obs", planner_sampler=recipe.eval.sampler,
                                              idm_sampler=recipe.eval.sampler, planner_steps=recipe.eval.ddim_steps,
                                              idm_steps=recipe.eval.ddim_steps, planner_eta=recipe.eval.ddim_eta,
                                              idm_eta=recipe.eval.ddim_eta, seed=recipe.eval.seed))
    _Joint(policy).load_state_dict(load_checkpoint(run / "ldp" / "latest.pt", dev)["model"])
    return policy.to(dev).eval(), recipe, stats


def _short(key: str) -> str:
    return key.rsplit("/", 1)[-1]


def dp_config(recipe: Recipe, proprio_dim: int, action_dim: int) -> DPConfig:
    return DPConfig.preset(
        recipe.model.size, action_dim=action_dim, proprio_dim=proprio_dim, image_size=recipe.data.image_size,
        horizon=recipe.horizons.window - 1, n_action_steps=recipe.horizons.action,
        image_key=_short(recipe.data.image_key) if recipe.data.image_key else None, proprio_keys=["proprio"],
        full_res_skip=recipe.model.planner_full_res_skip)


def dp_normalizer(stats: Stats) -> Normalizer:
    return (Normalizer().set("proprio", "minmax", torch.from_numpy(stats.obs_min), torch.from_numpy(stats.obs_max))
            .set("action", "minmax", torch.from_numpy(stats.action_min), torch.from_numpy(stats.action_max)))


def train_dp(recipe: Recipe, run_dir: str | Path, *, progress: ProgressFn | None = None,
             device: str = "auto") -> RunResult:
    """The Diffusion Policy baseline on the recipe's IDM selection (action-labelled episodes):
    image + proprio at t -> the next ``window - 1`` actions. Also makes the paper's
    under-trained-BC failure data (train for ~1,000 steps, then ``ldp-data eval --keep failures``)."""
    run = Path(run_dir)
    master = _rank() == 0
    with Store.open(recipe.store) as st:
        data = resolve(recipe, st)
        action_dim = st.stream_specs["action"].shape[0]
        layout = ObsLayout(latent_key=None, proprio_keys=list(recipe.data.proprio_keys))
        episodes = data.idm_optimal + (data.idm_suboptimal if recipe.idm.optimal_fraction < 1 else [])
        stats = compute_stats(st, layout, episodes, episodes, widen=recipe.normalization.widen,
                              action_mode=recipe.normalization.action)
        proprio_dim = sum(d for _, d in layout.dims(st))
    if master:
        run.mkdir(parents=True, exist_ok=True)
        (run / "recipe.yaml").write_text(yaml.safe_dump(recipe.model_dump(mode="json"), sort_keys=False))
        (run / "selection.json").write_text(json.dumps({"counts": {"dp": len(episodes), "val": len(data.val)},
                                                         "ids": {"dp": episodes, "val": data.val}}, indent=1))
        (run / "stats.json").write_text(json.dumps(stats.to_json(), indent=1))
    tr = recipe.train
    torch.manual_seed(tr.seed)
    model = DiffusionPolicy(dp_config(recipe, proprio_dim, action_dim), normalizer=dp_normalizer(stats))
    chunks = ChunkSampler(recipe.store, episodes, recipe.data.image_key, layout, stats, recipe.horizons.window - 1,
                          tr.batch_size, seed=tr.seed)

    def batches(start: int) -> Iterator[Any]:
        rng = np.random.default_rng([tr.seed, start, _rank()])
        while True:
            yield chunks.sample(rng)

    cfg = TrainConfig(out_dir=str(run / "dp"), max_steps=tr.steps, lr=tr.lr,
                      warmup_steps=min(tr.warmup_steps, tr.steps // 10), log_every=tr.log_every,
                      checkpoint_every=tr.checkpoint_every, eval_every=0, seed=tr.seed, device=device,
                      keep_checkpoints=False)
    t0 = time.perf_counter()
    res = train_loop(model, _stream(batches, "dp", tr.steps, progress), cfg)
    timings = {"dp_s": time.perf_counter() - t0}
    metrics = {"final_loss": float(np.mean(res.losses[-10:])) if res.losses else float("nan")}
    if master:
        (run / "metrics.json").write_text(json.dumps(metrics, indent=1))
        (run / "timings.json").write_text(json.dumps(timings, indent=1))
    _barrier()
    return RunResult(run_dir=run, counts={"dp": len(episodes), "val": len(data.val)}, timings=timings, metrics=metrics)


def load_dp_policy(run_dir: str | Path, device: str = "auto") -> tuple[DiffusionPolicy, Recipe, Stats]:
    run = Path(run_dir)
    recipe = read_run_recipe(run)
    stats = Stats.from_json(json.loads((run / "stats.json").read_text()))
    dev = pick_device(device)
    model = DiffusionPolicy(dp_config(recipe, len(stats.obs_min), len(stats.action_min)),
                            normalizer=dp_normalizer(stats))
    model.load_state_dict(load_checkpoint(run / "dp" / "latest.pt", dev)["model"])
    return model.to(dev).eval(), recipe, stats
