"""Training configuration: the paper's defaults (Adam, lr 1e-3, batch 2, 1 epoch,
tau 0.05, mask weight 0.05)."""

from __future__ import annotations

import dataclasses
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

import torch
import yaml

from vstrong.labels import LabelConfig
from vstrong.losses import LOSS_FORMS, LossForm
from vstrong.models.model import ModelConfig
from vstrong.models.uncertainty import UncertaintyConfig
from vstrong.training.calibrate import CalibrationConfig
from vstrong.utils.config import from_plain
from vstrong.utils.errors import ConfigError
from vstrong.utils.plain import to_plain

T = TypeVar("T")

# Device types training can run on; torch.device() also parses "meta", "xla", ... which
# the trainer cannot use.
DEVICE_TYPES = ("cpu", "cuda", "mps")


def _bad(flag: str, key: str, what: str, value: object) -> ConfigError:
    # The CLI spelling first (what the user typed), then the key of config.yaml, since
    # the same check runs for flags and for values read from a file.
    return ConfigError(f"{flag} must be {what}, got {value!r} (config key {key})")


def _is_int(value: object) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _is_number(value: object) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)


def _check_positive_int(value: object, flag: str, key: str) -> None:
    if not _is_int(value) or value < 1:  # type: ignore[operator]
        raise _bad(flag, key, "a positive integer", value)


def _check_finite(
    value: object,
    flag: str,
    key: str,
    what: str,
    lo: float,
    hi: float = math.inf,
    lo_open: bool = False,
) -> None:
    ok = _is_number(value) and math.isfinite(value)  # type: ignore[arg-type]
    if ok:
        v = float(value)  # type: ignore[arg-type]
        ok = (v > lo if lo_open else v >= lo) and v <= hi
    if not ok:
        raise _bad(flag, key, what, value)


def check_device(device: object, flag: str = "--device", key: str = "device") -> str:
    """Refuse a device string torch cannot parse or training cannot use (syntax only;
    :func:`check_device_available` asks the machine)."""
    what = "cpu, cuda, cuda:N or mps"
    if not isinstance(device, str):
        raise _bad(flag, key, what, device)
    try:
        dev = torch.device(device)
    except (RuntimeError, ValueError):
        raise _bad(flag, key, what, device) from None
    if dev.type not in DEVICE_TYPES:
        raise _bad(flag, key, what, device)
    return device


def check_device_available(device: str, flag: str = "--device") -> None:
    """Refuse a device this machine does not have, before any work is done on it."""
    dev = torch.device(check_device(device, flag))
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            build = "a CPU-only build" if torch.version.cuda is None else "no GPU visible"
            raise ConfigError(
                f"{flag} {device}: CUDA is not available on this machine "
                f"(torch {torch.__version__}, {build}); use --device cpu"
            )
        count = torch.cuda.device_count()
        if dev.index is not None and dev.index >= count:
            raise ConfigError(
                f"{flag} {device}: this machine has {count} CUDA device(s) "
                f"(cuda:0 .. cuda:{count - 1})"
            )
    elif dev.type == "mps" and not torch.backends.mps.is_available():
        raise ConfigError(
            f"{flag} {device}: MPS is not available on this machine; use --device cpu"
        )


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
    min_steps: int = 100
    """Train at least this many optimiser steps: when ``epochs`` passes give fewer, the
    run takes as many whole passes as reach it (0 = ``epochs`` only, the paper). One pass
    over a short drive is too few steps to train the decoder: on 60-frame synthetic logs
    (30 steps) held-out AUROC fell to 0.55 (grass-hills) and 0.86 (desert) on some seeds;
    with 100 it was 0.94 and 0.99, logs of 200 frames or more are unchanged, and 200 was
    no better than 100 (``docs/training.md``, "How much data")."""

    def validate(self) -> None:
        """Raise :class:`ConfigError` (naming the flag) for a value training cannot use."""
        _check_finite(self.lr, "--lr", "optim.lr", "a positive finite number", 0.0, lo_open=True)
        _check_finite(
            self.weight_decay,
            "--config.optim.weight-decay",
            "optim.weight_decay",
            "a finite number >= 0",
            0.0,
        )
        _check_positive_int(self.batch_size, "--batch-size", "optim.batch_size")
        _check_positive_int(self.epochs, "--epochs", "optim.epochs")
        if not _is_int(self.min_steps) or self.min_steps < 0:
            raise _bad(
                "--config.optim.min-steps", "optim.min_steps", "an integer >= 0", self.min_steps
            )

    def epochs_for(self, steps_per_epoch: int) -> int:
        """The passes a run takes when one pass is ``steps_per_epoch`` steps: ``epochs``,
        raised to reach ``min_steps``."""
        if steps_per_epoch < 1 or self.min_steps <= steps_per_epoch * self.epochs:
            return self.epochs
        return -(-self.min_steps // steps_per_epoch)


@dataclass
class LossConfig:
    """The pixel contrastive loss."""

    tau: float = 0.05
    """Temperature (paper: 0.05)."""
    mask_weight: float = 0.05
    """w in (1 - w) L(traj) + w L(mask); 0 = "w/o mask", 1 = "solely mask" (paper: 0.05)."""
    form: LossForm = "infonce"
    """The contrastive loss's form (``vstrong.losses``). infonce: each positive pair's own
    term is in its denominator beside the negatives (the loss is >= 0). paper: the negatives
    alone in the denominator, as the paper writes it. InfoNCE is the default because the
    paper form is unbounded below and keeps pushing already separated negatives to the
    antipode: on a real RELLIS-3D frame it saturated the scores to +1 / -1, and AUROC went
    0.893 (paper) -> 0.961 (InfoNCE) over 5 seeds (docs/real-images.md)."""

    def validate(self) -> None:
        """Raise :class:`ConfigError` (naming the flag) for a value training cannot use."""
        # tau divides the similarities: 0 gives inf / NaN logits, a negative one rewards
        # pulling negatives closer.
        _check_finite(
            self.tau, "--config.loss.tau", "loss.tau", "a positive finite number", 0.0, lo_open=True
        )
        _check_finite(
            self.mask_weight, "--mask-weight", "loss.mask_weight", "a number in [0, 1]", 0.0, 1.0
        )
        if not isinstance(self.form, str) or self.form not in LOSS_FORMS:
            raise _bad(
                "--config.loss.form", "loss.form", f"one of {', '.join(LOSS_FORMS)}", self.form
            )


@dataclass
class TrainConfig:
    """Everything that defines a training run; written to ``<run>/config.yaml``."""

    model: ModelConfig = field(default_factory=ModelConfig)
    labels: LabelConfig = field(default_factory=LabelConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    calibration: CalibrationConfig = field(default_factory=CalibrationConfig)
    """The score -> cost calibration fitted after training (held-back frames)."""
    uncertainty: UncertaintyConfig = field(default_factory=UncertaintyConfig)
    """The feature memory fitted after training (``vstrong.models.uncertainty``): what
    makes the model's per-pixel uncertainty; V-STRONG models only."""
    seed: int = 0
    """Seeds decoder initialisation and the frame order of every epoch."""
    device: str = "cpu"
    """torch device: cpu, cuda, cuda:1 ..."""
    cache_dir: Path | None = None
    """Where label and feature caches go; default: inside each log folder (``<log>/cache``)."""
    checkpoint_every: int = 200
    """Steps between resumable checkpoints (the final one is always written)."""
    ema_warmup_steps: int = 50
    """EMA warm-up: step t uses alpha_t = min(alpha, (1 + t) / (warmup + t)) so z follows
    the decoder while it changes fast; 0 = the paper's constant alpha. With the constant
    0.999 a run of a few hundred steps keeps most of z's first-batch value, computed by
    the random initial decoder (0.999^150 = 0.86): on a real RELLIS-3D frame (150 steps)
    AUROC over seeds 0 / 1 / 2 went 0.911 / 0.904 / 0.803 -> 0.930 / 0.980 / 0.883 with 50
    (docs/real-images.md). The effective averaging window grows as t / (warmup - 1) and
    reaches the paper's 1 / (1 - alpha) = 1000 steps after about 50 000 steps."""
    max_frames: int | None = None
    """Use at most this many labelled frames per log, evenly spaced (None: all)."""
    backend: str = "auto"
    """Who runs the frozen encoder that fills the feature cache: ``auto`` (OpenVINO when
    installed and the device is the CPU, else torch; ``VSTRONG_ENCODER_BACKEND`` pins
    it), ``torch`` or ``openvino`` (CPU only). Speed only: both give the same features
    (bitwise on EfficientNet-Lite1 at 320x240), so they share one cache, and a config
    without this key reads as ``auto`` (docs/training.md)."""

    def validate(self) -> None:
        """Check every value (nested configs too) without touching the machine; raises
        :class:`ConfigError` naming the flag.

        Called at the start of training rather than from ``__post_init__``: tyro turns a
        ValueError raised while it builds a nested config into a multi-line usage box
        (exit 2), and callers may assign fields after construction anyway."""
        self.optim.validate()
        self.loss.validate()
        self.labels.footprint.validate()
        self.calibration.validate()
        self.uncertainty.validate()
        if not _is_int(self.seed):
            raise _bad("--seed", "seed", "an integer", self.seed)
        check_device(self.device)
        _check_positive_int(self.checkpoint_every, "--config.checkpoint-every", "checkpoint_every")
        if not _is_int(self.ema_warmup_steps) or self.ema_warmup_steps < 0:
            raise _bad(
                "--config.ema-warmup-steps",
                "ema_warmup_steps",
                "an integer >= 0",
                self.ema_warmup_steps,
            )
        if self.max_frames is not None:
            _check_positive_int(self.max_frames, "--max-frames", "max_frames")
        check_train_backend(self.backend, self.device)

    def to_dict(self) -> dict[str, Any]:
        return to_plain(dataclasses.asdict(self))

    def to_yaml(self) -> str:
        return yaml.safe_dump(self.to_dict(), sort_keys=False)


def check_train_backend(
    backend: object, device: str, flag: str = "--config.backend", key: str = "backend"
) -> str:
    """Refuse an unknown encoder backend, and ``openvino`` off the CPU (its graph runs on
    the CPU only); syntax only, :func:`check_can_train` asks whether it is installed."""
    from vstrong.training.features import BACKENDS

    if not isinstance(backend, str) or backend not in BACKENDS:
        raise _bad(flag, key, f"one of {', '.join(BACKENDS)}", backend)
    if backend == "openvino" and torch.device(device).type != "cpu":
        raise ConfigError(
            f"{flag} openvino runs the encoder on the CPU, not --device {device}; use "
            f"{flag} torch or auto (config key {key})"
        )
    return backend


def check_can_train(config: TrainConfig) -> None:
    """Everything a run checks before it does any work: :meth:`TrainConfig.validate`, the
    device on this machine, and the mask proposer's name in the proposer registry.

    Raises:
        ConfigError: naming the flag, on one line.
    """
    from vstrong.labels.proposers import available_proposers

    config.validate()
    check_device_available(config.device)
    _check_backend_installed(config.backend, config.device)
    name = config.labels.proposer.name
    known = sorted(row[0] for row in available_proposers())
    if name not in known:
        raise _bad("--proposer", "labels.proposer.name", f"one of {', '.join(known)}", name)


def _check_backend_installed(backend: str, device: str) -> None:
    """The backend that would fill the feature cache (``auto`` resolved as
    :class:`vstrong.training.features.FeatureEncoder` resolves it) is installed, and a
    pinned ``auto`` names a backend: refused before the label pass rather than when the
    first frame is encoded."""
    from vstrong.training.features import ENV_BACKEND, resolve_backend
    from vstrong.utils.optional import package_version

    if backend == "auto" and torch.device(device).type != "cpu":
        return  # torch off the CPU
    resolved = resolve_backend(backend)  # an UnknownBackendError (one line) for a bad pin
    if resolved == "openvino" and package_version("openvino") is None:
        named = "--config.backend openvino" if backend == "openvino" else f"{ENV_BACKEND}=openvino"
        raise ConfigError(
            f"{named} needs the optional package openvino, which is not installed; "
            "pip install 'vstrong[openvino]' or use --config.backend torch"
        )


def without_unused_masks(config: TrainConfig) -> TrainConfig:
    """The config a run trains with: ``mask_weight = 0`` ("w/o mask") also turns the mask
    proposer off.

    The mask reaches training through more than its loss term: the trajectory term draws
    a share of its negatives (``traj_negatives_outside_mask``, 0.8) outside the accepted
    mask. A "without mask" run that still computed masks would use
    them there, so the ablation would not be one, and the proposals would cost time for
    nothing. Other configs are returned unchanged.
    """
    if config.loss.mask_weight != 0 or config.labels.proposer.name == "none":
        return config
    proposer = dataclasses.replace(config.labels.proposer, name="none")
    return dataclasses.replace(config, labels=dataclasses.replace(config.labels, proposer=proposer))


def config_from_dict(
    data: dict[str, Any], source: str | os.PathLike[str] | None = None
) -> TrainConfig:
    """Rebuild a TrainConfig from :meth:`TrainConfig.to_dict` output, strictly: unknown keys
    at any depth and wrongly typed values raise ``ConfigError`` naming ``source`` (e.g. the
    run's ``config.yaml``) and the dotted key."""
    optim = data.get("optim") if isinstance(data, dict) else None
    if isinstance(optim, dict) and "min_steps" not in optim:
        # Written before min_steps existed: that run trained its epochs only, and resuming
        # or comparing it must see the schedule it had, not today's default.
        data = {**data, "optim": {**optim, "min_steps": 0}}
    if isinstance(data, dict) and "calibration" not in data:
        # Written before calibration existed: that run trained on every frame, so holding
        # frames back now would make it another run (resume refused, adapt's frame pick
        # moved); the fit then uses the frames it did not train on, or its own.
        data = {**data, "calibration": {"holdout_every": 0}}
    # Written before backend existed: it reads as today's default (auto) unchanged, since
    # the backend changes no feature the run was trained on, only how fast they are made.
    return from_plain(TrainConfig, data, source=source)
