"""Checkpoints of any method: V-STRONG's (no ``method`` key, or ``method: vstrong``) and
the baselines'.

Baseline format (version 1), in one folder, beside the run's other files:

- ``model.yaml``: ``{"method": "schmid"|"seo", "format": "1", "model": ModelConfig,
  "baseline": <the method config>, "config": <the whole BaselineConfig>}``;
- ``model.safetensors``: every tensor of the model but the frozen encoder's; string
  metadata ``format``, ``method``, ``encoder``, ``input_width``, ``input_height``,
  ``vstrong_version``.

YAML first, weights last, each atomically; loading cross-checks the two.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import torch
import yaml
from safetensors import SafetensorError
from safetensors.torch import load as st_load
from safetensors.torch import save as st_save
from torch import nn

import vstrong
from vstrong.baselines.config import SchmidConfig, SeoConfig
from vstrong.baselines.schmid import SchmidModel
from vstrong.baselines.seo import SeoModel
from vstrong.models.checkpoint import CONFIG_FILE, WEIGHTS_FILE, broken_reason, load_model
from vstrong.models.errors import CheckpointError
from vstrong.models.model import ModelConfig
from vstrong.training.config import build_dataclass
from vstrong.utils.atomic import atomic_write_bytes, atomic_write_text
from vstrong.utils.errors import ConfigError

METHODS: tuple[str, ...] = ("vstrong", "schmid", "seo")
FORMAT_VERSION = "1"

BaselineModel = SchmidModel | SeoModel


class UnknownMethodError(CheckpointError, ValueError):
    """A method name that is not one of :data:`METHODS`."""


def check_method(method: str) -> str:
    """Return ``method`` if known, else raise :class:`UnknownMethodError`."""
    if method not in METHODS:
        raise UnknownMethodError(f"unknown method {method!r}; known methods: {', '.join(METHODS)}")
    return method


def _method_name(model: nn.Module) -> str:
    if isinstance(model, SchmidModel):
        return "schmid"
    if isinstance(model, SeoModel):
        return "seo"
    raise TypeError(f"not a baseline model: {type(model).__name__}")


def save_baseline(model: BaselineModel, folder: Path, config: dict[str, Any] | None = None) -> None:
    """Write ``folder/model.yaml`` and ``folder/model.safetensors`` for a baseline model.

    Args:
        model: a :class:`SchmidModel` or :class:`SeoModel`.
        folder: created if missing; other files are left alone.
        config: optional plain-data run config stored under ``config:``.
    """
    folder = Path(folder)
    method = _method_name(model)
    mc = model.model_config
    doc: dict[str, Any] = {
        "method": method,
        "format": FORMAT_VERSION,
        "model": mc.to_dict(),
        "baseline": _plain_cfg(model.config),
    }
    if config is not None:
        doc["config"] = config
    atomic_write_text(folder / CONFIG_FILE, yaml.safe_dump(doc, sort_keys=False))
    tensors = {
        k: v.detach().to("cpu").contiguous() for k, v in model.trainable_state_dict().items()
    }
    metadata = {
        "format": FORMAT_VERSION,
        "method": method,
        "encoder": mc.encoder,
        "input_width": str(mc.input_width),
        "input_height": str(mc.input_height),
        "vstrong_version": vstrong.__version__,
    }
    atomic_write_bytes(folder / WEIGHTS_FILE, st_save(tensors, metadata=metadata))


def _plain_cfg(cfg: SchmidConfig | SeoConfig) -> dict[str, Any]:
    import dataclasses

    from vstrong.utils.plain import to_plain

    return to_plain(dataclasses.asdict(cfg))


def _folder(folder: Path) -> Path:
    folder = Path(folder)
    if folder.is_file() and folder.name in (WEIGHTS_FILE, CONFIG_FILE):
        return folder.parent
    return folder


def _read_yaml(folder: Path) -> dict[str, Any]:
    cpath = folder / CONFIG_FILE
    if not cpath.is_file():
        raise CheckpointError(
            f"checkpoint file {cpath} is missing (is {folder} a model folder "
            "written by vstrong train?)"
        )
    try:
        doc = yaml.safe_load(cpath.read_text())
    except (yaml.YAMLError, UnicodeDecodeError) as e:
        raise CheckpointError(f"checkpoint config {cpath} is corrupt: {e}") from e
    if not isinstance(doc, dict) or not isinstance(doc.get("model"), dict):
        raise CheckpointError(f"checkpoint config {cpath} is corrupt: no 'model:' mapping")
    return doc


def method_of(folder: Path) -> str:
    """The method a checkpoint folder holds: ``"vstrong"`` when ``model.yaml`` records no
    method (V-STRONG checkpoints predate the key), else the recorded one.

    Raises:
        CheckpointError: ``model.yaml`` is missing or corrupt; UnknownMethodError for a
            method this version does not know.
    """
    folder = _folder(folder)
    doc = _read_yaml(folder)
    method = doc.get("method", "vstrong")
    if not isinstance(method, str):
        raise CheckpointError(f"{folder / CONFIG_FILE}: 'method' must be a string, got {method!r}")
    try:
        return check_method(method)
    except UnknownMethodError as e:
        raise UnknownMethodError(
            f"{folder / CONFIG_FILE}: {e} (written by a newer vstrong?)"
        ) from None


def _weights(path: Path) -> tuple[dict[str, torch.Tensor], dict[str, str]]:
    if not path.is_file():
        raise CheckpointError(f"checkpoint file {path} is missing")
    try:
        raw = path.read_bytes()
        tensors = st_load(raw)
        n = int.from_bytes(raw[:8], "little")
        meta = dict(json.loads(raw[8 : 8 + n]).get("__metadata__") or {})
    except (SafetensorError, ValueError, OSError) as e:
        raise CheckpointError(f"checkpoint weights {path} are corrupt: {e}") from e
    reason = broken_reason(tensors)
    if reason is not None:
        raise CheckpointError(
            f"checkpoint {path} is not a usable model: {reason}; retrain it (see docs/training.md)"
        )
    return tensors, meta


def load_checkpoint(folder: Path, encoder_weights: str | Path | None = None) -> nn.Module:
    """Rebuild the model of any method from a checkpoint folder (CPU, eval mode).

    Dispatches on :func:`method_of`: V-STRONG folders go to
    :func:`vstrong.models.load_model`; baseline folders are rebuilt here.

    Args:
        folder: the run folder (or its ``model.safetensors`` / ``model.yaml``).
        encoder_weights: override where the frozen encoder's weights are read from.

    Raises:
        CheckpointError: missing or corrupt files, files of two different checkpoints,
            weights that do not fit, a broken model (NaN / infinite tensors; for
            V-STRONG also ``z`` zero or never initialised); UnknownMethodError for an
            unknown method.
    """
    folder = _folder(folder)
    method = method_of(folder)
    if method == "vstrong":
        return load_model(folder, encoder_weights=encoder_weights)
    doc = _read_yaml(folder)
    cpath, wpath = folder / CONFIG_FILE, folder / WEIGHTS_FILE
    try:
        mc = ModelConfig.from_dict(doc["model"], source=cpath, key="model")
        cls_cfg = SchmidConfig if method == "schmid" else SeoConfig
        mcfg = build_dataclass(cls_cfg, doc.get("baseline") or {})
    except ConfigError:
        raise  # already names the file and the dotted key
    except (ValueError, TypeError) as e:
        raise CheckpointError(f"checkpoint config {cpath} is corrupt: {e}") from e
    tensors, meta = _weights(wpath)
    if meta.get("method") != method or meta.get("encoder") != mc.encoder:
        raise CheckpointError(
            f"{wpath} holds a {meta.get('method', 'vstrong')!r} model with encoder "
            f"{meta.get('encoder')!r} but {cpath} says {method!r} with {mc.encoder!r}; the "
            "folder mixes two checkpoints"
        )
    if encoder_weights is not None:
        mc.encoder_weights = str(encoder_weights)
    model: BaselineModel = SchmidModel(mc, mcfg) if method == "schmid" else SeoModel(mc, mcfg)
    try:
        missing, unexpected = model.load_state_dict(tensors, strict=False)
    except RuntimeError as e:
        raise CheckpointError(f"checkpoint {folder} does not fit its own config: {e}") from e
    missing = [k for k in missing if not k.startswith("encoder.")]
    if missing or unexpected:
        raise CheckpointError(
            f"checkpoint {wpath} does not fit the {method} model: "
            f"missing {missing}, unexpected {list(unexpected)}"
        )
    return model.eval()
