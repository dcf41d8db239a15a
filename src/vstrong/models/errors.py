"""Errors raised by the model layer, each saying what went wrong and what to do."""

from __future__ import annotations

from vstrong.utils.errors import UserError


class EncoderWeightsNotFoundError(UserError, FileNotFoundError):
    """Pretrained weights for an encoder are not where vstrong looks for them."""


class EncoderWeightsFormatError(UserError, ValueError):
    """An encoder weights folder holds no safetensors weights (e.g. only a pickled
    ``pytorch_model.bin``, which vstrong never loads) or weights that do not load."""


class UnknownEncoderError(UserError, KeyError):
    """An encoder name that is not in the registry."""

    def __str__(self) -> str:  # KeyError would print the message with quotes around it
        return str(self.args[0]) if self.args else ""


class CheckpointError(UserError, RuntimeError):
    """A model checkpoint is missing, corrupt or does not fit the requested model."""


class EncoderMismatchError(CheckpointError):
    """A checkpoint trained with one encoder is being loaded with another."""
