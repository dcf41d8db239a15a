"""Axis-aligned 2D grids on the ground plane (BEV maps and costmaps)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.floating]
IntArray = NDArray[np.integer]
BoolArray = NDArray[np.bool_]


@dataclass(frozen=True)
class GridSpec:
    """A grid of ``shape`` = (rows, cols) square cells of side ``resolution`` metres.

    ``origin`` is the (x, y) of the outer corner of cell (0, 0), as in ROS map_server.
    Row i spans y in [oy + i*res, oy + (i+1)*res); column j spans x likewise, so rows grow
    with +y and columns with +x (image display flips rows to put +y up).
    """

    origin: tuple[float, float]
    resolution: float
    shape: tuple[int, int]

    def __post_init__(self) -> None:
        if not self.resolution > 0:
            raise ValueError(f"grid resolution must be positive, got {self.resolution}")
        if len(self.shape) != 2 or min(self.shape) <= 0:
            raise ValueError(f"grid shape must be two positive ints, got {self.shape}")

    @property
    def extent(self) -> tuple[float, float, float, float]:
        """(x_min, x_max, y_min, y_max) in metres."""
        ox, oy = self.origin
        return (ox, ox + self.shape[1] * self.resolution, oy, oy + self.shape[0] * self.resolution)

    def world_to_cell(self, xy: ArrayLike) -> tuple[IntArray, BoolArray]:
        """Cell indices (..., 2) as (row, col) of points (..., 2), and whether inside."""
        xy = np.asarray(xy, dtype=np.float64)
        col = np.floor((xy[..., 0] - self.origin[0]) / self.resolution)
        row = np.floor((xy[..., 1] - self.origin[1]) / self.resolution)
        inside = (row >= 0) & (row < self.shape[0]) & (col >= 0) & (col < self.shape[1])
        rc = np.stack([np.where(inside, row, 0), np.where(inside, col, 0)], axis=-1)
        return rc.astype(np.int64), inside

    def world_to_continuous(self, xy: ArrayLike) -> FloatArray:
        """Fractional (row, col) (..., 2) with cell centres at integers."""
        xy = np.asarray(xy, dtype=np.float64)
        col = (xy[..., 0] - self.origin[0]) / self.resolution - 0.5
        row = (xy[..., 1] - self.origin[1]) / self.resolution - 0.5
        return np.stack([row, col], axis=-1)

    def cell_centres(self) -> FloatArray:
        """(rows, cols, 2) world (x, y) of every cell centre."""
        rows, cols = self.shape
        x = self.origin[0] + (np.arange(cols) + 0.5) * self.resolution
        y = self.origin[1] + (np.arange(rows) + 0.5) * self.resolution
        gx, gy = np.meshgrid(x, y)
        return np.stack([gx, gy], axis=-1)
