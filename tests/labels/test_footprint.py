"""Footprint projection, occlusion and fill: known answers and naive references."""

from __future__ import annotations

import numpy as np
import pytest
from labels_scenes import Scene, project_by_hand, straight_poses

from vstrong.labels import (
    BEHIND,
    OCCLUDED,
    OUTSIDE,
    VISIBLE,
    DepthShapeError,
    FootprintConfig,
    HorizonError,
    fill_trace_segments,
    footprint_labels,
    horizon_poses,
    occlusion_test,
    rasterize_triangles,
    segment_validity,
)
from vstrong.labels.footprint import surface_depth

CFG = FootprintConfig()


def _footprint(log, i=0, config=CFG, depth=None, ego=True):
    t = log.records[i].timestamp
    times, T = horizon_poses(log.pose_times, log.poses, t, config)
    d = log.load_depth(i) if depth is None else depth
    return footprint_labels(
        T,
        log.meta.T_vehicle_camera,
        log.meta.camera,
        log.meta.vehicle.track_width,
        d,
        log.ego_mask if ego else None,
        config,
        horizon_times=times,
    )


# ------------------------------------------------------------------------- horizon
def test_horizon_samples_start_at_interpolated_pose():
    t, T = straight_poses(50)
    times, H = horizon_poses(t, T, 0.35, FootprintConfig(horizon=5))
    np.testing.assert_allclose(times, [0.35, 0.4, 0.5, 0.6, 0.7, 0.8])
    np.testing.assert_allclose(H[:, 0, 3], 2.0 * times)
    times, _ = horizon_poses(t, T, 0.4, FootprintConfig(horizon=3))  # at a sample: not twice
    np.testing.assert_allclose(times, [0.4, 0.5, 0.6, 0.7])


def test_horizon_in_metres_and_seconds():
    t, T = straight_poses(200)  # 0.2 m per sample
    times, H = horizon_poses(t, T, 1.0, FootprintConfig(horizon=3.0, horizon_unit="metres"))
    assert H[-1, 0, 3] - H[0, 0, 3] == pytest.approx(3.0)
    times, _ = horizon_poses(t, T, 1.0, FootprintConfig(horizon=2.5, horizon_unit="seconds"))
    assert times[-1] == pytest.approx(3.5)


def test_horizon_shortens_at_log_end_and_at_pose_gaps():
    t, T = straight_poses(20)
    times, _ = horizon_poses(t, T, 1.5, CFG)
    assert times[-1] == pytest.approx(1.9) and len(times) == 5
    keep = (t < 1.0) | (t > 1.55)  # a 0.6 s dropout after t = 0.9
    t2, T2 = t[keep], T[keep]
    times, _ = horizon_poses(t2, T2, 0.5, FootprintConfig(max_pose_gap_s=0.5))
    assert times[-1] == pytest.approx(0.9)


def test_missing_frame_pose_is_a_clear_error():
    t, T = straight_poses(20)
    with pytest.raises(HorizonError, match="no pose at frame time"):
        horizon_poses(t, T, 5.0, CFG)
    keep = (t < 1.0) | (t > 1.55)
    with pytest.raises(HorizonError, match="gap"):
        horizon_poses(t[keep], T[keep], 1.2, FootprintConfig(max_pose_gap_s=0.5))


# ----------------------------------------------------------- known-answer: flat drive
def test_flat_straight_drive_gives_the_hand_computed_trapezoid(flat_log):
    scene = Scene(ego_rows=6)
    fp = _footprint(flat_log, ego=False)
    cam = scene.camera
    xs = 0.2 * np.arange(301)  # frame 0 at x = 0, next 300 samples 0.2 m apart
    half = scene.track_width / 2
    # Hand projection: a ground point at distance x and lateral y, level camera.
    with np.errstate(divide="ignore"):
        uL, vL = project_by_hand(scene, xs, half)
        uR, vR = project_by_hand(scene, xs, -half)

    def inside(u, v):
        return (u >= -0.5) & (u < cam.width - 0.5) & (v >= -0.5) & (v < cam.height - 0.5)

    both = inside(uL, vL) & inside(uR, vR) & (xs > CFG.min_depth_m)
    k0 = int(np.argmax(both))
    assert both[k0:].all()
    np.testing.assert_allclose(fp.traces.uv[0, 2:, 0], uL[2:], rtol=1e-5)
    v_near, v_far = vL[k0], vL[-1]
    slope = cam.fx * half / (cam.fy * scene.cam_height)  # du/dv of the trace lines
    r, c = np.mgrid[0 : cam.height, 0 : cam.width]
    expected = (
        (r >= v_far)
        & (r <= v_near)
        & (c >= cam.cx - slope * (r - cam.cy))
        & (c <= cam.cx + slope * (r - cam.cy))
    )
    assert expected.sum() > 300
    np.testing.assert_array_equal(fp.traj_mask, expected)
    # The ego mask is removed from the same trapezoid.
    fp_ego = _footprint(flat_log, ego=True)
    np.testing.assert_array_equal(fp_ego.traj_mask, expected & ~flat_log.ego_mask)
    assert (fp.traces.state[:, k0:] == VISIBLE).all()


def test_box_on_the_path_occludes_exactly_the_trace_behind_it(box_log):
    cfg = FootprintConfig(occlusion_abs_tol_m=0.05, occlusion_rel_tol=0.0)
    fp = _footprint(box_log, config=cfg)
    xs = 0.2 * np.arange(301)
    st = fp.traces.state
    in_view = (st == VISIBLE) | (st == OCCLUDED)
    behind_box = xs > 10.1
    for s in range(2):
        np.testing.assert_array_equal(st[s][in_view[s]] == OCCLUDED, behind_box[in_view[s]])
    assert in_view[:, behind_box].sum() > 100  # plenty of points were tested
    # The mask ends at the last segment before the box: no pixel on the box.
    last = int(np.nonzero(fp.seg_valid)[0].max())
    assert xs[last + 1] == pytest.approx(10.0)
    d = box_log.load_depth(0)
    assert not np.any(fp.traj_mask & (d < 11.2) & (d > 10.05) & (np.arange(120)[:, None] < 60))


def test_points_behind_the_camera_never_appear(tmp_path):
    from labels_scenes import write_log

    from vstrong.logs import Log

    scene = Scene()
    t, T = straight_poses(200, speed=-2.0)  # reversing: the whole horizon is behind
    log = Log.open(write_log(tmp_path / "rev", scene, t, T, [0.0]))
    fp = _footprint(log)
    assert (fp.traces.state[:, 2:] == BEHIND).all()
    assert np.isnan(fp.traces.uv[fp.traces.state == BEHIND]).all()
    assert not fp.traj_mask.any()
    # A naive projection without the depth test would have put them in the image.
    cam = scene.camera
    v_naive = cam.cy + cam.fy * scene.cam_height / (0.2 * np.arange(1, 200) * -1.0)
    assert np.any((v_naive > 0) & (v_naive < cam.height))


def test_trace_leaving_the_view_does_not_fill_across_the_gap(detour_log):
    fp = _footprint(detour_log)
    st = fp.traces.state
    seg = np.nonzero(fp.seg_valid)[0]
    runs = np.split(seg, np.nonzero(np.diff(seg) > 1)[0] + 1)
    assert len(runs) == 2, "the trace should leave the view and come back once"
    gap = np.arange(runs[0][-1] + 2, runs[1][0])
    assert (st[0, gap] == OUTSIDE).any()
    uv = fp.traces.uv
    near_top = np.nanmin(uv[:, runs[0][0] : runs[0][-1] + 2, 1])
    far_bottom = np.nanmax(uv[:, runs[1][0] : runs[1][-1] + 2, 1])
    band = slice(int(np.ceil(far_bottom)) + 1, int(np.floor(near_top)))
    assert band.stop - band.start >= 3
    assert not fp.traj_mask[band].any()  # nothing between the two visible pieces
    assert fp.traj_mask[int(near_top) + 1 :].any() and fp.traj_mask[: band.start].any()
    # A single polygon over all in-view points (no segments) would bridge the gap.
    import cv2

    vis = (st[0] == VISIBLE) & (st[1] == VISIBLE)
    poly = np.concatenate([uv[0, vis], uv[1, vis][::-1]])
    naive = np.zeros(fp.traj_mask.shape, dtype=np.uint8)
    cv2.fillPoly(naive, [np.round(poly).astype(np.int32)], 1)
    assert naive[band].any()


def test_wrong_depth_shape_is_a_clear_error(flat_log):
    with pytest.raises(DepthShapeError, match=r"depth map is \(60, 80\)"):
        _footprint(flat_log, depth=np.ones((60, 80), np.float32))


# --------------------------------------------------------------- naive references
def _naive_raster(tris, h, w):
    out = np.zeros((h, w), dtype=bool)
    for tri in tris:
        (x0, y0), (x1, y1), (x2, y2) = tri
        for r in range(h):
            for c in range(w):
                d0 = (x1 - x0) * (r - y0) - (y1 - y0) * (c - x0)
                d1 = (x2 - x1) * (r - y1) - (y2 - y1) * (c - x1)
                d2 = (x0 - x2) * (r - y2) - (y0 - y2) * (c - x2)
                if (d0 >= 0 and d1 >= 0 and d2 >= 0) or (d0 <= 0 and d1 <= 0 and d2 <= 0):
                    out[r, c] = True
    return out


def test_rasterize_triangles_matches_naive_point_in_triangle():
    rng = np.random.default_rng(3)
    tris = rng.uniform(-8, 40, size=(25, 3, 2))  # overlapping, some partly outside
    np.testing.assert_array_equal(rasterize_triangles(tris, 30, 36), _naive_raster(tris, 30, 36))
    assert not rasterize_triangles(np.zeros((0, 3, 2)), 5, 5).any()


def test_overlapping_segments_union_instead_of_cancelling():
    # Two segments that overlap completely (a trace folding back): even-odd fill would
    # cancel them; the union keeps them.
    uv = np.array([[[2.0, 2.0], [12.0, 2.0], [2.0, 2.0]], [[2.0, 12.0], [12.0, 12.0], [2.0, 12.0]]])
    m = fill_trace_segments(uv, np.array([True, True]), 16, 16)
    assert m[7, 7] and m.sum() == 11 * 11


def test_segment_validity_needs_all_four_points():
    vis = np.array([[1, 1, 1, 0, 1, 1], [1, 1, 1, 1, 1, 0]], dtype=bool)
    np.testing.assert_array_equal(segment_validity(vis), [True, True, False, False, False])


def test_occlusion_test_matches_naive_loop():
    rng = np.random.default_rng(1)
    depth = rng.uniform(1, 20, (24, 32)).astype(np.float32)
    depth[rng.random((24, 32)) < 0.2] = np.nan
    uv = rng.uniform(-0.5, [31.4, 23.4], (400, 2))
    z = rng.uniform(0.5, 25, 400)
    for rule in ("visible", "occluded"):
        cfg = FootprintConfig(occlusion_abs_tol_m=0.3, occlusion_rel_tol=0.05, unknown_depth=rule)
        got = occlusion_test(uv, z, depth, cfg)
        for k in range(len(z)):
            c0, r0 = int(np.floor(uv[k, 0])), int(np.floor(uv[k, 1]))
            ds = [
                depth[min(max(r, 0), 23), min(max(c, 0), 31)]
                for r in (r0, r0 + 1)
                for c in (c0, c0 + 1)
            ]
            ds = [d for d in ds if np.isfinite(d) and d > 0]
            if not ds:
                assert got[k] == (rule == "occluded")
                continue
            d = max(ds)
            assert got[k] == (z[k] > d + max(0.3, 0.05 * d))
    assert np.isnan(surface_depth(np.array([[0.0, 0.0]]), np.full((2, 2), np.nan))).all()


def test_distorted_camera_projects_traces_with_the_lens_model(tmp_path):
    from labels_scenes import write_log

    from vstrong.geometry import project, se3_inverse, transform_points, wheel_contact_points
    from vstrong.logs import Log

    scene = Scene(distortion=(-0.2, 0.05, 0.001, -0.001, 0.0), pitch=0.1)
    t, T = straight_poses(400)
    log = Log.open(write_log(tmp_path / "dist", scene, t, T, [0.0]))
    fp = _footprint(log)
    _, H = horizon_poses(log.pose_times, log.poses, 0.0, CFG)
    left, _ = wheel_contact_points(H, scene.track_width)
    p = transform_points(se3_inverse(H[0] @ scene.T_vehicle_camera), left)
    cam = scene.camera
    uv, valid = project(p, cam.K, cam.size, cam.distortion)
    vis = fp.traces.state[0] == VISIBLE
    assert vis.sum() > 100 and (valid[vis]).all()
    np.testing.assert_allclose(fp.traces.uv[0, vis], uv[vis], atol=1e-3)
    assert fp.traj_mask.sum() > 200
    # On the exact rendered depth of a distorted camera nothing on flat ground is occluded.
    assert not (fp.traces.state == OCCLUDED).any()
