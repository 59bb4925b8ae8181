"""Small helpers shared by the model files."""

from __future__ import annotations

import torch.nn as nn


def count_parameters(module: nn.Module) -> int:
    """Number of parameters (works on the meta device, so paper sizes cost nothing)."""
    return sum(p.numel() for p in module.parameters())
