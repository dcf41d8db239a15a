"""Training configuration: the paper's defaults (Adam, lr 1e-3, batch 2, 1 epoch,
tau 0.05, mask weight 0.05)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from vstrong.labels import LabelConfig
from vstrong.models.model import ModelConfig
from vstrong.utils.plain import to_plain


@dataclass
class OptimConfig:
    """Optimiser and schedule."""

    lr: float = 1e-3
    """Adam learning rate (paper: 1e-3)."""
    weight_decay: float = 0.0
    batch_size: int = 2
    """Frames per optimiser step, over all processes (paper: 2)."""
    epochs: int = 1
    """Passes over the labelled frames (paper: 1)."""


@dataclass
class LossConfig:
    """The pixel contrastive loss."""

    tau: float = 0.05
    """Temperature (paper: 0.05)."""
    mask_weight: float = 0.05
    """w in (1 - w) L(traj) + w L(mask); 0 = "w/o mask", 1 = "solely mask" (paper: 0.05)."""


@dataclass
class TrainConfig:
    """Everything that defines a training run; written to ``<run>/config.yaml``."""

    model: ModelConfig = field(default_factory=ModelConfig)
    labels: LabelConfig = field(default_factory=LabelConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    seed: int = 0
    """Seeds decoder initialisation and the frame order of every epoch."""
    device: str = "cpu"
    """torch device: cpu, cuda, cuda:1 ..."""
    cache_dir: Path | None = None
    """Where label and feature caches go; default: inside each log folder (``<log>/cache``)."""
    checkpoint_every: int = 200
    """Steps between resumable checkpoints (the final one is always written)."""
    ema_warmup_steps: int = 0
    """EMA warm-up: step t uses alpha_t = min(alpha, (1 + t) / (warmup + t)) so z can follow
    the decoder early in short runs; 0 = the paper's constant alpha."""
    max_frames: int | None = None
    """Use at most this many labelled frames per log, evenly spaced (None: all)."""

    def to_dict(self) -> dict[str, Any]:
        return to_plain(dataclasses.asdict(self))

    def to_yaml(self) -> str:
        return yaml.safe_dump(self.to_dict(), sort_keys=False)


def config_from_dict(data: dict[str, Any]) -> TrainConfig:
    """Rebuild a TrainConfig from :meth:`TrainConfig.to_dict` output (unknown keys rejected)."""
    return build_dataclass(TrainConfig, data)


def build_dataclass(cls: Any, data: Any) -> Any:
    """Rebuild dataclass ``cls`` from nested plain data (unknown keys rejected)."""
    if not dataclasses.is_dataclass(cls) or not isinstance(data, dict):
        return data
    hints = {f.name: f for f in dataclasses.fields(cls)}
    unknown = set(data) - set(hints)
    if unknown:
        raise ValueError(f"unknown {cls.__name__} keys: {sorted(unknown)}")
    kwargs = {}
    for name, f in hints.items():
        if name not in data:
            continue
        default = f.default_factory() if f.default_factory is not dataclasses.MISSING else f.default  # type: ignore[misc]
        value = data[name]
        if dataclasses.is_dataclass(default):
            value = build_dataclass(type(default), value)
        elif isinstance(default, tuple) and isinstance(value, list):
            value = tuple(value)
        elif name == "cache_dir" and value is not None:
            value = Path(value)
        kwargs[name] = value
    return cls(**kwargs)
