"""Latent planner: a diffusion model over the next H_p observation vectors (LDP §7).

The network is Diffusion Policy's ConditionalUnet1D, re-written here: a 1-D UNet over time whose
residual blocks are FiLM-conditioned (scale and bias) on ``[step embedding, global condition]``.
For LDP the sequence is the plan of ``H_p = 8`` future observation vectors (VAE latent 16 +
proprio 9 = 25 numbers each) and the global condition is the current observation vector.

Batch format of :meth:`LatentPlanner.compute_loss` (all tensors normalised to about [-1, 1])::

    obs        (B, D)       current observation vector (the condition)
    future     (B, H_p, D)  the next H_p observation vectors (the target)
    pad_mask   (B, H_p)     optional, True where a future step is end-of-episode padding
"""

from __future__ import annotations

import torch
import torch.nn as nn
from pydantic import BaseModel, ConfigDict, Field, model_validator

from ldp_data.errors import ConfigError
from ldp_models.diffusion import DiffusionConfig, NoiseSchedule, masked_mse, sinusoidal_embedding


class PlannerConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")

    obs_dim: int = Field(25, ge=1)
    """Observation vector size: latent (16) + proprio (9 robomimic, 14 ALOHA)."""
    horizon: int = Field(8, ge=4)
    """H_p, planned future states; the UNet halves it (len(down_dims) - 1) times."""
    down_dims: list[int] = [256, 512, 1024]
    diffusion_step_embed_dim: int = 256
    kernel_size: int = 5
    n_groups: int = 8
    mask_padding: bool = False
    """Exclude padded future steps from the loss (the original averages over all of them)."""
    residual: bool = False
    """Diffuse the change from the current state (future - obs) instead of the states themselves;
    a dimension that stays put (e.g. an object's orientation) is then zero, not a copy to learn."""
    full_res_skip: bool = False
    """Also feed the full-resolution skip to the output (DP's UNet drops it; narrow planners
    cannot pass every input value through the half-resolution path: docs/training.md)."""
    input_skip: bool = False
    """Add a linear (1x1 conv) path from the noisy input to the output. At high noise the
    epsilon target is nearly the input itself; a U-Net whose top level has fewer than about two
    channels per observation value cannot copy it through GroupNorm + Mish (docs/training.md)."""
    diffusion: DiffusionConfig = DiffusionConfig()

    @model_validator(mode="after")
    def _check(self) -> PlannerConfig:
        factor = 2 ** (len(self.down_dims) - 1)
        if self.horizon % factor:
            raise ValueError(f"horizon: must be divisible by {factor}, got {self.horizon}")
        for d in self.down_dims:
            if d % self.n_groups:
                raise ValueError(f"down_dims: {d} is not divisible by n_groups={self.n_groups}")
        return self

    @classmethod
    def preset(cls, name: str, **overrides: object) -> PlannerConfig:
        """``paper`` (robomimic, 65.6 M), ``aloha`` (obs 30, [512,1024,2048]) or ``tiny``."""
        presets: dict[str, dict[str, object]] = {
            "paper": {},
            "aloha": {"obs_dim": 30, "down_dims": [512, 1024, 2048]},
            "tiny": {"down_dims": [32, 64, 128], "diffusion_step_embed_dim": 32},
        }
        if name not in presets:
            raise ConfigError(f"planner preset: expected one of {sorted(presets)}, got {name!r}")
        return cls(**{**presets[name], **overrides})


# --- ConditionalUnet1D ----------------------------------------------------------------------


class Conv1dBlock(nn.Sequential):
    """Conv1d -> GroupNorm -> Mish."""

    def __init__(self, c_in: int, c_out: int, kernel_size: int, n_groups: int) -> None:
        super().__init__(
            nn.Conv1d(c_in, c_out, kernel_size, padding=kernel_size // 2),
            nn.GroupNorm(n_groups, c_out),
            nn.Mish(),
        )


class CondResBlock1D(nn.Module):
    """Two Conv1dBlocks with FiLM (``scale * h + bias``) from the condition in between."""

    def __init__(self, c_in: int, c_out: int, cond_dim: int, kernel_size: int, n_groups: int):
        super().__init__()
        self.c_out = c_out
        self.block1 = Conv1dBlock(c_in, c_out, kernel_size, n_groups)
        self.block2 = Conv1dBlock(c_out, c_out, kernel_size, n_groups)
        self.film = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, 2 * c_out))
        self.residual = nn.Conv1d(c_in, c_out, 1) if c_in != c_out else nn.Identity()

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        h = self.block1(x)  # (B, C_out, T)
        scale, bias = self.film(cond).unsqueeze(-1).chunk(2, dim=1)  # (B, C_out, 1) each
        h = self.block2(scale * h + bias)
        return h + self.residual(x)


class ConditionalUnet1D(nn.Module):
    """DP's 1-D UNet: ``(x (B, T, C), t (B,), global_cond (B, G)) -> (B, T, C)``."""

    def __init__(
        self,
        input_dim: int,
        global_cond_dim: int,
        down_dims: list[int],
        step_embed_dim: int = 256,
        kernel_size: int = 5,
        n_groups: int = 8,
        full_res_skip: bool = False,
        input_skip: bool = False,
    ) -> None:
        super().__init__()
        self.step_embed_dim = step_embed_dim
        self.step_mlp = nn.Sequential(
            nn.Linear(step_embed_dim, 4 * step_embed_dim),
            nn.Mish(),
            nn.Linear(4 * step_embed_dim, step_embed_dim),
        )
        cond_dim = step_embed_dim + global_cond_dim
        dims = [input_dim, *down_dims]
        levels = list(zip(dims[:-1], dims[1:], strict=True))
        blk = dict(cond_dim=cond_dim, kernel_size=kernel_size, n_groups=n_groups)

        self.down = nn.ModuleList()
        for i, (c_in, c_out) in enumerate(levels):
            last = i == len(levels) - 1
            self.down.append(
                nn.ModuleList(
                    [
                        CondResBlock1D(c_in, c_out, **blk),
                        CondResBlock1D(c_out, c_out, **blk),
                        nn.Identity() if last else nn.Conv1d(c_out, c_out, 3, stride=2, padding=1),
                    ]
                )
            )
        mid = down_dims[-1]
        self.mid = nn.ModuleList([CondResBlock1D(mid, mid, **blk), CondResBlock1D(mid, mid, **blk)])
        self.up = nn.ModuleList()
        for c_in, c_out in reversed(levels[1:]):  # every up level upsamples
            self.up.append(
                nn.ModuleList(
                    [
                        CondResBlock1D(2 * c_out, c_in, **blk),
                        CondResBlock1D(c_in, c_in, **blk),
                        nn.ConvTranspose1d(c_in, c_in, 4, stride=2, padding=1),
                    ]
                )
            )
        # DP's UNet never reads its full-resolution skip: every input value reaches the output
        # through the half-resolution path. ``full_res_skip`` joins it in before the last conv.
        self.full_res = CondResBlock1D(2 * down_dims[0], down_dims[0], **blk) if full_res_skip else None
        self.final = nn.Sequential(
            Conv1dBlock(down_dims[0], down_dims[0], kernel_size, n_groups),
            nn.Conv1d(down_dims[0], input_dim, 1),
        )
        self.input_skip = None
        if input_skip:  # starts as the identity: at high noise epsilon is about the input
            self.input_skip = nn.Conv1d(input_dim, input_dim, 1)
            with torch.no_grad():
                self.input_skip.weight.copy_(torch.eye(input_dim).unsqueeze(-1))
                self.input_skip.bias.zero_()

    def forward(self, x: torch.Tensor, t: torch.Tensor, global_cond: torch.Tensor) -> torch.Tensor:
        emb = self.step_mlp(sinusoidal_embedding(t, self.step_embed_dim, "sin_cos"))
        cond = torch.cat([emb, global_cond], dim=-1)  # (B, cond_dim)
        h = x.transpose(1, 2)  # (B, C, T)
        skips = []
        for res1, res2, downsample in self.down:
            h = res2(res1(h, cond), cond)
            skips.append(h)
            h = downsample(h)
        for block in self.mid:
            h = block(h, cond)
        for res1, res2, upsample in self.up:
            h = torch.cat([h, skips.pop()], dim=1)
            h = upsample(res2(res1(h, cond), cond))
        if self.full_res is not None:
            h = self.full_res(torch.cat([h, skips.pop()], dim=1), cond)
        out = self.final(h)
        if self.input_skip is not None:
            out = out + self.input_skip(x.transpose(1, 2))
        return out.transpose(1, 2)  # (B, T, C)


# --- the planner ----------------------------------------------------------------------------


class LatentPlanner(nn.Module):
    """epsilon-prediction diffusion over ``(B, H_p, D)`` plans, conditioned on ``(B, D)``."""

    def __init__(self, config: PlannerConfig | None = None) -> None:
        super().__init__()
        self.config = config or PlannerConfig()
        c = self.config
        self.net = ConditionalUnet1D(
            input_dim=c.obs_dim,
            global_cond_dim=c.obs_dim,
            down_dims=c.down_dims,
            step_embed_dim=c.diffusion_step_embed_dim,
            kernel_size=c.kernel_size,
            n_groups=c.n_groups,
            full_res_skip=c.full_res_skip,
            input_skip=c.input_skip,
        )
        self.schedule = NoiseSchedule(c.diffusion)

    def forward(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, dict[str, float]]:
        return self.compute_loss(batch)

    def compute_loss(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, dict[str, float]]:
        obs, future = batch["obs"], batch["future"]
        B, H, D = future.shape
        c = self.config
        if obs.shape != (B, D) or H != c.horizon or D != c.obs_dim:
            raise ConfigError(
                f"planner batch: expected obs (B, {c.obs_dim}) and future (B, {c.horizon}, "
                f"{c.obs_dim}), got obs {tuple(obs.shape)} and future {tuple(future.shape)}"
            )
        target = future - obs.unsqueeze(1) if c.residual else future
        noise = torch.randn_like(target)
        t = self.schedule.sample_timesteps(B, future.device)
        eps = self.net(self.schedule.add_noise(target, noise, t), t, obs)
        pad = batch.get("pad_mask")
        valid = (~pad.bool()) if (pad is not None and c.mask_padding) else None
        loss = masked_mse(eps, noise, valid)
        return loss, {"planner_loss": loss.item()}

    @torch.no_grad()
    def sample(
        self,
        obs: torch.Tensor,
        *,
        sampler: str | None = None,
        num_inference_steps: int | None = None,
        eta: float | None = None,
        generator: torch.Generator | None = None,
    ) -> torch.Tensor:
        """Plans ``(B, H_p, D)`` for conditions ``obs (B, D)`` (normalised space)."""
        c = self.config
        x = self.schedule.sample(
            lambda x, t: self.net(x, t, obs),
            (obs.shape[0], c.horizon, c.obs_dim),
            sampler=sampler,
            num_inference_steps=num_inference_steps,
            eta=eta,
            generator=generator,
            device=obs.device,
            dtype=obs.dtype,
        )
        return x + obs.unsqueeze(1) if c.residual else x
