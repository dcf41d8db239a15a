"""Point samples inside / outside label masks: the positive and negative pixels that the
contrastive loss compares."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

BoolArray = NDArray[np.bool_]


def frame_rng(seed: int, frame: int) -> np.random.Generator:
    """The generator of frame ``frame``: independent of which other frames are computed."""
    return np.random.default_rng([int(seed), int(frame)])


def sample_pixels(region: BoolArray, n: int, rng: np.random.Generator) -> NDArray[np.float32]:
    """``n`` pixel centres drawn uniformly from ``region``.

    Without replacement when the region has at least ``n`` pixels, with replacement
    otherwise, so every frame yields the same counts (empty region: no samples).

    Args:
        region: (H, W) bool, where samples may fall.
        n: number of samples.
        rng: random generator.

    Returns:
        (n, 2) float32 (u, v) pixel coordinates (column, row), or (0, 2) when the region
        is empty.
    """
    flat = np.flatnonzero(np.asarray(region, dtype=bool))
    if flat.size == 0 or n <= 0:
        return np.zeros((0, 2), dtype=np.float32)
    pick = rng.choice(flat, size=n, replace=flat.size < n)
    rows, cols = np.divmod(pick, region.shape[1])
    return np.stack([cols, rows], axis=1).astype(np.float32)


def sample_inside_outside(
    inside: BoolArray,
    allowed: BoolArray,
    n_pos: int,
    n_neg: int,
    rng: np.random.Generator,
    outside: BoolArray | None = None,
) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    """Positives in ``inside & allowed``, negatives in ``outside & allowed``.

    Args:
        inside: (H, W) positive region.
        allowed: (H, W) pixels that may be sampled at all (not ego vehicle, not unknown).
        n_pos, n_neg: counts.
        rng: random generator (positives are drawn first).
        outside: (H, W) negative region; default ``~inside``.

    Returns:
        pos (n_pos, 2), neg (n_neg, 2) float32 uv.
    """
    inside = np.asarray(inside, dtype=bool)
    allowed = np.asarray(allowed, dtype=bool)
    out = ~inside if outside is None else np.asarray(outside, dtype=bool)
    pos = sample_pixels(inside & allowed, n_pos, rng)
    neg = sample_pixels(out & allowed, n_neg, rng)
    return pos, neg
