"""Robust ground-plane fit of a LiDAR scan, for the sensor's height above the ground.

Footprint labels put the wheel contact points on the vehicle frame's z = 0 plane, so the
vehicle frame must sit on the ground: a height error moves every projected footprint by
that much. A percentile of the return heights is biased by whatever stands on the ground
(grass, bushes, the vehicle's own body); a RANSAC plane fit over a plausible region is not.

The region is chosen around the vehicle rather than only ahead of it: the ground directly
under the vehicle is hidden by the vehicle itself, and a ring of returns all around it gives
the plane's height at the origin by interpolation, where a region ahead only extrapolates
backwards (on a trail that rises ahead it reads the slope as height).

Two plane fits live here, one each for the two kinds of data the project fits planes to:

- :func:`fit_ground_plane`: RANSAC then total least squares, for scans, whose ground
  returns mix with grass, bushes and walls and whose normal may point anywhere near up;
- :func:`fit_height_plane`: ordinary least squares of the height ``z = a + b x + c y``, for
  points known to lie on the ground (the label horizon's wheel positions, the footprint
  pixels' depth), where z is the only noisy coordinate and the lateral slope may be
  unobservable.

Plane convention of :func:`fit_ground_plane`: ``n . p + d = 0`` with the unit normal ``n``
pointing up (``n_z > 0``), so ``n . p + d`` is the signed height of a point ``p`` above the
ground and ``d`` is the height of the frame origin (the sensor) above it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class GroundFitConfig:
    """Where to look for the ground and how strictly to fit it.

    The points are in a frame whose z axis is roughly up (a LiDAR mounted level, or the
    vehicle's base frame) and whose origin is the point whose height is wanted.
    """

    min_range: float = 2.0
    """Ignore returns closer than this horizontally (the vehicle's own body), metres."""
    max_range: float = 10.0
    """Ignore returns farther than this horizontally (the ground curves, returns thin out)."""
    max_z: float | None = 0.0
    """Only returns below this height in the frame (default: below the origin, i.e. below
    the sensor); None: no limit."""
    forward: tuple[float, float] | None = None
    """Restrict the region to a sector around this (x, y) direction; None: all around."""
    sector_deg: float = 90.0
    """Half-angle of that sector, degrees."""
    max_tilt_deg: float = 20.0
    """Planes whose normal is farther than this from the frame's z axis are not ground
    (walls, bushes, the slope of a ditch)."""
    threshold: float = 0.05
    """Inlier distance from the plane, metres (LiDAR range noise is a few centimetres)."""
    iterations: int = 300
    """RANSAC hypotheses (three points each)."""
    max_points: int = 20000
    """Subsample the region to at most this many points (deterministically)."""
    min_inliers: int = 50
    """Fewer inliers than this: no ground found."""
    refinements: int = 3
    """Least-squares refits on the inliers (each re-selects the inliers)."""
    seed: int = 0
    """RANSAC sampling seed: the same points give the same plane."""


@dataclass(frozen=True)
class GroundPlane:
    """A fitted ground plane ``normal . p + offset = 0`` in the frame of the points."""

    normal: FloatArray
    """(3,) unit normal, pointing up (z > 0)."""
    offset: float
    """d of the plane equation: the height of the frame origin above the ground, metres."""
    inliers: int
    """Region points within ``threshold`` of the plane."""
    candidates: int
    """Points of the region the fit saw (after subsampling)."""
    rmse: float
    """Root-mean-square distance of the inliers from the plane, metres."""

    @property
    def height(self) -> float:
        """Height of the frame origin (the sensor) above the ground, along the normal."""
        return float(self.offset)

    @property
    def height_along_z(self) -> float:
        """Distance from the origin down its own z axis to the plane (``d / n_z``): where a
        frame moved straight down its z axis meets the ground."""
        return float(self.offset / self.normal[2])

    @property
    def pitch_deg(self) -> float:
        """Ground slope along +x of the frame, degrees; positive where the ground rises
        along +x (equivalently the frame is pitched by minus this against the ground)."""
        return float(np.degrees(np.arctan2(-self.normal[0], self.normal[2])))

    @property
    def roll_deg(self) -> float:
        """Ground slope along +y of the frame, degrees; positive where it rises along +y."""
        return float(np.degrees(np.arctan2(-self.normal[1], self.normal[2])))

    @property
    def tilt_deg(self) -> float:
        """Angle between the normal and the frame's z axis, degrees."""
        return float(np.degrees(np.arccos(np.clip(self.normal[2], -1.0, 1.0))))

    def height_of(self, points: ArrayLike) -> FloatArray:
        """Signed height above the ground of points (..., 3) in the frame; shape (...,)."""
        return np.asarray(points, dtype=np.float64) @ self.normal + self.offset

    def summary(self) -> dict[str, float | int]:
        """Plain numbers for log.yaml ``source`` and reports."""
        return {
            "height": round(self.height, 4),
            "pitch_deg": round(self.pitch_deg, 3),
            "roll_deg": round(self.roll_deg, 3),
            "inliers": self.inliers,
            "candidates": self.candidates,
            "rmse": round(self.rmse, 4),
        }


def ground_region(points: ArrayLike, config: GroundFitConfig) -> NDArray[np.bool_]:
    """Which points may be ground: finite, ``min_range..max_range`` away horizontally,
    below ``max_z`` and inside the forward sector if one is set.

    Args:
        points: (N, 3) points.
        config: the region.

    Returns:
        (N,) bool.
    """
    p = np.asarray(points, dtype=np.float64)
    with np.errstate(invalid="ignore"):
        r = np.hypot(p[:, 0], p[:, 1])
        sel = np.isfinite(p).all(axis=1) & (r >= config.min_range) & (r <= config.max_range)
        if config.max_z is not None:
            sel &= p[:, 2] < config.max_z
    if config.forward is not None:
        fx, fy = config.forward
        heading = np.arctan2(fy, fx)
        bearing = np.arctan2(p[:, 1], p[:, 0])
        off = np.abs(np.angle(np.exp(1j * (bearing - heading))))
        sel &= off <= np.radians(config.sector_deg)
    return sel


def _plane_through(p: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Planes through point triples (K, 3, 3): unit normals (K, 3) with z >= 0 (NaN for
    degenerate triples) and offsets (K,)."""
    n = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    norm = np.linalg.norm(n, axis=1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        n = np.where(norm > 1e-9, n / norm, np.nan)
    n = np.where(n[:, 2:3] < 0, -n, n)
    return n, -np.einsum("kj,kj->k", n, p[:, 0])


def _least_squares(p: FloatArray) -> tuple[FloatArray, float]:
    """Total-least-squares plane of points (N, 3): the normal is the direction of least
    spread (smallest singular vector); returns (normal with z >= 0, offset)."""
    c = p.mean(axis=0)
    _, _, vt = np.linalg.svd(p - c, full_matrices=False)
    n = vt[2] if vt[2, 2] >= 0 else -vt[2]
    return n, float(-n @ c)


def fit_height_plane(points: ArrayLike, lateral: bool) -> FloatArray:
    """Least-squares ``(a, b, c)`` of the height plane ``z = a + b x + c y`` through points.

    Args:
        points: (N, 3) points.
        lateral: fit the lateral slope ``c``; when False it is 0 (a straight path or a
            narrow strip of points does not constrain it).

    Returns:
        (3,) ``(a, b, c)``.
    """
    p = np.asarray(points, dtype=np.float64)
    cols = [np.ones(len(p)), p[:, 0]] + ([p[:, 1]] if lateral else [])
    coef = np.linalg.lstsq(np.stack(cols, axis=1), p[:, 2], rcond=None)[0]
    return np.concatenate([coef, np.zeros(3 - len(coef))])


def fit_ground_plane(
    points: ArrayLike, config: GroundFitConfig | None = None
) -> GroundPlane | None:
    """RANSAC ground plane over the plausible region, refined by least squares.

    Hypotheses are planes through three random region points, kept only when their normal
    is within ``max_tilt_deg`` of z; the one with the most points within ``threshold``
    wins (ties: the first drawn), then it is refitted by total least squares on its
    inliers ``refinements`` times. The same points and seed always give the same plane.

    Args:
        points: (N, 3+) points (extra columns, e.g. intensity, are ignored) in a frame with
            z roughly up.
        config: region and fit settings (defaults: 2-10 m around, below the origin).

    Returns:
        The plane, or None when the region has fewer than ``min_inliers`` points or no
        hypothesis within the tilt limit gathers that many inliers.
    """
    cfg = config or GroundFitConfig()
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] < 3:
        raise ValueError(f"points must be (N, 3+), got shape {p.shape}")
    p = p[:, :3]
    p = p[ground_region(p, cfg)]
    rng = np.random.default_rng(cfg.seed)
    if len(p) > cfg.max_points:
        p = p[np.sort(rng.choice(len(p), cfg.max_points, replace=False))]
    if len(p) < max(cfg.min_inliers, 3):
        return None
    idx = rng.integers(0, len(p), size=(cfg.iterations, 3))
    normals, offsets = _plane_through(p[idx])
    ok = np.isfinite(normals).all(axis=1) & (normals[:, 2] >= np.cos(np.radians(cfg.max_tilt_deg)))
    if not ok.any():
        return None
    normals, offsets = normals[ok], offsets[ok]
    # Inlier counts for all hypotheses, in chunks to bound memory (K x N distances).
    counts = np.empty(len(normals), dtype=np.int64)
    step = max(1, 4_000_000 // len(p))
    for a in range(0, len(normals), step):
        dist = np.abs(normals[a : a + step] @ p.T + offsets[a : a + step, None])
        counts[a : a + step] = (dist <= cfg.threshold).sum(axis=1)
    best = int(np.argmax(counts))
    if counts[best] < cfg.min_inliers:
        return None
    n, d = normals[best], float(offsets[best])
    inl = np.abs(p @ n + d) <= cfg.threshold
    for _ in range(cfg.refinements):
        n_new, d_new = _least_squares(p[inl])
        inl_new = np.abs(p @ n_new + d_new) <= cfg.threshold
        if inl_new.sum() < cfg.min_inliers:
            break
        n, d, inl = n_new, d_new, inl_new
    res = p[inl] @ n + d
    return GroundPlane(
        normal=n,
        offset=d,
        inliers=int(inl.sum()),
        candidates=len(p),
        rmse=float(np.sqrt(np.mean(res * res))),
    )
