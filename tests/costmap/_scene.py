"""Analytic flat-ground camera scenes shared by the costmap tests and benchmarks."""

from __future__ import annotations

import numpy as np

from vstrong.geometry import make_se3, pixel_grid, pixel_rays, rotation_from_rpy


def camera_K(width: int = 64, height: int = 48, f: float | None = None) -> np.ndarray:
    f = f or 0.8 * width
    return np.array([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1.0]])


def T_vehicle_camera(height: float = 1.5, pitch_down: float = 0.3) -> np.ndarray:
    """Camera at (0.5, 0, height) looking forward, pitched down by ``pitch_down`` rad."""
    # Optical frame (x right, y down, z forward) to vehicle (x fwd, y left, z up).
    R_v_opt = np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0]], dtype=float)
    R = rotation_from_rpy(0.0, pitch_down, 0.0) @ R_v_opt
    return make_se3(R, [0.5, 0.0, height])


def flat_ground_depth(
    K: np.ndarray, T_vc: np.ndarray, width: int, height: int, ground_z: float = 0.0
) -> np.ndarray:
    """(H, W) z-depth of the plane z = ground_z in the vehicle frame; NaN above horizon."""
    rays_c = pixel_rays(pixel_grid(width, height), K)
    rays_v = rays_c @ T_vc[:3, :3].T
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (ground_z - T_vc[2, 3]) / rays_v[..., 2]
    return np.where(s > 0, s, np.nan)


def ground_points_vehicle(K, T_vc, depth):
    rays_c = pixel_rays(pixel_grid(depth.shape[1], depth.shape[0]), K)
    return (rays_c * depth[..., None]) @ T_vc[:3, :3].T + T_vc[:3, 3]
