"""Training runs: configs and presets (:mod:`exdof.train.configs`), the loop with checkpoints,
resumption and DDP (:mod:`exdof.train.run`)."""

from exdof.train.configs import MODELS, TRAIN_PRESETS, NetConfig, OptimConfig, TrainConfig, resolve, run_config
from exdof.train.run import TrainError, train

__all__ = [
    "MODELS",
    "TRAIN_PRESETS",
    "NetConfig",
    "OptimConfig",
    "TrainConfig",
    "TrainError",
    "resolve",
    "run_config",
    "train",
]
