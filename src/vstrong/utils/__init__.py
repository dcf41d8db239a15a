"""Small helpers shared by every layer; imports nothing else from vstrong."""

from vstrong.utils.atomic import atomic_write_bytes, atomic_write_text, replace_dir

__all__ = ["atomic_write_bytes", "atomic_write_text", "replace_dir"]
