"""Configuration of the baselines: one dataclass per method, nested in ``BaselineConfig``,
which takes the shared parts (model input, labels, optimiser, seed) from a V-STRONG
``TrainConfig`` so that all three methods train from the same labels and features."""

from __future__ import annotations

import copy
import dataclasses
import os
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import yaml

from vstrong.labels import LabelConfig
from vstrong.models.model import ModelConfig
from vstrong.training.calibrate import CalibrationConfig
from vstrong.training.config import OptimConfig, TrainConfig
from vstrong.utils.config import ConfigFieldError, from_plain
from vstrong.utils.plain import to_plain

SchmidInput = Literal["pixels", "features"]


@dataclass
class SchmidConfig:
    """Schmid et al. 2022: an autoencoder that learns to reconstruct traversed terrain only."""

    input: SchmidInput = "pixels"
    """What is reconstructed: ``pixels`` (the normalised RGB image, as in the original) or
    ``features`` (the frozen encoder's multi-scale features at its finest stride). Pixels
    is the default because it is the published method; ``features`` is the variant on the
    same representation as V-STRONG."""
    channels: tuple[int, ...] = (16, 32, 64)
    """Pixel AE: channels of the stride-2 conv stages (the code sits at stride
    2**len(channels)); features AE: hidden widths of the 1x1 MLP (first entry used)."""
    bottleneck: int = 8
    """Channels of the code. Small on purpose: an autoencoder with a wide code learns the
    identity and reconstructs everything, safe terrain or not."""
    error_window: int = 5
    """Pixel AE: side of the box filter averaging the squared error (a local, SSIM-like
    window, so single noisy pixels do not decide the cost). 1 disables it."""
    calibration_quantile: float = 0.95
    """The error scale e_q is this quantile of the error over the training trajectory
    pixels; cost = 1 - 2**(-e / e_q), so e = e_q gives cost 0.5."""
    epochs: int = 8
    """Passes over the labelled frames (trained from scratch, so more than V-STRONG's 1;
    8 keeps a 120-frame 320x240 run near two minutes on 2 CPU cores)."""
    flip: bool = True
    """Random horizontal flips of the training frames (cheap augmentation for few frames)."""

    def __post_init__(self) -> None:
        if not self.channels or min(self.channels) < 1:
            raise ConfigFieldError("channels", f"must be positive integers, got {self.channels}")
        for name in ("bottleneck", "error_window", "epochs"):
            _at_least(self, name, 1)
        if not 0.0 < self.calibration_quantile <= 1.0:
            raise ConfigFieldError(
                "calibration_quantile", f"must be in (0, 1], got {self.calibration_quantile}"
            )


@dataclass
class SeoConfig:
    """Seo et al. 2023: PU learning with a normalising flow, plus image-level SimCLR."""

    dim: int = 16
    """Dimension of the per-pixel feature the flow models."""
    hidden: int = 64
    """Channels of the trainable projection (a small FPN over the frozen encoder)."""
    flow_layers: int = 6
    """Affine coupling layers of the RealNVP flow."""
    flow_hidden: int = 64
    """Hidden width of each coupling layer's scale/translation MLP."""
    class_prior: float = 0.3
    """pi: the assumed fraction of traversable pixels among the unlabelled
    (outside-trajectory) samples, used by the non-negative PU risk."""
    nnpu_beta: float = 0.0
    """nnPU: the negative-risk estimate may go this far below 0 before the step is
    turned into gradient ascent on it (Kiryo et al. 2017)."""
    nnpu_gamma: float = 1.0
    """nnPU: step weight of that gradient-ascent correction."""
    nll_weight: float = 1.0
    """Weight of the flow's negative log-likelihood (per dimension) of the positives. It
    trains the flow only: the features are detached there, so the projection cannot
    shrink them to inflate the density."""
    pu_weight: float = 1.0
    """Weight of the nnPU risk (trains flow, classifier calibration and projection)."""
    contrastive_weight: float = 0.1
    """Weight of the image-level SimCLR (NT-Xent) term on the projection."""
    contrastive_images: int = 4
    """Images per contrastive batch (two augmented views each); the step's frames,
    topped up with random training frames."""
    contrastive_tau: float = 0.2
    """NT-Xent temperature."""
    crop_scale: tuple[float, float] = (0.35, 1.0)
    """Random resized crop: range of the crop's area fraction."""
    crop_size: tuple[int, int] = (160, 128)
    """(W, H) the crops are resized to (rounded to the encoder's input multiple); smaller
    than the model input to keep the extra encoder passes cheap."""
    jitter: float = 0.3
    """Colour jitter strength: brightness, contrast and saturation factors in
    [1 - jitter, 1 + jitter]."""
    epochs: int = 4
    """Passes over the labelled frames."""

    def __post_init__(self) -> None:
        for name in ("dim", "hidden", "flow_layers", "flow_hidden", "epochs"):
            _at_least(self, name, 1)
        _at_least(self, "contrastive_images", 2)  # NT-Xent needs another image to contrast
        if not 0.0 < self.class_prior < 1.0:
            raise ConfigFieldError("class_prior", f"must be in (0, 1), got {self.class_prior}")
        if not self.contrastive_tau > 0:
            raise ConfigFieldError(
                "contrastive_tau", f"must be positive, got {self.contrastive_tau}"
            )
        lo, hi = self.crop_scale
        if not 0.0 < lo <= hi <= 1.0:
            raise ConfigFieldError(
                "crop_scale", f"must be (low, high) with 0 < low <= high <= 1, got {lo, hi}"
            )
        if min(self.crop_size) < 1:
            raise ConfigFieldError("crop_size", f"must be positive, got {self.crop_size}")
        if not 0.0 <= self.jitter < 1.0:
            raise ConfigFieldError("jitter", f"must be in [0, 1), got {self.jitter}")


def _at_least(config: object, name: str, low: int) -> None:
    value = getattr(config, name)
    if value < low:
        raise ConfigFieldError(name, f"must be >= {low}, got {value}")


@dataclass
class BaselineConfig:
    """A baseline run: the shared parts of a ``TrainConfig`` plus the method settings."""

    model: ModelConfig = field(default_factory=ModelConfig)
    """Encoder and input size (the decoder settings are V-STRONG's and unused here)."""
    labels: LabelConfig = field(default_factory=LabelConfig)
    """Footprint labels, shared with V-STRONG (the same label cache is read)."""
    optim: OptimConfig = field(default_factory=OptimConfig)
    """lr, weight decay and batch size are used; the epochs come from the method config."""
    seed: int = 0
    """Seeds initialisation, frame order and augmentations."""
    device: str = "cpu"
    cache_dir: Path | None = None
    """Label and feature cache root (default: inside each log folder), as TrainConfig."""
    max_frames: int | None = None
    """At most this many labelled frames per log, evenly spaced (None: all)."""
    checkpoint_every: int = 200
    """Steps between resumable checkpoints (the final one is always written)."""
    calibration: CalibrationConfig = field(default_factory=CalibrationConfig)
    """The score -> cost calibration fitted after training, as V-STRONG's."""
    schmid: SchmidConfig = field(default_factory=SchmidConfig)
    seo: SeoConfig = field(default_factory=SeoConfig)

    @classmethod
    def from_train_config(
        cls, config: TrainConfig, schmid: SchmidConfig | None = None, seo: SeoConfig | None = None
    ) -> BaselineConfig:
        """The shared fields of ``config`` (deep-copied) plus method settings."""
        return cls(
            model=copy.deepcopy(config.model),
            labels=copy.deepcopy(config.labels),
            optim=copy.deepcopy(config.optim),
            seed=config.seed,
            device=config.device,
            cache_dir=config.cache_dir,
            max_frames=config.max_frames,
            checkpoint_every=config.checkpoint_every,
            calibration=copy.deepcopy(config.calibration),
            schmid=schmid if schmid is not None else SchmidConfig(),
            seo=seo if seo is not None else SeoConfig(),
        )

    def shared_train_config(self) -> TrainConfig:
        """The parts shared with V-STRONG as a ``TrainConfig`` (its other fields at their
        defaults), so the same checks (``check_can_train``) refuse the same values."""
        return TrainConfig(
            model=copy.deepcopy(self.model),
            labels=copy.deepcopy(self.labels),
            optim=copy.deepcopy(self.optim),
            seed=self.seed,
            device=self.device,
            cache_dir=self.cache_dir,
            max_frames=self.max_frames,
            checkpoint_every=self.checkpoint_every,
            calibration=copy.deepcopy(self.calibration),
        )

    def to_dict(self) -> dict[str, Any]:
        """Plain data (YAML-safe)."""
        return to_plain(dataclasses.asdict(self))

    def to_yaml(self) -> str:
        return yaml.safe_dump(self.to_dict(), sort_keys=False)

    @classmethod
    def from_dict(
        cls, data: dict[str, Any], source: str | os.PathLike[str] | None = None
    ) -> BaselineConfig:
        """Inverse of :meth:`to_dict`, strict: unknown keys and wrongly typed or impossible
        values raise ``ConfigError`` naming ``source`` and the dotted key."""
        if isinstance(data, dict) and "calibration" not in data:
            # Written before calibration existed: that run trained on every frame (see
            # vstrong.training.config.config_from_dict).
            data = {**data, "calibration": {"holdout_every": 0}}
        return from_plain(cls, data, source=source)


BASELINE_SETTINGS = ("schmid", "seo")
"""The per-method fields of :class:`BaselineConfig`."""


def method_config_class(method: str) -> type:
    """:class:`BaselineConfig` with only ``method``'s own settings (the other baselines'
    dropped): what ``vstrong train METHOD`` offers as ``--config.*`` flags, so no flag of
    another method is accepted and ignored. :func:`to_baseline_config` turns an instance
    into the stored :class:`BaselineConfig`."""
    if method not in BASELINE_SETTINGS:
        raise ValueError(f"{method!r} is not a baseline (one of {', '.join(BASELINE_SETTINGS)})")
    hints = typing.get_type_hints(BaselineConfig)
    fields = []
    for f in dataclasses.fields(BaselineConfig):
        if f.name in BASELINE_SETTINGS and f.name != method:
            continue
        default = (
            dataclasses.field(default_factory=f.default_factory)
            if f.default_factory is not dataclasses.MISSING
            else dataclasses.field(default=f.default)
        )
        fields.append((f.name, hints[f.name], default))
    return dataclasses.make_dataclass(f"{method.capitalize()}RunConfig", fields)


def to_baseline_config(config: object) -> BaselineConfig:
    """The :class:`BaselineConfig` of an instance of :func:`method_config_class` (the
    other baselines' settings at their defaults)."""
    return BaselineConfig(**{f.name: getattr(config, f.name) for f in dataclasses.fields(config)})  # type: ignore[arg-type]
