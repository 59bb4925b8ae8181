"""PyTorch models of Latent Diffusion Planning: VAE, latent planner, IDM, policy, DP baseline.

See ``docs/models.md``. Every trainable model exposes ``compute_loss(batch) -> (loss, metrics)``
and a pydantic config with ``preset("paper" | "tiny" | ...)``.
"""

from ldp_models.common import count_parameters
from ldp_models.diffusion import DiffusionConfig, NoiseSchedule
from ldp_models.dp_baseline import DiffusionPolicy, DPConfig
from ldp_models.idm import IDMConfig, InverseDynamics, window_to_pairs
from ldp_models.normalizer import Normalizer
from ldp_models.planner import ConditionalUnet1D, LatentPlanner, PlannerConfig
from ldp_models.policy import LDPPolicy, LDPPolicyConfig
from ldp_models.vae import VAE, VAEConfig

__all__ = [
    "VAE",
    "ConditionalUnet1D",
    "DPConfig",
    "DiffusionConfig",
    "DiffusionPolicy",
    "IDMConfig",
    "InverseDynamics",
    "LDPPolicy",
    "LDPPolicyConfig",
    "LatentPlanner",
    "NoiseSchedule",
    "Normalizer",
    "PlannerConfig",
    "VAEConfig",
    "count_parameters",
    "window_to_pairs",
]
