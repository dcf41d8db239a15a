"""The built-in methods: V-STRONG and the baselines of Schmid et al. and Seo et al."""

from __future__ import annotations

import copy
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from vstrong.baselines import BaselineConfig, SchmidConfig, SchmidModel, SeoConfig, SeoModel
from vstrong.baselines.config import method_config_class, to_baseline_config
from vstrong.baselines.train import train_baseline
from vstrong.logs import Log
from vstrong.methods.registry import Method
from vstrong.models.checkpoint import load_model
from vstrong.models.model import TraversabilityModel
from vstrong.training.config import TrainConfig
from vstrong.training.trainer import TrainResult, train

SHARED_FLAGS = {
    "encoder": "model.encoder",
    "lr": "optim.lr",
    "batch_size": "optim.batch_size",
    "proposer": "labels.proposer.name",
    "device": "device",
    "cache_dir": "cache_dir",
    "max_frames": "max_frames",
    "seed": "seed",
}
"""Short flags every built-in method takes (``--lr`` for ``--config.optim.lr`` ...)."""


def _fit_vstrong(
    config: TrainConfig,
    logs: Sequence[str | Path | Log],
    out: Path,
    resume: bool = True,
    progress: bool = True,
) -> TrainResult:
    return train(config, logs, out, resume=resume, progress=progress)


VSTRONG = Method(
    name="vstrong",
    label="V-STRONG",
    model_class=TraversabilityModel,
    config_class=TrainConfig,
    fit=_fit_vstrong,
    from_train_config=lambda config, _settings: config,
    build=lambda model_config, _settings: TraversabilityModel(model_config),
    describe=lambda m: (m.config, None),
    metadata=lambda m: {"dim": str(m.config.decoder.dim)},
    flags={**SHARED_FLAGS, "epochs": "optim.epochs", "mask_weight": "loss.mask_weight"},
    load=lambda folder, weights: load_model(folder, encoder_weights=weights),
)


def _baseline(name: str, label: str, model_class: type, settings_class: type) -> Method:
    def fit(
        config: Any,
        logs: Sequence[str | Path | Log],
        out: Path,
        resume: bool = True,
        progress: bool = True,
    ) -> TrainResult:
        bc = config if isinstance(config, BaselineConfig) else to_baseline_config(config)
        return train_baseline(name, bc, logs, out, progress=progress, resume=resume)

    def from_train_config(config: TrainConfig, settings: Any) -> BaselineConfig:
        return BaselineConfig.from_train_config(config, **{name: copy.deepcopy(settings)})

    return Method(
        name=name,
        label=label,
        model_class=model_class,
        config_class=method_config_class(name),
        fit=fit,
        from_train_config=from_train_config,
        build=model_class,
        settings_class=settings_class,
        flags={**SHARED_FLAGS, "epochs": f"{name}.epochs"},
        # V-STRONG's decoder, EMA and epoch count; a baseline's epochs are its own
        ignored=("optim.epochs", "model.decoder", "model.ema_alpha"),
    )


SCHMID = _baseline("schmid", "Schmid et al.", SchmidModel, SchmidConfig)
SEO = _baseline("seo", "Seo et al.", SeoModel, SeoConfig)
