"""Where the driven ground is, seen from one frame: height of every pixel above it, and
which pixels can be ground at all.

The future poses of the label horizon are where the vehicle's wheels will be, so they lie
on the ground by construction. A plane fitted to them, in the frame's own vehicle frame,
is the local driven ground; with the frame's depth, every pixel with a known depth gets
its height above that plane. Bushes, trunks, people and rocks stand well above it, while
grass, mud and puddles beside the trail lie on it (measured on a real RELLIS-3D frame:
traversable pixels 5-95 % heights -0.08 .. 0.16 m, 83 % of non-traversable pixels above
0.3 m). Mask proposers use this as the boundary a promptable segmenter would find
visually: a proposal must not climb onto what stands up from the ground, nor reach above
the horizon, where no camera ray can meet the ground.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from vstrong.geometry import CameraIntrinsics
from vstrong.geometry.camera import pixel_grid, pixel_rays
from vstrong.geometry.se3 import se3_inverse
from vstrong.logs.ground import fit_height_plane

FloatArray = NDArray[np.float64]

# Below this much driven path the plane's slope is not observable: level ground instead.
MIN_PLANE_EXTENT_M = 2.0


@dataclass
class GroundContext:
    """Per-pixel ground geometry of one frame, at the image resolution.

    Attributes:
        height: (H, W) float32 height in metres above the driven-ground plane; NaN where
            the depth is unknown.
        below_horizon: (H, W) bool: the pixel's ray points down onto the ground plane
            (pixels above the horizon can never be ground).
        plane: (3,) ``(a, b, c)`` of the plane ``z = a + b x + c y`` in the frame's vehicle
            frame.
    """

    height: NDArray[np.float32]
    below_horizon: NDArray[np.bool_]
    plane: FloatArray


def driven_ground_plane(T_world_vehicle: ArrayLike) -> FloatArray:
    """Plane through the horizon poses, in the vehicle frame of the first one.

    Args:
        T_world_vehicle: (M, 4, 4) the frame's pose followed by its future poses.

    Returns:
        (3,) ``(a, b, c)`` with ground height ``z = a + b x + c y``. Fitted by least
        squares to the pose positions when they span at least ``MIN_PLANE_EXTENT_M``;
        the lateral slope ``c`` only when the path also turns by that much sideways
        (a straight path does not constrain it); otherwise level ground ``z = 0``.
    """
    T = np.asarray(T_world_vehicle, dtype=np.float64)
    if T.ndim != 3 or T.shape[1:] != (4, 4) or T.shape[0] < 1:
        raise ValueError(f"T_world_vehicle must be (M, 4, 4), got {T.shape}")
    p = (se3_inverse(T[0]) @ T)[:, :3, 3]
    if np.ptp(p[:, 0]) < MIN_PLANE_EXTENT_M or len(p) < 3:
        return np.zeros(3)
    return fit_height_plane(p, lateral=np.ptp(p[:, 1]) >= MIN_PLANE_EXTENT_M)


# Footprint pixels with depth that refine the plane (fewer: the pose plane is kept), and
# the residual beyond which a footprint point is not ground (a leaf, a depth edge).
MIN_FOOTPRINT_POINTS = 50
FOOTPRINT_INLIER_M = 0.15


def refine_on_footprint(plane: FloatArray, points: ArrayLike) -> FloatArray:
    """The driven-ground plane moved onto the surface the camera sees under the footprint.

    The pose plane is only as good as the poses' height: a pose table whose vehicle origin
    sits a few centimetres off the ground (an estimated sensor height, SLAM drift, a made
    path) moves every height by as much. The footprint pixels' depth sees the real ground
    along the path, so the plane is refitted to those points (after moving the pose plane
    by their median residual, points farther than ``FOOTPRINT_INLIER_M`` from it are left
    out); the slope is refitted only where the points span ``MIN_PLANE_EXTENT_M``.

    Args:
        plane: (3,) the pose plane.
        points: (N, 3) vehicle-frame points of the footprint pixels with known depth.
    """
    p = np.asarray(points, dtype=np.float64)
    p = p[np.all(np.isfinite(p), axis=1)]
    if len(p) < MIN_FOOTPRINT_POINTS:
        return plane
    res = p[:, 2] - plane[0] - plane[1] * p[:, 0] - plane[2] * p[:, 1]
    inliers = np.abs(res - np.median(res)) <= FOOTPRINT_INLIER_M
    p = p[inliers]
    if len(p) < MIN_FOOTPRINT_POINTS:
        return plane
    if np.ptp(p[:, 0]) < MIN_PLANE_EXTENT_M:
        shifted = plane.copy()
        shifted[0] += float(np.median(res[inliers]))
        return shifted
    refined = fit_height_plane(p, lateral=np.ptp(p[:, 1]) >= MIN_PLANE_EXTENT_M)
    if np.ptp(p[:, 1]) < MIN_PLANE_EXTENT_M:
        refined[2] = plane[2]
        refined[:2] = fit_height_plane(p - np.outer(p[:, 1] * plane[2], [0, 0, 1]), lateral=False)[
            :2
        ]
    return refined


def ground_context(
    depth: ArrayLike,
    camera: CameraIntrinsics,
    T_vehicle_camera: ArrayLike,
    T_world_vehicle: ArrayLike,
    footprint: NDArray[np.bool_] | None = None,
) -> GroundContext:
    """Height above the driven ground and the below-horizon mask of one frame.

    Args:
        depth: (H, W) depth (camera z) in metres, NaN / <= 0 unknown.
        camera: intrinsics of the (H, W) image.
        T_vehicle_camera: (4, 4) camera extrinsics.
        T_world_vehicle: (M, 4, 4) the frame's pose and its future (horizon) poses.
        footprint: optional (H, W) trajectory mask: the plane is refined onto the surface
            its pixels see (:func:`refine_on_footprint`).

    Returns:
        :class:`GroundContext`.
    """
    d = np.asarray(depth, dtype=np.float64)
    h, w = d.shape
    plane = driven_ground_plane(T_world_vehicle)
    T = np.asarray(T_vehicle_camera, dtype=np.float64)
    R, t = T[:3, :3], T[:3, 3]
    rays = pixel_rays(pixel_grid(w, h), camera.K, camera.distortion)  # (H, W, 3), z = 1
    dirs = rays @ R.T  # ray directions in the vehicle frame
    with np.errstate(invalid="ignore"):
        known = np.isfinite(d) & (d > 0)
    pts = t + dirs * np.where(known, d, np.nan)[..., None]
    if footprint is not None:
        plane = refine_on_footprint(plane, pts[np.asarray(footprint, dtype=bool) & known])
    # Plane z - b x - c y - a = 0 has the (upward) normal n = (-b, -c, 1). The camera sits
    # above the plane, so a ray meets it ahead exactly when it points against n.
    n = np.array([-plane[1], -plane[2], 1.0])
    below = (dirs @ n) < 0.0
    height = pts[..., 2] - plane[0] - plane[1] * pts[..., 0] - plane[2] * pts[..., 1]
    # The normal distance to the plane: the vertical one divided by |n|.
    height = height / np.linalg.norm(n)
    return GroundContext(height.astype(np.float32), below, plane)
