"""The driven-ground geometry (height above the future wheel plane, horizon) and the
proposals it bounds."""

from __future__ import annotations

import numpy as np
import pytest
from labels_scenes import BOX, PATH, SKY, Scene, straight_poses

from vstrong.geometry import make_se3, rotation_about_z
from vstrong.geometry.camera import pixel_rays
from vstrong.labels import ClassicalProposer, ProposerConfig
from vstrong.labels.ground import driven_ground_plane, ground_context
from vstrong.labels.proposers import bound_by_ground


def _poses(xyz: np.ndarray, yaw: np.ndarray | None = None) -> np.ndarray:
    yaw = np.zeros(len(xyz)) if yaw is None else yaw
    return make_se3(rotation_about_z(yaw), xyz)


def test_plane_through_a_rising_straight_path():
    x = np.linspace(0, 16, 50)
    T = _poses(np.stack([x, np.zeros_like(x), 0.3 + 0.04 * x], 1))
    # In the first pose's frame the path starts at z = 0 and rises 4 cm per metre; a
    # straight path says nothing about the lateral slope.
    np.testing.assert_allclose(driven_ground_plane(T), [0.0, 0.04, 0.0], atol=1e-9)


def test_plane_from_a_turning_path_and_from_the_first_pose_frame():
    rng = np.random.default_rng(0)
    x, y = rng.uniform(0, 10, 40), rng.uniform(-4, 4, 40)
    z = 0.1 + 0.02 * x - 0.03 * y
    T = _poses(np.stack([x, y, z], 1))
    T = np.concatenate([_poses(np.array([[0.0, 0.0, 0.1]])), T])
    np.testing.assert_allclose(driven_ground_plane(T), [0.0, 0.02, -0.03], atol=1e-9)
    # The same path seen from a first pose turned by 90 degrees: x and y swap roles.
    T_turned = T.copy()
    T_turned[0] = make_se3(rotation_about_z(np.pi / 2), [0.0, 0.0, 0.1])
    np.testing.assert_allclose(driven_ground_plane(T_turned), [0.0, -0.03, -0.02], atol=1e-9)


def test_short_or_missing_path_is_level_ground():
    T = _poses(np.array([[0.0, 0, 0], [1.0, 0, 0.5]]))
    np.testing.assert_array_equal(driven_ground_plane(T), np.zeros(3))
    np.testing.assert_array_equal(driven_ground_plane(T[:1]), np.zeros(3))
    with pytest.raises(ValueError):
        driven_ground_plane(np.eye(4))


def test_height_and_horizon_on_an_analytic_scene():
    scene = Scene(boxes=[(6.0, 7.0, 1.0, 3.0, 1.2)], pitch=0.1)
    _, T = straight_poses(60, speed=2.0)
    _rgb, depth, cls = scene.render(T[0])
    ctx = ground_context(depth, scene.camera, scene.T_vehicle_camera, T)
    on_ground = np.isin(cls, [PATH]) | (cls == 2)
    np.testing.assert_allclose(ctx.height[on_ground], 0.0, atol=1e-6)
    box_h = ctx.height[cls == BOX]
    assert box_h.min() > -1e-6 and 1.0 < box_h.max() <= 1.2 + 1e-6
    assert np.all(np.isnan(ctx.height[cls == SKY]))
    # Every ground pixel looks down onto the plane; every sky pixel looks above it.
    assert ctx.below_horizon[on_ground].all() and not ctx.below_horizon[cls == SKY].any()


def test_height_matches_a_per_pixel_reference():
    scene = Scene(
        width=40, height=30, cam_height=1.3, pitch=0.05, distortion=(0.02, -0.01, 0.001, 0.0)
    )
    x = np.linspace(0, 12, 30)
    T = _poses(np.stack([x, 0.1 * np.sin(x), 0.05 * x], 1))
    rng = np.random.default_rng(1)
    depth = rng.uniform(1, 20, (30, 40)).astype(np.float32)
    depth[rng.random((30, 40)) < 0.2] = np.nan
    ctx = ground_context(depth, scene.camera, scene.T_vehicle_camera, T)
    a, b, c = ctx.plane
    Tvc = scene.T_vehicle_camera
    for v in range(0, 30, 7):
        for u in range(0, 40, 9):
            ray = pixel_rays(np.array([u, v], float), scene.camera.K, scene.camera.distortion)
            if not np.isfinite(depth[v, u]):
                assert np.isnan(ctx.height[v, u])
                continue
            p = Tvc[:3, :3] @ (ray * depth[v, u]) + Tvc[:3, 3]
            h = (p[2] - a - b * p[0] - c * p[1]) / np.sqrt(1 + b * b + c * c)
            assert ctx.height[v, u] == pytest.approx(h, abs=1e-4)


def _camouflage_scene() -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, Scene]:
    """A path with a path-coloured box standing on it: colour alone cannot tell them
    apart, geometry can."""
    scene = Scene(width=160, height=120, boxes=[(7.0, 9.0, -1.0, 1.5, 1.5)], pitch=0.12)
    _, T = straight_poses(60, speed=2.0)
    rgb, depth, cls = scene.render(T[0])
    rgb[cls == BOX] = rgb[cls == PATH].mean(axis=0).astype(np.uint8)
    return rgb, depth, cls, T, scene


def test_ground_bounded_proposals_leave_out_what_stands_up():
    rgb, depth, cls, T, scene = _camouflage_scene()
    prior = np.zeros(cls.shape, bool)
    prior[95:, 60:100] = True
    prior &= cls == PATH
    pts = np.argwhere(prior)[:, ::-1].astype(float)[:8]
    ctx = ground_context(depth, scene.camera, scene.T_vehicle_camera, T)
    box = cls == BOX
    colour_only = ClassicalProposer(ProposerConfig(ground_bounded=False))
    masks, _ = colour_only.propose(rgb, pts, prior=prior)
    assert max(float((m & box).sum() / box.sum()) for m in masks) > 0.5
    bounded = ClassicalProposer(ProposerConfig())
    masks, _scores = bounded.propose(rgb, pts, prior=prior, ground=ctx)
    # What stands up by more than the obstacle height stays out (the box's bottom
    # 0.2 m is ground-like by that rule).
    up = box & (ctx.height > 0.3)
    assert len(masks) and max(float((m & up).sum() / up.sum()) for m in masks) < 0.05
    assert min(float((m & (cls == PATH)).sum()) for m in masks) > 2 * prior.sum()


def test_bound_by_ground_drops_masks_on_obstacles_and_cuts_the_sky():
    _rgb, depth, cls, T, scene = _camouflage_scene()
    ctx = ground_context(depth, scene.camera, scene.T_vehicle_camera, T)
    rows = np.any(cls == BOX, axis=1)
    box_and_path_beside = (cls == BOX) | ((cls == PATH) & rows[:, None])
    masks = np.stack([cls == PATH, box_and_path_beside, np.ones_like(cls, bool)])
    scores = np.array([1.0, 2.0, 3.0], np.float32)
    kept, kept_scores = bound_by_ground(masks, scores, ctx, ProposerConfig())
    # The whole image is mostly ground, so it survives but loses the sky; the box with
    # the path beside it is dropped.
    assert kept_scores.tolist() == [1.0, 3.0]
    assert not (kept[1] & (cls == SKY)).any() and (kept[0] == (cls == PATH)).all()


def test_footprint_pixels_put_the_plane_back_on_the_ground():
    # Poses 11 cm above the real ground (an estimated sensor height that is off): the
    # pose plane floats, the footprint pixels' depth does not.
    scene = Scene(pitch=0.1)
    _, T = straight_poses(60, speed=2.0)
    _, depth, cls = scene.render(T[0])
    floating = T.copy()
    floating[:, 2, 3] += 0.11
    T_vc = scene.T_vehicle_camera.copy()
    T_vc[2, 3] -= 0.11  # the camera is where it is; the vehicle origin is what moved up
    ground = np.isin(cls, [PATH, 2])
    off = ground_context(depth, scene.camera, T_vc, floating)
    np.testing.assert_allclose(off.height[ground], -0.11, atol=1e-6)
    footprint = np.zeros_like(ground)
    footprint[80:, 60:100] = True
    fixed = ground_context(depth, scene.camera, T_vc, floating, footprint=footprint & ground)
    np.testing.assert_allclose(fixed.height[ground], 0.0, atol=1e-6)
    # Too few footprint pixels with depth: the pose plane is kept.
    few = np.zeros_like(ground)
    few[100, 70:80] = True
    kept = ground_context(depth, scene.camera, T_vc, floating, footprint=few)
    np.testing.assert_allclose(kept.plane, off.plane)
