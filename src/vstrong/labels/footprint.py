"""Footprint labels, the first label stage: future wheel traces projected into a frame.

Pipeline for frame t, all vectorised over the horizon:

1. :func:`horizon_poses`: T_world_vehicle at t (interpolated) followed by the pose-table
   samples after t, up to the horizon (samples, metres or seconds).
2. Left / right wheel contact points (``track_width``) into the camera frame.
3. :func:`project_traces`: each point gets a state: behind the camera, outside the image,
   or in view; in-view points are then occlusion-tested by :func:`occlusion_test`
   (``p_z <= D(p) + max(abs_tol, rel_tol * D(p))``).
4. :func:`fill_trace_segments`: the region between the traces is filled segment by
   segment: segment k (samples k and k+1 of both traces) is filled only when all four of
   its points are visible, so a trace that leaves the view or is occluded in the middle
   leaves a gap instead of a polygon spanning it. Each segment is the quadrilateral
   L_k, L_k+1, R_k+1, R_k (the left trace followed by the reversed right trace), split
   into two triangles and rasterised by :func:`rasterize_triangles` (pixel centre inside
   or on the boundary), whose union is exact where OpenCV's even-odd fill would cancel
   overlapping segments (tight turns).
5. The ego-vehicle mask is removed from the result.

With ``FootprintConfig.past_horizon_s > 0`` the same steps run a second time on
:func:`past_poses`, the track driven in the last seconds before t (newest first): ground
the vehicle has just driven over is drivable, and cameras looking back (a rear camera)
see it where the future never appears. Both masks are kept apart so a report can say
which positives came from where (``FrameLabels.past_mask``).

Any camera works: points with z <= ``min_depth_m`` are BEHIND (never projected, so a
point behind a side or rear camera cannot wrap round into the image), segments are
filled only between visible points (a trace that leaves the image and comes back gives
two pieces, nothing across the gap), and the camera's distortion is applied (points
beyond its monotonic range are OUTSIDE).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from vstrong.geometry import (
    CameraIntrinsics,
    interpolate_poses,
    project,
    se3_inverse,
    transform_points,
)
from vstrong.geometry.vehicle import wheel_contact_points
from vstrong.labels.config import FootprintConfig
from vstrong.labels.errors import DepthShapeError, HorizonError

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

# Per-point states of a projected trace (uint8 codes, stored in FrameLabels).
VISIBLE, BEHIND, OUTSIDE, OCCLUDED = 0, 1, 2, 3
STATE_NAMES = {VISIBLE: "visible", BEHIND: "behind", OUTSIDE: "outside", OCCLUDED: "occluded"}


def horizon_poses(
    pose_times: ArrayLike, poses: ArrayLike, t: float, config: FootprintConfig
) -> tuple[FloatArray, FloatArray]:
    """Vehicle poses from frame time ``t`` over the label horizon.

    The first pose is interpolated at ``t``; then follow the pose-table samples with time
    strictly after ``t``: the next ``horizon`` samples (unit "samples"), those within
    ``horizon`` metres of path length ("metres") or ``horizon`` seconds ("seconds"). The
    horizon is cut before the first table gap longer than ``config.max_pose_gap_s``; near
    the end of a log it is simply shorter.

    Args:
        pose_times: (N,) strictly increasing pose times.
        poses: (N, 4, 4) T_world_vehicle.
        t: frame time.
        config: horizon settings.

    Returns:
        times: (M,) times of the horizon poses, M >= 1, times[0] == t.
        T_world_vehicle: (M, 4, 4).

    Raises:
        HorizonError: ``t`` lies outside the pose table, or inside a gap between two pose
            samples longer than ``max_pose_gap_s`` (the frame's own pose is missing).
    """
    times, T, after, T0 = _frame_pose(pose_times, poses, t, config)
    fut_t, fut_T = times[after:], T[after:]
    # Stop before the first gap longer than allowed (t -> first future sample included).
    steps = np.diff(np.concatenate([[t], fut_t]))
    big = np.nonzero(steps > config.max_pose_gap_s)[0]
    if big.size:
        fut_t, fut_T = fut_t[: big[0]], fut_T[: big[0]]
    if config.horizon_unit == "samples":
        n = int(config.horizon)
        fut_t, fut_T = fut_t[:n], fut_T[:n]
    elif config.horizon_unit == "seconds":
        keep = fut_t <= t + config.horizon
        fut_t, fut_T = fut_t[keep], fut_T[keep]
    elif config.horizon_unit == "metres":
        xyz = np.concatenate([T0[:, :3, 3], fut_T[:, :3, 3]])
        dist = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xyz, axis=0), axis=1))])
        keep = dist[1:] <= config.horizon
        fut_t, fut_T = fut_t[keep], fut_T[keep]
    else:
        raise ValueError(
            f"horizon_unit must be samples, metres or seconds, got {config.horizon_unit!r}"
        )
    return np.concatenate([[t], fut_t]), np.concatenate([T0, fut_T])


def _frame_pose(
    pose_times: ArrayLike, poses: ArrayLike, t: float, config: FootprintConfig
) -> tuple[FloatArray, FloatArray, int, FloatArray]:
    """The checked pose table, the position of its first sample strictly after ``t`` and
    the (1, 4, 4) pose interpolated at ``t``; raises HorizonError as :func:`horizon_poses`."""
    times = np.asarray(pose_times, dtype=np.float64)
    T = np.asarray(poses, dtype=np.float64)
    if times.ndim != 1 or T.shape != (times.shape[0], 4, 4) or times.size == 0:
        raise HorizonError(
            f"pose table must be (N,) times and (N, 4, 4) poses, got {times.shape} and {T.shape}"
        )
    if not times[0] <= t <= times[-1]:
        raise HorizonError(
            f"no pose at frame time {t:.6f}: the pose table covers "
            f"[{times[0]:.6f}, {times[-1]:.6f}]"
        )
    after = int(np.searchsorted(times, t, side="right"))  # first sample strictly after t
    if after < times.size and after > 0:
        gap = times[after] - times[after - 1]
        if gap > config.max_pose_gap_s:
            raise HorizonError(
                f"pose missing at frame time {t:.6f}: it falls in a {gap:.3f} s gap of the "
                f"pose table ([{times[after - 1]:.6f}, {times[after]:.6f}]), longer than "
                f"max_pose_gap_s={config.max_pose_gap_s}"
            )
    # Interpolate from the two bracketing samples only: the full table can be long.
    lo = max(after - 1, 0)
    T0 = interpolate_poses(times[lo : lo + 2], T[lo : lo + 2], np.array([t]))
    return times, T, after, T0


def past_poses(
    pose_times: ArrayLike, poses: ArrayLike, t: float, config: FootprintConfig
) -> tuple[FloatArray, FloatArray]:
    """Vehicle poses of the track driven before frame time ``t``, newest first.

    The first pose is interpolated at ``t``; then follow the pose-table samples with time
    strictly before ``t`` and at most ``config.past_horizon_s`` earlier, in descending
    time. The track stops at the first table gap longer than ``max_pose_gap_s`` (going
    back in time); at the start of a log it is simply shorter.

    Args:
        pose_times: (N,) strictly increasing pose times.
        poses: (N, 4, 4) T_world_vehicle.
        t: frame time.
        config: ``past_horizon_s`` and ``max_pose_gap_s``.

    Returns:
        times: (P,) descending, P >= 1, times[0] == t (P == 1 when past_horizon_s is 0).
        T_world_vehicle: (P, 4, 4).

    Raises:
        HorizonError: as :func:`horizon_poses` (the frame's own pose is missing).
    """
    times, T, _, T0 = _frame_pose(pose_times, poses, t, config)
    before = int(np.searchsorted(times, t, side="left"))  # samples strictly before t
    past_t, past_T = times[:before][::-1], T[:before][::-1]
    keep = past_t >= t - config.past_horizon_s
    past_t, past_T = past_t[keep], past_T[keep]
    steps = -np.diff(np.concatenate([[t], past_t]))
    big = np.nonzero(steps > config.max_pose_gap_s)[0]
    if big.size:
        past_t, past_T = past_t[: big[0]], past_T[: big[0]]
    return np.concatenate([[t], past_t]), np.concatenate([T0, past_T])


@dataclass
class Traces:
    """Projected left / right wheel traces of one frame.

    Index 0 of the leading axis is the left trace, 1 the right trace.
    """

    uv: NDArray[np.float32]
    """(2, M, 2) pixel coordinates (NaN behind the camera)."""
    depth: NDArray[np.float32]
    """(2, M) camera-frame z of each point, metres."""
    state: NDArray[np.uint8]
    """(2, M) VISIBLE / BEHIND / OUTSIDE / OCCLUDED."""

    @property
    def in_view(self) -> BoolArray:
        """(2, M) in front of the camera and inside the image (before occlusion filtering)."""
        return (self.state == VISIBLE) | (self.state == OCCLUDED)

    @property
    def visible(self) -> BoolArray:
        """(2, M) in view and not occluded (after occlusion filtering)."""
        return self.state == VISIBLE


def project_traces(
    T_world_vehicle: ArrayLike,
    T_vehicle_camera_now: ArrayLike,
    camera: CameraIntrinsics,
    track_width: float,
    config: FootprintConfig,
) -> Traces:
    """Wheel contact points of future poses, projected into the frame's camera.

    Args:
        T_world_vehicle: (M, 4, 4) horizon poses; ``T_world_vehicle[0]`` is the frame's.
        T_vehicle_camera_now: (4, 4) camera extrinsics (camera -> vehicle).
        camera: intrinsics (distortion is applied when present).
        track_width: metres between left and right contact points.
        config: near clipping distance and contact-point offset.

    Returns:
        Traces with states VISIBLE / BEHIND / OUTSIDE (no occlusion test yet).
    """
    T_wv = np.asarray(T_world_vehicle, dtype=np.float64)
    T_world_camera = T_wv[0] @ np.asarray(T_vehicle_camera_now, dtype=np.float64)
    T_camera_world = se3_inverse(T_world_camera)
    left, right = wheel_contact_points(T_wv, track_width, config.longitudinal_offset_m)
    p_cam = transform_points(T_camera_world, np.stack([left, right]))  # (2, M, 3)
    dist = camera.distortion if camera.has_distortion else None
    uv, inside = project(p_cam, camera.K, camera.size, dist, min_depth=config.min_depth_m)
    z = p_cam[..., 2]
    state = np.full(z.shape, OUTSIDE, dtype=np.uint8)
    state[z <= config.min_depth_m] = BEHIND
    state[inside] = VISIBLE
    return Traces(uv=uv.astype(np.float32), depth=z.astype(np.float32), state=state)


def pixel_index(uv: ArrayLike) -> tuple[NDArray[np.intp], NDArray[np.intp]]:
    """(row, col) of the pixel containing each uv (pixel c covers [c - 0.5, c + 0.5))."""
    uv = np.asarray(uv, dtype=np.float64)
    return (np.floor(uv[..., 1] + 0.5).astype(np.intp), np.floor(uv[..., 0] + 0.5).astype(np.intp))


def surface_depth(uv: ArrayLike, depth: NDArray[np.floating]) -> FloatArray:
    """Depth of the seen surface at sub-pixel positions: the largest known depth of the
    2x2 pixel centres around each point (NaN when all four are unknown).

    Taking the largest of the bilinear support, not the nearest pixel, matters on
    grazing ground: near the horizon one pixel of rounding changes the depth by metres,
    which would mark far trace points as occluded. A real occluder covers the whole
    support, so it is still found.

    Args:
        uv: (..., 2) pixel coordinates inside the image.
        depth: (H, W) depth map.

    Returns:
        (...,) depth.
    """
    uv = np.asarray(uv, dtype=np.float64)
    d = np.asarray(depth)
    h, w = d.shape
    cf = np.floor(uv[..., 0]).astype(np.intp)
    rf = np.floor(uv[..., 1]).astype(np.intp)
    c0, c1 = np.clip(cf, 0, w - 1), np.clip(cf + 1, 0, w - 1)
    r0, r1 = np.clip(rf, 0, h - 1), np.clip(rf + 1, 0, h - 1)
    # Gather first, then clean: only the few looked-up values are converted.
    four = np.stack([d[r0, c0], d[r0, c1], d[r1, c0], d[r1, c1]]).astype(np.float64)
    four = np.where(np.isfinite(four) & (four > 0), four, -np.inf)
    best = four.max(axis=0)
    return np.where(np.isfinite(best), best, np.nan)


def occlusion_test(
    uv: ArrayLike, z: ArrayLike, depth: NDArray[np.floating], config: FootprintConfig
) -> BoolArray:
    """Which in-image points are hidden behind what the depth map saw.

    A point is kept (not occluded) where ``z <= D + max(abs_tol, rel_tol * D)``, with
    ``D`` the :func:`surface_depth` at the point. Unknown depth (all of the 2x2 support
    NaN or <= 0) follows ``config.unknown_depth``.

    Args:
        uv: (..., 2) pixel coordinates, all inside the image.
        z: (...,) camera-frame depth of the points.
        depth: (H, W) depth map, metres along the optical axis.
        config: tolerances and the unknown-depth rule.

    Returns:
        (...,) True where the point is occluded.
    """
    d = surface_depth(uv, depth)
    known = np.isfinite(d)
    tol = np.maximum(config.occlusion_abs_tol_m, config.occlusion_rel_tol * np.where(known, d, 0))
    with np.errstate(invalid="ignore"):
        occluded = np.asarray(z) > d + tol
    unknown_occluded = config.unknown_depth == "occluded"
    return np.where(known, occluded, unknown_occluded)


def rasterize_triangles(triangles: ArrayLike, height: int, width: int) -> BoolArray:
    """Union of filled triangles: pixels whose centre lies inside or on a triangle.

    Vectorised scanline fill: every (triangle, row) pair gets the span of the triangle
    on that row's centre line; spans are accumulated in a difference image and summed,
    so overlapping triangles add up instead of cancelling.

    Args:
        triangles: (K, 3, 2) vertices as (u, v) pixel coordinates (finite).
        height, width: output size.

    Returns:
        (height, width) bool mask.
    """
    tri = np.asarray(triangles, dtype=np.float64).reshape(-1, 3, 2)
    out_shape = (height, width)
    if tri.shape[0] == 0:
        return np.zeros(out_shape, dtype=bool)
    v = tri[..., 1]
    r0 = np.clip(np.ceil(v.min(axis=1)), 0, height)
    r1 = np.clip(np.floor(v.max(axis=1)), -1, height - 1)
    n_rows = np.maximum(r1 - r0 + 1, 0).astype(np.int64)
    total = int(n_rows.sum())
    if total == 0:
        return np.zeros(out_shape, dtype=bool)
    k = np.repeat(np.arange(tri.shape[0]), n_rows)
    starts = np.concatenate([[0], np.cumsum(n_rows)[:-1]])
    row = r0[k] + (np.arange(total) - starts[k])
    lo = np.full(total, np.inf)
    hi = np.full(total, -np.inf)
    for a, b in ((0, 1), (1, 2), (2, 0)):  # three edges, not a per-point loop
        ua, va = tri[k, a, 0], tri[k, a, 1]
        ub, vb = tri[k, b, 0], tri[k, b, 1]
        vmin, vmax = np.minimum(va, vb), np.maximum(va, vb)
        on = (row >= vmin) & (row <= vmax)
        flat = va == vb
        with np.errstate(divide="ignore", invalid="ignore"):
            u = ua + (row - va) * (ub - ua) / (vb - va)
        e_lo = np.where(flat, np.minimum(ua, ub), u)
        e_hi = np.where(flat, np.maximum(ua, ub), u)
        lo = np.where(on, np.minimum(lo, e_lo), lo)
        hi = np.where(on, np.maximum(hi, e_hi), hi)
    c0 = np.clip(np.ceil(lo), 0, width).astype(np.int64)
    c1 = np.clip(np.floor(hi), -1, width - 1).astype(np.int64)
    ok = c0 <= c1
    out = np.zeros(out_shape, dtype=bool)
    if not np.any(ok):
        return out
    row_i, c0, c1 = row[ok].astype(np.int64), c0[ok], c1[ok]
    # Accumulate only inside the bounding box of the spans: the footprint usually covers
    # a small part of the image, and the cumulative sum dominates the cost.
    ra, rb, ca, cb = row_i.min(), row_i.max() + 1, c0.min(), c1.max() + 1
    bw = cb - ca + 1
    n = (rb - ra) * bw
    rel = (row_i - ra) * bw
    diff = np.bincount(rel + (c0 - ca), minlength=n) - np.bincount(rel + (c1 + 1 - ca), minlength=n)
    out[ra:rb, ca:cb] = np.cumsum(diff.reshape(rb - ra, bw), axis=1)[:, : cb - ca] > 0
    return out


def segment_validity(visible: BoolArray) -> BoolArray:
    """(M-1,) segment k is usable when samples k and k+1 of both traces are visible.

    Args:
        visible: (2, M) per-point visibility (left, right).
    """
    v = np.asarray(visible, dtype=bool)
    both = v[0] & v[1]
    return both[:-1] & both[1:]


def fill_trace_segments(uv: ArrayLike, seg_valid: ArrayLike, height: int, width: int) -> BoolArray:
    """Fill the region between the left and right traces, segment by segment.

    Args:
        uv: (2, M, 2) left / right trace pixel coordinates.
        seg_valid: (M-1,) which segments to fill (see :func:`segment_validity`).
        height, width: mask size.

    Returns:
        (height, width) bool mask, the union of the valid segments' quadrilaterals.
    """
    uv = np.asarray(uv, dtype=np.float64)
    k = np.nonzero(np.asarray(seg_valid, dtype=bool))[0]
    L0, L1, R0, R1 = uv[0, k], uv[0, k + 1], uv[1, k], uv[1, k + 1]
    tris = np.concatenate([np.stack([L0, L1, R1], axis=1), np.stack([L0, R1, R0], axis=1)])
    return rasterize_triangles(tris, height, width)


@dataclass
class Footprint:
    """Result of the footprint stage for one frame."""

    traces: Traces
    """Projected traces with their final states (occlusion applied)."""
    seg_valid: BoolArray
    """(M-1,) segments that were filled."""
    traj_mask: BoolArray
    """(H, W) trajectory mask, ego vehicle removed."""
    horizon_times: FloatArray
    """(M,) times of the horizon poses."""


def footprint_labels(
    horizon_T_world_vehicle: ArrayLike,
    T_vehicle_camera: ArrayLike,
    camera: CameraIntrinsics,
    track_width: float,
    depth: NDArray[np.floating],
    ego_mask: BoolArray | None,
    config: FootprintConfig,
    horizon_times: ArrayLike | None = None,
) -> Footprint:
    """Trajectory mask of one frame from its horizon poses and depth map.

    Args:
        horizon_T_world_vehicle: (M, 4, 4) poses from :func:`horizon_poses`.
        T_vehicle_camera: (4, 4) camera extrinsics.
        camera: intrinsics and image size (W, H).
        track_width: wheel track, metres.
        depth: (H, W) depth in metres, NaN (or <= 0) unknown.
        ego_mask: (H, W) True on the own vehicle, or None.
        config: footprint settings.
        horizon_times: (M,) times, kept for diagnostics.

    Returns:
        :class:`Footprint`.

    Raises:
        DepthShapeError: depth or ego mask do not match the camera's image size.
    """
    W, H = camera.size
    depth = np.asarray(depth)
    if depth.shape != (H, W):
        raise DepthShapeError(f"depth map is {depth.shape} but the camera image is ({H}, {W})")
    if ego_mask is not None and np.shape(ego_mask) != (H, W):
        raise DepthShapeError(
            f"ego mask is {np.shape(ego_mask)} but the camera image is ({H}, {W})"
        )
    traces = project_traces(horizon_T_world_vehicle, T_vehicle_camera, camera, track_width, config)
    seen = traces.state == VISIBLE
    if np.any(seen):
        occ = occlusion_test(traces.uv[seen], traces.depth[seen], depth, config)
        st = traces.state[seen]
        st[occ] = OCCLUDED
        traces.state[seen] = st
    seg = segment_validity(traces.visible)
    mask = fill_trace_segments(traces.uv, seg, H, W)
    if ego_mask is not None:
        mask &= ~np.asarray(ego_mask, dtype=bool)
    times = (
        np.asarray(horizon_times, dtype=np.float64)
        if horizon_times is not None
        else np.zeros(traces.state.shape[1])
    )
    return Footprint(traces=traces, seg_valid=seg, traj_mask=mask, horizon_times=times)
