import numpy as np
import pytest

from vstrong.geometry import rigidity_error, wheel_contact_points, yaw_of
from vstrong.sim.drive import arc_length, guide_curve, resample, smooth_path, vehicle_poses


def test_guide_curve_is_smooth_and_evenly_spaced():
    xy = guide_curve(np.random.default_rng(0), 300.0, curviness=0.05, step=0.5)
    seg = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    np.testing.assert_allclose(seg, 0.5)
    heading = np.unwrap(np.arctan2(np.diff(xy[:, 1]), np.diff(xy[:, 0])))
    curvature = np.abs(np.diff(heading)) / 0.5
    assert curvature.max() <= 1 / 15 + 1e-9  # clamped
    assert arc_length(xy)[-1] == pytest.approx(300.0, abs=0.5)


def test_smooth_path_keeps_ends_and_spacing():
    zigzag = np.array([[0, 0], [10, 3], [20, -3], [30, 3], [40, 0]], float)
    p = smooth_path(zigzag, 3.0, step=0.1)
    np.testing.assert_allclose(p[0], zigzag[0])
    np.testing.assert_allclose(np.linalg.norm(np.diff(p, axis=0), axis=1)[:-1], 0.1, atol=1e-4)
    assert np.abs(p[:, 1]).max() < 3.0  # corners are rounded off
    np.testing.assert_allclose(resample(p, 0.5)[-1], p[-1], atol=0.5)


def test_poses_on_a_tilted_plane_have_known_roll_pitch_and_wheels_on_the_ground():
    a, b = 0.1, -0.05  # z = a x + b y

    def height(xy):
        return a * xy[..., 0] + b * xy[..., 1]

    path = np.stack([np.linspace(0, 50, 501), np.zeros(501)], 1)  # straight along +x
    t = np.linspace(0, 10, 101)
    T = vehicle_poses(path, t, speed=2.0, height_fn=height, wheelbase=2.5, track_width=1.6)
    assert rigidity_error(T).max() < 1e-12
    np.testing.assert_allclose(T[:, 0, 3], 2.0 * t)  # constant speed along the path
    np.testing.assert_allclose(yaw_of(T), 0.0, atol=1e-12)
    # Nose-up on an up-slope: the vehicle x axis rises by a per metre.
    x_axis = T[:, :3, 0]
    np.testing.assert_allclose(x_axis[:, 2] / np.hypot(x_axis[:, 0], x_axis[:, 1]), a, atol=1e-12)
    # On the ground up to the pitch-roll coupling (second order in the slopes: < 1 mm here).
    for offset in (0.0, 2.5):  # rear and front axle
        for p in wheel_contact_points(T, 1.6, longitudinal_offset=offset):
            np.testing.assert_allclose(p[:, 2], height(p[:, :2]), atol=1e-3)


def test_poses_stop_at_the_end_of_the_path():
    path = np.stack([np.linspace(0, 5, 51), np.zeros(51)], 1)
    T = vehicle_poses(path, np.array([0.0, 1.0, 10.0]), 1.0, lambda xy: 0 * xy[..., 0], 2.5, 1.6)
    np.testing.assert_allclose(T[:, 0, 3], [0.0, 1.0, 5.0])
