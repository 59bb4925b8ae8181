"""The planner must fit a small known sequence (issue: the latent planner under-fits).

Windows of straight-line motion: the current state holds positions p and scaled velocities u,
the future is p + k·v for k = 1..8 (u constant). A planner that learned anything forecasts it
far better than repeating the current state. DP's 1-D UNet never reads its full-resolution
skip, so a narrow planner cannot even copy its noisy input at high noise levels (the epsilon
error at t = 90, where eps ≈ x_t, stays near 0.2 and the forecast is ~8x worse than standing
still); with ``full_res_skip`` (what the CPU recipes use) the same budget learns.
"""

from __future__ import annotations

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


def _fit(full_res_skip: bool, steps: int = 400) -> dict[str, float]:
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    planner = LatentPlanner(PlannerConfig.preset("tiny", obs_dim=12, horizon=8, down_dims=[32, 64, 128],
                                                 full_res_skip=full_res_skip))
    opt = torch.optim.Adam(planner.parameters(), 1e-3)
    for _ in range(steps):
        loss, _ = planner.compute_loss(_batch(rng, 64))
        opt.zero_grad()
        loss.backward()
        opt.step()
    held = _batch(np.random.default_rng(1), 256)
    with torch.no_grad():
        t = torch.full((256,), 90)
        noise = torch.randn(held["future"].shape, generator=torch.Generator().manual_seed(2))
        eps = planner.net(planner.schedule.add_noise(held["future"], noise, t), t, held["obs"])
        plan = planner.sample(held["obs"], sampler="ddim", num_inference_steps=10, eta=1.0,
                              generator=torch.Generator().manual_seed(0))
    return {"eps_t90": float(((eps - noise) ** 2).mean()),
            "forecast": float(((plan - held["future"]) ** 2).mean()),
            "repeat": float(((held["obs"][:, None] - held["future"]) ** 2).mean())}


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
