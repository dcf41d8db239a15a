"""Geometry core: pure numpy functions, broadcasting over leading dimensions.

The boundary: everything here works on numpy arrays (float64). Torch code (models,
planning) converts at its own edge; geometry on the label / log / costmap side stays in
numpy, where it is exact and easy to test.
"""

from vstrong.geometry.camera import (
    CameraIntrinsics,
    distort_normalised,
    max_monotonic_radius,
    pixel_grid,
    pixel_rays,
    project,
    undistort_normalised,
    unproject,
)
from vstrong.geometry.grid import GridSpec
from vstrong.geometry.se3 import (
    interpolate_poses,
    make_se3,
    quat_slerp,
    quat_to_rotation,
    rigidity_error,
    rotation_about_z,
    rotation_from_rpy,
    rotation_to_quat,
    se3_compose,
    se3_from_kitti,
    se3_from_quat_trans,
    se3_inverse,
    se3_to_kitti,
    transform_points,
)
from vstrong.geometry.vehicle import wheel_contact_points, yaw_of

__all__ = [
    "CameraIntrinsics",
    "GridSpec",
    "distort_normalised",
    "interpolate_poses",
    "make_se3",
    "max_monotonic_radius",
    "pixel_grid",
    "pixel_rays",
    "project",
    "quat_slerp",
    "quat_to_rotation",
    "rigidity_error",
    "rotation_about_z",
    "rotation_from_rpy",
    "rotation_to_quat",
    "se3_compose",
    "se3_from_kitti",
    "se3_from_quat_trans",
    "se3_inverse",
    "se3_to_kitti",
    "transform_points",
    "undistort_normalised",
    "unproject",
    "wheel_contact_points",
    "yaw_of",
]
