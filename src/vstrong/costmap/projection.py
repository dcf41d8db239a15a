"""Pixel costs to a bird's-eye grid with the depth map.

Every pixel with a known depth is unprojected (``vstrong.geometry`` camera model, OpenCV
frame), moved into the vehicle frame (x forward, y left, z up), kept if its height is in
the config's band and it is within ``max_range`` horizontally, and binned into the
grid cell under it; the cell's value is the mean (or max) cost of its pixels.

:class:`BevProjector` is the fast path: the per-pixel rays are computed once per camera
(undistortion included) and cached in the vehicle frame as float32, so a frame costs a
few multiply-adds per pixel and a binning pass: one fused numba loop, or numpy with
``np.bincount`` over the flat cell indices of the kept pixels (identical results).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from vstrong.costmap.config import CostmapConfig
from vstrong.geometry import GridSpec, pixel_grid, pixel_rays

try:  # numba is a dependency, but the numpy path keeps projection usable without it
    import numba

    _HAVE_NUMBA = True
except ImportError:  # pragma: no cover - exercised only where numba is missing
    _HAVE_NUMBA = False

F32 = NDArray[np.float32]
Backend = Literal["auto", "numba", "numpy"]


def _bev_loop(
    d: F32,
    c: F32,
    rz: F32,
    rcol: F32,
    rrow: F32,
    tz: np.float32,
    col0: np.float32,
    row0: np.float32,
    zmin: np.float32,
    zmax: np.float32,
    vc: np.float32,
    vr: np.float32,
    r2: np.float32,
    rows: int,
    cols: int,
    use_max: bool,
    acc: np.ndarray,
    counts: NDArray[np.int64],
) -> None:
    """One pass over the pixels: the numpy path's arithmetic, in the same float32
    operations and order, so both backends give identical cells and values.

    acc: (n,) float64 sums (mean) or float32 -inf-initialised maxima; counts: (n,) int64.
    """
    for i in range(d.shape[0]):
        di = d[i]
        ci = c[i]
        if not (di > 0) or not np.isfinite(ci):
            continue
        z = di * rz[i]
        z += tz
        if not (z >= zmin and z <= zmax):
            continue
        cf = di * rcol[i]
        cf += col0
        rf = di * rrow[i]
        rf += row0
        dc = cf + vc
        dr = rf + vr
        if not (dc * dc + dr * dr <= r2):
            continue
        if not (cf >= 0 and cf < cols and rf >= 0 and rf < rows):
            continue
        k = int(rf) * cols + int(cf)
        counts[k] += 1
        if use_max:
            if ci > acc[k]:
                acc[k] = ci
        else:
            acc[k] += ci


def _bev_loop_posed(
    d: F32,
    c: F32,
    rx: F32,
    ry: F32,
    rz: F32,
    t: F32,
    R: F32,
    tg: F32,
    ox: np.float32,
    oy: np.float32,
    inv: np.float32,
    zmin: np.float32,
    zmax: np.float32,
    r2: np.float32,
    rows: int,
    cols: int,
    use_max: bool,
    acc: np.ndarray,
    counts: NDArray[np.int64],
) -> None:
    """:func:`_bev_loop` into another frame's grid (R (2, 3), tg (2,): rows 0-1 of
    T_grid_vehicle); band and range in the vehicle frame, as the numpy path."""
    for i in range(d.shape[0]):
        di = d[i]
        ci = c[i]
        if not (di > 0) or not np.isfinite(ci):
            continue
        z = di * rz[i]
        z += t[2]
        if not (z >= zmin and z <= zmax):
            continue
        x = di * rx[i]
        x += t[0]
        y = di * ry[i]
        y += t[1]
        if not (x * x + y * y <= r2):
            continue
        xg = R[0, 0] * x + R[0, 1] * y + R[0, 2] * z + tg[0]
        yg = R[1, 0] * x + R[1, 1] * y + R[1, 2] * z + tg[1]
        cf = (xg - ox) * inv
        rf = (yg - oy) * inv
        if not (cf >= 0 and cf < cols and rf >= 0 and rf < rows):
            continue
        k = int(rf) * cols + int(cf)
        counts[k] += 1
        if use_max:
            if ci > acc[k]:
                acc[k] = ci
        else:
            acc[k] += ci


def _compiled(fn: Callable[..., None]) -> Callable[..., None]:
    # Cached on disk where numba finds a writable place; where it finds none (a read-only
    # install without a writable user cache) it refuses at decoration, so compile in memory.
    try:
        return numba.njit(cache=True, nogil=True)(fn)  # type: ignore[no-any-return]
    except RuntimeError:
        return numba.njit(nogil=True)(fn)  # type: ignore[no-any-return]


_bev_numba = _compiled(_bev_loop) if _HAVE_NUMBA else None
_bev_posed_numba = _compiled(_bev_loop_posed) if _HAVE_NUMBA else None


class BevProjector:
    """Projects (H, W) cost + depth frames of one camera into a grid.

    Args:
        K: (3, 3) intrinsics.
        T_vehicle_camera: (4, 4) camera pose in the vehicle frame.
        grid: default target grid (vehicle frame unless a ``T_grid_vehicle`` is passed).
        size: image (width, height) the rays are cached for.
        distortion: optional (k1, k2, p1, p2[, k3]).
        config: height band, range and aggregation (defaults: ``CostmapConfig()``).
        backend: ``"numba"`` (one fused pass, compiled once and cached on disk),
            ``"numpy"`` (vectorised, no compiler), or ``"auto"`` (numba when importable).
            Both use the same float32 operations in the same order and give
            identical results (tested).

    It keeps per-pixel work buffers between calls, so give each thread its own.
    """

    def __init__(
        self,
        K: ArrayLike,
        T_vehicle_camera: ArrayLike,
        grid: GridSpec,
        size: tuple[int, int],
        distortion: ArrayLike | None = None,
        config: CostmapConfig | None = None,
        backend: Backend = "auto",
    ) -> None:
        if backend not in ("auto", "numba", "numpy"):
            raise ValueError(f"backend must be auto, numba or numpy, got {backend!r}")
        if backend == "numba" and not _HAVE_NUMBA:
            raise RuntimeError("backend 'numba' requested but numba is not installed")
        self.backend = (
            "numba"
            if backend == "auto" and _HAVE_NUMBA
            else ("numpy" if backend == "auto" else backend)
        )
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

    def accumulate(
        self,
        cost: ArrayLike,
        depth: ArrayLike,
        T_grid_vehicle: ArrayLike | None = None,
        grid: GridSpec | None = None,
    ) -> tuple[F32, NDArray[np.int64]]:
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
        w, h = self.size
        cost = np.asarray(cost)
        depth = np.asarray(depth)
        if cost.shape != (h, w) or depth.shape != (h, w):
            raise ValueError(f"cost {cost.shape} and depth {depth.shape} must be ({h}, {w})")
        d = depth.reshape(-1).astype(np.float32, copy=False)
        c = cost.reshape(-1).astype(np.float32, copy=False)
        if self.backend == "numba":
            return self._accumulate_numba(c, d, g, T_grid_vehicle)
        return self._accumulate_numpy(c, d, g, T_grid_vehicle)

    def _accumulate_numpy(
        self, c: F32, d: F32, g: GridSpec, T_grid_vehicle: ArrayLike | None
    ) -> tuple[F32, NDArray[np.int64]]:
        """:meth:`accumulate` in vectorised numpy: the kept pixels' cells, then binning."""
        cfg = self.config
        rows, cols = g.shape
        n = rows * cols
        # Reused work buffers: fresh 1 MB arrays per frame cost page faults that take
        # as long as the arithmetic (so one projector must not be shared by threads).
        z, colf, rowf, _ = self._buf
        ok, bad = self._mask
        with np.errstate(invalid="ignore", over="ignore"):
            np.multiply(d, self._rays[2], out=z)
            z += np.float32(self._t[2])
            np.greater(d, 0, out=ok)
            ok &= np.greater_equal(z, np.float32(cfg.min_height), out=bad)
            ok &= np.less_equal(z, np.float32(cfg.max_height), out=bad)
            ok &= np.isfinite(c, out=bad)
            if T_grid_vehicle is None:
                self._vehicle_grid_cells(d, g)
            else:
                self._posed_grid_cells(d, g, np.asarray(T_grid_vehicle, dtype=np.float64))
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

    def _vehicle_grid_cells(self, d: F32, g: GridSpec) -> None:
        """Continuous cell coordinates (work buffers col, row) of the pixels in a
        vehicle-frame grid, and the range test folded into ``ok``. Uses the z buffer, which
        holds the pixels' heights until the height band has been tested."""
        z, colf, rowf, tmp = self._buf
        ok, bad = self._mask
        rx, ry, _ = self._rays
        tx, ty = (np.float32(v) for v in self._t[:2])
        inv = np.float32(1.0 / g.resolution)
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
        ok &= np.less_equal(tmp, np.float32((self.config.max_range * inv) ** 2), out=bad)

    def _posed_grid_cells(self, d: F32, g: GridSpec, Tg: NDArray[np.float64]) -> None:
        """As :meth:`_vehicle_grid_cells` for a grid in which the vehicle has pose ``Tg``
        (4, 4); the range test is made in the vehicle frame."""
        z, colf, rowf, _ = self._buf
        ok, _ = self._mask
        rx, ry, _ = self._rays
        tx, ty = (np.float32(v) for v in self._t[:2])
        inv = np.float32(1.0 / g.resolution)
        x = d * rx
        x += tx
        y = d * ry
        y += ty
        ok &= x * x + y * y <= np.float32(self.config.max_range**2)
        R = Tg[:3, :3].astype(np.float32)
        xg = R[0, 0] * x + R[0, 1] * y + R[0, 2] * z + np.float32(Tg[0, 3])
        yg = R[1, 0] * x + R[1, 1] * y + R[1, 2] * z + np.float32(Tg[1, 3])
        np.multiply(xg - np.float32(g.origin[0]), inv, out=colf)
        np.multiply(yg - np.float32(g.origin[1]), inv, out=rowf)

    def _accumulate_numba(
        self, c: F32, d: F32, g: GridSpec, T_grid_vehicle: ArrayLike | None
    ) -> tuple[F32, NDArray[np.int64]]:
        cfg = self.config
        rows, cols = g.shape
        n = rows * cols
        inv = np.float32(1.0 / g.resolution)
        tx, ty, tz = (np.float32(v) for v in self._t)
        f32 = np.float32
        use_max = cfg.aggregation == "max"
        acc = np.full(n, -np.inf, dtype=np.float32) if use_max else np.zeros(n)
        counts = np.zeros(n, dtype=np.int64)
        assert _bev_numba is not None and _bev_posed_numba is not None
        # Scalars exactly as the numpy path forms them (float32), for identical results.
        if T_grid_vehicle is None:
            if self._scaled is None or self._scaled[0] is not g:
                self._scaled = (g, self._rays[0] * inv, self._rays[1] * inv)
            _, rcol, rrow = self._scaled
            _bev_numba(
                d,
                c,
                self._rays[2],
                rcol,
                rrow,
                tz,
                f32((tx - f32(g.origin[0])) * inv),
                f32((ty - f32(g.origin[1])) * inv),
                f32(cfg.min_height),
                f32(cfg.max_height),
                f32(f32(g.origin[0]) * inv),
                f32(f32(g.origin[1]) * inv),
                f32((cfg.max_range * inv) ** 2),
                rows,
                cols,
                use_max,
                acc,
                counts,
            )
        else:
            Tg = np.asarray(T_grid_vehicle, dtype=np.float64)
            _bev_posed_numba(
                d,
                c,
                *self._rays,
                self._t.astype(np.float32),
                np.ascontiguousarray(Tg[:2, :3], dtype=np.float32),
                Tg[:2, 3].astype(np.float32),
                f32(g.origin[0]),
                f32(g.origin[1]),
                inv,
                f32(cfg.min_height),
                f32(cfg.max_height),
                f32(cfg.max_range**2),
                rows,
                cols,
                use_max,
                acc,
                counts,
            )
        if use_max:
            values = acc
        else:
            with np.errstate(invalid="ignore", divide="ignore"):
                values = (acc / counts).astype(np.float32)
        values[counts == 0] = np.nan
        return values.reshape(rows, cols), counts.reshape(rows, cols)

    def __call__(self, cost: ArrayLike, depth: ArrayLike) -> tuple[F32, NDArray[np.int64]]:
        """Project into ``self.grid`` (vehicle frame); see :meth:`accumulate`."""
        return self.accumulate(cost, depth)


_PROJECTORS: dict[tuple[object, ...], BevProjector] = {}
_MAX_CACHED = 8


def project_to_bev(
    cost: ArrayLike,
    depth: ArrayLike,
    K: ArrayLike,
    T_vehicle_camera: ArrayLike,
    grid: GridSpec,
    distortion: ArrayLike | None = None,
    config: CostmapConfig | None = None,
) -> tuple[F32, NDArray[np.int64]]:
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

    The projector (cached rays) of the last few cameras is kept, so calling this per
    frame of a log costs about what a :class:`BevProjector` call does; with the numpy
    backend (numba missing) cached projectors share work buffers, so call it from one
    thread at a time, or build a projector per thread.
    """
    h, w = np.shape(cost)
    cfg = config or CostmapConfig()
    Karr = np.ascontiguousarray(K, dtype=np.float64)
    Tarr = np.ascontiguousarray(T_vehicle_camera, dtype=np.float64)
    dist = None if distortion is None else tuple(float(v) for v in np.ravel(distortion))
    key = (Karr.tobytes(), Tarr.tobytes(), grid, (w, h), dist, cfg)
    proj = _PROJECTORS.get(key)
    if proj is None:
        if len(_PROJECTORS) >= _MAX_CACHED:
            _PROJECTORS.pop(next(iter(_PROJECTORS)))
        proj = _PROJECTORS[key] = BevProjector(Karr, Tarr, grid, (w, h), dist, cfg)
    return proj(cost, depth)
