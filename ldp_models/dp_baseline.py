"""Diffusion Policy baseline: actions diffused by a ConditionalUnet1D (LDP §14, DP §16.1).

The condition is ``[image features, proprio]`` for the current frame (observation horizon 1):
a ResNet-18-style image encoder with GroupNorm instead of BatchNorm, reduced by a spatial
softmax to keypoint coordinates and a linear layer. The UNet denoises a chunk of ``horizon``
actions (16); :meth:`DiffusionPolicy.act` returns the first ``n_action_steps`` (8).

Batch format of :meth:`DiffusionPolicy.compute_loss`::

    image      (B, 3, H, W) or (B, H, W, 3)  uint8, or float already in [-1, 1]
    proprio    (B, P)                          normalised
    action     (B, horizon, A)                 normalised
    pad_mask   (B, horizon)                    optional, True on end-of-episode padding
"""

from __future__ import annotations

from collections import deque
from collections.abc import Mapping

import torch
import torch.nn as nn
import torch.nn.functional as F
from pydantic import BaseModel, ConfigDict, Field, model_validator

from ldp_data.errors import ConfigError
from ldp_models.diffusion import DiffusionConfig, NoiseSchedule, masked_mse
from ldp_models.normalizer import Normalizer
from ldp_models.planner import ConditionalUnet1D
from ldp_models.vae import VAE


class DPConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")

    action_dim: int = 7
    proprio_dim: int = 9
    image_size: int = 64
    horizon: int = Field(16, ge=4)
    n_action_steps: int = Field(8, ge=1)
    # image encoder
    stem_channels: int = 64
    stage_channels: list[int] = [64, 128, 256, 512]
    stage_blocks: list[int] = [2, 2, 2, 2]
    stem_pool: bool = True
    """7x7 stride-2 stem + max-pool as in ResNet-18; False: a 3x3 stride-1 stem (small images)."""
    num_keypoints: int = 32
    feature_dim: int = 64
    # action UNet
    down_dims: list[int] = [256, 512, 1024]
    diffusion_step_embed_dim: int = 256
    kernel_size: int = 5
    n_groups: int = 8
    mask_padding: bool = False
    full_res_skip: bool = False
    """Feed the UNet's full-resolution skip to its output (see PlannerConfig.full_res_skip)."""
    diffusion: DiffusionConfig = DiffusionConfig()
    image_key: str | None = "agentview_image"
    """None: a state-space DP, conditioned on the low-dim vector alone (no image encoder)."""
    proprio_keys: list[str] = ["robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos"]
    action_key: str = "action"

    @model_validator(mode="after")
    def _check(self) -> DPConfig:
        if len(self.stage_channels) != len(self.stage_blocks):
            raise ValueError(
                f"stage_blocks: needs one entry per stage_channels entry ({len(self.stage_channels)}), "
                f"got {len(self.stage_blocks)}"
            )
        if self.n_action_steps > self.horizon:
            raise ValueError(f"n_action_steps: {self.n_action_steps} exceeds horizon {self.horizon}")
        return self

    @classmethod
    def preset(cls, name: str, **overrides: object) -> DPConfig:
        """``paper`` (ResNet-18 GN + UNet [256,512,1024]) or ``tiny`` (CPU tests)."""
        presets: dict[str, dict[str, object]] = {
            "paper": {},
            "tiny": {
                "stem_channels": 16,
                "stage_channels": [16, 32, 32, 64],
                "stage_blocks": [1, 1, 1, 1],
                "stem_pool": False,
                "num_keypoints": 16,
                "feature_dim": 32,
                "down_dims": [32, 64, 128],
                "diffusion_step_embed_dim": 32,
            },
        }
        if name not in presets:
            raise ConfigError(f"DP preset: expected one of {sorted(presets)}, got {name!r}")
        return cls(**{**presets[name], **overrides})


def _gn(c: int) -> nn.GroupNorm:
    return nn.GroupNorm(max(1, c // 16), c)  # robomimic's replacement of BatchNorm


class BasicBlock(nn.Module):
    def __init__(self, c_in: int, c_out: int, stride: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(c_in, c_out, 3, stride, 1, bias=False)
        self.norm1 = _gn(c_out)
        self.conv2 = nn.Conv2d(c_out, c_out, 3, 1, 1, bias=False)
        self.norm2 = _gn(c_out)
        self.shortcut: nn.Module = nn.Identity()
        if stride != 1 or c_in != c_out:
            self.shortcut = nn.Sequential(nn.Conv2d(c_in, c_out, 1, stride, bias=False), _gn(c_out))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = F.relu(self.norm1(self.conv1(x)))
        return F.relu(self.norm2(self.conv2(h)) + self.shortcut(x))


class SpatialSoftmax(nn.Module):
    """Feature map ``(B, C, H, W)`` -> expected (x, y) of ``K`` learned keypoints ``(B, 2K)``."""

    def __init__(self, c_in: int, num_keypoints: int) -> None:
        super().__init__()
        self.kp = nn.Conv2d(c_in, num_keypoints, 1)
        self.log_temperature = nn.Parameter(torch.zeros(()))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        B, _, H, W = x.shape
        logits = self.kp(x).flatten(2) / self.log_temperature.exp()  # (B, K, HW)
        attn = logits.softmax(dim=-1)
        ys, xs = torch.meshgrid(
            torch.linspace(-1, 1, H, device=x.device),
            torch.linspace(-1, 1, W, device=x.device),
            indexing="ij",
        )
        ex = (attn * xs.reshape(1, 1, -1)).sum(-1)
        ey = (attn * ys.reshape(1, 1, -1)).sum(-1)
        return torch.cat([ex, ey], dim=-1)  # (B, 2K)


class ImageEncoder(nn.Module):
    def __init__(self, c: DPConfig) -> None:
        super().__init__()
        if c.stem_pool:
            stem = [
                nn.Conv2d(3, c.stem_channels, 7, 2, 3, bias=False),
                _gn(c.stem_channels),
                nn.ReLU(),
                nn.MaxPool2d(3, 2, 1),
            ]
        else:
            stem = [nn.Conv2d(3, c.stem_channels, 3, 1, 1, bias=False), _gn(c.stem_channels), nn.ReLU()]
        layers: list[nn.Module] = [*stem]
        prev = c.stem_channels
        for i, (ch, n) in enumerate(zip(c.stage_channels, c.stage_blocks, strict=True)):
            for j in range(n):
                layers.append(BasicBlock(prev, ch, 2 if (j == 0 and i > 0) else 1))
                prev = ch
        self.backbone = nn.Sequential(*layers)
        self.pool = SpatialSoftmax(prev, c.num_keypoints)
        self.proj = nn.Linear(2 * c.num_keypoints, c.feature_dim)

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        return self.proj(self.pool(self.backbone(image)))  # (B, feature_dim)


class DiffusionPolicy(nn.Module):
    def __init__(self, config: DPConfig | None = None, normalizer: Normalizer | None = None):
        super().__init__()
        self.config = config or DPConfig()
        c = self.config
        self.encoder = ImageEncoder(c) if c.image_key is not None else None
        self.net = ConditionalUnet1D(
            input_dim=c.action_dim,
            global_cond_dim=(c.feature_dim if self.encoder is not None else 0) + c.proprio_dim,
            down_dims=c.down_dims,
            step_embed_dim=c.diffusion_step_embed_dim,
            kernel_size=c.kernel_size,
            n_groups=c.n_groups,
            full_res_skip=c.full_res_skip,
        )
        self.schedule = NoiseSchedule(c.diffusion)
        self.normalizer = normalizer or Normalizer()
        self._queue: deque[torch.Tensor] = deque()

    def condition(self, image: torch.Tensor | None, proprio: torch.Tensor) -> torch.Tensor:
        if self.encoder is None:
            return proprio
        if image is None:
            raise ConfigError("DP policy: this policy conditions on an image, but none was given")
        return torch.cat([self.encoder(VAE.preprocess(image)), proprio], dim=-1)

    def forward(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, dict[str, float]]:
        return self.compute_loss(batch)

    def compute_loss(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, dict[str, float]]:
        action = batch["action"]
        c = self.config
        if action.shape[1:] != (c.horizon, c.action_dim):
            raise ConfigError(f"DP batch: action: expected (B, {c.horizon}, {c.action_dim}), got {tuple(action.shape)}")
        cond = self.condition(batch.get("image"), batch["proprio"])
        noise = torch.randn_like(action)
        t = self.schedule.sample_timesteps(action.shape[0], action.device)
        pred = self.net(self.schedule.add_noise(action, noise, t), t, cond)
        pad = batch.get("pad_mask")
        valid = (~pad.bool()) if (pad is not None and c.mask_padding) else None
        loss = masked_mse(pred, noise, valid)
        return loss, {"dp_loss": loss.item()}

    @torch.no_grad()
    def sample(
        self,
        image: torch.Tensor | None,
        proprio: torch.Tensor,
        *,
        sampler: str | None = None,
        num_inference_steps: int | None = None,
        eta: float | None = None,
        generator: torch.Generator | None = None,
    ) -> torch.Tensor:
        """Normalised action chunks ``(B, horizon, A)``."""
        cond = self.condition(image, proprio)
        c = self.config
        return self.schedule.sample(
            lambda x, t: self.net(x, t, cond),
            (cond.shape[0], c.horizon, c.action_dim),
            sampler=sampler,
            num_inference_steps=num_inference_steps,
            eta=eta,
            generator=generator,
            device=cond.device,
            dtype=cond.dtype,
        )

    def reset(self) -> None:
        self._queue.clear()

    @torch.no_grad()
    def act(self, obs: Mapping[str, torch.Tensor], **sample_kwargs: object) -> torch.Tensor:
        """Raw observation dict (one frame) -> unnormalised actions ``(n_action_steps, A)``."""
        c = self.config
        dev = next(self.parameters()).device
        image = None
        if c.image_key is not None:
            if c.image_key not in obs:
                raise ConfigError(f"DP policy: observation has no key {c.image_key!r} (has {sorted(obs)})")
            image = torch.as_tensor(obs[c.image_key], device=dev).unsqueeze(0)
        parts = []
        for key in c.proprio_keys:
            if key not in obs:
                raise ConfigError(f"DP policy: observation has no key {key!r} (has {sorted(obs)})")
            v = torch.as_tensor(obs[key], device=dev, dtype=torch.float32).reshape(1, -1)
            parts.append(self.normalizer.normalize(key, v) if key in self.normalizer else v)
        actions = self.sample(image, torch.cat(parts, dim=-1), **sample_kwargs)[0, : c.n_action_steps]
        if c.action_key in self.normalizer:
            actions = self.normalizer.unnormalize(c.action_key, actions)
        return actions

    @torch.no_grad()
    def select_action(self, obs: Mapping[str, torch.Tensor]) -> torch.Tensor:
        if not self._queue:
            self._queue.extend(self.act(obs))
        return self._queue.popleft()
