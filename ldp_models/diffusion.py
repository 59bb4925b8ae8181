"""DDPM noise schedule, DDPM ancestral sampling and a DDIM sampler (own implementation).

The schedule matches what LDP and Diffusion Policy use (diffusers' ``DDPMScheduler`` with
``num_train_timesteps=100, beta_schedule="squaredcos_cap_v2", clip_sample=True,
prediction_type="epsilon", variance_type="fixed_small"``), written from the formulas:

* betas: ``beta_i = min(1 - abar((i+1)/T) / abar(i/T), 0.999)`` with
  ``abar(u) = cos((u + 0.008) / 1.008 * pi / 2) ** 2`` (Nichol & Dhariwal's cosine schedule);
* forward process ``x_t = sqrt(abar_t) x0 + sqrt(1 - abar_t) eps``;
* a DDPM step predicts ``x0`` from ``eps``, clips it to ``[-1, 1]`` and samples the posterior
  ``q(x_{t-1} | x_t, x0)`` with the "fixed_small" variance ``(1 - abar_{t-1}) / (1 - abar_t) beta_t``;
* a DDIM step (Song et al.) uses the same clipped ``x0`` and ``eps`` re-derived from it;
  ``eta=0`` is deterministic, ``eta=1`` with every training step equals DDPM.

Samplers take a denoiser ``eps_fn(x_t, t) -> eps`` where ``t`` is a ``(B,)`` long tensor.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
from pydantic import BaseModel, ConfigDict, Field

from ldp_data.errors import ConfigError

EpsFn = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]


class DiffusionConfig(BaseModel):
    """Noise schedule and sampler settings shared by the planner, the IDM and the DP baseline."""

    model_config = ConfigDict(extra="forbid")

    num_train_timesteps: int = Field(100, ge=1)
    max_beta: float = Field(0.999, gt=0, le=1)
    clip_sample: bool = True
    clip_range: float = Field(1.0, gt=0)
    sampler: str = Field("ddpm", pattern="^(ddpm|ddim)$")
    """``ddpm``: ancestral sampling over all training steps (the paper); ``ddim``: DDIM."""
    num_inference_steps: int = Field(10, ge=1)
    """DDIM steps (ignored by ``ddpm``, which always runs all ``num_train_timesteps``)."""
    ddim_eta: float = Field(0.0, ge=0)


def squaredcos_cap_v2_betas(num_steps: int, max_beta: float = 0.999) -> torch.Tensor:
    """The cosine beta schedule of diffusers' ``squaredcos_cap_v2`` as float32 ``(T,)``."""

    def alpha_bar(u: float) -> float:
        return math.cos((u + 0.008) / 1.008 * math.pi / 2) ** 2

    betas = [min(1 - alpha_bar((i + 1) / num_steps) / alpha_bar(i / num_steps), max_beta) for i in range(num_steps)]
    return torch.tensor(betas, dtype=torch.float32)


class NoiseSchedule:
    """DDPM/DDIM arithmetic over a fixed beta schedule (no parameters, no state)."""

    def __init__(self, config: DiffusionConfig | None = None) -> None:
        self.config = config or DiffusionConfig()
        T = self.config.num_train_timesteps
        self.num_train_timesteps = T
        self.betas = squaredcos_cap_v2_betas(T, self.config.max_beta)  # (T,)
        self.alphas = 1.0 - self.betas
        self.alphas_cumprod = torch.cumprod(self.alphas, dim=0)  # (T,)

    # -- training ---------------------------------------------------------------------------
    def sample_timesteps(self, n: int, device: torch.device | str = "cpu") -> torch.Tensor:
        """Uniform ``t ~ U{0..T-1}`` of shape ``(n,)``, long."""
        return torch.randint(0, self.num_train_timesteps, (n,), device=device)

    def add_noise(self, x0: torch.Tensor, noise: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """``x_t = sqrt(abar_t) x0 + sqrt(1 - abar_t) noise``; ``t`` is ``(B,)``."""
        abar = self.alphas_cumprod.to(x0.device)[t].to(x0.dtype)
        abar = abar.reshape(-1, *([1] * (x0.ndim - 1)))
        return abar.sqrt() * x0 + (1 - abar).sqrt() * noise

    # -- single steps -------------------------------------------------------------------------
    def _abar(self, t: int) -> float:
        return float(self.alphas_cumprod[t]) if t >= 0 else 1.0

    def predict_x0(self, eps: torch.Tensor, t: int, x_t: torch.Tensor) -> torch.Tensor:
        abar_t = self._abar(t)
        x0 = (x_t - math.sqrt(1 - abar_t) * eps) / math.sqrt(abar_t)
        if self.config.clip_sample:
            x0 = x0.clamp(-self.config.clip_range, self.config.clip_range)
        return x0

    def ddpm_step(
        self,
        eps: torch.Tensor,
        t: int,
        x_t: torch.Tensor,
        noise: torch.Tensor | None = None,
        generator: torch.Generator | None = None,
    ) -> torch.Tensor:
        """One ancestral step ``x_t -> x_{t-1}`` (posterior mean plus fixed_small noise)."""
        abar_t, abar_prev = self._abar(t), self._abar(t - 1)
        alpha_t = abar_t / abar_prev
        beta_t = 1 - alpha_t
        x0 = self.predict_x0(eps, t, x_t)
        coef_x0 = math.sqrt(abar_prev) * beta_t / (1 - abar_t)
        coef_xt = math.sqrt(alpha_t) * (1 - abar_prev) / (1 - abar_t)
        mean = coef_x0 * x0 + coef_xt * x_t
        if t == 0:
            return mean
        var = max((1 - abar_prev) / (1 - abar_t) * beta_t, 1e-20)
        if noise is None:
            noise = _randn_like(x_t, generator)
        return mean + math.sqrt(var) * noise

    def ddim_step(
        self,
        eps: torch.Tensor,
        t: int,
        t_prev: int,
        x_t: torch.Tensor,
        eta: float = 0.0,
        noise: torch.Tensor | None = None,
        generator: torch.Generator | None = None,
    ) -> torch.Tensor:
        """One DDIM step ``x_t -> x_{t_prev}`` (``t_prev = -1`` means the clean sample)."""
        abar_t, abar_prev = self._abar(t), self._abar(t_prev)
        x0 = self.predict_x0(eps, t, x_t)
        eps = (x_t - math.sqrt(abar_t) * x0) / math.sqrt(1 - abar_t)  # consistent with clipped x0
        var = (1 - abar_prev) / (1 - abar_t) * (1 - abar_t / abar_prev)
        std = eta * math.sqrt(max(var, 0.0))
        out = math.sqrt(abar_prev) * x0 + math.sqrt(max(1 - abar_prev - std**2, 0.0)) * eps
        if std > 0:
            if noise is None:
                noise = _randn_like(x_t, generator)
            out = out + std * noise
        return out

    def ddim_timesteps(self, num_inference_steps: int) -> list[int]:
        """'Leading' spacing as in diffusers: e.g. 10 of 100 gives 90, 80, ..., 0."""
        T = self.num_train_timesteps
        if not 1 <= num_inference_steps <= T:
            raise ConfigError(f"num_inference_steps: must be in 1..{T}, got {num_inference_steps}")
        ratio = T // num_inference_steps
        return [i * ratio for i in range(num_inference_steps)][::-1]

    # -- full samplers ------------------------------------------------------------------------
    @torch.no_grad()
    def sample(
        self,
        eps_fn: EpsFn,
        shape: tuple[int, ...],
        *,
        sampler: str | None = None,
        num_inference_steps: int | None = None,
        eta: float | None = None,
        generator: torch.Generator | None = None,
        device: torch.device | str = "cpu",
        dtype: torch.dtype = torch.float32,
    ) -> torch.Tensor:
        """Draw ``x_T ~ N(0, I)`` of ``shape`` and denoise it to ``x_0``.

        ``sampler`` defaults to the config's: ``ddpm`` runs every training step (k = T-1..0);
        ``ddim`` runs ``num_inference_steps`` evenly spaced steps.
        """
        sampler = sampler or self.config.sampler
        x = torch.randn(shape, generator=generator, device=device, dtype=dtype)
        batch = shape[0]
        if sampler == "ddpm":
            for t in range(self.num_train_timesteps - 1, -1, -1):
                tt = torch.full((batch,), t, device=device, dtype=torch.long)
                x = self.ddpm_step(eps_fn(x, tt), t, x, generator=generator)
            return x
        if sampler == "ddim":
            steps = self.ddim_timesteps(num_inference_steps or self.config.num_inference_steps)
            eta = self.config.ddim_eta if eta is None else eta
            for i, t in enumerate(steps):
                t_prev = steps[i + 1] if i + 1 < len(steps) else -1
                tt = torch.full((batch,), t, device=device, dtype=torch.long)
                x = self.ddim_step(eps_fn(x, tt), t, t_prev, x, eta=eta, generator=generator)
            return x
        raise ConfigError(f"sampler: expected 'ddpm' or 'ddim', got {sampler!r}")


def _randn_like(x: torch.Tensor, generator: torch.Generator | None) -> torch.Tensor:
    return torch.randn(x.shape, generator=generator, device=x.device, dtype=x.dtype)


def sinusoidal_embedding(t: torch.Tensor, dim: int, order: str = "sin_cos") -> torch.Tensor:
    """Transformer-style timestep features ``(B,) -> (B, dim)``.

    Frequencies ``exp(-i ln(10000) / (dim/2 - 1))``. Diffusion Policy's UNet concatenates
    ``[sin, cos]``; IDQL's fixed FourierFeatures (LDP's IDM) concatenates ``[cos, sin]``.
    """
    half = dim // 2
    freqs = torch.exp(torch.arange(half, device=t.device, dtype=torch.float32) * -(math.log(10000) / (half - 1)))
    args = t.float().reshape(-1, 1) * freqs.reshape(1, -1)  # (B, half)
    parts = (args.sin(), args.cos()) if order == "sin_cos" else (args.cos(), args.sin())
    return torch.cat(parts, dim=-1)


def masked_mse(pred: torch.Tensor, target: torch.Tensor, valid: torch.Tensor | None) -> torch.Tensor:
    """MSE over all elements, or over the elements whose leading-axes ``valid`` mask is True."""
    err = (pred - target) ** 2
    if valid is None:
        return err.mean()
    w = valid.to(err.dtype).reshape(*valid.shape, *([1] * (err.ndim - valid.ndim)))
    w = w.expand_as(err)
    return (err * w).sum() / w.sum().clamp_min(1.0)
