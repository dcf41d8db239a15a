"""Frozen pretrained image encoders behind a registry with metadata.

``create_encoder(name)`` returns an :class:`Encoder` whose ``meta`` says its input
normalisation, strides and channels, so nothing else hard-codes them.
"""

from vstrong.models.encoders.base import (
    IMAGENET_MEAN,
    IMAGENET_STD,
    Encoder,
    EncoderMeta,
    normalise_images,
)
from vstrong.models.encoders.efficientnet import EfficientNetLiteEncoder
from vstrong.models.encoders.hf import HUB_IDS, Dinov2Encoder, SamEncoder
from vstrong.models.encoders.registry import (
    DEFAULT_ENCODER,
    available_encoders,
    create_encoder,
    list_encoders,
    register_encoder,
)

__all__ = [
    "DEFAULT_ENCODER",
    "HUB_IDS",
    "IMAGENET_MEAN",
    "IMAGENET_STD",
    "Dinov2Encoder",
    "EfficientNetLiteEncoder",
    "Encoder",
    "EncoderMeta",
    "SamEncoder",
    "available_encoders",
    "create_encoder",
    "list_encoders",
    "normalise_images",
    "register_encoder",
]
