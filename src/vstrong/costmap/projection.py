"""Pixel costs to a bird's-eye grid with the depth map.

Every pixel with a known depth is unprojected (``vstrong.geometry`` camera model, OpenCV
frame), moved into the vehicle frame (x forward, y left, z up), kept if its height is in
the config's band and it is within ``max_range`` horizontally, and binned into the
grid cell under it; the cell's value is the mean (or max) cost of its pixels.

:class:`BevProjector` is the fast path: the per-pixel rays are computed once per camera
(undistortion included) and cached in the vehicle frame as float32, so a frame costs a
few multiply-adds per pixel and ``np.bincount`` over the flat cell indices of the
kept pixels.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from vstrong.costmap.config import CostmapConfig
from vstrong.geometry import GridSpec, pixel_grid, pixel_rays

F32 = NDArray[np.float32]


class BevProjector:
    """Projects (H, W) cost + depth frames of one camera into a grid.

    Args:
        K: (3, 3) intrinsics.
        T_vehicle_camera: (4, 4) camera pose in the vehicle frame.
        grid: default target grid (vehicle frame unless a ``T_grid_vehicle`` is passed).
        size: image (width, height) the rays are cached for.
        distortion: optional (k1, k2, p1, p2[, k3]).
        config: height band, range and aggregation (defaults: ``CostmapConfig()``).

    It keeps per-pixel work buffers between calls, so give each thread its own.
    """

    def __init__(self, K: ArrayLike, T_vehicle_camera: ArrayLike, grid: GridSpec,
                 size: tuple[int, int], distortion: ArrayLike | None = None,
                 config: CostmapConfig | None = None) -> None:
        self.grid = grid
        self.size = (int(size[0]), int(size[1]))
        self.config = config or CostmapConfig()
        T = np.asarray(T_vehicle_camera, dtype=np.float64)
        if T.shape != (4, 4):
            raise ValueError(f"T_vehicle_camera must be (4, 4), got {T.shape}")
        w, h = self.size
        rays = pixel_rays(pixel_grid(w, h), K, distortion).reshape(-1, 3) @ T[:3, :3].T
        # One contiguous float32 array per component: the per-frame work is then three
        # fused multiply-adds over contiguous memory (float64 would double the traffic).
        self._rays = tuple(np.ascontiguousarray(rays[:, i], dtype=np.float32) for i in range(3))
        self._t = T[:3, 3].copy()
        self._scaled: tuple[GridSpec, F32, F32] | None = None
        npx = w * h
        self._buf = tuple(np.empty(npx, dtype=np.float32) for _ in range(4))
        self._mask = (np.empty(npx, dtype=bool), np.empty(npx, dtype=bool))

    def accumulate(self, cost: ArrayLike, depth: ArrayLike, T_grid_vehicle: ArrayLike | None = None,
                   grid: GridSpec | None = None) -> tuple[F32, NDArray[np.int64]]:
        """Per-cell aggregated cost and pixel count of one frame.

        Args:
            cost: (H, W) float cost in [0, 1] (NaN pixels are skipped).
            depth: (H, W) z-depth in metres; NaN / <= 0 unknown.
            T_grid_vehicle: optional (4, 4) vehicle pose in the grid's frame (e.g.
                T_world_vehicle for a world-aligned grid); identity when None. The height
                band and range are always tested in the vehicle frame.
            grid: target grid; ``self.grid`` when None.

        Returns:
            values: (rows, cols) float32 mean (or max) cost, NaN where count is 0.
            counts: (rows, cols) int64 pixels per cell.
        """
        g = grid or self.grid
        cfg = self.config
        w, h = self.size
        cost = np.asarray(cost)
        depth = np.asarray(depth)
        if cost.shape != (h, w) or depth.shape != (h, w):
            raise ValueError(f"cost {cost.shape} and depth {depth.shape} must be ({h}, {w})")
        d = depth.reshape(-1).astype(np.float32, copy=False)
        c = cost.reshape(-1).astype(np.float32, copy=False)
        rx, ry, rz = self._rays
        tx, ty, tz = (np.float32(v) for v in self._t)
        rows, cols = g.shape
        n = rows * cols
        inv = np.float32(1.0 / g.resolution)
        # Reused work buffers: fresh 1 MB arrays per frame cost page faults that take
        # as long as the arithmetic (so one projector must not be shared by threads).
        z, colf, rowf, tmp = self._buf
        ok, bad = self._mask
        with np.errstate(invalid="ignore", over="ignore"):
            np.multiply(d, rz, out=z)
            z += tz
            np.greater(d, 0, out=ok)
            ok &= np.greater_equal(z, np.float32(cfg.min_height), out=bad)
            ok &= np.less_equal(z, np.float32(cfg.max_height), out=bad)
            ok &= np.isfinite(c, out=bad)
            if T_grid_vehicle is None:
                # Fold the metre-to-cell scaling into the cached rays (once per grid), so
                # the continuous cell coordinates are one multiply-add per axis.
                if self._scaled is None or self._scaled[0] is not g:
                    self._scaled = (g, rx * inv, ry * inv)
                _, rcol, rrow = self._scaled
                np.multiply(d, rcol, out=colf)
                colf += (tx - np.float32(g.origin[0])) * inv
                np.multiply(d, rrow, out=rowf)
                rowf += (ty - np.float32(g.origin[1])) * inv
                # Range test in cell units about the vehicle origin's cell coordinates.
                np.add(colf, np.float32(g.origin[0]) * inv, out=tmp)
                np.square(tmp, out=tmp)
                np.add(rowf, np.float32(g.origin[1]) * inv, out=z)  # z no longer needed
                np.square(z, out=z)
                tmp += z
                ok &= np.less_equal(tmp, np.float32((cfg.max_range * inv) ** 2), out=bad)
            else:
                x = d * rx
                x += tx
                y = d * ry
                y += ty
                ok &= x * x + y * y <= np.float32(cfg.max_range**2)
                Tg = np.asarray(T_grid_vehicle, dtype=np.float64)
                R = Tg[:3, :3].astype(np.float32)
                xg = R[0, 0] * x + R[0, 1] * y + R[0, 2] * z + np.float32(Tg[0, 3])
                yg = R[1, 0] * x + R[1, 1] * y + R[1, 2] * z + np.float32(Tg[1, 3])
                np.multiply(xg - np.float32(g.origin[0]), inv, out=colf)
                np.multiply(yg - np.float32(g.origin[1]), inv, out=rowf)
            ok &= np.greater_equal(colf, 0, out=bad)
            ok &= np.less(colf, cols, out=bad)
            ok &= np.greater_equal(rowf, 0, out=bad)
            ok &= np.less(rowf, rows, out=bad)
            # Flat cell index floor(row) * cols + floor(col), in float32 while that is
            # exact (n < 2^24 cells), cast to int only for the kept pixels.
            np.floor(rowf, out=rowf)
            np.floor(colf, out=colf)
            if n < 2**24:
                rowf *= np.float32(cols)
                rowf += colf
        # Compact once, then bin: cheaper than masking the weights of every pixel.
        keep = np.flatnonzero(ok)
        if n < 2**24:
            flat = rowf[keep].astype(np.intp)
        else:
            flat = rowf[keep].astype(np.intp) * cols + colf[keep].astype(np.intp)
        ck = c[keep]
        counts = np.bincount(flat, minlength=n)
        if cfg.aggregation == "mean":
            sums = np.bincount(flat, weights=ck, minlength=n)
            with np.errstate(invalid="ignore", divide="ignore"):
                values = (sums / counts).astype(np.float32)
        else:
            values = np.full(n, -np.inf, dtype=np.float32)
            np.maximum.at(values, flat, ck)
        values[counts == 0] = np.nan
        return values.reshape(rows, cols), counts.reshape(rows, cols)

    def __call__(self, cost: ArrayLike, depth: ArrayLike) -> tuple[F32, NDArray[np.int64]]:
        """Project into ``self.grid`` (vehicle frame); see :meth:`accumulate`."""
        return self.accumulate(cost, depth)


def project_to_bev(cost: ArrayLike, depth: ArrayLike, K: ArrayLike, T_vehicle_camera: ArrayLike,
                   grid: GridSpec, distortion: ArrayLike | None = None,
                   config: CostmapConfig | None = None) -> tuple[F32, NDArray[np.int64]]:
    """Project one cost image into a vehicle-frame grid.

    Args:
        cost: (H, W) float cost in [0, 1].
        depth: (H, W) z-depth in metres, NaN (or <= 0) unknown.
        K: (3, 3) intrinsics.
        T_vehicle_camera: (4, 4) camera pose in the vehicle frame.
        grid: target grid in the vehicle frame (e.g. :func:`vehicle_grid`).
        distortion: optional (k1, k2, p1, p2[, k3]).
        config: height band, range, aggregation.

    Returns:
        costmap: (rows, cols) float32, NaN where no pixel landed.
        counts: (rows, cols) int64 pixels per cell.

    For many frames of one camera build a :class:`BevProjector` once instead.
    """
    h, w = np.shape(cost)
    return BevProjector(K, T_vehicle_camera, grid, (w, h), distortion, config)(cost, depth)
