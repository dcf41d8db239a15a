"""Geometric truth: ground / obstacle / ignored per pixel from a frame's depth alone.

No human labels: every pixel with a known depth becomes a point in the frame's vehicle
frame, the points give a **local** ground surface (a plane per bird's-eye cell, not one
plane, so slopes, banks and ditches are followed), and a pixel is *ground* when its point
lies at most ``ground_tol`` above that surface (and within ``max_ground_range_m``), an
*obstacle* when it stands ``obstacle_height`` or more above it, and *ignored* in between,
without depth, beyond ``max_range_m``, on the vehicle itself or where the surface is
unknown. It serves as the self-supervised negatives for cost calibration and as
evaluation truth on drives without labels (docs/labels.md, "Geometric truth").

The surface, cell by cell of a bird's-eye grid (``cell_m``):

1. **Cell statistics.** A ridge-regularised plane through the cell's points; the cell's
   value is the plane at the cell centre plus a low percentile of the residuals (the
   lower envelope of what was seen there, free of the slope's own spread); its spread is
   the residuals' 90th minus that percentile.
2. **Trusted cells** look like a surface: spread at most ``max_spread_m`` and a plane no
   steeper than ``max_slope``. A bush, a trunk or the mix of ground and an obstacle face
   spreads over decimetres to metres and is not trusted.
3. **Support.** Trusted cells are joined where neighbours differ by at most
   ``max_slope`` times their distance (plus half ``ground_tol`` of noise), across empty
   cells up to ``max_gap_m`` wide (sparse far LiDAR rings). The components holding the
   wheel positions of the frame's pose and its future poses (on the ground by
   construction) are ground; a component that does not hold one is ground too when none
   of its cells lies more than ``ground_tol`` above the slope-bounded envelope
   (:func:`slope_envelope`) of the ground found so far (ground seen past a gap or
   between bushes), but the flat top of a box or a wall is reached only over its face
   and stays out.
4. **Fill.** Every other observed cell (under a bush, at an obstacle's foot) gets the
   lower of its own low percentile and a plane fitted to the supported cells around it
   (:func:`local_plane_fill`, weights of about a metre, :data:`FILL_SIGMA_M`), so the
   ground under an obstacle continues the slope around it; farther than ``max_fill_m``
   from support the surface is unknown.

Each cell's ground is a plane (its own for supported cells, the fill plane's slope
otherwise); a pixel's height is its point's z minus the plane of the cell it lies in
(:meth:`GroundSurface.height_at`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from functools import lru_cache

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.ndimage import distance_transform_edt, gaussian_filter
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from vstrong.geometry import CameraIntrinsics
from vstrong.geometry.camera import pixel_grid, pixel_rays
from vstrong.geometry.se3 import se3_inverse
from vstrong.labels.config import FootprintConfig
from vstrong.labels.errors import DepthShapeError, FrameIndexError, HorizonError
from vstrong.labels.footprint import horizon_poses
from vstrong.logs import Log, VehicleGeometry
from vstrong.utils.errors import ConfigError

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

#: Label values of the (H, W) uint8 truth image.
GROUND = 0
OBSTACLE = 1
IGNORED = 255

#: Upper percentile of a cell's plane residuals; the spread is it minus ``percentile``.
SPREAD_PERCENTILE = 90.0
#: Ridge of the per-cell plane, as a fraction of cell_m squared per point: a cell whose
#: points span only a few centimetres sideways (one LiDAR ring, one image column) gets a
#: flat plane instead of a slope fitted to noise, while a cell covered evenly keeps 94 %
#: of its slope (its offsets' variance is cell_m^2 / 12, 17 times this).
CELL_PLANE_RIDGE = 0.005
#: Ridge of the fill plane (cells squared): with support on one side only, the fitted
#: slope is damped instead of extrapolated at full strength (by a fifth where the support
#: surrounds the cell).
FILL_PLANE_RIDGE = 1.0
#: Weight scale of the fill plane, metres: the ground under an obstacle continues the
#: ground within about a metre around it (a plane over several metres would lift the
#: bottom of a ditch towards its banks).
FILL_SIGMA_M = 1.0
#: Margin around the vehicle's footprint inside which points are its own body: a LiDAR
#: return or a depth-fill smear within a hand's width of the tracks is the robot.
BODY_MARGIN_M = 0.1
#: Rounds of accepting components that are not joined to the driven path.
ACCEPT_ROUNDS = 4


@dataclass(frozen=True)
class GeometricTruthConfig:
    """Thresholds of the geometric truth (metres unless named otherwise).

    The defaults and why they are what they are: docs/labels.md, "Geometric truth".
    """

    ground_tol: float = 0.10
    """A point at most this high above the local ground is ground: LiDAR range noise
    (2-3 cm), the depth fill's smear and short grass or mud ruts, not a kerb."""
    obstacle_height: float = 0.30
    """A point at least this high above the local ground is an obstacle: about the
    ground clearance of a Warthog / Husky class vehicle and the wheel radius, what it
    cannot drive over. Between ``ground_tol`` and this the truth says nothing."""
    cell_m: float = 0.5
    """Side of a ground-grid cell: the ground is resolved at this scale; smaller cells
    have too few far LiDAR returns, larger ones blur banks and ditch walls."""
    max_slope: float = 0.6
    """Steepest ground (rise over run, 0.6 = 31 deg) followed from cell to cell: about
    what a wheeled rover climbs, so ditch walls and banks of 30 deg stay ground, while a
    steeper rise over one cell (an obstacle's face) separates an obstacle's top from the
    ground."""
    max_range_m: float = 30.0
    """Points farther than this horizontally from the vehicle are ignored: past about
    30 m a 64-beam LiDAR's ground rings are 5 m or more apart and the ground is guessed,
    not seen."""
    max_ground_range_m: float = 20.0
    """Ground is labelled only this near (horizontally); obstacles up to ``max_range_m``.
    Past about 20 m a 64-beam LiDAR's ground rings are 2 m and more apart and the tops of
    low vegetation pass for ground (on the RELLIS-3D frame only 36 % of the ground labels
    at 20-30 m lay on traversable classes, 92 % within 10 m), while what stands a metre
    or more above the ground is still told apart as well as near by (99.7 %)."""
    min_points: int = 1
    """Cells with fewer points are not trusted as a ground surface (raise it for noisy
    depth; at 1, one return is one sample of the surface)."""
    percentile: float = 5.0
    """Low percentile of a cell's plane residuals taken as its ground: the lower envelope
    of grass, leaves and noise, robust to a few stray low returns."""
    max_spread_m: float = 0.2
    """A cell whose residuals spread more than this (90th minus ``percentile``) is volume
    (a bush, an obstacle face), not a surface, and cannot carry the ground alone."""
    max_gap_m: float = 3.0
    """Empty gaps up to this wide are bridged when joining ground cells: the spacing of
    a 64-beam LiDAR's rings at about 20 m."""
    max_fill_m: float = 4.0
    """How far from supported ground the surface is filled in under obstacles; past it
    the ground is unknown and the pixels are ignored."""
    horizon_m: float = 20.0
    """Metres of future path whose wheel positions anchor the ground
    (:func:`frame_geometric_truth`)."""
    ignore_above_horizon: bool = False
    """Also ignore every pixel whose ray points above the horizontal (tree crowns, the
    upper part of anything taller than the camera). Off by default: those points are
    obstacles by their height, and on the RELLIS-3D frame ignoring them leaves 47 % of
    the labelled pixels unjudged."""

    def validate(self, prefix: str = "geometric") -> None:
        """Refuse impossible values before any work.

        Raises:
            ConfigError: one line naming ``prefix.field``, the rule and the value. A
                ``prefix`` that is a flag (``--config.geometry``) names the hyphenated
                flag and the config key, as every other ``--config.*`` check does.
        """

        def fail(field: str, what: str) -> ConfigError:
            if not prefix.startswith("--"):
                return ConfigError(f"{prefix}.{field} {what}")
            key = prefix.removeprefix("--").removeprefix("config.")
            flag = f"{prefix}.{field.replace('_', '-')}"
            return ConfigError(f"{flag} {what} (config key {key}.{field})")

        positive = ("cell_m", "max_slope", "max_range_m", "max_ground_range_m")
        at_least_zero = ("ground_tol", "max_spread_m", "max_gap_m", "max_fill_m", "horizon_m")
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name == "ignore_above_horizon":
                if not isinstance(v, bool):
                    raise fail(f.name, f"must be true or false, got {v!r}")
                continue
            if f.name == "min_points":
                if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                    raise fail(f.name, f"must be an integer >= 1, got {v!r}")
                continue
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
                raise fail(f.name, f"must be a finite number, got {v!r}")
            if f.name in positive and v <= 0:
                raise fail(f.name, f"must be > 0, got {v!r}")
            if f.name in at_least_zero and v < 0:
                raise fail(f.name, f"must be >= 0, got {v!r}")
        if not 0 <= self.percentile < SPREAD_PERCENTILE:
            raise fail(
                "percentile",
                f"must be in [0, {SPREAD_PERCENTILE:g}), got {self.percentile!r}",
            )
        if self.obstacle_height <= self.ground_tol:
            raise fail(
                "obstacle_height",
                f"must be greater than ground_tol ({self.ground_tol!r}), "
                f"got {self.obstacle_height!r}",
            )


@dataclass(frozen=True)
class GroundSurface:
    """Local ground on a bird's-eye grid in the frame's vehicle frame: a plane per cell.

    Cell ``(r, c)`` covers ``x in origin[0] + [c, c + 1) * cell_m`` and
    ``y in origin[1] + [r, r + 1) * cell_m``; its ground is the plane through
    ``heights[r, c]`` at the cell centre with slopes ``slopes[r, c]``.
    """

    origin: FloatArray
    """(2,) x, y of the grid's corner."""
    cell_m: float
    heights: FloatArray
    """(R, C) ground z at the cell centres; NaN where unknown (no points there, or too
    far from supported ground)."""
    slopes: FloatArray
    """(R, C, 2) dz/dx, dz/dy of the cell's ground plane."""
    support: BoolArray
    """(R, C) cells whose own points are the ground (joined to the driven path or
    accepted); the rest are filled in or unknown."""

    def height_at(self, xy: ArrayLike) -> FloatArray:
        """Ground z under points (..., 2) -> (...,): the plane of the cell each point
        lies in. Exact on any plane; a cell across a kink is off by about an eighth of
        cell_m times the change of slope plus its low percentile's offset (up to 8 cm at
        the edges of the tests' 30 deg ditch). NaN outside the grid and in unknown cells.
        """
        xy = np.asarray(xy, dtype=np.float64)
        R, C = self.heights.shape
        u = (xy[..., 0] - self.origin[0]) / self.cell_m
        v = (xy[..., 1] - self.origin[1]) / self.cell_m
        inside = (u >= 0) & (u < C) & (v >= 0) & (v < R)
        c = np.clip(np.floor(np.where(inside, u, 0)), 0, C - 1).astype(np.intp)
        r = np.clip(np.floor(np.where(inside, v, 0)), 0, R - 1).astype(np.intp)
        k = self.slopes[r, c]
        dx, dy = (u - c - 0.5) * self.cell_m, (v - r - 0.5) * self.cell_m
        z = self.heights[r, c] + k[..., 0] * dx + k[..., 1] * dy
        return np.where(inside, z, np.nan)


@dataclass(frozen=True)
class GeometricTruth:
    """The geometric truth of one frame."""

    label: NDArray[np.uint8]
    """(H, W) :data:`GROUND`, :data:`OBSTACLE` or :data:`IGNORED`."""
    height: NDArray[np.float32]
    """(H, W) height above the local ground, metres; NaN where unknown."""
    surface: GroundSurface


# -- kernels ---------------------------------------------------------------------------

_NEIGHBOURS = ((-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1))


def _shifted(a: FloatArray, dr: int, dc: int, fill: float) -> FloatArray:
    """``out[r, c] = a[r - dr, c - dc]`` (``fill`` outside): a's values moved by (dr, dc)."""
    out = np.full_like(a, fill)
    R, C = a.shape
    out[max(dr, 0) : R + min(dr, 0), max(dc, 0) : C + min(dc, 0)] = a[
        max(-dr, 0) : R + min(-dr, 0), max(-dc, 0) : C + min(-dc, 0)
    ]
    return out


def slope_envelope(values: ArrayLike, rise: float) -> FloatArray:
    """Slope-bounded lower envelope: ``min over cells k of values[k] + rise * d(., k)``.

    ``d`` is the 8-neighbour chamfer distance in cells (1 along a row or column,
    sqrt(2) diagonally; at most 8 % above the Euclidean one), so the result is the
    highest surface through no value's cell above it whose slope is ``rise`` per cell.
    Iterated min-plus passes over the 8 neighbours until nothing changes.

    Args:
        values: (R, C) heights; NaN for cells without one.
        rise: allowed rise per cell (>= 0).

    Returns:
        (R, C) the envelope; NaN everywhere when no cell has a value.
    """
    e = np.asarray(values, dtype=np.float64)
    e = np.where(np.isfinite(e), e, np.inf)
    steps = [(dr, dc, rise * math.hypot(dr, dc)) for dr, dc in _NEIGHBOURS]
    for _ in range(sum(e.shape) * 2 + 1):
        new = e.copy()
        for dr, dc, step in steps:
            np.minimum(new, _shifted(e, dr, dc, np.inf) + step, out=new)
        if np.array_equal(new, e):
            break
        e = new
    return np.where(np.isfinite(e), e, np.nan)


def cell_percentiles(
    cells: NDArray[np.intp], values: FloatArray, n_cells: int, percentiles: tuple[float, ...]
) -> list[FloatArray]:
    """Per-cell percentiles (lower nearest rank) of values.

    Args:
        cells: (N,) cell index of each value, in ``[0, n_cells)``.
        values: (N,) values.
        n_cells: number of cells.
        percentiles: in [0, 100].

    Returns:
        One (n_cells,) array per percentile: the value of rank
        ``floor(q / 100 * (n - 1))`` among the cell's n sorted values; NaN for empty cells.
    """
    order = np.lexsort((values, cells))
    sorted_values = values[order]
    counts = np.bincount(cells, minlength=n_cells)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    filled = counts > 0
    out = []
    for q in percentiles:
        rank = np.floor(q / 100.0 * np.maximum(counts - 1, 0)).astype(np.intp)
        o = np.full(n_cells, np.nan)
        o[filled] = sorted_values[(starts + rank)[filled]]
        out.append(o)
    return out


def cell_planes(
    cells: NDArray[np.intp], offsets: FloatArray, z: FloatArray, n_cells: int, ridge: float
) -> FloatArray:
    """Ridge-regularised least-squares plane of each cell's points.

    Minimises ``sum (z - a - b dx - c dy)^2 + ridge * n * (b^2 + c^2)`` per cell.

    Args:
        cells: (N,) cell index of each point.
        offsets: (N, 2) point x, y minus its cell's centre.
        z: (N,) point heights.
        n_cells: number of cells.
        ridge: slope penalty per point (m^2).

    Returns:
        (n_cells, 3) ``(a, b, c)``: height at the centre and slopes along x, y; zeros for
        empty cells.
    """

    def s(w: FloatArray | None = None) -> FloatArray:
        return np.bincount(cells, weights=w, minlength=n_cells).astype(np.float64)

    dx, dy = offsets[:, 0], offsets[:, 1]
    n, sx, sy = s(), s(dx), s(dy)
    A = np.empty((n_cells, 3, 3))
    A[:, 0] = np.stack([n, sx, sy], axis=-1)
    A[:, 1] = np.stack([sx, s(dx * dx) + ridge * n, s(dx * dy)], axis=-1)
    A[:, 2] = np.stack([sy, A[:, 1, 2], s(dy * dy) + ridge * n], axis=-1)
    b = np.stack([s(z), s(dx * z), s(dy * z)], axis=-1)
    coef = np.zeros((n_cells, 3))
    ok = n > 0
    coef[ok] = np.linalg.solve(A[ok], b[ok][..., None])[..., 0]
    return coef


def local_plane_fill(
    support: ArrayLike, values: ArrayLike, sigma_cells: float, radius_cells: float
) -> FloatArray:
    """A plane fitted around every cell to the supported cells near it.

    A weighted least-squares plane per cell through the supported cells' values, with
    Gaussian weights of ``sigma_cells`` cut at ``radius_cells`` (a square window), and
    the slope damped by :data:`FILL_PLANE_RIDGE`; it continues the surrounding ground's
    slope under an obstacle instead of flattening or raising it.

    Args:
        support: (R, C) bool, cells with a value.
        values: (R, C) heights (read where ``support``).
        sigma_cells: weight scale in cells (> 0).
        radius_cells: window radius in cells.

    Returns:
        (R, C, 3) the plane at each cell: height at the centre, and slopes per cell along
        the rows (r) and the columns (c); NaN where no supported cell lies within the
        window.
    """
    w = np.asarray(support, dtype=np.float64)
    v = np.where(w > 0, np.asarray(values, dtype=np.float64), 0.0)
    R, C = w.shape
    ii, jj = np.mgrid[0:R, 0:C].astype(np.float64)

    def f(a: FloatArray) -> FloatArray:
        return gaussian_filter(a, sigma_cells, mode="constant", truncate=radius_cells / sigma_cells)

    n, si, sj, sv = f(w), f(w * ii), f(w * jj), f(v)
    # Sums over the window in coordinates relative to the target cell (i, j).
    di, dj = si - n * ii, sj - n * jj
    dii = f(w * ii * ii) - 2 * ii * si + n * ii * ii
    djj = f(w * jj * jj) - 2 * jj * sj + n * jj * jj
    dij = f(w * ii * jj) - ii * sj - jj * si + n * ii * jj
    div, djv = f(v * ii) - ii * sv, f(v * jj) - jj * sv
    A = np.stack(
        [
            np.stack([n, di, dj], axis=-1),
            np.stack([di, dii + FILL_PLANE_RIDGE * n, dij], axis=-1),
            np.stack([dj, dij, djj + FILL_PLANE_RIDGE * n], axis=-1),
        ],
        axis=-2,
    )
    b = np.stack([sv, div, djv], axis=-1)
    out = np.full((R, C, 3), np.nan)
    ok = n > 1e-9
    out[ok] = np.linalg.solve(A[ok], b[ok][..., None])[..., 0]
    return out


def step_components(values: ArrayLike, rise: float, tol: float) -> tuple[int, NDArray[np.intp]]:
    """Connected components of cells whose 8-neighbours differ by little.

    Two neighbouring cells with values are joined when ``|v1 - v2| <= rise * d + tol``
    (``d`` = 1 or sqrt(2) cells).

    Args:
        values: (R, C) heights, NaN for cells that join nothing.
        rise: allowed rise per cell.
        tol: allowed extra step (noise).

    Returns:
        (number of components, (R, C) component id; every NaN cell is a component of its
        own).
    """
    v = np.asarray(values, dtype=np.float64)
    R, C = v.shape
    idx = np.arange(R * C).reshape(R, C)
    a_ids, b_ids = [], []
    for dr, dc in ((0, 1), (1, 0), (1, 1), (1, -1)):
        ra, ca = slice(0, R - dr), slice(max(0, -dc), C - max(0, dc))
        rb, cb = slice(dr, R), slice(max(0, dc), C - max(0, -dc))
        with np.errstate(invalid="ignore"):
            ok = np.abs(v[ra, ca] - v[rb, cb]) <= rise * math.hypot(dr, dc) + tol
        a_ids.append(idx[ra, ca][ok])
        b_ids.append(idx[rb, cb][ok])
    a, b = np.concatenate(a_ids), np.concatenate(b_ids)
    graph = coo_matrix((np.ones(len(a)), (a, b)), shape=(R * C, R * C))
    n, comp = connected_components(graph, directed=False)
    return int(n), comp.reshape(R, C).astype(np.intp)


# -- the ground surface ----------------------------------------------------------------


@dataclass(frozen=True)
class _Grid:
    origin: FloatArray
    cell: float
    shape: tuple[int, int]

    def index(self, xy: FloatArray) -> tuple[NDArray[np.intp], NDArray[np.intp]]:
        """(row, col) of points (N, 2), clipped into the grid."""
        R, C = self.shape
        c = np.clip(np.floor((xy[:, 0] - self.origin[0]) / self.cell), 0, C - 1)
        r = np.clip(np.floor((xy[:, 1] - self.origin[1]) / self.cell), 0, R - 1)
        return r.astype(np.intp), c.astype(np.intp)


def _grid_around(xy: FloatArray, cell: float) -> _Grid:
    """A grid covering points (N, 2) with one spare cell on every side."""
    if len(xy) == 0:
        return _Grid(np.array([-cell, -cell]), cell, (2, 2))
    lo = np.floor(xy.min(axis=0) / cell) * cell - cell
    hi = np.floor(xy.max(axis=0) / cell) * cell + 2 * cell
    C, R = (np.round((hi - lo) / cell).astype(int)).tolist()
    return _Grid(lo, cell, (R, C))


@dataclass(frozen=True)
class _Cells:
    count: NDArray[np.intp]
    """(R, C) points per cell."""
    low: FloatArray
    """(R, C) detrended low value (plane at the centre + low residual percentile)."""
    raw_low: FloatArray
    """(R, C) low percentile of the z values themselves."""
    slopes: FloatArray
    """(R, C, 2) dz/dx, dz/dy of the cell's plane."""
    trusted: BoolArray
    """(R, C) cells that look like a ground surface."""


def _cell_statistics(points: FloatArray, grid: _Grid, config: GeometricTruthConfig) -> _Cells:
    """Per-cell plane, low values and the surface test of points (N, 3)."""
    R, C = grid.shape
    r, c = grid.index(points[:, :2])
    cells = r * C + c
    centre = grid.origin + (np.stack([c, r], axis=1) + 0.5) * grid.cell
    offsets = points[:, :2] - centre
    coef = cell_planes(cells, offsets, points[:, 2], R * C, CELL_PLANE_RIDGE * grid.cell**2)
    pc = coef[cells]
    residual = points[:, 2] - (pc[:, 0] + pc[:, 1] * offsets[:, 0] + pc[:, 2] * offsets[:, 1])
    q = config.percentile
    r_low, r_high = cell_percentiles(cells, residual, R * C, (q, SPREAD_PERCENTILE))
    (raw_low,) = cell_percentiles(cells, points[:, 2], R * C, (q,))
    count = np.bincount(cells, minlength=R * C).reshape(R, C)
    low = (coef[:, 0] + r_low).reshape(R, C)
    spread = (r_high - r_low).reshape(R, C)
    slopes = coef[:, 1:].reshape(R, C, 2)
    with np.errstate(invalid="ignore"):
        trusted = (
            (count >= config.min_points)
            & (spread <= config.max_spread_m)
            & (np.hypot(slopes[..., 0], slopes[..., 1]) <= config.max_slope)
        )
    return _Cells(count, low, raw_low.reshape(R, C), slopes, trusted)


def _anchor_values(
    cells: _Cells, grid: _Grid, anchors: FloatArray, config: GeometricTruthConfig
) -> tuple[FloatArray, BoolArray]:
    """Values of the trusted cells with the anchors' cells set; and the anchor mask.

    An anchor's cell keeps what its points say where that is within ``obstacle_height``
    of the anchor (the depth sees the real ground under a slightly wrong pose height),
    and takes the anchor's own z otherwise (no points, or something on the path).
    """
    value = np.where(cells.trusted, cells.low, np.nan)
    anchor = np.zeros(grid.shape, dtype=bool)
    if len(anchors) == 0:
        return value, anchor
    r, c = grid.index(anchors[:, :2])
    z = np.full(grid.shape, np.inf)
    np.minimum.at(z, (r, c), anchors[:, 2])
    anchor = np.isfinite(z)
    seen = np.where(cells.trusted, cells.low, cells.raw_low)
    with np.errstate(invalid="ignore"):
        agrees = np.isfinite(seen) & (np.abs(seen - z) <= config.obstacle_height)
    value[anchor] = np.where(agrees, seen, z)[anchor]
    return value, anchor


def _bridged(value: FloatArray, empty: BoolArray, max_gap_cells: float) -> FloatArray:
    """Values with empty cells up to ``max_gap_cells`` from a valued cell given that
    cell's value, so components join across gaps between sparse returns (a cell with
    points that is not trusted is never bridged: it blocks)."""
    has = np.isfinite(value)
    if not has.any():
        return value
    dist, (ir, ic) = distance_transform_edt(~has, return_indices=True)
    bridge = empty & ~has & (dist <= max_gap_cells)
    return np.where(bridge, value[ir, ic], value)


def _support(
    value: FloatArray, anchor: BoolArray, empty: BoolArray, config: GeometricTruthConfig
) -> BoolArray:
    """(R, C) cells whose value is ground: components joined to an anchor, then those
    lying nowhere above the slope envelope of the ground found so far."""
    cell = config.cell_m
    node = np.isfinite(value)
    bridged = _bridged(value, empty, config.max_gap_m / cell)
    n, comp = step_components(bridged, config.max_slope * cell, 0.5 * config.ground_tol)
    ground = np.zeros(n, dtype=bool)
    ground[comp[anchor]] = True
    for _ in range(ACCEPT_ROUNDS):
        support = node & ground[comp]
        envelope = slope_envelope(np.where(support, value, np.nan), config.max_slope * cell)
        candidate = node & ~support
        if not candidate.any():
            break
        excess = np.full(n, -np.inf)
        above = np.where(np.isfinite(envelope), value - envelope, np.inf)
        np.maximum.at(excess, comp[candidate], above[candidate])
        accept = (excess <= config.ground_tol) & ~ground
        if not accept.any():
            break
        ground |= accept
    return node & ground[comp]


def local_ground_surface(
    points: ArrayLike, anchors: ArrayLike | None, config: GeometricTruthConfig
) -> GroundSurface:
    """The local ground under points seen from one frame (module docstring, steps 1-4).

    Args:
        points: (N, 3) vehicle-frame points (x forward, y left, z up) with known depth.
        anchors: (M, 3) points known to lie on the ground (the wheel positions of the
            frame's pose and its future poses). None or none: the vehicle origin, which
            lies on the ground by the vehicle frame's definition.
        config: thresholds.

    Returns:
        :class:`GroundSurface` covering the points and anchors.
    """
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    a = np.zeros((0, 3)) if anchors is None else np.asarray(anchors, dtype=np.float64)
    a = a.reshape(-1, 3) if a.size else np.zeros((1, 3))
    grid = _grid_around(np.concatenate([p[:, :2], a[:, :2]]), config.cell_m)
    cells = _cell_statistics(p, grid, config)
    value, anchor = _anchor_values(cells, grid, a, config)
    empty = cells.count < config.min_points
    support = _support(value, anchor, empty, config)
    fill = local_plane_fill(
        support, value, FILL_SIGMA_M / config.cell_m, config.max_fill_m / config.cell_m
    )
    far = distance_transform_edt(~support) * config.cell_m > config.max_fill_m
    heights = np.where(support, value, np.fmin(cells.raw_low, fill[..., 0]))
    heights[far & ~support] = np.nan
    # Cells without points hold no pixel; an anchor's own cell would only bend the
    # surface towards the anchor's height at the cell's corner.
    heights[cells.count == 0] = np.nan
    fill_slopes = fill[..., [2, 1]] / config.cell_m  # per cell along (c, r) -> dz/dx, dz/dy
    # An anchor can make an untrusted cell (a wheel next to a post) supported: its value
    # is its low percentile, but its plane is a fit through ground and face together.
    own = (support & cells.trusted)[..., None]
    slopes = np.where(own, cells.slopes, np.nan_to_num(fill_slopes))
    return GroundSurface(grid.origin, config.cell_m, heights, slopes, support)


# -- per frame -------------------------------------------------------------------------


@lru_cache(maxsize=4)
def _camera_rays(camera: CameraIntrinsics, width: int, height: int) -> FloatArray:
    """(H, W, 3) camera-frame rays of every pixel, read-only: undistorting them is most
    of the cost of a frame, and a log's frames share one camera."""
    rays = pixel_rays(pixel_grid(width, height), camera.K, camera.distortion)
    rays.setflags(write=False)
    return rays


def vehicle_points(
    depth: ArrayLike, camera: CameraIntrinsics, T_vehicle_camera: ArrayLike
) -> tuple[FloatArray, FloatArray]:
    """Every pixel's ray and point in the vehicle frame.

    Args:
        depth: (H, W) depth (camera z) in metres; NaN or <= 0 unknown.
        camera: intrinsics (with distortion) of the (H, W) image.
        T_vehicle_camera: (4, 4) camera extrinsics.

    Returns:
        directions: (H, W, 3) ray directions (camera z = 1) in the vehicle frame.
        points: (H, W, 3) vehicle-frame points; NaN where the depth is unknown.
    """
    d = np.asarray(depth, dtype=np.float64)
    h, w = d.shape
    T = np.asarray(T_vehicle_camera, dtype=np.float64)
    directions = _camera_rays(camera, w, h) @ T[:3, :3].T
    with np.errstate(invalid="ignore"):
        known = np.isfinite(d) & (d > 0)
    points = T[:3, 3] + directions * np.where(known, d, np.nan)[..., None]
    return directions, points


def pose_anchors(T_world_vehicle: ArrayLike, track_width: float | None = None) -> FloatArray:
    """Ground points of the horizon poses in the vehicle frame of the first one.

    Args:
        T_world_vehicle: (M, 4, 4) the frame's pose followed by its future poses.
        track_width: distance between the wheels; None: the pose origins only.

    Returns:
        (K, 3) the vehicle origins and, with a track width, the left and right wheel
        contact points (the vehicle frame's origin lies on the ground between them).
    """
    T = np.asarray(T_world_vehicle, dtype=np.float64)
    if T.ndim != 3 or T.shape[1:] != (4, 4) or T.shape[0] < 1:
        raise ValueError(f"T_world_vehicle must be (M, 4, 4), got {T.shape}")
    rel = se3_inverse(T[0]) @ T
    origin, left = rel[:, :3, 3], rel[:, :3, 1]
    if not track_width:
        return origin
    half = 0.5 * float(track_width)
    return np.concatenate([origin, origin + half * left, origin - half * left])


def vehicle_body(points: FloatArray, vehicle: VehicleGeometry) -> BoolArray:
    """(...,) points (..., 3) inside the vehicle's own footprint box (grown by
    :data:`BODY_MARGIN_M`), at any height: the vehicle's body, wheels or tracks, which a
    LiDAR close to them returns and whose low parts would otherwise pass for ground."""
    m = BODY_MARGIN_M
    x, y = points[..., 0], points[..., 1]
    with np.errstate(invalid="ignore"):
        return (
            (x >= -vehicle.rear_overhang - m)
            & (x <= vehicle.length - vehicle.rear_overhang + m)
            & (np.abs(y) <= 0.5 * vehicle.width + m)
        )


def geometric_truth(
    depth: ArrayLike,
    camera: CameraIntrinsics,
    T_vehicle_camera: ArrayLike,
    T_world_vehicle: ArrayLike | None,
    config: GeometricTruthConfig | None = None,
    vehicle: VehicleGeometry | None = None,
    ignore: ArrayLike | None = None,
    track_width: float | None = None,
) -> GeometricTruth:
    """Ground / obstacle / ignored for every pixel of one frame's depth.

    Args:
        depth: (H, W) depth (camera z) in metres; NaN or <= 0 unknown (for real logs the
            LiDAR projected with occlusion, nearest return wins).
        camera: intrinsics of the (H, W) image.
        T_vehicle_camera: (4, 4) camera extrinsics.
        T_world_vehicle: (M, 4, 4) the frame's pose followed by its future poses, whose
            wheel positions anchor the ground; None: the vehicle origin alone.
        config: thresholds (defaults: :class:`GeometricTruthConfig`).
        vehicle: the vehicle: its track places the wheel anchors (:func:`pose_anchors`)
            and points inside its footprint are its own body (:func:`vehicle_body`),
            ignored. None: pose origins as anchors, no body.
        ignore: optional (H, W) bool pixels to leave out (the ego vehicle's mask).
        track_width: the wheel track of the anchors when no ``vehicle`` is given.

    Returns:
        :class:`GeometricTruth`.
    """
    cfg = config or GeometricTruthConfig()
    cfg.validate()
    directions, points = vehicle_points(depth, camera, T_vehicle_camera)
    h, w = points.shape[:2]
    with np.errstate(invalid="ignore"):
        use = np.isfinite(points[..., 2])
        use &= np.hypot(points[..., 0], points[..., 1]) <= cfg.max_range_m
    if ignore is not None:
        use &= ~np.asarray(ignore, dtype=bool)
    if vehicle is not None:
        use &= ~vehicle_body(points, vehicle)
    anchors = None
    if T_world_vehicle is not None:
        track = track_width if vehicle is None else vehicle.track_width
        anchors = pose_anchors(T_world_vehicle, track)
    surface = local_ground_surface(points[use], anchors, cfg)
    height = np.full((h, w), np.nan)
    height[use] = points[use][:, 2] - surface.height_at(points[use][:, :2])
    label = np.full((h, w), IGNORED, dtype=np.uint8)
    with np.errstate(invalid="ignore"):
        near = np.hypot(points[..., 0], points[..., 1]) <= cfg.max_ground_range_m
        label[(height <= cfg.ground_tol) & near] = GROUND
        label[height >= cfg.obstacle_height] = OBSTACLE
    if cfg.ignore_above_horizon:
        label[directions[..., 2] >= 0.0] = IGNORED
    return GeometricTruth(label, height.astype(np.float32), surface)


def frame_geometric_truth(
    log: Log, index: int, config: GeometricTruthConfig | None = None
) -> GeometricTruth:
    """:func:`geometric_truth` of frame position ``index`` of a log: its depth, camera,
    extrinsics, ego mask and vehicle, anchored by the wheel positions of the poses from
    the frame time over ``config.horizon_m`` metres of path.

    Raises:
        FrameIndexError: ``index`` is outside the log.
        HorizonError: the frame's pose is missing (outside or in a gap of the pose table).
        DepthShapeError: the depth map does not match the camera.
    """
    cfg = config or GeometricTruthConfig()
    cfg.validate()
    n = len(log)
    if not -n <= index < n:
        raise FrameIndexError(f"{log.root}: frame {index} is outside the log's {n} frames")
    rec = log.records[index]
    horizon = FootprintConfig(horizon=max(cfg.horizon_m, 1e-6), horizon_unit="metres")
    try:
        _, T = horizon_poses(log.pose_times, log.poses, rec.timestamp, horizon)
    except HorizonError as e:
        raise HorizonError(f"{log.root}: frame {index} (t={rec.timestamp:.6f}): {e}") from None
    depth = log.load_depth(index)
    cam = log.meta.camera
    if depth.shape != (cam.height, cam.width):
        raise DepthShapeError(
            f"{log.root}: frame {index}: depth is {depth.shape[1]}x{depth.shape[0]} "
            f"but the camera is {cam.width}x{cam.height}"
        )
    return geometric_truth(
        depth,
        cam,
        log.meta.T_vehicle_camera,
        T,
        cfg,
        vehicle=log.meta.vehicle,
        ignore=log.ego_mask,
    )


@dataclass(frozen=True)
class TruthAgreement:
    """How a geometric truth agrees with traversability labels (1 / 0 / -1 ignored)."""

    ground: int
    """Pixels labelled ground where the labels judge (traversability 0 or 1)."""
    ground_traversable: int
    """Of those, labelled traversable."""
    obstacle: int
    """Pixels labelled obstacle where the labels judge."""
    obstacle_non_traversable: int
    """Of those, labelled non-traversable."""
    judged: int
    """Pixels the labels judge."""
    judged_ignored: int
    """Of those, ignored by the geometric truth."""

    @property
    def agreement(self) -> float:
        """Share of the truth's non-ignored, judged pixels that the labels agree with."""
        n = self.ground + self.obstacle
        return (self.ground_traversable + self.obstacle_non_traversable) / n if n else math.nan

    @property
    def ground_precision(self) -> float:
        """Share of ground pixels that are traversable."""
        return self.ground_traversable / self.ground if self.ground else math.nan

    @property
    def obstacle_precision(self) -> float:
        """Share of obstacle pixels that are non-traversable."""
        return self.obstacle_non_traversable / self.obstacle if self.obstacle else math.nan

    @property
    def ignored_share(self) -> float:
        """Share of the judged pixels the truth ignores."""
        return self.judged_ignored / self.judged if self.judged else math.nan

    def __add__(self, other: TruthAgreement) -> TruthAgreement:
        return TruthAgreement(
            *(getattr(self, f.name) + getattr(other, f.name) for f in fields(self))
        )


def truth_agreement(label: ArrayLike, traversability: ArrayLike) -> TruthAgreement:
    """Counts of :class:`TruthAgreement`.

    Args:
        label: (H, W) geometric truth (:data:`GROUND` / :data:`OBSTACLE` / :data:`IGNORED`).
        traversability: (H, W) 1 traversable, 0 non-traversable, -1 ignored (as
            ``Ontology.traversability`` gives).
    """
    lab = np.asarray(label)
    trav = np.asarray(traversability)
    judged = trav >= 0
    ground, obstacle = (lab == GROUND) & judged, (lab == OBSTACLE) & judged
    return TruthAgreement(
        ground=int(ground.sum()),
        ground_traversable=int((ground & (trav == 1)).sum()),
        obstacle=int(obstacle.sum()),
        obstacle_non_traversable=int((obstacle & (trav == 0)).sum()),
        judged=int(judged.sum()),
        judged_ignored=int((judged & (lab == IGNORED)).sum()),
    )
