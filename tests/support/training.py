"""Small training configs for tests: a 128x96 model input, a 16-d decoder and few point
samples per frame, so a run on a tiny log takes seconds."""

from __future__ import annotations

from vstrong.labels import LabelConfig, SamplingConfig
from vstrong.models.decoder import DecoderConfig
from vstrong.models.model import ModelConfig
from vstrong.training import (
    TrainConfig,
)
from vstrong.training.calibrate import CalibrationConfig
from vstrong.training.config import OptimConfig


def small_config(**kw) -> TrainConfig:
    labels = LabelConfig(
        sampling=SamplingConfig(
            traj_positives=32, traj_negatives=64, mask_positives=32, mask_negatives=64
        )
    )
    cfg = TrainConfig(
        model=ModelConfig(
            input_width=128, input_height=96, decoder=DecoderConfig(dim=16, hidden=32)
        ),
        labels=labels,
        # One pass over the tiny logs, as the tests' step counts assume (the default
        # min_steps would repeat a 6-step pass 17 times); min_steps has its own tests.
        optim=OptimConfig(min_steps=0),
        # Every frame trained on, as the tests' frame and step counts assume; the frames
        # held back for the calibration fit have their own tests.
        calibration=CalibrationConfig(holdout_every=0),
        checkpoint_every=3,
        **kw,
    )
    return cfg
