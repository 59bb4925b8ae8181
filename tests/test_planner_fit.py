"""The planner must fit a small known sequence (issue: the latent planner under-fits).

Windows of straight-line motion: the current state holds positions p and scaled velocities u,
the future is p + k·v for k = 1..8 (u constant). A planner that learned anything forecasts it
far better than repeating the current state. DP's 1-D UNet never reads its full-resolution
skip, so a narrow planner cannot even copy its noisy input at high noise levels (the epsilon
error at t = 90, where eps ≈ x_t, stays near 0.2 and the forecast is ~8x worse than standing
still); with ``full_res_skip`` (what the CPU recipes use) the same budget learns.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import torch

from ldp_models.planner import LatentPlanner, PlannerConfig


def _batch(rng: np.random.Generator, b: int, n: int = 6, h: int = 8) -> dict[str, torch.Tensor]:
    p = rng.uniform(-0.5, 0.5, (b, n))
    v = rng.uniform(-0.1, 0.1, (b, n))
    k = np.arange(1, h + 1)[None, :, None]
    future = np.concatenate([p[:, None] + k * v[:, None], np.repeat(5 * v[:, None], h, 1)], 2)
    return {"obs": torch.tensor(np.concatenate([p, 5 * v], 1), dtype=torch.float32),
            "future": torch.tensor(future, dtype=torch.float32)}


def _train(planner: LatentPlanner, batch: Callable[[np.random.Generator, int], dict[str, torch.Tensor]],
           steps: int) -> dict[str, float]:
    """Train ``steps`` Adam steps on ``batch`` windows, then measure on 256 held-out ones: the
    epsilon error at t = 90 (where eps is about the input), the DDIM-10 forecast, and the
    repeat-the-current-state baseline."""
    rng = np.random.default_rng(0)
    opt = torch.optim.Adam(planner.parameters(), 1e-3)
    for _ in range(steps):
        loss, _ = planner.compute_loss(batch(rng, 64))
        opt.zero_grad()
        loss.backward()
        opt.step()
    held = batch(np.random.default_rng(1), 256)
    with torch.no_grad():
        t = torch.full((256,), 90)
        noise = torch.randn(held["future"].shape, generator=torch.Generator().manual_seed(2))
        eps = planner.net(planner.schedule.add_noise(held["future"], noise, t), t, held["obs"])
        plan = planner.sample(held["obs"], sampler="ddim", num_inference_steps=10, eta=1.0,
                              generator=torch.Generator().manual_seed(0))
    return {"eps_t90": float(((eps - noise) ** 2).mean()),
            "forecast": float(((plan - held["future"]) ** 2).mean()),
            "repeat": float(((held["obs"][:, None] - held["future"]) ** 2).mean())}


def _fit(full_res_skip: bool, steps: int = 400) -> dict[str, float]:
    torch.manual_seed(0)
    planner = LatentPlanner(PlannerConfig.preset("tiny", obs_dim=12, horizon=8, down_dims=[32, 64, 128],
                                                 full_res_skip=full_res_skip))
    return _train(planner, _batch, steps)


@pytest.mark.slow
def test_narrow_planner_with_full_res_skip_beats_repeating_the_state() -> None:
    with_skip = _fit(True)
    assert with_skip["forecast"] < 0.8 * with_skip["repeat"], with_skip
    assert with_skip["eps_t90"] < 0.1, with_skip
    without = _fit(False)  # the measured cause: the same budget without the skip cannot copy x_t
    assert without["eps_t90"] > 2 * with_skip["eps_t90"], (without, with_skip)
    assert without["forecast"] > with_skip["forecast"], (without, with_skip)


def test_residual_planner_diffuses_the_change_from_the_current_state() -> None:
    """``residual=True`` is the same network trained on ``future - obs`` and sampled as
    ``obs + x``: with equal weights and noise the two parametrisations agree exactly."""
    torch.manual_seed(0)
    cfg = dict(obs_dim=12, horizon=8, down_dims=[32, 64, 128], full_res_skip=True)
    plain = LatentPlanner(PlannerConfig.preset("tiny", **cfg))
    resid = LatentPlanner(PlannerConfig.preset("tiny", residual=True, **cfg))
    resid.load_state_dict(plain.state_dict())
    b = _batch(np.random.default_rng(3), 16)
    torch.manual_seed(1)
    loss_r, _ = resid.compute_loss(b)
    torch.manual_seed(1)
    loss_p, _ = plain.compute_loss({"obs": b["obs"], "future": b["future"] - b["obs"][:, None]})
    assert torch.equal(loss_r, loss_p)
    with torch.no_grad():
        xr = resid.sample(b["obs"], sampler="ddim", num_inference_steps=5, generator=torch.Generator().manual_seed(0))
        xp = plain.sample(b["obs"], sampler="ddim", num_inference_steps=5, generator=torch.Generator().manual_seed(0))
    assert torch.allclose(xr, xp + b["obs"][:, None], atol=1e-6)
    assert not torch.allclose(xr, xp, atol=1e-3)  # the current state really is added back


# --- the image recipe's planner: 25 observation values through a 32-channel top level -------

def _batch25(rng: np.random.Generator, b: int, h: int = 8) -> dict[str, torch.Tensor]:
    """25 values like the CPU image recipe's (16 latent + 9 proprio): 13 positions, the first 12
    moving at a constant velocity that the last 12 values carry (scaled)."""
    p = rng.uniform(-0.5, 0.5, (b, 13))
    v = np.zeros((b, 13))
    v[:, :12] = rng.uniform(-0.1, 0.1, (b, 12))
    k = np.arange(1, h + 1)[None, :, None]
    future = np.concatenate([p[:, None] + k * v[:, None], np.repeat(5 * v[:, None, :12], h, 1)], 2)
    return {"obs": torch.tensor(np.concatenate([p, 5 * v[:, :12]], 1), dtype=torch.float32),
            "future": torch.tensor(future, dtype=torch.float32)}


def _fit25(planner: LatentPlanner, steps: int = 400) -> dict[str, float]:
    torch.manual_seed(0)
    return _train(planner, _batch25, steps)


@pytest.mark.slow
def test_tiny_image_recipe_planner_copies_its_input() -> None:
    """The cause of issue 19's image planner: at high noise the epsilon target is about the
    noisy input, and 25 values do not fit through the 32 GroupNorm + Mish channels of the tiny
    U-Net's top level (the CPU image run before the fix: epsilon MSE 0.087 at t = 90, forecast
    7x worse than standing still; with the input skip: 0.014 and below standing still,
    docs/training.md). The tiny image recipes' planner has the linear input skip; the same
    planner without it is the regression this test catches (measured here: epsilon MSE at
    t = 90 0.020 vs 0.229, forecast 0.078 vs 0.406 after 400 steps; repeating the state: 0.041)."""
    from ldp_data.recipes import Recipe
    from ldp_models.training.pipeline import build_models

    recipe = Recipe.load(Path(__file__).parents[1] / "recipes/lift/tiny/ldp_actionfree_subopt.yaml")
    torch.manual_seed(0)
    shipped, _ = build_models(recipe, obs_dim=25, action_dim=7)
    assert shipped.config.input_skip and shipped.config.down_dims[0] < 2 * 25
    fit = _fit25(shipped)
    assert fit["eps_t90"] < 0.03, fit
    assert fit["forecast"] < 2 * fit["repeat"], fit
    torch.manual_seed(0)
    without = _fit25(LatentPlanner(shipped.config.model_copy(update={"input_skip": False})))
    assert without["eps_t90"] > 5 * fit["eps_t90"], (without, fit)
    assert without["forecast"] > 3 * fit["forecast"], (without, fit)
    assert without["forecast"] > 5 * without["repeat"], without  # the symptom: far worse than standing still


def test_input_skip_starts_as_the_identity() -> None:
    cfg = PlannerConfig.preset("tiny", obs_dim=25, horizon=8, down_dims=[32, 64, 128], input_skip=True)
    planner = LatentPlanner(cfg)
    x = torch.randn(4, 8, 25)
    skip = planner.net.input_skip
    assert skip is not None and torch.allclose(skip(x.transpose(1, 2)).transpose(1, 2), x)
    assert LatentPlanner(cfg.model_copy(update={"input_skip": False})).net.input_skip is None


def test_a_planner_too_narrow_to_copy_its_input_is_warned_about() -> None:
    from ldp_data.recipes import Recipe
    from ldp_models.training.pipeline import build_models

    recipes = Path(__file__).parents[1] / "recipes"
    tiny = recipes / "lift/tiny/ldp_actionfree_subopt.yaml"
    with pytest.warns(UserWarning, match=r"top level has 32 channels for 25 observation values.*planner_input_skip"):
        build_models(Recipe.load(tiny, {"model.planner_input_skip": False}), obs_dim=25, action_dim=7)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the shipped recipes: no warning
        build_models(Recipe.load(tiny), obs_dim=25, action_dim=7)
        build_models(Recipe.load(recipes / "lift/cpu/ldp_actionfree_subopt.yaml"), obs_dim=25, action_dim=7)
        build_models(Recipe.load(recipes / "lift/state/ldp_actionfree_subopt.yaml"), obs_dim=19, action_dim=7)
        build_models(Recipe.load(recipes / "lift/cpu/ldp_actionfree_subopt.yaml",
                                 {"model.planner_input_skip": False}), obs_dim=25, action_dim=7)  # 64 wide
