"""The encoder registry: names → constructors, and which of them can run here."""

from __future__ import annotations

import importlib.util
from collections.abc import Callable
from pathlib import Path

from vstrong.models.encoders.base import Encoder
from vstrong.models.encoders.efficientnet import EfficientNetLiteEncoder, default_weights_file
from vstrong.models.encoders.hf import Dinov2Encoder, SamEncoder
from vstrong.models.errors import UnknownEncoderError
from vstrong.utils.paths import weights_dir

DEFAULT_ENCODER = "efficientnet-lite1"

Factory = Callable[[str, "str | Path | None"], Encoder]

_REGISTRY: dict[str, Factory] = {
    "efficientnet-lite0": EfficientNetLiteEncoder,
    "efficientnet-lite1": EfficientNetLiteEncoder,
    "efficientnet-lite2": EfficientNetLiteEncoder,
    "sam-vit-b": SamEncoder,
    "sam-vit-l": SamEncoder,
    "sam-vit-h": SamEncoder,
    "dinov2-small": Dinov2Encoder,
    "dinov2-base": Dinov2Encoder,
    "dinov2-large": Dinov2Encoder,
}


def register_encoder(name: str, factory: Factory) -> None:
    """Add an encoder: ``factory(name, weights)`` must return a frozen :class:`Encoder`."""
    if name in _REGISTRY:
        raise ValueError(f"encoder {name!r} is already registered")
    _REGISTRY[name] = factory


def list_encoders() -> list[str]:
    """All registered encoder names (available here or not)."""
    return list(_REGISTRY)


def create_encoder(name: str, weights: str | Path | None = None) -> Encoder:
    """Build a frozen, eval-mode encoder by name.

    Args:
        name: a name from :func:`list_encoders`.
        weights: a weights file (EfficientNet: ``.pth`` state dict) or folder (HF models:
            a ``save_pretrained`` folder); None for the default location (the pip wheel
            for EfficientNet, ``weights_dir() / name`` for HF models).
    """
    if name not in _REGISTRY:
        raise UnknownEncoderError(
            f"unknown encoder {name!r}; known encoders: {', '.join(_REGISTRY)}"
        )
    return _REGISTRY[name](name, weights)


def available_encoders() -> list[tuple[str, bool, str]]:
    """``(name, available, reason if not)`` for each registered encoder, without loading it."""
    rows: list[tuple[str, bool, str]] = []
    has_hf = importlib.util.find_spec("transformers") is not None
    for name in _REGISTRY:
        if name.startswith("efficientnet"):
            try:
                path = default_weights_file(name)
                ok, why = path.is_file(), "" if path.is_file() else f"weights file {path} missing"
            except Exception as e:
                ok, why = False, str(e)
        elif not has_hf:
            ok, why = False, "needs transformers: pip install 'vstrong[hf]'"
        else:
            folder = weights_dir() / name
            ok = (folder / "config.json").is_file()
            why = "" if ok else f"no weights in {folder} (see docs/model.md)"
        rows.append((name, ok, why))
    return rows
