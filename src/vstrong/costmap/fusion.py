"""Fusing consecutive frames into one rolling costmap using the vehicle poses.

Design: the fused map lives in a **world-aligned** grid (axes along world x / y, so
cells never rotate or resample) of the config's extent, **re-centred on the vehicle**
at every update like ROS costmap_2d's rolling window. The window's origin snaps to whole
cells of a lattice fixed in the world, so re-centring is an integer shift of the
stored arrays (cells leaving the window are forgotten, new ones start empty) and a cell
keeps its meaning across frames. ``forward_offset`` is ignored here: a world-aligned
window cannot lean "ahead" of a turning vehicle.

Each cell keeps a weighted sum of costs and a weight. For ``aggregation="mean"`` a frame
adds its pixels (weight = pixel count), so the fused value equals projecting the pooled
pixels of all frames at once; for ``"max"`` a frame adds its per-cell maximum with weight
1. ``decay`` < 1 multiplies the old sums and weights before each update, a recency
weighting with a half-life of log(0.5) / log(decay) frames (dynamic scenes, drifting
poses); the default 1.0 is a plain running mean.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

from vstrong.costmap.projection import BevProjector
from vstrong.geometry import GridSpec


def _shift(a: NDArray[np.float64], di: int, dj: int) -> NDArray[np.float64]:
    """out[i, j] = a[i + di, j + dj], zeros where that falls outside."""
    out = np.zeros_like(a)
    rows, cols = a.shape
    if abs(di) >= rows or abs(dj) >= cols:
        return out
    src_r = slice(max(di, 0), rows + min(di, 0))
    dst_r = slice(max(-di, 0), rows + min(-di, 0))
    src_c = slice(max(dj, 0), cols + min(dj, 0))
    dst_c = slice(max(-dj, 0), cols + min(-dj, 0))
    out[dst_r, dst_c] = a[src_r, src_c]
    return out


class RollingCostmap:
    """A world-aligned, vehicle-centred costmap fused over frames (see the module doc).

    Args:
        projector: the camera's projector (its config gives extent, resolution,
            aggregation, height band and range).
        decay: in (0, 1]; 1 = running mean over all frames seen in the window.
    """

    def __init__(self, projector: BevProjector, decay: float = 1.0) -> None:
        if not 0 < decay <= 1:
            raise ValueError(f"decay must be in (0, 1], got {decay}")
        self.projector = projector
        self.decay = float(decay)
        cfg = projector.config
        self.resolution = cfg.resolution
        self.shape = (
            max(1, round(cfg.extent_y / cfg.resolution)),
            max(1, round(cfg.extent_x / cfg.resolution)),
        )
        self._sum = np.zeros(self.shape)
        self._weight = np.zeros(self.shape)
        # the uncertainty, fused with the same weights (its own weight counts only the
        # frames that had one)
        self._usum = np.zeros(self.shape)
        self._uweight = np.zeros(self.shape)
        self._offset: tuple[int, int] | None = None  # (row, col) of cell (0, 0) in the lattice
        self.frames = 0

    @property
    def grid(self) -> GridSpec | None:
        """The current world grid (None before the first update)."""
        if self._offset is None:
            return None
        i0, j0 = self._offset
        return GridSpec(
            origin=(j0 * self.resolution, i0 * self.resolution),
            resolution=self.resolution,
            shape=self.shape,
        )

    def _recentre(self, xy: tuple[float, float]) -> None:
        rows, cols = self.shape
        j0 = math.floor(xy[0] / self.resolution - cols / 2)
        i0 = math.floor(xy[1] / self.resolution - rows / 2)
        if self._offset is not None and self._offset != (i0, j0):
            di, dj = i0 - self._offset[0], j0 - self._offset[1]
            self._sum = _shift(self._sum, di, dj)
            self._weight = _shift(self._weight, di, dj)
            self._usum = _shift(self._usum, di, dj)
            self._uweight = _shift(self._uweight, di, dj)
        self._offset = (i0, j0)

    def update(
        self,
        cost: ArrayLike,
        depth: ArrayLike,
        T_world_vehicle: ArrayLike,
        uncertainty: ArrayLike | None = None,
        projector: BevProjector | None = None,
        decay: bool = True,
    ) -> None:
        """Fuse one frame.

        Args:
            cost: (H, W) cost in [0, 1].
            depth: (H, W) z-depth, NaN unknown.
            T_world_vehicle: (4, 4) vehicle pose of the frame.
            uncertainty: (H, W) uncertainty in [0, 1] (NaN unknown), fused per cell like
                the cost (the mean, or with ``aggregation="max"`` the maximum); None: the
                frame has none.
            projector: this frame's camera projector (a rig's cameras share one map;
                each has its own extrinsics and intrinsics); default ``self.projector``.
                Its grid config must be this map's.
            decay: apply ``self.decay`` before this frame; False for the second and
                later frames of one rig step, so a map of several cameras forgets per
                step, not per camera.
        """
        proj = self.projector if projector is None else projector
        T = np.asarray(T_world_vehicle, dtype=np.float64)
        self._recentre((float(T[0, 3]), float(T[1, 3])))
        values, counts = proj.accumulate(cost, depth, T_grid_vehicle=T, grid=self.grid)
        mean = proj.config.aggregation == "mean"
        w = counts.astype(np.float64) if mean else (counts > 0).astype(np.float64)
        if decay and self.decay != 1.0:
            for a in (self._sum, self._weight, self._usum, self._uweight):
                a *= self.decay
        self._sum += np.where(counts > 0, values, 0.0) * w
        self._weight += w
        if uncertainty is not None:
            u_values, u_counts = proj.accumulate(
                uncertainty, depth, T_grid_vehicle=T, grid=self.grid
            )
            uw = u_counts.astype(np.float64) if mean else (u_counts > 0).astype(np.float64)
            self._usum += np.where(u_counts > 0, u_values, 0.0) * uw
            self._uweight += uw
        self.frames += 1

    def costmap(self) -> tuple[NDArray[np.float32], GridSpec]:
        """(rows, cols) float32 fused cost (NaN where never observed) and its world grid."""
        if self.grid is None:
            raise RuntimeError("RollingCostmap.costmap() before any update()")
        with np.errstate(invalid="ignore", divide="ignore"):
            out = np.where(self._weight > 0, self._sum / self._weight, np.nan)
        return out.astype(np.float32), self.grid

    def uncertainty(self) -> NDArray[np.float32]:
        """(rows, cols) float32 fused uncertainty (NaN where no frame with one saw the
        cell), on the grid of :meth:`costmap`."""
        if self.grid is None:
            raise RuntimeError("RollingCostmap.uncertainty() before any update()")
        with np.errstate(invalid="ignore", divide="ignore"):
            out = np.where(self._uweight > 0, self._usum / self._uweight, np.nan)
        return out.astype(np.float32)

    @property
    def weights(self) -> NDArray[np.float64]:
        """(rows, cols) fused weight per cell (pixel counts for mean aggregation)."""
        return self._weight.copy()


def resample_to_vehicle(
    costmap: ArrayLike, grid: GridSpec, T_world_vehicle: ArrayLike, vehicle_grid: GridSpec
) -> NDArray[np.float32]:
    """Nearest-cell lookup of a world-grid costmap into a vehicle-frame grid.

    Args:
        costmap: (rows, cols) world-aligned costmap on ``grid``.
        grid: its world grid.
        T_world_vehicle: (4, 4) vehicle pose.
        vehicle_grid: target grid in the vehicle frame.

    Returns:
        (vrows, vcols) float32; NaN outside ``grid`` or where the source is NaN.
    """
    T = np.asarray(T_world_vehicle, dtype=np.float64)
    centres = vehicle_grid.cell_centres()
    xy = centres @ T[:2, :2].T + T[:2, 3]
    rc, inside = grid.world_to_cell(xy)
    src = np.asarray(costmap, dtype=np.float32)
    return np.where(inside, src[rc[..., 0], rc[..., 1]], np.nan).astype(np.float32)
