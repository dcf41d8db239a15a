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
"""

from __future__ import annotations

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

WEIGHTS_FILE = "model.safetensors"
CONFIG_FILE = "model.yaml"
FORMAT_VERSION = "1"


def save_model(model: TraversabilityModel, folder: Path, config: dict | None = None) -> None:
    """Write ``folder/model.yaml`` and ``folder/model.safetensors`` atomically.

    Args:
        model: the model to save (any device; tensors are copied to CPU).
        folder: created if missing; other files in it are left alone.
        config: optional extra plain-data config (e.g. the training config) stored under
            ``config:`` in ``model.yaml``.
    """
    folder = Path(folder)
    cfg = model.config
    doc: dict[str, Any] = {"model": cfg.to_dict()}
    if config is not None:
        doc["config"] = config
    atomic_write_text(folder / CONFIG_FILE, yaml.safe_dump(doc, sort_keys=False))
    tensors = {k: v.detach().to("cpu").contiguous()
               for k, v in model.trainable_state_dict().items()}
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
        CheckpointError: a file is missing, unreadable, or the two disagree.
    """
    folder = Path(folder)
    if folder.is_file() and folder.name == WEIGHTS_FILE:
        folder = folder.parent
    wpath, cpath = folder / WEIGHTS_FILE, folder / CONFIG_FILE
    for p in (cpath, wpath):
        if not p.is_file():
            raise CheckpointError(f"checkpoint file {p} is missing (is {folder} a vstrong "
                                  "model folder written by save_model / vstrong train?)")
    try:
        doc = yaml.safe_load(cpath.read_text())
        if not isinstance(doc, dict) or not isinstance(doc.get("model"), dict):
            raise ValueError("no 'model:' mapping")
        method = doc.get("method", "vstrong")
        cfg = ModelConfig.from_dict(doc["model"])
    except (yaml.YAMLError, ValueError, TypeError, UnicodeDecodeError) as e:
        raise CheckpointError(f"checkpoint config {cpath} is corrupt: {e}") from e
    if method != "vstrong":
        raise CheckpointError(f"{folder} holds a {method!r} baseline, not a V-STRONG model; "
                              "load it with vstrong.baselines.load_checkpoint "
                              "(predict / evaluate do)")
    try:
        raw = wpath.read_bytes()
        tensors = st_load(raw)
        metadata = _metadata(raw)
    except (SafetensorError, ValueError, OSError) as e:
        raise CheckpointError(f"checkpoint weights {wpath} are corrupt: {e}") from e
    if metadata.get("encoder") != cfg.encoder:
        raise CheckpointError(f"{wpath} was trained with encoder {metadata.get('encoder')!r} but "
                              f"{cpath} says {cfg.encoder!r}; the folder mixes two checkpoints")
    for key in ("z", "z_initialised"):
        if key not in tensors:
            raise CheckpointError(f"checkpoint weights {wpath} lack the tensor {key!r}")
    return cfg, tensors, metadata


def _metadata(raw: bytes) -> dict[str, str]:
    """The ``__metadata__`` of a safetensors blob (header: u64 length + JSON)."""
    import json

    n = int.from_bytes(raw[:8], "little")
    header = json.loads(raw[8 : 8 + n])
    return dict(header.get("__metadata__") or {})


def load_model(folder: Path, encoder_weights: str | Path | None = None,
               expect_encoder: str | None = None) -> TraversabilityModel:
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
            f"Use --encoder {cfg.encoder} or train a new model.")
    if encoder_weights is not None:
        cfg.encoder_weights = str(encoder_weights)
    model = TraversabilityModel(cfg)
    try:
        missing, unexpected = model.load_state_dict(tensors, strict=False)
    except RuntimeError as e:  # shape mismatch
        raise CheckpointError(f"checkpoint {folder} does not fit its own config: {e}") from e
    missing = [k for k in missing if not k.startswith("encoder.")]
    if missing or unexpected:
        raise CheckpointError(f"checkpoint {folder / WEIGHTS_FILE} does not fit the model: "
                              f"missing {missing}, unexpected {list(unexpected)}")
    return model.eval()
