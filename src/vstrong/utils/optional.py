"""Optional heavy dependencies behind extras, with a message that says how to get them."""

from __future__ import annotations

import importlib
from importlib.metadata import PackageNotFoundError, version
from types import ModuleType

from vstrong.utils.errors import UserError

EXTRAS = {"transformers": "hf", "rosbags": "ros", "onnxruntime": "onnx", "onnx": "onnx"}


class MissingDependencyError(UserError, ImportError):
    """An optional dependency is not installed."""


def require(module: str, purpose: str) -> ModuleType:
    """Import ``module`` or raise a :class:`MissingDependencyError` naming the extra."""
    try:
        return importlib.import_module(module)
    except ImportError as e:
        extra = EXTRAS.get(module.split(".")[0])
        hint = f"pip install 'vstrong[{extra}]'" if extra else f"pip install {module}"
        raise MissingDependencyError(
            f"{purpose} needs the optional package {module!r}, which is not installed ({e}). "
            f"Install it with: {hint}"
        ) from e


def package_version(name: str) -> str | None:
    """Installed version of a distribution, or None."""
    try:
        return version(name)
    except PackageNotFoundError:
        return None
