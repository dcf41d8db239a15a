"""The simulated human driver: a smooth guide curve, a collision-free path along it, and
the kinematic vehicle poses on the terrain.

Trail mode drives the trail centre with a little lateral wander. Off-trail mode plans a
minimum-cost route (scikit-image MCP, i.e. Dijkstra on a grid) near the guide curve,
around inflated obstacles and optionally preferring the trail, then smooths it like a
driver would; the world generator afterwards removes any obstacle the smoothed path
passes too close to, so the path is collision-free by construction.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray
from scipy.ndimage import gaussian_filter1d

from vstrong.geometry import make_se3, rotation_from_rpy

FloatArray = NDArray[np.float64]


def guide_curve(
    rng: np.random.Generator,
    length: float,
    curviness: float,
    step: float = 0.5,
    correlation: float = 20.0,
    max_curvature: float = 1 / 15,
) -> FloatArray:
    """A smooth random planar curve starting at (0, 0): (N, 2) points ``step`` apart.

    Curvature follows an Ornstein-Uhlenbeck process (std ``curviness`` 1/m, correlation
    length ``correlation`` m), clamped to ``max_curvature``.
    """
    n = max(int(np.ceil(length / step)) + 1, 2)
    a = np.exp(-step / correlation)
    noise = rng.standard_normal(n)
    kappa = np.empty(n)
    kappa[0] = curviness * noise[0]
    for i in range(1, n):
        kappa[i] = a * kappa[i - 1] + curviness * np.sqrt(1 - a * a) * noise[i]
    kappa = np.clip(kappa, -max_curvature, max_curvature)
    heading = rng.uniform(-np.pi, np.pi) + np.concatenate([[0.0], np.cumsum(kappa[:-1] * step)])
    xy = np.concatenate(
        [[[0.0, 0.0]], np.cumsum(step * np.stack([np.cos(heading), np.sin(heading)], 1)[:-1], 0)]
    )
    return xy


def resample(xy: FloatArray, step: float) -> FloatArray:
    """Resample a polyline (N, 2) at constant arc-length spacing ``step``."""
    s = arc_length(xy)
    q = np.arange(0.0, s[-1] + 1e-9, step)
    return np.stack([np.interp(q, s, xy[:, 0]), np.interp(q, s, xy[:, 1])], axis=1)


def arc_length(xy: FloatArray) -> FloatArray:
    """(N,) cumulative arc length of a polyline (N, 2)."""
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])


def smooth_path(xy: FloatArray, sigma_m: float, step: float = 0.1) -> FloatArray:
    """Gaussian-smooth a polyline by arc length (ends kept), resampled at ``step``."""
    pts = resample(xy, 0.25)
    sm = gaussian_filter1d(pts, sigma_m / 0.25, axis=0, mode="nearest")
    sm[0], sm[-1] = pts[0], pts[-1]
    return resample(sm, step)


def plan_route(
    cost: FloatArray, start_rc: tuple[int, int], end_rc: tuple[int, int]
) -> NDArray[np.int64]:
    """Minimum-cost 8-connected route over a cost grid (inf = impassable); (N, 2) (row, col).

    Raises:
        RuntimeError: when no route exists.
    """
    from skimage.graph import MCP_Geometric

    mcp = MCP_Geometric(cost, fully_connected=True)
    costs, _ = mcp.find_costs([start_rc], [end_rc])
    if not np.isfinite(costs[end_rc]):
        raise RuntimeError("no collision-free route between start and goal")
    return np.asarray(mcp.traceback(end_rc), dtype=np.int64)


def wander_offsets(
    rng: np.random.Generator, n: int, step: float, amplitude: float, correlation: float = 15.0
) -> FloatArray:
    """(n,) smooth lateral offsets in [-amplitude, amplitude] (a sum of slow sines)."""
    s = np.arange(n) * step
    out = np.zeros(n)
    for _ in range(3):
        wl = rng.uniform(0.7, 2.0) * correlation
        out += np.sin(2 * np.pi * s / wl + rng.uniform(0, 2 * np.pi))
    return amplitude * out / 3.0


def vehicle_poses(
    path_xy: FloatArray,
    times: FloatArray,
    speed: float,
    height_fn: object,
    wheelbase: float,
    track_width: float,
) -> FloatArray:
    """Kinematic vehicle poses T_world_vehicle (N, 4, 4) along a path at constant speed.

    The vehicle origin (between the rear wheels) moves along the path; heading is the path
    tangent; roll and pitch put all four wheels on the terrain, and the origin height is
    the mean of the rear wheels' ground heights, so the contact points
    ``wheel_contact_points(T, track_width)`` lie on the ground.

    Args:
        path_xy: (M, 2) smooth path, densely sampled.
        times: (N,) pose times from 0.
        speed: m/s.
        height_fn: callable (..., 2) xy -> (...,) ground height.
        wheelbase, track_width: vehicle geometry, metres.
    """
    s_path = arc_length(path_xy)
    s = np.clip(speed * np.asarray(times, dtype=np.float64), 0.0, s_path[-1])
    x = np.interp(s, s_path, path_xy[:, 0])
    y = np.interp(s, s_path, path_xy[:, 1])
    d = np.gradient(path_xy, s_path, axis=0)
    yaw_path = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
    yaw = np.interp(s, s_path, yaw_path)
    c, sn = np.cos(yaw), np.sin(yaw)
    fwd, left = np.stack([c, sn], -1), np.stack([-sn, c], -1)
    xy = np.stack([x, y], -1)
    half = 0.5 * track_width
    h_rl = height_fn(xy + half * left)  # type: ignore[operator]
    h_rr = height_fn(xy - half * left)  # type: ignore[operator]
    h_fl = height_fn(xy + wheelbase * fwd + half * left)  # type: ignore[operator]
    h_fr = height_fn(xy + wheelbase * fwd - half * left)  # type: ignore[operator]
    # R = Rz(yaw) Ry(pitch) Rx(roll): a point at +y/2 rises by cos(pitch) sin(roll) y/2,
    # and positive pitch lowers the nose.
    pitch = np.arctan2(0.5 * (h_rl + h_rr) - 0.5 * (h_fl + h_fr), wheelbase)
    roll = np.arcsin(np.clip((h_rl - h_rr) / (track_width * np.cos(pitch)), -1, 1))
    z = 0.5 * (h_rl + h_rr)
    R = rotation_from_rpy(roll, pitch, yaw)
    return make_se3(R, np.stack([x, y, z], -1))
