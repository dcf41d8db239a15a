"""Vehicle-frame helpers.

Vehicle frame (ROS REP-103 ``base_footprint``): x forward, y left, z up, origin on the
ground plane midway between the wheels of the reference axle.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from vstrong.geometry.se3 import transform_points

FloatArray = NDArray[np.floating]


def wheel_contact_points(
    T_world_vehicle: ArrayLike, track_width: float, longitudinal_offset: float = 0.0
) -> tuple[FloatArray, FloatArray]:
    """World positions of the left and right wheel contact points.

    Args:
        T_world_vehicle: (..., 4, 4) vehicle poses.
        track_width: distance between the left and right contact points, metres (> 0).
        longitudinal_offset: x offset of the contact points in the vehicle frame.

    Returns:
        left, right: (..., 3) world points; left is at +y/2, right at -y/2.
    """
    if not track_width > 0:
        raise ValueError(f"track_width must be positive, got {track_width}")
    half = 0.5 * float(track_width)
    left = transform_points(T_world_vehicle, np.array([longitudinal_offset, half, 0.0]))
    right = transform_points(T_world_vehicle, np.array([longitudinal_offset, -half, 0.0]))
    return left, right


def yaw_of(T_world_vehicle: ArrayLike) -> FloatArray:
    """Heading (...,) of the vehicle x axis projected on the world xy plane, radians."""
    T = np.asarray(T_world_vehicle, dtype=np.float64)
    return np.arctan2(T[..., 1, 0], T[..., 0, 0])
