"""Training: geographic batch-hard triplet loss, pair batch sampler, augmentation, the loop.

Entry points: `train` / `train_from_files` (the loop), `load_trained_model` (a finished run's
network, for evaluation), `load_config` / `TrainConfig` (the YAML schema).
"""

from ualpr.training.checkpoints import load_trained_model
from ualpr.training.config import TrainConfig, load_config, parse_config
from ualpr.training.trainer import train, train_from_files

__all__ = ["TrainConfig", "load_config", "load_trained_model", "parse_config", "train",
           "train_from_files"]
