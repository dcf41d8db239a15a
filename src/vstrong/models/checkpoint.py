"""Checkpoints of every method, in one format: ``model.safetensors`` (the trainable
tensors) and ``model.yaml`` (ModelConfig and the method's settings).

Format (version 1), in one folder:

- ``model.yaml``: ``{"method": <name>, "format": "1", "model": ModelConfig as a dict,
  "baseline": <the method's own model settings, for methods that have them>, "config":
  <the caller's config>, "calibration": <the score -> cost calibration>}`` (``config``
  only when given, e.g. the whole training config; ``calibration`` see
  :mod:`vstrong.models.calibration`: checkpoints written before it existed load with one
  warning and the old mapping ``(1 - score) / 2``).
  V-STRONG checkpoints written before the ``method`` key existed have neither ``method``
  nor ``format`` and read as ``method: vstrong``.
- ``model.safetensors``: every tensor of the model but the frozen encoder's (which is
  rebuilt from its own pretrained weights), e.g. V-STRONG's ``decoder.*``, ``z`` (D,)
  float32 and ``z_initialised`` (bool scalar); string metadata ``format``, ``method``,
  ``encoder``, ``input_width``, ``input_height``, ``vstrong_version`` and what the method
  adds (V-STRONG: ``dim``).

Each file is written atomically (temp file + rename); the YAML is written first and the
safetensors file last, and loading cross-checks them (method and encoder).

A broken model is never used: :func:`write_checkpoint` refuses NaN / infinite tensors, and
:func:`read_checkpoint_files` refuses them too, as well as a ``z`` that was never
initialised or is zero (such a model scores every pixel alike: cost 0.5, or NaN,
everywhere). See :func:`broken_reason`. Which model class a method name stands for is the
method registry's business (:mod:`vstrong.methods`); this module knows only the files.
"""

from __future__ import annotations

import warnings
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
import yaml
from safetensors import SafetensorError, safe_open
from safetensors.torch import save as st_save

import vstrong
from vstrong.models.calibration import LEGACY, Calibration, CalibrationError
from vstrong.models.errors import CheckpointError, EncoderMismatchError
from vstrong.models.model import ModelConfig, TraversabilityModel
from vstrong.models.uncertainty import FeatureMemory, UncertaintyError, memory_from_tensors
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


@dataclass
class CheckpointFiles:
    """What :func:`read_checkpoint_files` read and checked of a checkpoint folder."""

    folder: Path
    method: str
    """``model.yaml``'s ``method`` (``"vstrong"`` when absent)."""
    model_config: ModelConfig
    settings: dict[str, Any]
    """The method's own model settings as plain data (``{}`` when it has none)."""
    tensors: dict[str, torch.Tensor]
    metadata: dict[str, str]
    calibration: Calibration | None = None
    """``model.yaml``'s score -> cost calibration; None for a checkpoint written before
    calibration existed."""
    uncertainty: dict[str, Any] | None = None
    """``model.yaml``'s feature-memory record (``uncertainty:``); None when it has none."""

    @property
    def weights_path(self) -> Path:
        return self.folder / WEIGHTS_FILE

    @property
    def config_path(self) -> Path:
        return self.folder / CONFIG_FILE


def checkpoint_folder(folder: str | Path) -> Path:
    """The folder of a checkpoint given as the folder or one of its two files."""
    folder = Path(folder)
    if folder.is_file() and folder.name in (WEIGHTS_FILE, CONFIG_FILE):
        return folder.parent
    return folder


def write_checkpoint(
    folder: Path,
    method: str,
    model_config: ModelConfig,
    tensors: Mapping[str, torch.Tensor],
    settings: Mapping[str, Any] | None = None,
    config: Mapping[str, Any] | None = None,
    metadata: Mapping[str, str] | None = None,
    calibration: Calibration | None = None,
    uncertainty: Mapping[str, Any] | None = None,
) -> None:
    """Write ``folder/model.yaml`` and then ``folder/model.safetensors``, atomically.

    Args:
        folder: created if missing; other files in it are left alone.
        method: the method's registry name, recorded in both files.
        model_config: encoder and input size.
        tensors: the trainable state (any device; copied to CPU).
        settings: the method's own model settings (plain data), stored under ``baseline:``.
        config: optional extra plain-data config (e.g. the training config) stored under
            ``config:``.
        metadata: extra string metadata of the weights file.
        calibration: the model's score -> cost calibration (stored under
            ``calibration:``; None stores none, which loads as the old mapping).
        uncertainty: the feature memory's record (``FeatureMemory.to_dict``), stored under
            ``uncertainty:``; its tensors are the ``memory.*`` entries of ``tensors``.

    Raises:
        CheckpointError: a tensor is NaN / infinite (nothing is written). A model whose
            ``z`` is not initialised yet is saved (a checkpoint may be taken before any
            data is seen) but will not load.
    """
    folder = Path(folder)
    cpu = {k: v.detach().to("cpu").contiguous() for k, v in tensors.items()}
    reason = non_finite_reason(cpu)
    if reason is not None:
        raise CheckpointError(f"{folder / WEIGHTS_FILE}: refusing to save a broken model: {reason}")
    doc: dict[str, Any] = {
        "method": method,
        "format": FORMAT_VERSION,
        "model": model_config.to_dict(),
    }
    if settings is not None:
        doc["baseline"] = dict(settings)
    if config is not None:
        doc["config"] = config
    if calibration is not None:
        doc["calibration"] = calibration.to_dict()
    if uncertainty is not None:
        doc["uncertainty"] = dict(uncertainty)
    atomic_write_text(folder / CONFIG_FILE, yaml.safe_dump(doc, sort_keys=False))
    meta = {
        "format": FORMAT_VERSION,
        "method": method,
        "encoder": model_config.encoder,
        "input_width": str(model_config.input_width),
        "input_height": str(model_config.input_height),
        "vstrong_version": vstrong.__version__,
        **(metadata or {}),
    }
    atomic_write_bytes(folder / WEIGHTS_FILE, st_save(cpu, metadata=meta))


def read_model_yaml(folder: str | Path) -> dict[str, Any]:
    """``model.yaml`` of a checkpoint folder as a mapping with a ``model:`` mapping.

    Raises:
        CheckpointError: missing or corrupt, naming the file.
    """
    folder = checkpoint_folder(folder)
    cpath = folder / CONFIG_FILE
    if not cpath.is_file():
        raise CheckpointError(
            f"checkpoint file {cpath} is missing (is {folder} a vstrong model folder "
            "written by vstrong train?)"
        )
    try:
        doc = yaml.safe_load(cpath.read_text())
    except (OSError, yaml.YAMLError, UnicodeDecodeError) as e:
        raise CheckpointError(f"checkpoint config {cpath} is corrupt: {e}") from e
    if not isinstance(doc, dict) or not isinstance(doc.get("model"), dict):
        raise CheckpointError(f"checkpoint config {cpath} is corrupt: no 'model:' mapping")
    method = doc.get("method", "vstrong")
    if not isinstance(method, str):
        raise CheckpointError(f"{cpath}: 'method' must be a string, got {method!r}")
    return doc


def read_weights(path: Path) -> tuple[dict[str, torch.Tensor], dict[str, str]]:
    """The tensors and string metadata of a safetensors file.

    Raises:
        CheckpointError: missing or not a (whole) safetensors file, naming it.
    """
    if not path.is_file():
        raise CheckpointError(f"checkpoint file {path} is missing")
    try:
        with safe_open(str(path), framework="pt") as f:
            metadata = dict(f.metadata() or {})
            tensors = {k: f.get_tensor(k) for k in f.keys()}  # noqa: SIM118 - not a dict
    except (SafetensorError, ValueError, OSError) as e:
        why = (str(e).splitlines() or [type(e).__name__])[0]
        raise CheckpointError(f"checkpoint weights {path} are corrupt: {why}") from e
    return tensors, metadata


def read_checkpoint_files(folder: str | Path) -> CheckpointFiles:
    """Read and check a checkpoint folder of any method, without building the model.

    Raises:
        CheckpointError: a file is missing or corrupt, the two files belong to different
            checkpoints (method or encoder differ), or the weights are a broken model
            (:func:`broken_reason`), each naming the file.
        ConfigError: ``model.yaml``'s model config is invalid (naming file and key).
    """
    folder = checkpoint_folder(folder)
    cpath, wpath = folder / CONFIG_FILE, folder / WEIGHTS_FILE
    doc = read_model_yaml(folder)
    method = doc.get("method", "vstrong")
    try:
        mc = ModelConfig.from_dict(doc["model"], source=cpath, key="model")
    except ConfigError:
        raise  # already names the file and the dotted key
    except (ValueError, TypeError) as e:
        raise CheckpointError(f"checkpoint config {cpath} is corrupt: {e}") from e
    settings = doc.get("baseline") or {}
    if not isinstance(settings, dict):
        raise CheckpointError(f"checkpoint config {cpath} is corrupt: 'baseline' is not a mapping")
    tensors, metadata = read_weights(wpath)
    if metadata.get("method", "vstrong") != method or metadata.get("encoder") != mc.encoder:
        raise CheckpointError(
            f"{wpath} holds a {metadata.get('method', 'vstrong')!r} model with encoder "
            f"{metadata.get('encoder')!r} but {cpath} says {method!r} with {mc.encoder!r}; "
            "the folder mixes two checkpoints"
        )
    reason = broken_reason(tensors)
    if reason is not None:
        raise CheckpointError(
            f"checkpoint {wpath} is not a usable model: {reason}; retrain it (see docs/training.md)"
        )
    calibration = None
    if doc.get("calibration") is not None:
        try:
            calibration = Calibration.from_dict(doc["calibration"], where="calibration")
        except CalibrationError as e:
            raise CheckpointError(
                f"checkpoint {cpath} is not a usable model: refusing a broken {e}; "
                "retrain it (see docs/training.md)"
            ) from None
    unc = doc.get("uncertainty")
    if unc is not None and not isinstance(unc, dict):
        raise CheckpointError(
            f"checkpoint config {cpath} is corrupt: 'uncertainty' is not a mapping"
        )
    return CheckpointFiles(folder, method, mc, settings, tensors, metadata, calibration, unc)


class UncalibratedModelWarning(UserWarning):
    """A model whose costs are the old uncalibrated ``(1 - score) / 2``."""


def attach_calibration(model: torch.nn.Module, files: CheckpointFiles) -> None:
    """Give a loaded model its checkpoint's calibration (``model.calibration``).

    A checkpoint written before calibration existed gets :data:`LEGACY` and one warning
    line saying its costs have no absolute meaning; a calibration stored as ``legacy``
    (a training run that found no negatives to fit on) warns as well, with its reason.
    """
    cal = files.calibration
    if cal is None:
        warnings.warn(
            f"{files.config_path} has no cost calibration (written before vstrong calibrated "
            "costs): its costs are the old (1 - score) / 2, not probabilities; retrain or "
            "`vstrong adapt` it to calibrate",
            UncalibratedModelWarning,
            stacklevel=3,
        )
        cal = LEGACY
    elif cal.is_legacy:
        why = cal.info.get("reason", "no calibration was fitted")
        warnings.warn(
            f"{files.config_path}: costs are uncalibrated (1 - score) / 2 ({why})",
            UncalibratedModelWarning,
            stacklevel=3,
        )
    model.calibration = cal  # type: ignore[assignment]


def load_tensors(model: torch.nn.Module, files: CheckpointFiles) -> None:
    """Load a checkpoint's tensors into ``model`` (its encoder excepted), refusing
    tensors that do not fit it."""
    try:
        missing, unexpected = model.load_state_dict(files.tensors, strict=False)
    except RuntimeError as e:  # shape mismatch
        raise CheckpointError(f"checkpoint {files.folder} does not fit its own config: {e}") from e
    missing = [k for k in missing if not k.startswith("encoder.")]
    if missing or unexpected:
        raise CheckpointError(
            f"checkpoint {files.weights_path} does not fit the {files.method} model: "
            f"missing {missing}, unexpected {list(unexpected)}"
        )


def save_model(model: TraversabilityModel, folder: Path, config: dict | None = None) -> None:
    """Write a V-STRONG model's checkpoint (see :func:`write_checkpoint`), with its
    calibration when it has one."""
    cfg = model.config
    write_checkpoint(
        folder,
        "vstrong",
        cfg,
        model.trainable_state_dict(),
        config=config,
        metadata={"dim": str(cfg.decoder.dim)},
        calibration=getattr(model, "calibration", None),
        uncertainty=model.memory.to_dict() if model.memory is not None else None,
    )


def read_checkpoint(folder: Path) -> tuple[ModelConfig, dict[str, torch.Tensor], dict[str, str]]:
    """Read and validate a V-STRONG checkpoint folder without building the model.

    Returns:
        ``(ModelConfig, tensors, safetensors metadata)``.

    Raises:
        CheckpointError: as :func:`read_checkpoint_files`, or the folder holds another
            method's model, or lacks ``z``.
    """
    files = _read_vstrong(folder)
    return files.model_config, files.tensors, files.metadata


def _read_vstrong(folder: str | Path) -> CheckpointFiles:
    folder = checkpoint_folder(folder)
    for p in (folder / CONFIG_FILE, folder / WEIGHTS_FILE):
        if not p.is_file():
            raise CheckpointError(
                f"checkpoint file {p} is missing (is {folder} a vstrong "
                "model folder written by save_model / vstrong train?)"
            )
    method = read_model_yaml(folder).get("method", "vstrong")
    if method != "vstrong":
        raise CheckpointError(
            f"{folder} holds a {method!r} model, not a V-STRONG model; "
            "load it with vstrong.methods.load_checkpoint (predict / evaluate do)"
        )
    files = read_checkpoint_files(folder)
    for key in ("z", "z_initialised"):
        if key not in files.tensors:
            raise CheckpointError(
                f"checkpoint weights {files.weights_path} lack the tensor {key!r}"
            )
    return files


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
    files = _read_vstrong(folder)
    cfg = files.model_config
    if expect_encoder is not None and expect_encoder != cfg.encoder:
        raise EncoderMismatchError(
            f"checkpoint {folder} was trained with encoder {cfg.encoder!r}; it cannot be used "
            f"with encoder {expect_encoder!r} (its decoder expects {cfg.encoder}'s features). "
            f"Use --encoder {cfg.encoder} or train a new model."
        )
    if encoder_weights is not None:
        cfg.encoder_weights = str(encoder_weights)
    model = TraversabilityModel(cfg)
    memory = pop_memory(files)
    load_tensors(model, files)
    attach_calibration(model, files)
    model.memory = memory
    return model.eval()


def pop_memory(files: CheckpointFiles) -> FeatureMemory | None:
    """Take the feature memory's ``memory.*`` tensors out of ``files.tensors`` and build
    it with ``model.yaml``'s record; None for a checkpoint without one.

    Raises:
        CheckpointError: a memory that is half there, broken or over the size cap, in
            one line naming ``model.yaml``.
    """
    try:
        return memory_from_tensors(files.tensors, files.uncertainty, "uncertainty memory")
    except UncertaintyError as e:
        raise CheckpointError(
            f"checkpoint {files.config_path} is not a usable model: refusing a broken {e}; "
            "retrain it (see docs/training.md)"
        ) from None
