"""beta-VAE with the AutoencoderKL layout LDP uses (LDP §4): 64x64 RGB -> 2x2x4 latent.

Own torch implementation of the Stable-Diffusion-style KL autoencoder: an encoder of six
down blocks (ResNet blocks with GroupNorm + SiLU; a stride-2 conv after all but the last),
a mid block (ResNet, single-head self-attention, ResNet), GroupNorm-SiLU-conv to the
posterior's mean and log-variance, and a mirrored decoder (three ResNet blocks per up block,
nearest x2 + conv after all but the last). Paper size has 41,672,679 parameters.

* :meth:`VAE.encode` returns the posterior ``(mean, logvar)``, each ``(B, 4, 2, 2)``.
* :meth:`VAE.latent_vector` gives the flat ``(B, 16)`` posterior mean LDP's planner uses,
  flattened in ``LATENT_LAYOUT`` order ("hwc", as the original JAX code stores it).
* :meth:`VAE.compute_loss` on ``{"image": (B, 3, H, W) or (B, H, W, 3)}`` returns
  ``mse + beta * kl``; uint8 images are mapped to [-1, 1], float images must already be.
"""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F
from pydantic import BaseModel, ConfigDict, Field, model_validator

from ldp_data.errors import ConfigError

LATENT_LAYOUT = "hwc"
"""Element order of :meth:`VAE.latent_vector`: height, width, then channel (NHWC flatten)."""


class VAEConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")

    in_channels: int = 3
    block_out_channels: list[int] = [128, 256, 256, 256, 256, 256]
    layers_per_block: int = Field(2, ge=1)
    """ResNet blocks per encoder block; the decoder uses one more."""
    latent_channels: int = 4
    norm_num_groups: int = 32
    norm_eps: float = 1e-6
    mid_attention: bool = True
    image_size: int = 64
    beta: float = Field(1e-5, ge=0)
    """KL weight: 1e-5 Lift, 1e-6 Can / Square, 1e-7 ALOHA cube."""
    logvar_clip: tuple[float, float] = (-30.0, 20.0)

    @model_validator(mode="after")
    def _check(self) -> VAEConfig:
        for c in self.block_out_channels:
            if c % self.norm_num_groups:
                raise ValueError(f"block_out_channels: {c} is not divisible by norm_num_groups={self.norm_num_groups}")
        factor = 2 ** (len(self.block_out_channels) - 1)
        if self.image_size % factor:
            raise ValueError(f"image_size: must be divisible by {factor}, got {self.image_size}")
        return self

    @property
    def latent_shape(self) -> tuple[int, int, int]:
        """``(C, H, W)`` of the latent, e.g. (4, 2, 2)."""
        side = self.image_size // 2 ** (len(self.block_out_channels) - 1)
        return (self.latent_channels, side, side)

    @property
    def latent_dim(self) -> int:
        c, h, w = self.latent_shape
        return c * h * w

    @classmethod
    def preset(cls, name: str, **overrides: object) -> VAEConfig:
        """``paper`` (41.7 M) or ``tiny`` (1.84 M, same 2x2x4 latent)."""
        presets: dict[str, dict[str, object]] = {
            "paper": {},
            "tiny": {"block_out_channels": [32, 64, 64, 64, 64, 64], "layers_per_block": 1},
        }
        if name not in presets:
            raise ConfigError(f"VAE preset: expected one of {sorted(presets)}, got {name!r}")
        return cls(**{**presets[name], **overrides})


# --- building blocks --------------------------------------------------------------------------


class ResBlock(nn.Module):
    """GN-SiLU-conv3x3 twice, plus a 1x1 shortcut when the width changes."""

    def __init__(self, c_in: int, c_out: int, groups: int, eps: float) -> None:
        super().__init__()
        self.norm1 = nn.GroupNorm(groups, c_in, eps=eps)
        self.conv1 = nn.Conv2d(c_in, c_out, 3, padding=1)
        self.norm2 = nn.GroupNorm(groups, c_out, eps=eps)
        self.conv2 = nn.Conv2d(c_out, c_out, 3, padding=1)
        self.shortcut = nn.Conv2d(c_in, c_out, 1) if c_in != c_out else nn.Identity()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = self.conv1(F.silu(self.norm1(x)))
        h = self.conv2(F.silu(self.norm2(h)))
        return self.shortcut(x) + h


class SelfAttention2D(nn.Module):
    """Single-head self-attention over the H*W positions, GroupNorm first, residual."""

    def __init__(self, c: int, groups: int, eps: float) -> None:
        super().__init__()
        self.norm = nn.GroupNorm(groups, c, eps=eps)
        self.q, self.k, self.v, self.proj = (nn.Linear(c, c) for _ in range(4))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        B, C, H, W = x.shape
        h = self.norm(x).reshape(B, C, H * W).transpose(1, 2)  # (B, HW, C)
        h = F.scaled_dot_product_attention(self.q(h), self.k(h), self.v(h))
        return x + self.proj(h).transpose(1, 2).reshape(B, C, H, W)


class MidBlock(nn.Sequential):
    def __init__(self, c: int, groups: int, eps: float, attention: bool) -> None:
        layers: list[nn.Module] = [ResBlock(c, c, groups, eps)]
        if attention:
            layers.append(SelfAttention2D(c, groups, eps))
        layers.append(ResBlock(c, c, groups, eps))
        super().__init__(*layers)


class Downsample(nn.Module):
    """Pad right/bottom by one, then a 3x3 stride-2 conv (halves the side exactly)."""

    def __init__(self, c: int) -> None:
        super().__init__()
        self.conv = nn.Conv2d(c, c, 3, stride=2)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.conv(F.pad(x, (0, 1, 0, 1)))


class Upsample(nn.Module):
    def __init__(self, c: int) -> None:
        super().__init__()
        self.conv = nn.Conv2d(c, c, 3, padding=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.conv(F.interpolate(x, scale_factor=2.0, mode="nearest"))


class Encoder(nn.Module):
    def __init__(self, c: VAEConfig) -> None:
        super().__init__()
        g, eps, chans = c.norm_num_groups, c.norm_eps, c.block_out_channels
        self.conv_in = nn.Conv2d(c.in_channels, chans[0], 3, padding=1)
        blocks: list[nn.Module] = []
        prev = chans[0]
        for i, ch in enumerate(chans):
            for j in range(c.layers_per_block):
                blocks.append(ResBlock(prev if j == 0 else ch, ch, g, eps))
            prev = ch
            if i < len(chans) - 1:
                blocks.append(Downsample(ch))
        self.down = nn.Sequential(*blocks)
        self.mid = MidBlock(chans[-1], g, eps, c.mid_attention)
        self.norm_out = nn.GroupNorm(g, chans[-1], eps=eps)
        self.conv_out = nn.Conv2d(chans[-1], 2 * c.latent_channels, 3, padding=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = self.mid(self.down(self.conv_in(x)))
        return self.conv_out(F.silu(self.norm_out(h)))


class Decoder(nn.Module):
    def __init__(self, c: VAEConfig) -> None:
        super().__init__()
        g, eps = c.norm_num_groups, c.norm_eps
        chans = list(reversed(c.block_out_channels))
        self.conv_in = nn.Conv2d(c.latent_channels, chans[0], 3, padding=1)
        self.mid = MidBlock(chans[0], g, eps, c.mid_attention)
        blocks: list[nn.Module] = []
        prev = chans[0]
        for i, ch in enumerate(chans):
            for j in range(c.layers_per_block + 1):
                blocks.append(ResBlock(prev if j == 0 else ch, ch, g, eps))
            prev = ch
            if i < len(chans) - 1:
                blocks.append(Upsample(ch))
        self.up = nn.Sequential(*blocks)
        self.norm_out = nn.GroupNorm(g, chans[-1], eps=eps)
        self.conv_out = nn.Conv2d(chans[-1], c.in_channels, 3, padding=1)

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        h = self.up(self.mid(self.conv_in(z)))
        return self.conv_out(F.silu(self.norm_out(h)))


# --- the VAE ----------------------------------------------------------------------------------


class VAE(nn.Module):
    def __init__(self, config: VAEConfig | None = None) -> None:
        super().__init__()
        self.config = config or VAEConfig()
        c = self.config
        self.encoder = Encoder(c)
        self.quant_conv = nn.Conv2d(2 * c.latent_channels, 2 * c.latent_channels, 1)
        self.post_quant_conv = nn.Conv2d(c.latent_channels, c.latent_channels, 1)
        self.decoder = Decoder(c)

    @staticmethod
    def preprocess(image: torch.Tensor) -> torch.Tensor:
        """uint8 ``(B, H, W, 3)`` or ``(B, 3, H, W)`` -> float ``(B, 3, H, W)`` in [-1, 1]."""
        if image.ndim == 4 and image.shape[-1] in (1, 3) and image.shape[1] not in (1, 3):
            image = image.permute(0, 3, 1, 2)
        if image.dtype == torch.uint8:
            image = image.float() / 127.5 - 1.0
        return image

    def encode(self, image: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Posterior ``(mean, logvar)``, each ``(B, C_lat, h, w)``; logvar is clipped."""
        moments = self.quant_conv(self.encoder(self.preprocess(image)))
        mean, logvar = moments.chunk(2, dim=1)
        return mean, logvar.clamp(*self.config.logvar_clip)

    def decode(self, z: torch.Tensor) -> torch.Tensor:
        """Latent ``(B, C_lat, h, w)`` -> image ``(B, 3, H, W)`` in about [-1, 1]."""
        return self.decoder(self.post_quant_conv(z))

    @torch.no_grad()
    def latent_vector(self, image: torch.Tensor) -> torch.Tensor:
        """Posterior mean flattened to ``(B, latent_dim)`` in ``LATENT_LAYOUT`` (h, w, c) order."""
        mean, _ = self.encode(image)
        return mean.permute(0, 2, 3, 1).reshape(mean.shape[0], -1)

    def decode_vector(self, z: torch.Tensor) -> torch.Tensor:
        """Inverse of the flattening in :meth:`latent_vector`, then :meth:`decode`."""
        c, h, w = self.config.latent_shape
        return self.decode(z.reshape(z.shape[0], h, w, c).permute(0, 3, 1, 2))

    def forward(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, dict[str, float]]:
        return self.compute_loss(batch)

    def compute_loss(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, dict[str, float]]:
        x = self.preprocess(batch["image"])
        size = self.config.image_size
        if x.ndim != 4 or x.shape[1:] != (self.config.in_channels, size, size):
            raise ConfigError(
                f"VAE batch: image: expected (B, {self.config.in_channels}, {size}, {size}), "
                f"got {tuple(batch['image'].shape)}"
            )
        mean, logvar = self.encode(x)
        z = mean + torch.exp(0.5 * logvar) * torch.randn_like(mean)  # posterior sample
        recon = self.decode(z)
        mse = F.mse_loss(recon, x)
        kl = 0.5 * (mean.pow(2) + logvar.exp() - 1.0 - logvar).sum(dim=(1, 2, 3)).mean()
        loss = mse + self.config.beta * kl
        return loss, {"vae_loss": loss.item(), "mse": mse.item(), "kl": kl.item()}
