"""Filling cells without data."""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.ndimage import distance_transform_edt


def fill_nearest(
    costmap: ArrayLike, max_distance_cells: float | None = None
) -> NDArray[np.float32]:
    """Fill NaN cells from the nearest known cell (Euclidean, in cells), as the paper does.

    Args:
        costmap: (rows, cols) float, NaN where no data.
        max_distance_cells: cells further than this from any known cell stay NaN; None
            fills everything.

    Returns:
        (rows, cols) float32; a copy. All-NaN input is returned unchanged (nothing to
        fill from); ties between equidistant known cells follow scipy's choice.
    """
    c = np.asarray(costmap, dtype=np.float32)
    if c.ndim != 2:
        raise ValueError(f"costmap must be (rows, cols), got {c.shape}")
    missing = np.isnan(c)
    if not missing.any() or missing.all():
        return c.copy()
    dist, (ri, ci) = distance_transform_edt(missing, return_distances=True, return_indices=True)
    out = c[ri, ci]
    if max_distance_cells is not None:
        out[dist > max_distance_cells] = np.nan
    return out
