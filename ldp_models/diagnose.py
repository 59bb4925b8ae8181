"""``ldp-data diagnose RUN``: why a planner does (not) learn, measured on its own data.

For a finished LDP run it reports, on the planner's training windows and on the held-out
(validation) windows:

* per observation dimension: the spread of the normalised values, the step-to-step change
  relative to that spread (a latent that jumps as much from one frame to the next as across the
  whole dataset cannot be forecast), and the share of values outside [-1, 1] (unreachable by a
  sampler that clips x0 there);
* the planner's epsilon error by noise level (at t = 90 the target is nearly the input, so a
  large error there means the network cannot even copy its input);
* the forecast error of each sampler beside the "repeat the current state" baseline, overall
  and per dimension.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ldp_data.errors import ConfigError


@torch.no_grad()
def diagnose(run_dir: str | Path, *, n: int = 256, seed: int = 0) -> dict[str, Any]:
    from ldp_data.samplers import ObsLayout, WindowSampler
    from ldp_data.store import Store
    from ldp_models.training.pipeline import latent_key_for, load_policy

    run = Path(run_dir)
    if not (run / "selection.json").exists() or not (run / "ldp" / "latest.pt").exists():
        raise ConfigError(f"{run}: not a finished LDP run (diagnose needs selection.json and ldp/latest.pt)")
    policy, recipe, stats = load_policy(run, device="cpu")
    ids = json.loads((run / "selection.json").read_text())["ids"]
    layout = ObsLayout(latent_key=latent_key_for(recipe.data.image_key) if recipe.data.image_key else None,
                       proprio_keys=list(recipe.data.proprio_keys))
    with Store.open(recipe.store) as st:
        names = []
        for key, d in layout.dims(st):
            names += [f"{key}[{i}]" for i in range(d)] if d > 1 else [key]
        val_opt = [i for i in ids.get("val", []) if st.episode(i).optimal is True]
        # raw statistics of the planner's training episodes, in normalised units
        xs = [stats.norm_obs(layout.load(st, i)) for i in ids["planner"]]
    allx = np.concatenate(xs)
    steps = np.concatenate([np.diff(x, axis=0) for x in xs if len(x) > 1])
    spread = allx.std(0)
    dims = [{"name": nm, "min": round(float(allx[:, k].min()), 3), "max": round(float(allx[:, k].max()), 3),
             "std": round(float(spread[k]), 4),
             "step_change_over_spread": round(float(steps[:, k].std() / max(spread[k], 1e-8)), 4),
             "outside_unit": round(float((np.abs(allx[:, k]) > 1).mean()), 4)} for k, nm in enumerate(names)]
    planner = policy.planner
    out: dict[str, Any] = {"run": run.name, "recipe": recipe.name, "obs_dim": len(names), "dims": dims}
    for label, eps in (("train", ids["planner"]), ("heldout", val_opt)):
        if not eps:
            continue
        rng = np.random.default_rng(seed)
        w = WindowSampler(recipe.store, eps, layout, stats, recipe.horizons.window, batch_size=n, seed=seed).sample(rng)
        obs, fut = w["obs"], w["future"]
        valid = (~w["pad_mask"]).unsqueeze(-1).float()
        gen = torch.Generator().manual_seed(seed)
        by_t = {}
        for t0 in (0, 10, 50, 90):
            t = torch.full((len(obs),), t0)
            noise = torch.randn(fut.shape, generator=gen)
            e = planner.net(planner.schedule.add_noise(fut, noise, t), t, obs)
            by_t[str(t0)] = round(float(((e - noise) ** 2).mean()), 4)

        def mse(pred: torch.Tensor, fut: torch.Tensor = fut, valid: torch.Tensor = valid) -> float:
            return float(((pred - fut) ** 2 * valid).sum() / (valid.sum() * fut.shape[-1]))

        repeat = obs.unsqueeze(1).expand_as(fut)
        samplers = {}
        for name, kw in (("ddpm100", {"sampler": "ddpm"}),
                         ("ddim10-eta0", {"sampler": "ddim", "num_inference_steps": 10, "eta": 0.0}),
                         ("ddim10-eta1", {"sampler": "ddim", "num_inference_steps": 10, "eta": 1.0})):
            plan = planner.sample(obs, generator=torch.Generator().manual_seed(seed), **kw)
            per_dim = ((plan - fut) ** 2 * valid).sum((0, 1)) / valid.sum()
            samplers[name] = {"forecast_mse": round(mse(plan), 4),
                              "saturated": round(float((plan.abs() > 0.99).float().mean()), 4),
                              "per_dim": [round(float(x), 4) for x in per_dim]}
        rep_dim = ((repeat - fut) ** 2 * valid).sum((0, 1)) / valid.sum()
        out[label] = {"episodes": len(eps), "windows": len(obs), "eps_mse_by_t": by_t,
                      "repeat_mse": round(mse(repeat), 4), "repeat_per_dim": [round(float(x), 4) for x in rep_dim],
                      "samplers": samplers}
    return out


def render(d: dict[str, Any], top: int = 8) -> str:
    """A short text report: the verdict first, then the dimensions that explain it."""
    lines = [f"run {d['run']} ({d['recipe']}), observation vector of {d['obs_dim']} values"]
    for label in ("train", "heldout"):
        r = d.get(label)
        if not r:
            continue
        best = min(r["samplers"].items(), key=lambda kv: kv[1]["forecast_mse"])
        lines.append(f"{label} ({r['episodes']} episodes, {r['windows']} windows): repeat-state MSE {r['repeat_mse']}; "
                     + ", ".join(f"{k} {v['forecast_mse']} (sat. {v['saturated']})" for k, v in r["samplers"].items()))
        lines.append(f"  epsilon MSE by noise level t: {r['eps_mse_by_t']}  (t=90 is nearly copying the input)")
        if best[1]["forecast_mse"] >= r["repeat_mse"]:
            worst = np.argsort(np.asarray(best[1]["per_dim"]) - np.asarray(r["repeat_per_dim"]))[::-1][:top]
            lines.append(f"  the planner does not beat standing still ({best[0]}); worst dimensions vs repeat:")
            for k in worst:
                lines.append(f"    {d['dims'][k]['name']}: forecast {best[1]['per_dim'][k]} vs repeat "
                             f"{r['repeat_per_dim'][k]}")
    jumpy = sorted(d["dims"], key=lambda x: -x["step_change_over_spread"])[:top]
    lines.append("dimensions that change most from step to step (relative to their spread):")
    lines += [f"  {x['name']}: {x['step_change_over_spread']} (std {x['std']}, outside [-1,1] {x['outside_unit']})"
              for x in jumpy]
    return "\n".join(lines)
