"""Training: feature cache, trainer (single process or torch.distributed), adaptation."""

from vstrong.training.config import LossConfig, OptimConfig, TrainConfig, config_from_dict
from vstrong.training.distributed import DistContext, init_distributed
from vstrong.training.features import FeatureCache, feature_key
from vstrong.training.trainer import StopTraining, TrainResult, adapt, load_run_config, train

__all__ = [
    "DistContext",
    "FeatureCache",
    "LossConfig",
    "OptimConfig",
    "StopTraining",
    "TrainConfig",
    "TrainResult",
    "adapt",
    "config_from_dict",
    "feature_key",
    "init_distributed",
    "load_run_config",
    "train",
]
