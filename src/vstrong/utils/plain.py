"""Plain data for YAML / JSON: :func:`vstrong.utils.config.to_plain`, the one writer of
configs, kept importable from here."""

from vstrong.utils.config import to_plain

__all__ = ["to_plain"]
