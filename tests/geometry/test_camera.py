import numpy as np
import pytest

from vstrong.geometry import (
    CameraIntrinsics,
    distort_normalised,
    make_se3,
    max_monotonic_radius,
    project,
    rotation_from_rpy,
    se3_inverse,
    transform_points,
    undistort_normalised,
    unproject,
    wheel_contact_points,
)

CAM = CameraIntrinsics(width=640, height=480, fx=500.0, fy=500.0, cx=319.5, cy=239.5)
RELLIS_DIST = (-0.134313, -0.025905, 0.002181, 0.00084, 0.0)


def camera_on_vehicle(height):
    """T_vehicle_camera for a camera at `height` looking along the vehicle's +x, level."""
    # Columns: camera x (right) = -y_vehicle, camera y (down) = -z, camera z = +x.
    R = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    return make_se3(R, [0.0, 0.0, height])


def test_flat_road_wheel_points_known_pixels():
    """A level camera 2 m up; wheel contact points 10 m ahead, 1.6 m track.

    By hand: in the camera, the left wheel is at x=-0.8, y=+2 (ground is 2 m below),
    z=10, so u = cx + f*(-0.8)/10 = 319.5 - 40 = 279.5 and v = cy + f*2/10 = 339.5.
    """
    T_vc = camera_on_vehicle(2.0)
    T_wv = make_se3(np.eye(3), [10.0, 0.0, 0.0])  # vehicle 10 m ahead of the camera's vehicle
    left, right = wheel_contact_points(T_wv, track_width=1.6)
    T_cw = se3_inverse(T_vc)  # world = vehicle frame at t=0
    uv, valid = project(transform_points(T_cw, np.stack([left, right])), CAM.K, CAM.size)
    assert valid.all()
    np.testing.assert_allclose(uv[0], [279.5, 339.5], atol=1e-9)
    np.testing.assert_allclose(uv[1], [359.5, 339.5], atol=1e-9)


def test_points_behind_camera_never_valid():
    rng = np.random.default_rng(0)
    p = rng.normal(size=(1000, 3)) * [5, 5, 5]
    p[:, 2] = -np.abs(p[:, 2])  # all behind
    # Points far behind whose naive projection would land in the image:
    p[:10] = [[0.1, 0.1, -5.0]] * 10
    _, valid = project(p, CAM.K, CAM.size)
    assert not valid.any()
    _, valid_d = project(p, CAM.K, CAM.size, distortion=RELLIS_DIST)
    assert not valid_d.any()
    _, on_plane = project(np.array([[0.0, 0.0, 0.0]]), CAM.K, CAM.size)
    assert not on_plane.any()


def test_image_bounds():
    # Pixel centres of the corner pixels are valid, half a pixel further is not.
    z = 10.0
    pts = np.array(
        [
            [(-0.5 - CAM.cx) * z / CAM.fx, 0, z],  # u = -0.5: valid
            [(-0.5001 - CAM.cx) * z / CAM.fx, 0, z],  # just outside
            [(CAM.width - 0.5001 - CAM.cx) * z / CAM.fx, 0, z],
            [(CAM.width - 0.5 - CAM.cx) * z / CAM.fx, 0, z],
        ]
    )
    _, valid = project(pts, CAM.K, CAM.size)
    assert valid.tolist() == [True, False, True, False]


@pytest.mark.parametrize("distortion", [None, RELLIS_DIST])
def test_unproject_project_round_trip(distortion):
    rng = np.random.default_rng(3)
    depth = rng.uniform(0.5, 80, size=(CAM.height, CAM.width)).astype(np.float32)
    depth[::7, ::5] = np.nan
    pts = unproject(depth, CAM.K, distortion)
    assert np.isnan(pts[::7, ::5]).all()
    uv, valid = project(pts, CAM.K, CAM.size, distortion)
    known = np.isfinite(depth)
    assert valid[known].all() and not valid[~known].any()
    u, v = np.meshgrid(np.arange(CAM.width), np.arange(CAM.height))
    np.testing.assert_allclose(uv[known][:, 0], u[known], atol=1e-6)
    np.testing.assert_allclose(uv[known][:, 1], v[known], atol=1e-6)
    np.testing.assert_allclose(pts[..., 2][known], depth[known], rtol=1e-6)


def test_project_unproject_point_round_trip():
    rng = np.random.default_rng(4)
    p = np.column_stack([rng.uniform(-3, 3, 200), rng.uniform(-2, 2, 200), rng.uniform(4, 50, 200)])
    uv, valid = project(p, CAM.K, CAM.size, RELLIS_DIST)
    depth = np.full((CAM.height, CAM.width), np.nan)
    # Back-project each projected point through the ray of its exact (sub-pixel) uv.
    from vstrong.geometry import pixel_rays

    back = pixel_rays(uv[valid], CAM.K, RELLIS_DIST) * p[valid][:, 2:3]
    np.testing.assert_allclose(back, p[valid], atol=1e-6)
    assert depth.shape == (480, 640)


def test_distortion_inverse_and_monotonic_limit():
    rng = np.random.default_rng(5)
    xy = rng.uniform(-0.5, 0.5, size=(500, 2))
    np.testing.assert_allclose(
        undistort_normalised(distort_normalised(xy, RELLIS_DIST), RELLIS_DIST), xy, atol=1e-9
    )
    r_max = max_monotonic_radius(RELLIS_DIST)
    assert 1.2 < r_max < 1.35  # root of 1 + 3 k1 r^2 + 5 k2 r^4 for RELLIS-3D
    # A point far outside the field of view folds back into the image under the lens
    # model; project must reject it.
    far = np.array([[3.0 * 10, 0.0, 10.0]])
    _, valid = project(far, CAM.K, CAM.size, RELLIS_DIST)
    assert not valid.any()


def test_scaled_intrinsics_keep_pixel_centres():
    half = CAM.scaled(320, 240)
    p = np.array([[1.0, -0.5, 7.0]])
    uv_full, _ = project(p, CAM.K, CAM.size)
    uv_half, _ = project(p, half.K, half.size)
    np.testing.assert_allclose((uv_full + 0.5) / 2 - 0.5, uv_half, atol=1e-12)


def test_camera_validation():
    with pytest.raises(ValueError, match="positive"):
        CameraIntrinsics(width=0, height=10, fx=1, fy=1, cx=0, cy=0)
    with pytest.raises(ValueError, match="4 or 5"):
        CameraIntrinsics(width=10, height=10, fx=1, fy=1, cx=0, cy=0, distortion=(0.1,))


def test_wheel_contact_points_follow_heading():
    T = make_se3(rotation_from_rpy(0, 0, np.pi / 2), [5.0, 5.0, 1.0])
    left, right = wheel_contact_points(T, 2.0)
    # Facing +y: left is -x.
    np.testing.assert_allclose(left, [4.0, 5.0, 1.0], atol=1e-12)
    np.testing.assert_allclose(right, [6.0, 5.0, 1.0], atol=1e-12)
    with pytest.raises(ValueError):
        wheel_contact_points(T, 0.0)
