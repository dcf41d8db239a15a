import numpy as np
import pytest

from vstrong.geometry import (
    interpolate_poses,
    make_se3,
    quat_to_rotation,
    rigidity_error,
    rotation_from_rpy,
    rotation_to_quat,
    se3_compose,
    se3_from_kitti,
    se3_from_quat_trans,
    se3_inverse,
    se3_to_kitti,
    transform_points,
)


def random_poses(rng, n):
    q = rng.normal(size=(n, 4))
    return se3_from_quat_trans(q, rng.normal(scale=5, size=(n, 3)))


def test_inverse_and_compose_identities():
    rng = np.random.default_rng(0)
    A, B, C = random_poses(rng, 3)
    eye = np.eye(4)
    np.testing.assert_allclose(se3_compose(A, se3_inverse(A)), eye, atol=1e-12)
    np.testing.assert_allclose(se3_compose(se3_inverse(A), A), eye, atol=1e-12)
    np.testing.assert_allclose(
        se3_inverse(se3_compose(A, B)), se3_inverse(B) @ se3_inverse(A), atol=1e-12
    )
    np.testing.assert_allclose(se3_compose(A, B, C), A @ B @ C, atol=1e-12)
    np.testing.assert_allclose(se3_inverse(se3_inverse(A)), A, atol=1e-12)


def test_transform_points_known_answer_and_broadcast():
    # 90 degrees about z, then +1 in x: (1, 0, 0) -> (1, 1, 0).
    T = make_se3(rotation_from_rpy(0, 0, np.pi / 2), [1, 0, 0])
    np.testing.assert_allclose(transform_points(T, [1, 0, 0]), [1, 1, 0], atol=1e-12)
    pts = np.arange(12, dtype=float).reshape(2, 2, 3)
    out = transform_points(T, pts)
    assert out.shape == (2, 2, 3)
    # Leading dims broadcast numpy-style (aligned right): Ts[j] applies to pts[:, j].
    Ts = np.stack([T, np.eye(4)])
    both = transform_points(Ts, pts)
    np.testing.assert_allclose(both[:, 1], pts[:, 1])
    np.testing.assert_allclose(both[:, 0], transform_points(T, pts[:, 0]))


def test_quaternion_round_trip_and_known_rotation():
    rng = np.random.default_rng(1)
    q = rng.normal(size=(50, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q *= np.sign(q[:, :1])
    R = quat_to_rotation(q)
    assert rigidity_error(make_se3(R, np.zeros(3))).max() < 1e-12
    np.testing.assert_allclose(rotation_to_quat(R), q, atol=1e-12)
    # 180 degrees about x exercises the non-w branch of Shepperd's method.
    R_x = quat_to_rotation([0.0, 1.0, 0.0, 0.0])
    np.testing.assert_allclose(R_x, np.diag([1.0, -1.0, -1.0]), atol=1e-12)
    np.testing.assert_allclose(rotation_to_quat(R_x), [0, 1, 0, 0], atol=1e-12)


def test_kitti_rows_round_trip():
    rng = np.random.default_rng(2)
    T = random_poses(rng, 7)
    rows = se3_to_kitti(T)
    assert rows.shape == (7, 12)
    np.testing.assert_array_equal(se3_from_kitti(rows), T)
    # Row-major 3x4: the 4th value is tx.
    assert rows[0, 3] == T[0, 0, 3] and rows[0, 11] == T[0, 2, 3]
    with pytest.raises(ValueError, match="12 values"):
        se3_from_kitti(np.zeros(11))


def test_rigidity_error_flags_bad_matrices():
    T = np.eye(4)
    assert rigidity_error(T) == 0
    T2 = T.copy()
    T2[0, 0] = 1.1
    assert rigidity_error(T2) > 0.05
    T3 = np.diag([1.0, 1.0, -1.0, 1.0])  # a reflection is orthogonal but not a rotation
    assert rigidity_error(T3) > 1


def test_interpolate_poses_midpoint_and_ends():
    T0 = make_se3(np.eye(3), [0, 0, 0])
    T1 = make_se3(rotation_from_rpy(0, 0, np.pi / 2), [2, 0, 0])
    times = np.array([10.0, 12.0])
    Ts = np.stack([T0, T1])
    mid = interpolate_poses(times, Ts, 11.0)
    np.testing.assert_allclose(mid[:3, 3], [1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(mid[:3, :3], rotation_from_rpy(0, 0, np.pi / 4), atol=1e-12)
    np.testing.assert_allclose(interpolate_poses(times, Ts, [10.0, 12.0]), Ts, atol=1e-12)
    with pytest.raises(ValueError, match="outside the pose range"):
        interpolate_poses(times, Ts, 12.5)
