"""Inverse dynamics model: diffuses one action from an (s, s') pair (LDP §8, IDQL-style).

The reverse network is IDQL's MLPResNet fed with ``[noisy action, s, s', time features]``,
where the time features are fixed 256-d Fourier features (``[cos, sin]``) passed through a
Dense-Mish-Dense MLP. Paper size (robomimic: obs 25, action 7, 3 blocks) has 1,792,007
parameters.

Batch format of :meth:`InverseDynamics.compute_loss` (normalised tensors)::

    s          (N, D)   observation vector at time t
    s_next     (N, D)   observation vector at time t+1
    action     (N, A)   the action taken at time t
    pad_mask   (N,)     optional, True where the transition is end-of-episode padding

:func:`window_to_pairs` turns planner-style windows ``(B, T+1, D)`` into such pairs.
"""

from __future__ import annotations

import torch
import torch.nn as nn
from pydantic import BaseModel, ConfigDict, Field

from ldp_data.errors import ConfigError
from ldp_models.diffusion import DiffusionConfig, NoiseSchedule, masked_mse, sinusoidal_embedding


class IDMConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")

    obs_dim: int = Field(25, ge=1)
    action_dim: int = Field(7, ge=1)
    hidden_dim: int = 256
    n_blocks: int = Field(3, ge=1)
    """3 in the paper (5 for Can)."""
    time_dim: int = 256
    """Size of the Fourier time features and of the time MLP."""
    use_layer_norm: bool = True
    dropout: float = Field(0.0, ge=0, lt=1)
    mask_padding: bool = False
    """Exclude padded (s_T, s_T) transitions from the loss (the original keeps them)."""
    diffusion: DiffusionConfig = DiffusionConfig()

    @classmethod
    def preset(cls, name: str, **overrides: object) -> IDMConfig:
        """``paper`` (1.79 M), ``can`` (5 blocks), ``aloha`` (obs 30, action 14) or ``tiny``."""
        presets: dict[str, dict[str, object]] = {
            "paper": {},
            "can": {"n_blocks": 5},
            "aloha": {"obs_dim": 30, "action_dim": 14},
            "tiny": {"hidden_dim": 64, "n_blocks": 2, "time_dim": 32},
        }
        if name not in presets:
            raise ConfigError(f"IDM preset: expected one of {sorted(presets)}, got {name!r}")
        return cls(**{**presets[name], **overrides})


class MLPResBlock(nn.Module):
    """``x + Dense(4h -> h)(ReLU(Dense(h -> 4h)(LayerNorm(Dropout(x)))))``."""

    def __init__(self, dim: int, use_layer_norm: bool, dropout: float) -> None:
        super().__init__()
        self.dropout = nn.Dropout(dropout) if dropout > 0 else nn.Identity()
        self.norm = nn.LayerNorm(dim) if use_layer_norm else nn.Identity()
        self.fc1 = nn.Linear(dim, 4 * dim)
        self.fc2 = nn.Linear(4 * dim, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.fc2(torch.relu(self.fc1(self.norm(self.dropout(x)))))


class MLPResNet(nn.Module):
    def __init__(self, d_in: int, d_out: int, hidden: int, n_blocks: int, layer_norm: bool, dropout: float):
        super().__init__()
        self.inp = nn.Linear(d_in, hidden)
        self.blocks = nn.Sequential(*[MLPResBlock(hidden, layer_norm, dropout) for _ in range(n_blocks)])
        self.out = nn.Linear(hidden, d_out)
        for lin in (self.inp, self.out):  # xavier_uniform on the outer layers, as in IDQL
            nn.init.xavier_uniform_(lin.weight)
            nn.init.zeros_(lin.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.out(torch.relu(self.blocks(self.inp(x))))


class InverseDynamics(nn.Module):
    """epsilon-prediction diffusion over actions ``(N, A)`` given ``(s, s')``."""

    def __init__(self, config: IDMConfig | None = None) -> None:
        super().__init__()
        self.config = config or IDMConfig()
        c = self.config
        self.time_mlp = nn.Sequential(nn.Linear(c.time_dim, c.time_dim), nn.Mish(), nn.Linear(c.time_dim, c.time_dim))
        self.net = MLPResNet(
            c.action_dim + 2 * c.obs_dim + c.time_dim,
            c.action_dim,
            c.hidden_dim,
            c.n_blocks,
            c.use_layer_norm,
            c.dropout,
        )
        self.schedule = NoiseSchedule(c.diffusion)

    def eps(self, a_t: torch.Tensor, t: torch.Tensor, s: torch.Tensor, s_next: torch.Tensor):
        """Predicted noise ``(N, A)`` for noisy actions ``a_t`` at steps ``t (N,)``."""
        temb = self.time_mlp(sinusoidal_embedding(t, self.config.time_dim, "cos_sin"))
        return self.net(torch.cat([a_t, s, s_next, temb], dim=-1))

    def forward(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, dict[str, float]]:
        return self.compute_loss(batch)

    def compute_loss(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, dict[str, float]]:
        s, s_next, action = batch["s"], batch["s_next"], batch["action"]
        c = self.config
        N = action.shape[0]
        if s.shape != (N, c.obs_dim) or s_next.shape != s.shape or action.shape[1:] != (c.action_dim,):
            raise ConfigError(
                f"IDM batch: expected s, s_next (N, {c.obs_dim}) and action (N, {c.action_dim}), "
                f"got {tuple(s.shape)}, {tuple(s_next.shape)}, {tuple(action.shape)}"
            )
        noise = torch.randn_like(action)
        t = self.schedule.sample_timesteps(N, action.device)
        pred = self.eps(self.schedule.add_noise(action, noise, t), t, s, s_next)
        pad = batch.get("pad_mask")
        valid = (~pad.bool()) if (pad is not None and c.mask_padding) else None
        loss = masked_mse(pred, noise, valid)
        return loss, {"idm_loss": loss.item()}

    @torch.no_grad()
    def sample(
        self,
        s: torch.Tensor,
        s_next: torch.Tensor,
        *,
        sampler: str | None = None,
        num_inference_steps: int | None = None,
        eta: float | None = None,
        generator: torch.Generator | None = None,
    ) -> torch.Tensor:
        """Actions ``(N, A)`` for the ``N`` pairs, all denoised together (normalised space)."""
        return self.schedule.sample(
            lambda a, t: self.eps(a, t, s, s_next),
            (s.shape[0], self.config.action_dim),
            sampler=sampler,
            num_inference_steps=num_inference_steps,
            eta=eta,
            generator=generator,
            device=s.device,
            dtype=s.dtype,
        )


def window_to_pairs(
    obs: torch.Tensor, action: torch.Tensor, pad_mask: torch.Tensor | None = None
) -> dict[str, torch.Tensor]:
    """Windows to IDM pairs: ``obs (B, T+1, D)``, ``action (B, >=T, A)`` -> ``N = B*T`` pairs.

    ``s = obs[:, :T]``, ``s_next = obs[:, 1:]``, ``a = action[:, :T]`` (9 frames give 8 pairs).
    ``pad_mask (B, T+1)`` marks padded frames; a pair is padded when its ``s_next`` is.
    """
    B, T1, D = obs.shape
    T = T1 - 1
    out = {
        "s": obs[:, :T].reshape(B * T, D),
        "s_next": obs[:, 1:].reshape(B * T, D),
        "action": action[:, :T].reshape(B * T, action.shape[-1]),
    }
    if pad_mask is not None:
        out["pad_mask"] = pad_mask[:, 1:].reshape(B * T)
    return out
