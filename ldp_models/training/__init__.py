"""Model-agnostic training: :func:`train` runs any model with ``compute_loss(batch)``."""

from ldp_models.training.loop import TrainConfig, TrainResult, load_checkpoint, lr_at, train

__all__ = ["TrainConfig", "TrainResult", "load_checkpoint", "lr_at", "train"]
