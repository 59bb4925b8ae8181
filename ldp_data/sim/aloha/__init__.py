"""ALOHA sim (bimanual ViperX) transfer-cube: scenes from ``gym-aloha``'s assets, a scripted
policy, and a generator that writes ACT-format episodes or store episodes.

Importing this package does not import MuJoCo; the scene is built on first use.
"""

from ldp_data.sim.aloha.generate import (
    GeneratedEpisode,
    GenerationSummary,
    GeneratorConfig,
    NoiseConfig,
    TransferCubeGenerator,
    generate_episodes,
    run_generation,
    write_act_episode,
)

__all__ = [
    "GeneratedEpisode",
    "GenerationSummary",
    "GeneratorConfig",
    "NoiseConfig",
    "TransferCubeGenerator",
    "generate_episodes",
    "run_generation",
    "write_act_episode",
]
