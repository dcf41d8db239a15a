"""Shared timing helper of the benchmark scripts (not a benchmark itself)."""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence

import numpy as np


def interleaved(
    fns: Sequence[Callable[[], object]], repeats: int, warmup: int = 3
) -> list[tuple[float, float]]:
    """(median, min) ms of each callable, timed round-robin so that load from other
    processes on a shared machine hits every row alike."""
    for fn in fns:
        for _ in range(warmup):
            fn()
    times: list[list[float]] = [[] for _ in fns]
    for _ in range(repeats):
        for i, fn in enumerate(fns):
            t0 = time.perf_counter()
            fn()
            times[i].append(time.perf_counter() - t0)
    return [(1e3 * float(np.median(t)), 1e3 * float(np.min(t))) for t in times]
