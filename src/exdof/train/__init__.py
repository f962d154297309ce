"""Training runs: configs and presets (:mod:`exdof.train.configs`), the loop with checkpoints,
resumption and DDP (:mod:`exdof.train.run`)."""

from exdof.train.configs import MODELS, PRESETS, TrainConfig, resolve
from exdof.train.run import TrainError, train

__all__ = ["MODELS", "PRESETS", "TrainConfig", "TrainError", "resolve", "train"]
