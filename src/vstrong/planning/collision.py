"""The collision protocol: vehicle footprint against lethal cells, and run statistics.

A run **collides** when, at any pose of its executed path, the vehicle's footprint
rectangle overlaps a lethal cell of the ground-truth BEV map: the body, not a point, so
grazing a lethal cell with a corner counts. The rectangle spans vehicle-frame
x in [-rear_overhang, length - rear_overhang], y in [-width / 2, width / 2]. Between
poses the path is densified (x, y and yaw linearly) so that no two checked poses are
more than a quarter of a cell apart, which keeps a fast or turning vehicle from
skipping a cell between samples. A cell is a closed square; overlap is tested exactly
with the separating-axis theorem (a footprint that only touches a cell's edge, with
zero overlap area, does not collide).

A run **succeeds** when it reaches its goal. As in the paper, the collision rate is
collisions among successful runs / successful runs: a run that never got there is a
planning failure, not a collision statistic. With no successful run the rate is
undefined and :func:`collision_rate` returns NaN (JSON writers should turn it into
null).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial import cKDTree

from vstrong.geometry import GridSpec


def densify_path(path: ArrayLike, max_step: float) -> tuple[NDArray[np.float64], NDArray[np.intp]]:
    """Insert poses so consecutive (x, y) are at most ``max_step`` apart.

    Args:
        path: (N, 3) x, y, yaw.
        max_step: metres (> 0).

    Returns:
        dense: (M, 3) poses, M >= N, containing the originals.
        source: (M,) index of the original segment start each dense pose belongs to
            (original pose i maps to i).
    """
    p = np.asarray(path, dtype=np.float64).reshape(-1, 3)
    if len(p) < 2:
        return p.copy(), np.zeros(len(p), dtype=np.intp)
    seg = np.hypot(*np.diff(p[:, :2], axis=0).T)
    n_sub = np.maximum(1, np.ceil(seg / max_step).astype(np.intp))
    idx = np.repeat(np.arange(len(p) - 1), n_sub)
    frac = np.concatenate([np.arange(k) / k for k in n_sub])
    dense = p[idx] + frac[:, None] * (p[idx + 1] - p[idx])
    dense = np.vstack([dense, p[-1:]])
    source = np.concatenate([idx, [len(p) - 1]])
    return dense, source


def _first_hit(
    path: ArrayLike,
    lethal: ArrayLike,
    grid: GridSpec,
    length: float,
    width: float,
    rear_overhang: float,
) -> int | None:
    p = np.asarray(path, dtype=np.float64).reshape(-1, 3)
    lethal = np.asarray(lethal, dtype=bool)
    if lethal.shape != grid.shape:
        raise ValueError(f"lethal {lethal.shape} does not match grid {grid.shape}")
    if not (length > 0 and width > 0):
        raise ValueError("footprint length and width must be positive")
    cells = np.argwhere(lethal)
    if len(p) == 0 or len(cells) == 0:
        return None
    res = grid.resolution
    dense, source = densify_path(p, 0.25 * res)
    a, b = 0.5 * length, 0.5 * width  # half extents
    fwd = 0.5 * length - rear_overhang  # rectangle centre ahead of the pose origin
    cos, sin = np.cos(dense[:, 2]), np.sin(dense[:, 2])
    centre = dense[:, :2] + fwd * np.stack([cos, sin], axis=1)
    cell_xy = np.stack(
        [grid.origin[0] + (cells[:, 1] + 0.5) * res, grid.origin[1] + (cells[:, 0] + 0.5) * res],
        axis=1,
    )
    h = 0.5 * res
    # Candidate pairs: cells whose centre is within the rectangle's circumradius plus a
    # cell's half diagonal of the rectangle centre; SAT decides exactly.
    reach = float(np.hypot(a, b) + h * np.sqrt(2.0)) + 1e-9
    tree = cKDTree(cell_xy)
    pairs = tree.query_ball_point(centre, reach)
    counts = np.fromiter((len(q) for q in pairs), dtype=np.intp, count=len(pairs))
    if counts.sum() == 0:
        return None
    pi = np.repeat(np.arange(len(dense)), counts)
    ci = np.concatenate([np.asarray(q, dtype=np.intp) for q in pairs if q])
    d = cell_xy[ci] - centre[pi]
    c, s = np.abs(cos[pi]), np.abs(sin[pi])
    # Separating axes: world x, world y, body u = (cos, sin), body v = (-sin, cos).
    # Strict inequalities: touching edges (zero overlap) is not a collision.
    hit = (np.abs(d[:, 0]) < h + a * c + b * s) & (np.abs(d[:, 1]) < h + a * s + b * c)
    du = d[:, 0] * cos[pi] + d[:, 1] * sin[pi]
    dv = -d[:, 0] * sin[pi] + d[:, 1] * cos[pi]
    hit &= (np.abs(du) < a + h * (c + s)) & (np.abs(dv) < b + h * (c + s))
    if not hit.any():
        return None
    return int(source[pi[hit].min()])


def first_collision(
    path: ArrayLike,
    lethal: ArrayLike,
    grid: GridSpec,
    length: float,
    width: float,
    rear_overhang: float,
) -> int | None:
    """Index of the first path pose whose footprint (or the motion from it to the next
    pose) overlaps a lethal cell, or None.

    Args:
        path: (N, 3) x, y, yaw in the grid's frame.
        lethal: (rows, cols) bool on ``grid``.
        grid: the lethal map's grid.
        length, width, rear_overhang: footprint (``VehicleGeometry``), metres.
    """
    return _first_hit(path, lethal, grid, length, width, rear_overhang)


def footprint_collides(
    path: ArrayLike,
    lethal: ArrayLike,
    grid: GridSpec,
    length: float,
    width: float,
    rear_overhang: float,
) -> bool:
    """Whether the footprint along ``path`` (N, 3) ever overlaps a lethal cell; see
    :func:`first_collision` for the index."""
    return _first_hit(path, lethal, grid, length, width, rear_overhang) is not None


def path_length(path: ArrayLike) -> float:
    """Length (m) of the (x, y) polyline of a (N, >=2) path."""
    p = np.asarray(path, dtype=np.float64)
    if len(p) < 2:
        return 0.0
    return float(np.hypot(*np.diff(p[:, :2], axis=0).T).sum())


def path_length_ratio(path: ArrayLike, expert_path: ArrayLike) -> float:
    """Planned / expert path length (1 = as long as the expert drove); NaN if the
    expert path has zero length."""
    e = path_length(expert_path)
    return path_length(path) / e if e > 0 else float("nan")


def collision_rate(collided: Sequence[bool], reached: Sequence[bool]) -> float:
    """Collisions among successful runs / successful runs (the paper's definition);
    NaN when no run succeeded."""
    col = np.asarray(collided, dtype=bool)
    ok = np.asarray(reached, dtype=bool)
    if col.shape != ok.shape:
        raise ValueError("collided and reached must have the same length")
    n = int(ok.sum())
    return float((col & ok).sum() / n) if n else float("nan")


def success_rate(reached: Sequence[bool]) -> float:
    """Successful runs / runs; NaN for no runs."""
    ok = np.asarray(reached, dtype=bool)
    return float(ok.mean()) if ok.size else float("nan")
