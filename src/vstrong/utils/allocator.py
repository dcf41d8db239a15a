"""Keep glibc's allocator from returning inference buffers to the kernel after every frame.

A CPU forward pass allocates and frees the same few-megabyte activations every frame.
glibc serves blocks above its mmap threshold (128 KiB at start) with fresh ``mmap`` calls
and gives freed heap tops back to the kernel above its trim threshold, so each frame pays
page faults to zero those megabytes again. On this project's 2-core machine that cost
the torch image-to-cost path about a third of its time (see ``docs/deploy.md``).
:func:`tune_allocator` raises both thresholds once per process: blocks up to 32 MiB (the
largest mmap threshold glibc accepts) come from the heap, and up to 256 MiB of freed
heap stays mapped for the next frame. That is what ``tcmalloc`` or ``jemalloc`` preloaded
would do, without asking a user to preload anything.

Set ``VSTRONG_MALLOC_TUNING=0`` to leave the allocator alone (a process that must return
memory to the system at once). Other C libraries (musl, macOS, Windows) are left as
they are.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import platform

ENV = "VSTRONG_MALLOC_TUNING"
"""``0`` / ``false`` / ``no`` / ``off`` leaves the allocator alone."""

MMAP_THRESHOLD = 32 * 1024 * 1024
"""Blocks up to this size come from the heap (glibc's largest allowed value on 64-bit)."""
TRIM_THRESHOLD = 256 * 1024 * 1024
"""Freed memory at the top of the heap kept for reuse before it goes back to the kernel."""

# mallopt parameter numbers from glibc's malloc.h
_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3

_state: dict[str, bool] = {}


def tune_allocator() -> bool:
    """Raise glibc's mmap and trim thresholds, once per process.

    Returns:
        True when the thresholds are (now or already) raised; False where the C library
        is not glibc, ``mallopt`` refuses, or :data:`ENV` turns it off.
    """
    if "done" in _state:
        return _state["done"]
    _state["done"] = _apply()
    return _state["done"]


def _apply() -> bool:
    if os.environ.get(ENV, "1").strip().lower() in ("0", "false", "no", "off"):
        return False
    if platform.system() != "Linux" or platform.libc_ver()[0] != "glibc":
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    mallopt.restype = ctypes.c_int
    ok = mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD) == 1
    return mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD) == 1 and ok
