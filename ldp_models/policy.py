"""LDP at test time (Algorithm 1, receding horizon) and joint planner + IDM training.

Per control chunk :meth:`LDPPolicy.act`:

1. build the current observation vector ``s0`` (VAE posterior mean of the image, flattened,
   plus proprio; each key normalised);
2. sample a plan of ``H_p`` future states with the planner (DDPM-100 or DDIM-k);
3. keep the first ``H_a`` states and form the pairs ``(s0, s1), (s1, s2), ..., (s_{Ha-1}, s_Ha)``;
4. denoise all ``H_a`` actions in ONE batched IDM call (each depends only on its own pair,
   so this equals the paper's one-by-one loop), unnormalise and return them.

Training: :meth:`LDPPolicy.compute_loss` takes ``{"planner": planner_batch, "idm": idm_batch}``
and returns ``alpha_planner * L_plan + alpha_idm * L_idm`` (one gradient over both models,
as in the original), so the planner and the IDM can be fed from different subsets.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Mapping

import torch
import torch.nn as nn
from pydantic import BaseModel, ConfigDict, Field

from ldp_data.errors import ConfigError
from ldp_models.idm import InverseDynamics
from ldp_models.normalizer import Normalizer
from ldp_models.planner import LatentPlanner
from ldp_models.vae import VAE


class LDPPolicyConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")

    action_horizon: int = Field(4, ge=1)
    """H_a, actions executed per plan (must be <= the planner's H_p)."""
    obs_keys: list[str] = ["latent", "robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos"]
    """Order of the observation vector; each key is normalised with its own statistics."""
    latent_key: str = "latent"
    image_key: str = "agentview_image"
    """When ``latent_key`` is absent from an observation dict, this image is VAE-encoded."""
    action_key: str = "action"
    planner_sampler: str = Field("ddpm", pattern="^(ddpm|ddim)$")
    planner_steps: int = Field(10, ge=1)
    """DDIM steps for the planner (DDPM always runs every training step)."""
    idm_sampler: str = Field("ddpm", pattern="^(ddpm|ddim)$")
    idm_steps: int = Field(10, ge=1)
    planner_eta: float | None = Field(None, ge=0.0, le=1.0)
    """DDIM noise for the planner (None: the schedule's default, 0 = deterministic)."""
    idm_eta: float | None = Field(None, ge=0.0, le=1.0)
    alpha_planner: float = 1.0
    alpha_idm: float = 1.0
    seed: int | None = None
    """Seed of the sampling generator (None: torch's global RNG)."""


class LDPPolicy(nn.Module):
    def __init__(
        self,
        planner: LatentPlanner,
        idm: InverseDynamics,
        *,
        vae: VAE | None = None,
        normalizer: Normalizer | None = None,
        config: LDPPolicyConfig | None = None,
    ) -> None:
        super().__init__()
        self.config = config or LDPPolicyConfig()
        if planner.config.obs_dim != idm.config.obs_dim:
            raise ConfigError(
                f"LDP policy: planner obs_dim {planner.config.obs_dim} != IDM obs_dim {idm.config.obs_dim}"
            )
        if self.config.action_horizon > planner.config.horizon:
            raise ConfigError(
                f"LDP policy: action_horizon {self.config.action_horizon} exceeds the planner "
                f"horizon {planner.config.horizon}"
            )
        self.planner = planner
        self.idm = idm
        self.vae = vae.requires_grad_(False) if vae is not None else None  # trained separately
        self.normalizer = normalizer or Normalizer()
        self._queue: deque[torch.Tensor] = deque()
        self._seed: int | None = None
        self._generator: torch.Generator | None = None
        self.last_plan: torch.Tensor | None = None
        self.reset()

    @property
    def device(self) -> torch.device:
        return next(self.planner.parameters()).device

    # -- training -------------------------------------------------------------------------
    def forward(self, batch: Mapping[str, dict[str, torch.Tensor]]):
        return self.compute_loss(batch)

    def compute_loss(self, batch: Mapping[str, dict[str, torch.Tensor]]) -> tuple[torch.Tensor, dict[str, float]]:
        lp, mp = self.planner.compute_loss(batch["planner"])
        li, mi = self.idm.compute_loss(batch["idm"])
        loss = self.config.alpha_planner * lp + self.config.alpha_idm * li
        return loss, {"loss": loss.item(), **mp, **mi}

    # -- inference ------------------------------------------------------------------------
    def reset(self, seed: int | None = None) -> None:
        """Forget queued actions and the last plan; re-seed the sampler if a seed is given."""
        self._queue.clear()
        self.last_plan = None
        self._seed = self.config.seed if seed is None else seed
        self._generator = None  # (re)built on the model's device at the next plan

    def _sampling_generator(self, device: torch.device) -> torch.Generator | None:
        if self._seed is None:
            return None
        if self._generator is None or self._generator.device != device:
            self._generator = torch.Generator(device=device).manual_seed(self._seed)
        return self._generator

    def obs_vector(self, obs: Mapping[str, torch.Tensor] | torch.Tensor) -> torch.Tensor:
        """Normalised observation vectors ``(B, D)``.

        ``obs`` is either a raw vector ``(D,)``/``(B, D)`` (normalised with key ``"obs"``
        when the normaliser has it, else taken as already normalised) or a dict of raw
        per-key arrays in ``config.obs_keys`` (an image under ``config.image_key`` is
        encoded with the VAE when the latent itself is missing).
        """
        dev = self.device
        if not isinstance(obs, Mapping):
            x = torch.as_tensor(obs, device=dev, dtype=torch.float32)
            x = x.unsqueeze(0) if x.ndim == 1 else x
            return self.normalizer.normalize("obs", x) if "obs" in self.normalizer else x
        c = self.config
        single = self._is_single(obs)
        parts = []
        for key in c.obs_keys:
            if key in obs:
                v = torch.as_tensor(obs[key], device=dev).float()
                v = v.unsqueeze(0) if single else v
                v = v.reshape(v.shape[0], -1)  # (B, d); a (h, w, c) latent flattens as hwc
            elif key == c.latent_key and self.vae is not None and c.image_key in obs:
                img = torch.as_tensor(obs[c.image_key], device=dev)
                v = self.vae.latent_vector(img.unsqueeze(0) if single else img)
            else:
                raise ConfigError(f"LDP policy: observation has no key {key!r} (has {sorted(obs)})")
            if key in self.normalizer:
                v = self.normalizer.normalize(key, v)
            parts.append(v)
        x = torch.cat(parts, dim=-1)
        if x.shape[-1] != self.planner.config.obs_dim:
            raise ConfigError(
                f"LDP policy: observation vector has {x.shape[-1]} values, the planner expects "
                f"{self.planner.config.obs_dim}"
            )
        return x

    @torch.no_grad()
    def plan_actions(self, s0: torch.Tensor) -> torch.Tensor:
        """Normalised ``s0 (B, D)`` -> normalised actions ``(B, H_a, A)``; sets ``last_plan``."""
        c = self.config
        gen = self._sampling_generator(s0.device)
        plan = self.planner.sample(
            s0, sampler=c.planner_sampler, num_inference_steps=c.planner_steps, eta=c.planner_eta, generator=gen
        )  # (B, H_p, D)
        self.last_plan = plan
        B, Ha, D = s0.shape[0], c.action_horizon, s0.shape[-1]
        states = torch.cat([s0.unsqueeze(1), plan[:, :Ha]], dim=1)  # (B, H_a + 1, D)
        s = states[:, :-1].reshape(B * Ha, D)
        s_next = states[:, 1:].reshape(B * Ha, D)
        actions = self.idm.sample(  # one batched call for every pair of every batch element
            s, s_next, sampler=c.idm_sampler, num_inference_steps=c.idm_steps, eta=c.idm_eta, generator=gen
        )
        return actions.reshape(B, Ha, -1)

    @torch.no_grad()
    def act(self, obs: Mapping[str, torch.Tensor] | torch.Tensor) -> torch.Tensor:
        """One action chunk: ``(H_a, A)`` for a single observation, ``(B, H_a, A)`` for a batch."""
        single = self._is_single(obs)
        actions = self.plan_actions(self.obs_vector(obs))
        if self.config.action_key in self.normalizer:
            actions = self.normalizer.unnormalize(self.config.action_key, actions)
        return actions[0] if single else actions

    @torch.no_grad()
    def select_action(self, obs: Mapping[str, torch.Tensor] | torch.Tensor) -> torch.Tensor:
        """One action ``(A,)`` for one observation; re-plans when the chunk is used up."""
        if not self._queue:
            self._queue.extend(self.act(obs))
        return self._queue.popleft()

    def _is_single(self, obs: Mapping[str, torch.Tensor] | torch.Tensor) -> bool:
        if not isinstance(obs, Mapping):
            return torch.as_tensor(obs).ndim == 1
        c = self.config
        for key in c.obs_keys:
            if key in obs:
                v = torch.as_tensor(obs[key])
                # a latent may come as (h, w, c) / (D,) for one frame
                return v.ndim == 1 or (key == c.latent_key and v.ndim == 3)
        return torch.as_tensor(obs[c.image_key]).ndim == 3
