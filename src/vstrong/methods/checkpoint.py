"""Saving and loading the model of any registered method, through the one checkpoint
format (:mod:`vstrong.models.checkpoint`)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from torch import nn

from vstrong.methods.registry import UnknownMethodError, get_method, method_of_model
from vstrong.models.checkpoint import (
    CONFIG_FILE,
    attach_calibration,
    checkpoint_folder,
    load_tensors,
    read_checkpoint_files,
    read_model_yaml,
    write_checkpoint,
)
from vstrong.models.errors import CheckpointError
from vstrong.utils.config import from_plain
from vstrong.utils.errors import ConfigError


def save_checkpoint(model: nn.Module, folder: Path, config: dict[str, Any] | None = None) -> None:
    """Write ``folder/model.yaml`` and ``folder/model.safetensors`` for the model of any
    registered method (the method is found from the model's class).

    Args:
        config: optional plain-data run config stored under ``config:``.

    Raises:
        CheckpointError: a tensor is NaN / infinite (nothing is written).
    """
    import dataclasses

    from vstrong.utils.plain import to_plain

    method = method_of_model(model)
    model_config, settings = method.describe(model)
    plain = None if settings is None else to_plain(dataclasses.asdict(settings))
    # the feature memory's tensors travel in the state dict; its record must go with them
    memory = getattr(model, "memory", None)
    write_checkpoint(
        Path(folder),
        method.name,
        model_config,
        model.trainable_state_dict(),  # type: ignore[operator]
        settings=plain,
        config=config,
        metadata=method.metadata(model),
        calibration=getattr(model, "calibration", None),
        uncertainty=None if memory is None else memory.to_dict(),
    )


def method_of(folder: str | Path) -> str:
    """The method a checkpoint folder holds: ``"vstrong"`` when ``model.yaml`` records no
    method (V-STRONG checkpoints predate the key), else the recorded one.

    Raises:
        CheckpointError: ``model.yaml`` is missing or corrupt; UnknownMethodError for a
            method that is not registered.
    """
    folder = checkpoint_folder(folder)
    name = read_model_yaml(folder).get("method", "vstrong")
    try:
        return get_method(name).name
    except UnknownMethodError as e:
        raise UnknownMethodError(
            f"{folder / CONFIG_FILE}: {e} (written by a newer vstrong?)"
        ) from None


def load_checkpoint(folder: str | Path, encoder_weights: str | Path | None = None) -> nn.Module:
    """Rebuild the model of any method from a checkpoint folder (CPU, eval mode).

    Args:
        folder: the run folder (or its ``model.safetensors`` / ``model.yaml``).
        encoder_weights: override where the frozen encoder's weights are read from.

    Raises:
        CheckpointError: missing or corrupt files, files of two different checkpoints,
            weights that do not fit, a broken model (NaN / infinite tensors; for
            V-STRONG also ``z`` zero or never initialised), each naming the file;
            UnknownMethodError for a method that is not registered.
    """
    folder = checkpoint_folder(folder)
    method = get_method(method_of(folder))
    if method.load is not None:
        return method.load(folder, encoder_weights)
    files = read_checkpoint_files(folder)
    settings = None
    if method.settings_class is not None:
        try:
            settings = from_plain(method.settings_class, files.settings)
        except ConfigError:
            raise
        except (ValueError, TypeError) as e:
            raise CheckpointError(f"checkpoint config {files.config_path} is corrupt: {e}") from e
    if encoder_weights is not None:
        files.model_config.encoder_weights = str(encoder_weights)
    model = method.build(files.model_config, settings)
    load_tensors(model, files)
    attach_calibration(model, files)
    return model.eval()
