"""The V-STRONG model: frozen encoders, the traversability decoder, the EMA vector z.

Tensors only; images are handled by :mod:`vstrong.inference`. Imports nothing from
labels/, training/ or cli/.
"""

from vstrong.models.checkpoint import load_model, read_checkpoint, save_model
from vstrong.models.decoder import DecoderConfig, TraversabilityDecoder, sample_points
from vstrong.models.encoders import (
    Encoder,
    EncoderMeta,
    available_encoders,
    create_encoder,
    list_encoders,
)
from vstrong.models.errors import (
    CheckpointError,
    EncoderMismatchError,
    EncoderWeightsFormatError,
    EncoderWeightsNotFoundError,
    UnknownEncoderError,
)
from vstrong.models.model import ModelConfig, TraversabilityModel
from vstrong.models.preprocess import prepare_images, resize_images, scale_uv

__all__ = [
    "CheckpointError",
    "DecoderConfig",
    "Encoder",
    "EncoderMeta",
    "EncoderMismatchError",
    "EncoderWeightsFormatError",
    "EncoderWeightsNotFoundError",
    "ModelConfig",
    "TraversabilityDecoder",
    "TraversabilityModel",
    "UnknownEncoderError",
    "available_encoders",
    "create_encoder",
    "list_encoders",
    "load_model",
    "prepare_images",
    "read_checkpoint",
    "resize_images",
    "sample_points",
    "save_model",
    "scale_uv",
]
