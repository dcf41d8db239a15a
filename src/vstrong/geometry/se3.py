"""Rigid transforms as homogeneous 4x4 matrices (numpy, float64 by default).

Names carry their frames: ``T_a_b`` maps points from frame ``b`` into frame ``a``, so
``T_a_c = T_a_b @ T_b_c`` and ``p_a = transform_points(T_a_b, p_b)``. Every function
broadcasts over leading dimensions.

Quaternions are (w, x, y, z), Hamilton convention, as in RELLIS-3D's ``transforms.yaml``.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.floating]


def make_se3(R: ArrayLike, t: ArrayLike) -> FloatArray:
    """Assemble transforms from rotations and translations.

    Args:
        R: (..., 3, 3) rotation matrices.
        t: (..., 3) translations.

    Returns:
        (..., 4, 4) homogeneous transforms.
    """
    R = np.asarray(R, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    batch = np.broadcast_shapes(R.shape[:-2], t.shape[:-1])
    T = np.zeros((*batch, 4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def se3_inverse(T: ArrayLike) -> FloatArray:
    """Invert rigid transforms using R^T (exact for orthonormal R).

    Args:
        T: (..., 4, 4) rigid transforms.

    Returns:
        (..., 4, 4) inverses.
    """
    T = np.asarray(T, dtype=np.float64)
    R_inv = np.swapaxes(T[..., :3, :3], -1, -2)
    t_inv = -np.einsum("...ij,...j->...i", R_inv, T[..., :3, 3])
    return make_se3(R_inv, t_inv)


def se3_compose(*transforms: ArrayLike) -> FloatArray:
    """Compose transforms left to right: ``se3_compose(A, B, C) == A @ B @ C``.

    Args:
        transforms: each (..., 4, 4), broadcast together.
    """
    if not transforms:
        raise ValueError("se3_compose needs at least one transform")
    out = np.asarray(transforms[0], dtype=np.float64)
    for T in transforms[1:]:
        out = out @ np.asarray(T, dtype=np.float64)
    return out


def transform_points(T: ArrayLike, points: ArrayLike) -> FloatArray:
    """Apply rigid transforms to 3D points.

    Args:
        T: (..., 4, 4) transform(s) from the points' frame into the target frame.
        points: (..., 3) points; leading dims broadcast against T's leading dims.

    Returns:
        (..., 3) transformed points.
    """
    T = np.asarray(T, dtype=np.float64)
    p = np.asarray(points, dtype=np.float64)
    return np.einsum("...ij,...j->...i", T[..., :3, :3], p) + T[..., :3, 3]


def quat_to_rotation(q: ArrayLike) -> FloatArray:
    """Rotation matrices from quaternions (w, x, y, z); normalised first.

    Args:
        q: (..., 4) quaternions, non-zero.

    Returns:
        (..., 3, 3) rotation matrices.
    """
    q = np.asarray(q, dtype=np.float64)
    norm = np.linalg.norm(q, axis=-1, keepdims=True)
    if np.any(norm == 0):
        raise ValueError("zero quaternion has no rotation")
    w, x, y, z = np.moveaxis(q / norm, -1, 0)
    R = np.stack(
        [
            1 - 2 * (y * y + z * z),
            2 * (x * y - w * z),
            2 * (x * z + w * y),
            2 * (x * y + w * z),
            1 - 2 * (x * x + z * z),
            2 * (y * z - w * x),
            2 * (x * z - w * y),
            2 * (y * z + w * x),
            1 - 2 * (x * x + y * y),
        ],
        axis=-1,
    )
    return R.reshape(*q.shape[:-1], 3, 3)


def rotation_to_quat(R: ArrayLike) -> FloatArray:
    """Quaternions (w, x, y, z) with w >= 0 from rotation matrices (Shepperd's method).

    Args:
        R: (..., 3, 3) rotation matrices.

    Returns:
        (..., 4) unit quaternions.
    """
    R = np.asarray(R, dtype=np.float64)
    m = R.reshape(-1, 3, 3)
    q = np.empty((m.shape[0], 4))
    tr = np.trace(m, axis1=1, axis2=2)
    diag = np.stack([m[:, 0, 0], m[:, 1, 1], m[:, 2, 2]], axis=1)
    # Pick the numerically largest of w, x, y, z per matrix to divide by.
    choice = np.argmax(np.concatenate([tr[:, None], diag], axis=1), axis=1)
    for c in range(4):
        sel = choice == c
        if not np.any(sel):
            continue
        s = m[sel]
        if c == 0:
            r = np.sqrt(1.0 + tr[sel]) * 2
            q[sel] = np.stack(
                [
                    0.25 * r,
                    (s[:, 2, 1] - s[:, 1, 2]) / r,
                    (s[:, 0, 2] - s[:, 2, 0]) / r,
                    (s[:, 1, 0] - s[:, 0, 1]) / r,
                ],
                axis=1,
            )
        else:
            i = c - 1
            j, k = (i + 1) % 3, (i + 2) % 3
            r = np.sqrt(1.0 + s[:, i, i] - s[:, j, j] - s[:, k, k]) * 2
            out = np.empty((s.shape[0], 4))
            out[:, 0] = (s[:, k, j] - s[:, j, k]) / r
            out[:, 1 + i] = 0.25 * r
            out[:, 1 + j] = (s[:, j, i] + s[:, i, j]) / r
            out[:, 1 + k] = (s[:, k, i] + s[:, i, k]) / r
            q[sel] = out
    q *= np.where(q[:, :1] < 0, -1.0, 1.0)
    return q.reshape(*R.shape[:-2], 4)


def se3_from_quat_trans(q: ArrayLike, t: ArrayLike) -> FloatArray:
    """Transforms from quaternions (w, x, y, z) and translations.

    Args:
        q: (..., 4) quaternions.
        t: (..., 3) translations.

    Returns:
        (..., 4, 4) transforms.
    """
    return make_se3(quat_to_rotation(q), t)


def se3_from_kitti(rows: ArrayLike) -> FloatArray:
    """Transforms from KITTI pose rows (12 floats: a row-major 3x4 matrix).

    Args:
        rows: (..., 12) pose rows, as in KITTI / RELLIS-3D ``poses.txt``.

    Returns:
        (..., 4, 4) transforms.
    """
    rows = np.asarray(rows, dtype=np.float64)
    if rows.shape[-1] != 12:
        raise ValueError(f"KITTI pose rows have 12 values, got {rows.shape[-1]}")
    m = rows.reshape(*rows.shape[:-1], 3, 4)
    return make_se3(m[..., :3], m[..., 3])


def se3_to_kitti(T: ArrayLike) -> FloatArray:
    """KITTI pose rows (..., 12) from transforms (..., 4, 4)."""
    T = np.asarray(T, dtype=np.float64)
    return T[..., :3, :4].reshape(*T.shape[:-2], 12)


def rigidity_error(T: ArrayLike) -> FloatArray:
    """How far transforms are from rigid: max |R^T R - I|, |det R - 1| and bottom-row error.

    Args:
        T: (..., 4, 4) matrices.

    Returns:
        (...,) non-negative errors; NaN where T has NaNs.
    """
    T = np.asarray(T, dtype=np.float64)
    R = T[..., :3, :3]
    ortho = np.abs(np.swapaxes(R, -1, -2) @ R - np.eye(3)).max(axis=(-1, -2))
    det = np.abs(np.linalg.det(R) - 1.0)
    bottom = np.abs(T[..., 3, :] - np.array([0.0, 0.0, 0.0, 1.0])).max(axis=-1)
    return np.maximum(np.maximum(ortho, det), bottom)


def rotation_about_z(yaw: ArrayLike) -> FloatArray:
    """Rotation matrices (..., 3, 3) for yaw angles (...,) in radians."""
    yaw = np.asarray(yaw, dtype=np.float64)
    c, s = np.cos(yaw), np.sin(yaw)
    R = np.zeros((*yaw.shape, 3, 3))
    R[..., 0, 0], R[..., 0, 1] = c, -s
    R[..., 1, 0], R[..., 1, 1] = s, c
    R[..., 2, 2] = 1.0
    return R


def rotation_from_rpy(roll: ArrayLike, pitch: ArrayLike, yaw: ArrayLike) -> FloatArray:
    """Rotation matrices R = Rz(yaw) Ry(pitch) Rx(roll) (ROS convention), shape (..., 3, 3)."""
    roll, pitch, yaw = (np.asarray(a, dtype=np.float64) for a in (roll, pitch, yaw))
    roll, pitch, yaw = np.broadcast_arrays(roll, pitch, yaw)
    cr, sr = np.cos(roll), np.sin(roll)
    cp, sp = np.cos(pitch), np.sin(pitch)
    cy, sy = np.cos(yaw), np.sin(yaw)
    R = np.stack(
        [
            cy * cp,
            cy * sp * sr - sy * cr,
            cy * sp * cr + sy * sr,
            sy * cp,
            sy * sp * sr + cy * cr,
            sy * sp * cr - cy * sr,
            -sp,
            cp * sr,
            cp * cr,
        ],
        axis=-1,
    )
    return R.reshape(*roll.shape, 3, 3)


def quat_slerp(q0: ArrayLike, q1: ArrayLike, u: ArrayLike) -> FloatArray:
    """Spherical linear interpolation between unit quaternions, shortest arc.

    Args:
        q0, q1: (..., 4) unit quaternions (w, x, y, z).
        u: (...,) interpolation parameters in [0, 1].

    Returns:
        (..., 4) unit quaternions.
    """
    q0 = np.asarray(q0, dtype=np.float64)
    q1 = np.asarray(q1, dtype=np.float64)
    u = np.asarray(u, dtype=np.float64)[..., None]
    dot = np.sum(q0 * q1, axis=-1, keepdims=True)
    q1 = np.where(dot < 0, -q1, q1)
    dot = np.abs(dot)
    theta = np.arccos(np.clip(dot, -1.0, 1.0))
    sin_theta = np.sin(theta)
    small = sin_theta < 1e-9
    safe = np.where(small, 1.0, sin_theta)
    w0 = np.where(small, 1.0 - u, np.sin((1.0 - u) * theta) / safe)
    w1 = np.where(small, u, np.sin(u * theta) / safe)
    q = w0 * q0 + w1 * q1
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def interpolate_poses(times: ArrayLike, T: ArrayLike, query: ArrayLike) -> FloatArray:
    """Poses at query times: linear in translation, slerp in rotation.

    Args:
        times: (N,) strictly increasing sample times.
        T: (N, 4, 4) poses at those times.
        query: (...,) times within [times[0], times[-1]].

    Returns:
        (..., 4, 4) interpolated poses.

    Raises:
        ValueError: a query time lies outside the sampled range.
    """
    times = np.asarray(times, dtype=np.float64)
    T = np.asarray(T, dtype=np.float64)
    query = np.asarray(query, dtype=np.float64)
    if query.size and (np.nanmin(query) < times[0] or np.nanmax(query) > times[-1]):
        raise ValueError(f"query time outside the pose range [{times[0]:.6f}, {times[-1]:.6f}]")
    if times.shape[0] == 1:
        return np.broadcast_to(T[0], (*query.shape, 4, 4)).copy()
    i1 = np.clip(np.searchsorted(times, query, side="right"), 1, times.shape[0] - 1)
    i0 = i1 - 1
    u = (query - times[i0]) / (times[i1] - times[i0])
    # Only the bracketing samples are converted: long pose tables stay cheap per query.
    q0 = rotation_to_quat(T[i0, :3, :3])
    q1 = rotation_to_quat(T[i1, :3, :3])
    R = quat_to_rotation(quat_slerp(q0, q1, u))
    t = T[i0, :3, 3] * (1.0 - u[..., None]) + T[i1, :3, 3] * u[..., None]
    return make_se3(R, t)
