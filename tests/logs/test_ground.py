"""Ground-plane fit: a synthetic tilted plane with outliers (known answer) and the real
RELLIS-3D example scan (skipped when ../shared/data is absent)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from vstrong.geometry import rotation_from_rpy
from vstrong.logs.ground import (
    GroundFitConfig,
    fit_ground_plane,
    fit_height_plane,
    ground_region,
)
from vstrong.logs.rellis3d import LIDAR_GROUND, estimate_lidar_height, read_scan

DATA = Path(__file__).resolve().parents[2].parent / "shared" / "data"
RELLIS_SCAN = DATA / "rellis3d-example" / "000104.bin"


def tilted_scene(height: float, pitch_deg: float, roll_deg: float, seed: int = 0) -> np.ndarray:
    """Sensor-frame points: a ground plane ``height`` below the sensor, sloped by
    ``pitch_deg`` along x and ``roll_deg`` along y, 1 cm range noise, plus outliers (a
    bush, a wall, a car roof's worth of points above the ground, scattered junk and a few
    returns below the ground)."""
    rng = np.random.default_rng(seed)
    a, b = np.tan(np.radians(pitch_deg)), np.tan(np.radians(roll_deg))
    r = np.sqrt(rng.uniform(0.5**2, 15.0**2, 30000))
    phi = rng.uniform(-np.pi, np.pi, r.size)
    x, y = r * np.cos(phi), r * np.sin(phi)
    ground = np.stack([x, y, -height + a * x + b * y], axis=1)
    n = np.array([-a, -b, 1.0]) / np.linalg.norm([-a, -b, 1.0])
    ground += rng.normal(0.0, 0.01, (len(ground), 1)) * n
    bush = rng.normal([4.0, 2.0, -height + 0.6], [0.5, 0.5, 0.4], (4000, 3))
    wall = np.stack(
        [np.full(3000, -6.0), rng.uniform(-5, 5, 3000), rng.uniform(-height, 1.0, 3000)], axis=1
    )
    roof = np.stack(
        [rng.uniform(2, 5, 3000), rng.uniform(-6, -3, 3000), np.full(3000, -height + 1.4)], axis=1
    )
    junk = rng.uniform([-10, -10, -height - 1], [10, 10, 2], (3000, 3))
    below = np.stack([x[:300], y[:300], -height - rng.uniform(0.2, 1.0, 300)], axis=1)
    return np.concatenate([ground, bush, wall, roof, junk, below])


def test_synthetic_tilted_plane_with_outliers() -> None:
    pts = tilted_scene(1.30, pitch_deg=2.0, roll_deg=-1.0)
    g = fit_ground_plane(pts)
    assert g is not None
    # Height of the origin above the plane (along the normal) and the slopes.
    want_h = 1.30 / np.linalg.norm([np.tan(np.radians(2.0)), np.tan(np.radians(-1.0)), 1.0])
    assert g.height == pytest.approx(want_h, abs=0.01)
    assert g.height_along_z == pytest.approx(1.30, abs=0.01)
    assert g.pitch_deg == pytest.approx(2.0, abs=0.1)
    assert g.roll_deg == pytest.approx(-1.0, abs=0.1)
    assert np.linalg.norm(g.normal) == pytest.approx(1.0) and g.normal[2] > 0
    assert g.rmse < 0.02 and g.inliers > 0.5 * g.candidates
    # The outliers are not ground: a bush point is ~0.6 m above it, the origin 1.3 m.
    assert g.height_of(
        np.array(
            [4.0, 2.0, -1.30 + 0.6 + 4.0 * np.tan(np.radians(2.0)) - 2.0 * np.tan(np.radians(1.0))]
        )
    ) == pytest.approx(0.6, abs=0.02)


def test_tilted_sensor_and_level_ground_give_the_same_answer_as_a_rotation() -> None:
    # A level plane seen by a sensor rolled / pitched on its mount: the fit reads the
    # slope in the sensor frame, which is the mount tilt with the opposite sign.
    pts = tilted_scene(0.8, 0.0, 0.0, seed=1)
    R = rotation_from_rpy(np.radians(1.5), np.radians(-3.0), 0.0)  # sensor <- level
    g = fit_ground_plane(pts @ R)  # points in the tilted sensor frame: R^T p
    assert g is not None
    assert g.height == pytest.approx(0.8, abs=0.01)
    np.testing.assert_allclose(g.normal, R.T @ [0.0, 0.0, 1.0], atol=2e-3)


def test_fit_is_deterministic_and_needs_points() -> None:
    pts = tilted_scene(1.0, 1.0, 0.5, seed=2)
    a, b = fit_ground_plane(pts), fit_ground_plane(pts)
    assert a is not None and b is not None
    np.testing.assert_array_equal(a.normal, b.normal)
    assert a.offset == b.offset and a.inliers == b.inliers
    assert fit_ground_plane(np.zeros((0, 3))) is None
    assert fit_ground_plane(pts[:10]) is None  # fewer region points than min_inliers
    # A vertical wall alone is no ground: no hypothesis within the tilt limit.
    wall = np.stack(
        [np.full(500, 5.0), np.linspace(-4, 4, 500), np.linspace(-2, -0.1, 500)], axis=1
    )
    wall[:, 1] += np.random.default_rng(0).normal(0, 0.3, 500)
    assert fit_ground_plane(wall) is None
    with pytest.raises(ValueError, match=r"\(N, 3\+\)"):
        fit_ground_plane(np.zeros((5, 2)))


def test_region_selects_ring_below_and_sector() -> None:
    pts = np.array(
        [
            [1.0, 0.0, -1.0],
            [5.0, 0.0, -1.0],
            [5.0, 0.0, 0.5],
            [0.0, 5.0, -1.0],
            [-5.0, 0.0, -1.0],
            [np.nan, 0.0, -1.0],
            [12.0, 0.0, -1.0],
        ]
    )
    np.testing.assert_array_equal(
        ground_region(pts, GroundFitConfig()), [False, True, False, True, True, False, False]
    )
    ahead = GroundFitConfig(forward=(-1.0, 0.0), sector_deg=60.0)
    np.testing.assert_array_equal(
        ground_region(pts, ahead), [False, False, False, False, True, False, False]
    )
    assert ground_region(pts, GroundFitConfig(max_z=None))[2]


def test_real_rellis3d_scan_height_and_pitch() -> None:
    if not RELLIS_SCAN.is_file():
        pytest.skip(f"the real RELLIS-3D example scan is not available at {RELLIS_SCAN}")
    scan = read_scan(RELLIS_SCAN)[:, :3]
    g = fit_ground_plane(scan, LIDAR_GROUND)
    assert g is not None
    # A RANSAC fit of this scan puts the ground 1.307 m below the LiDAR, sloped ~1.3 deg
    # along the LiDAR's x (rising towards -x, the Warthog's forward), level along y.
    assert g.height == pytest.approx(1.307, abs=0.03)
    assert abs(g.pitch_deg) == pytest.approx(1.3, abs=0.3)
    assert abs(g.roll_deg) < 0.5
    assert g.inliers > 5000 and g.rmse < 0.04
    # The importer's estimate is that fit (the 10th percentile rule gave 1.419 m).
    h = estimate_lidar_height(scan)
    assert h == pytest.approx(1.307, abs=0.03)
    assert h < 1.419 - 0.08
    # Other seeds agree to a centimetre.
    hs = [
        fit_ground_plane(
            scan, GroundFitConfig(min_range=2.0, max_range=10.0, max_z=0.0, seed=s)
        ).height
        for s in range(1, 4)
    ]
    assert max(hs) - min(hs) < 0.02


def test_height_plane_known_answer_with_and_without_the_lateral_slope() -> None:
    rng = np.random.default_rng(3)
    x, y = rng.uniform(-5, 5, 200), rng.uniform(-2, 2, 200)
    pts = np.stack([x, y, 0.3 + 0.1 * x - 0.05 * y], axis=1)
    np.testing.assert_allclose(fit_height_plane(pts, lateral=True), [0.3, 0.1, -0.05], atol=1e-12)
    # Without the lateral term the slope along y is not fitted: c is 0 and a, b are the
    # least-squares answer of z = a + b x alone (y is symmetric noise about 0 here).
    flat = fit_height_plane(pts, lateral=False)
    assert flat[2] == 0.0
    A = np.stack([np.ones_like(x), x], axis=1)
    np.testing.assert_allclose(flat[:2], np.linalg.lstsq(A, pts[:, 2], rcond=None)[0])
    np.testing.assert_allclose(flat[:2], [0.3, 0.1], atol=0.02)
