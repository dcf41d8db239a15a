"""Model checkpoints: ``model.safetensors`` (decoder + z) and ``model.yaml`` (ModelConfig).

Format (version 1), in one folder:

- ``model.safetensors``: tensors ``decoder.*``, ``z`` (D,) float32 and ``z_initialised``
  (bool scalar); string metadata ``format``, ``encoder``, ``input_width``,
  ``input_height``, ``dim``, ``vstrong_version``. The frozen encoder is not stored: it
  is rebuilt from its own pretrained weights.
- ``model.yaml``: ``{"model": ModelConfig as a dict, "config": <the caller's config>}``
  (``config`` only when given, e.g. the whole training config).

Each file is written atomically (temp file + rename); the YAML is written first and the
safetensors file last, and loading cross-checks them.

A broken model is never used: :func:`save_model` refuses NaN / infinite tensors, and
loading refuses them too, as well as a ``z`` that was never initialised or is zero (such
a model scores every pixel alike: cost 0.5, or NaN, everywhere). See :func:`broken_reason`.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
import yaml
from safetensors import SafetensorError
from safetensors.torch import load as st_load
from safetensors.torch import save as st_save

import vstrong
from vstrong.models.errors import CheckpointError, EncoderMismatchError
from vstrong.models.model import ModelConfig, TraversabilityModel
from vstrong.utils.atomic import atomic_write_bytes, atomic_write_text
from vstrong.utils.errors import ConfigError

WEIGHTS_FILE = "model.safetensors"
CONFIG_FILE = "model.yaml"
FORMAT_VERSION = "1"


def non_finite_reason(tensors: Mapping[str, torch.Tensor]) -> str | None:
    """Which floating-point tensor holds NaN / infinite values, as a phrase, or None."""
    for name, t in tensors.items():
        if t.is_floating_point() and not bool(torch.isfinite(t).all()):
            bad = int((~torch.isfinite(t)).sum())
            return (
                f"tensor {name!r} holds {bad} NaN / infinite value(s) of {t.numel()} "
                "(a diverged training run)"
            )
    return None


def broken_reason(tensors: Mapping[str, torch.Tensor]) -> str | None:
    """Why a model's (non-encoder) tensors cannot give meaningful costs, or None if they can.

    Refused: any NaN / infinite value (a diverged training run: the cost would be NaN),
    ``z_initialised`` false (``z`` never set from data: the model was not trained) and a
    zero ``z`` (the score is 0 and the cost 0.5 everywhere). Baselines have no ``z``;
    only the finiteness check applies to them.
    """
    reason = non_finite_reason(tensors)
    if reason is not None:
        return reason
    if "z_initialised" in tensors and not bool(tensors["z_initialised"]):
        return "its traversability vector z was never initialised (the model was not trained)"
    if "z" in tensors and float(tensors["z"].float().norm()) < 1e-6:
        return "its traversability vector z is zero (every pixel would get cost 0.5)"
    return None


def check_model(model: torch.nn.Module, where: str) -> None:
    """Raise :class:`CheckpointError` if ``model`` is broken (see :func:`broken_reason`);
    ``where`` names it in the message (a file, a folder)."""
    reason = broken_reason(_own_tensors(model))
    if reason is not None:
        raise CheckpointError(f"{where}: refusing a broken model: {reason}")


def _own_tensors(model: torch.nn.Module) -> dict[str, torch.Tensor]:
    trainable = getattr(model, "trainable_state_dict", None)
    if callable(trainable):
        return dict(trainable())
    return {k: v for k, v in model.state_dict().items() if not k.startswith("encoder.")}


def save_model(model: TraversabilityModel, folder: Path, config: dict | None = None) -> None:
    """Write ``folder/model.yaml`` and ``folder/model.safetensors`` atomically.

    Args:
        model: the model to save (any device; tensors are copied to CPU).
        folder: created if missing; other files in it are left alone.
        config: optional extra plain-data config (e.g. the training config) stored under
            ``config:`` in ``model.yaml``.

    Raises:
        CheckpointError: a tensor is NaN / infinite (nothing is written). A model whose
            ``z`` is not initialised yet is saved (a checkpoint may be taken before any
            data is seen) but will not load.
    """
    folder = Path(folder)
    tensors = {
        k: v.detach().to("cpu").contiguous() for k, v in model.trainable_state_dict().items()
    }
    reason = non_finite_reason(tensors)
    if reason is not None:
        raise CheckpointError(f"{folder / WEIGHTS_FILE}: refusing to save a broken model: {reason}")
    cfg = model.config
    doc: dict[str, Any] = {"model": cfg.to_dict()}
    if config is not None:
        doc["config"] = config
    atomic_write_text(folder / CONFIG_FILE, yaml.safe_dump(doc, sort_keys=False))
    metadata = {
        "format": FORMAT_VERSION,
        "encoder": cfg.encoder,
        "input_width": str(cfg.input_width),
        "input_height": str(cfg.input_height),
        "dim": str(cfg.decoder.dim),
        "vstrong_version": vstrong.__version__,
    }
    atomic_write_bytes(folder / WEIGHTS_FILE, st_save(tensors, metadata=metadata))


def read_checkpoint(folder: Path) -> tuple[ModelConfig, dict[str, torch.Tensor], dict[str, str]]:
    """Read and validate a checkpoint folder without building the model.

    Returns:
        ``(ModelConfig, tensors, safetensors metadata)``.

    Raises:
        CheckpointError: a file is missing, unreadable, or the two disagree; or the weights
            are a broken model (:func:`broken_reason`: NaN / infinite values, ``z`` zero or
            never initialised).
    """
    folder = Path(folder)
    if folder.is_file() and folder.name == WEIGHTS_FILE:
        folder = folder.parent
    wpath, cpath = folder / WEIGHTS_FILE, folder / CONFIG_FILE
    for p in (cpath, wpath):
        if not p.is_file():
            raise CheckpointError(
                f"checkpoint file {p} is missing (is {folder} a vstrong "
                "model folder written by save_model / vstrong train?)"
            )
    try:
        doc = yaml.safe_load(cpath.read_text())
        if not isinstance(doc, dict) or not isinstance(doc.get("model"), dict):
            raise ValueError("no 'model:' mapping")
        method = doc.get("method", "vstrong")
        cfg = ModelConfig.from_dict(doc["model"], source=cpath, key="model")
    except ConfigError:
        raise  # already names the file and the dotted key
    except (yaml.YAMLError, ValueError, TypeError, UnicodeDecodeError) as e:
        raise CheckpointError(f"checkpoint config {cpath} is corrupt: {e}") from e
    if method != "vstrong":
        raise CheckpointError(
            f"{folder} holds a {method!r} baseline, not a V-STRONG model; "
            "load it with vstrong.baselines.load_checkpoint "
            "(predict / evaluate do)"
        )
    try:
        raw = wpath.read_bytes()
        tensors = st_load(raw)
        metadata = _metadata(raw)
    except (SafetensorError, ValueError, OSError) as e:
        raise CheckpointError(f"checkpoint weights {wpath} are corrupt: {e}") from e
    if metadata.get("encoder") != cfg.encoder:
        raise CheckpointError(
            f"{wpath} was trained with encoder {metadata.get('encoder')!r} but "
            f"{cpath} says {cfg.encoder!r}; the folder mixes two checkpoints"
        )
    for key in ("z", "z_initialised"):
        if key not in tensors:
            raise CheckpointError(f"checkpoint weights {wpath} lack the tensor {key!r}")
    reason = broken_reason(tensors)
    if reason is not None:
        raise CheckpointError(
            f"checkpoint {wpath} is not a usable model: {reason}; retrain it (see docs/training.md)"
        )
    return cfg, tensors, metadata


def _metadata(raw: bytes) -> dict[str, str]:
    """The ``__metadata__`` of a safetensors blob (header: u64 length + JSON)."""
    import json

    n = int.from_bytes(raw[:8], "little")
    header = json.loads(raw[8 : 8 + n])
    return dict(header.get("__metadata__") or {})


def load_model(
    folder: Path, encoder_weights: str | Path | None = None, expect_encoder: str | None = None
) -> TraversabilityModel:
    """Rebuild a :class:`TraversabilityModel` from a checkpoint folder (on CPU, eval mode).

    Args:
        folder: the folder given to :func:`save_model` (or its ``model.safetensors``).
        encoder_weights: override where the encoder's pretrained weights are read from.
        expect_encoder: if given, refuse a checkpoint trained with another encoder.

    Raises:
        EncoderMismatchError: the checkpoint's encoder is not ``expect_encoder``.
        CheckpointError: missing or corrupt files, or weights that do not fit the config.
    """
    cfg, tensors, _ = read_checkpoint(folder)
    if expect_encoder is not None and expect_encoder != cfg.encoder:
        raise EncoderMismatchError(
            f"checkpoint {folder} was trained with encoder {cfg.encoder!r}; it cannot be used "
            f"with encoder {expect_encoder!r} (its decoder expects {cfg.encoder}'s features). "
            f"Use --encoder {cfg.encoder} or train a new model."
        )
    if encoder_weights is not None:
        cfg.encoder_weights = str(encoder_weights)
    model = TraversabilityModel(cfg)
    try:
        missing, unexpected = model.load_state_dict(tensors, strict=False)
    except RuntimeError as e:  # shape mismatch
        raise CheckpointError(f"checkpoint {folder} does not fit its own config: {e}") from e
    missing = [k for k in missing if not k.startswith("encoder.")]
    if missing or unexpected:
        raise CheckpointError(
            f"checkpoint {folder / WEIGHTS_FILE} does not fit the model: "
            f"missing {missing}, unexpected {list(unexpected)}"
        )
    return model.eval()
