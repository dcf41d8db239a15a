import numpy as np
import pytest

from vstrong.costmap import (
    UNKNOWN_PGM,
    BevProjector,
    CostmapConfig,
    RollingCostmap,
    fill_nearest,
    load_map_server,
    load_npz,
    project_to_bev,
    resample_to_vehicle,
    save_map_server,
    save_npz,
    to_occupancy_grid,
    vehicle_grid,
)
from vstrong.geometry import GridSpec, make_se3, rotation_about_z, transform_points, unproject

from ._scene import T_vehicle_camera, camera_K, flat_ground_depth, ground_points_vehicle

W, H = 64, 48


def _naive_project(cost, depth, K, T_vc, grid, cfg):
    """Per-pixel loop reference for the vectorised projector."""
    pts = transform_points(T_vc, unproject(depth, K))
    sums, counts = {}, {}
    maxes = {}
    for r in range(depth.shape[0]):
        for c in range(depth.shape[1]):
            p = pts[r, c]
            if not np.all(np.isfinite(p)) or not np.isfinite(cost[r, c]):
                continue
            if not (cfg.min_height <= p[2] <= cfg.max_height):
                continue
            if p[0] ** 2 + p[1] ** 2 > cfg.max_range**2:
                continue
            rc, inside = grid.world_to_cell(p[:2])
            if not inside:
                continue
            key = tuple(rc)
            sums[key] = sums.get(key, 0.0) + cost[r, c]
            counts[key] = counts.get(key, 0) + 1
            maxes[key] = max(maxes.get(key, -1.0), cost[r, c])
    out = np.full(grid.shape, np.nan)
    cnt = np.zeros(grid.shape, dtype=int)
    for k, n in counts.items():
        out[k] = sums[k] / n if cfg.aggregation == "mean" else maxes[k]
        cnt[k] = n
    return out, cnt


def test_vehicle_grid_layout():
    g = vehicle_grid()
    assert g.shape == (200, 200) and g.resolution == 0.2
    assert g.extent == pytest.approx((-20, 20, -20, 20))
    g2 = vehicle_grid(CostmapConfig(extent_x=40, extent_y=20, forward_offset=15))
    assert g2.shape == (100, 200) and g2.extent == pytest.approx((-5, 35, -10, 10))
    with pytest.raises(ValueError):
        CostmapConfig(aggregation="median")  # type: ignore[arg-type]


@pytest.mark.parametrize("backend", ["numpy", "numba"])
@pytest.mark.parametrize("aggregation", ["mean", "max"])
def test_projection_matches_naive_loop(aggregation, backend):
    rng = np.random.default_rng(0)
    K, T = camera_K(W, H), T_vehicle_camera()
    depth = flat_ground_depth(K, T, W, H)
    depth[rng.random(depth.shape) < 0.1] = np.nan
    # Bumps so the height band matters, and a few NaN costs.
    depth *= 1 + 0.3 * rng.standard_normal(depth.shape) * (rng.random(depth.shape) < 0.1)
    cost = rng.random((H, W))
    cost[rng.random(cost.shape) < 0.05] = np.nan
    cfg = CostmapConfig(
        extent_x=30,
        extent_y=20,
        resolution=0.5,
        aggregation=aggregation,
        max_range=12.0,
        min_height=-0.5,
        max_height=0.5,
    )
    grid = vehicle_grid(cfg)
    got, cnt = BevProjector(K, T, grid, (W, H), config=cfg, backend=backend)(cost, depth)
    ref, ref_cnt = _naive_project(cost, depth, K, T, grid, cfg)
    assert cnt.sum() > 100
    one_shot = project_to_bev(cost, depth, K, T, grid, config=cfg)
    np.testing.assert_array_equal(one_shot[1], cnt)
    np.testing.assert_array_equal(cnt, ref_cnt)
    np.testing.assert_allclose(got, ref, rtol=1e-5, atol=1e-6, equal_nan=True)
    assert got.dtype == np.float32


def test_flat_ground_stripe_lands_in_expected_cells():
    # Cost 1 on the ground strip 6 m <= x < 8 m, 0 elsewhere: exactly the cells whose
    # x-range lies in [6, 8) get cost 1; no pixel of the strip lands elsewhere.
    K, T = camera_K(320, 240), T_vehicle_camera(pitch_down=0.25)
    depth = flat_ground_depth(K, T, 320, 240)
    p = ground_points_vehicle(K, T, depth)
    cost = ((p[..., 0] >= 6) & (p[..., 0] < 8)).astype(np.float32)
    cfg = CostmapConfig(extent_x=20, extent_y=10, resolution=0.5, forward_offset=10)
    grid = vehicle_grid(cfg)
    cm, cnt = project_to_bev(cost, depth, K, T, grid, config=cfg)
    centres_x = grid.cell_centres()[..., 0]
    known = cnt > 0
    inside = (centres_x > 6) & (centres_x < 8)
    assert known[inside].sum() > 20
    np.testing.assert_array_equal(cm[known & inside], 1.0)
    np.testing.assert_array_equal(cm[known & ~inside], 0.0)
    # Nothing lands behind the camera's first visible ground point.
    assert not known[centres_x < 0].any()


@pytest.mark.parametrize("aggregation", ["mean", "max"])
def test_numba_and_numpy_backends_are_identical(aggregation):
    rng = np.random.default_rng(7)
    K, T = camera_K(320, 240), T_vehicle_camera(pitch_down=0.15)
    depth = flat_ground_depth(K, T, 320, 240) * rng.uniform(0.7, 1.3, (240, 320))
    depth[rng.random(depth.shape) < 0.05] = np.nan
    cost = rng.random((240, 320)).astype(np.float32)
    cost[rng.random(cost.shape) < 0.02] = np.nan
    cfg = CostmapConfig(aggregation=aggregation, max_range=18.0)
    grid = vehicle_grid(cfg)
    a = BevProjector(K, T, grid, (320, 240), config=cfg, backend="numba")(cost, depth)
    b = BevProjector(K, T, grid, (320, 240), config=cfg, backend="numpy")(cost, depth)
    assert a[1].sum() > 1000
    np.testing.assert_array_equal(a[1], b[1])
    np.testing.assert_array_equal(a[0], b[0])  # NaN == NaN for assert_array_equal
    # Into a world grid through a vehicle pose (the fusion path).
    T_wv = make_se3(rotation_about_z(0.7), [3.0, -2.0, 0.1])
    world = GridSpec(origin=(-15.3, -22.1), resolution=0.25, shape=(160, 170))
    pa = BevProjector(K, T, grid, (320, 240), config=cfg, backend="numba")
    pb = BevProjector(K, T, grid, (320, 240), config=cfg, backend="numpy")
    a = pa.accumulate(cost, depth, T_grid_vehicle=T_wv, grid=world)
    b = pb.accumulate(cost, depth, T_grid_vehicle=T_wv, grid=world)
    assert a[1].sum() > 1000
    np.testing.assert_array_equal(a[1], b[1])
    np.testing.assert_array_equal(a[0], b[0])
    with pytest.raises(ValueError):
        BevProjector(K, T, grid, (320, 240), backend="cuda")  # type: ignore[arg-type]


def test_projector_with_distortion_matches_geometry_unproject():
    K, T = camera_K(W, H), T_vehicle_camera()
    dist = (-0.1, 0.01, 0.001, -0.001)
    rng = np.random.default_rng(1)
    depth = rng.uniform(2, 15, (H, W))
    cost = rng.random((H, W))
    cfg = CostmapConfig(resolution=0.5, min_height=-20, max_height=20)
    grid = vehicle_grid(cfg)
    got, cnt = BevProjector(K, T, grid, (W, H), dist, cfg)(cost, depth)
    pts = transform_points(T, unproject(depth, K, dist))
    rc, inside = grid.world_to_cell(pts[..., :2])
    ref_cnt = np.zeros(grid.shape, dtype=int)
    np.add.at(ref_cnt, (rc[inside][:, 0], rc[inside][:, 1]), 1)
    # float32 rays may move a point that sits on a cell edge: allow a handful.
    assert np.abs(cnt - ref_cnt).sum() <= 4
    assert cnt.sum() == ref_cnt.sum()
    assert np.isnan(got[cnt == 0]).all()


def test_fill_nearest():
    c = np.full((5, 7), np.nan, dtype=np.float32)
    c[0, 0] = 0.1
    c[4, 6] = 0.9
    f = fill_nearest(c)
    assert f[0, 1] == pytest.approx(0.1) and f[1, 1] == pytest.approx(0.1)
    assert f[4, 5] == pytest.approx(0.9) and f[3, 6] == pytest.approx(0.9)
    assert not np.isnan(f).any() and np.isnan(c[1, 1])  # input untouched
    # Naive reference: nearest known cell by brute force (no ties in this layout).
    known = np.argwhere(~np.isnan(c))
    for r in range(5):
        for col in range(7):
            d = ((known - [r, col]) ** 2).sum(1)
            if np.sort(d)[0] != np.sort(d)[1]:
                k = known[np.argmin(d)]
                assert f[r, col] == c[k[0], k[1]]
    limited = fill_nearest(c, max_distance_cells=1.5)
    assert limited[1, 1] == pytest.approx(0.1) and np.isnan(limited[2, 3])
    assert np.isnan(fill_nearest(np.full((3, 3), np.nan))).all()


def _world_cost(xy):
    # A smooth world-fixed cost field with a sharp-ish feature, in [0, 1].
    return 0.5 + 0.4 * np.sin(0.3 * xy[..., 0]) * np.cos(0.25 * xy[..., 1])


def _frame(K, T_vc, T_wv, w, h):
    depth = flat_ground_depth(K, T_vc, w, h)
    p_v = ground_points_vehicle(K, T_vc, depth)
    p_w = transform_points(T_wv, p_v)
    return _world_cost(p_w[..., :2]), depth


def test_rolling_costmap_two_moving_frames_agree_on_overlap():
    K, T_vc = camera_K(160, 120), T_vehicle_camera(pitch_down=0.35)
    cfg = CostmapConfig(extent_x=30, extent_y=30, resolution=0.5, max_range=14)
    proj = BevProjector(K, T_vc, vehicle_grid(cfg), (160, 120), config=cfg)
    T1 = make_se3(rotation_about_z(0.3), [10.0, -4.0, 0.0])
    T2 = make_se3(rotation_about_z(0.45), [12.3, -2.9, 0.0])  # moved ~2.5 m and turned
    c1, d1 = _frame(K, T_vc, T1, 160, 120)
    c2, d2 = _frame(K, T_vc, T2, 160, 120)

    single1, single2 = RollingCostmap(proj), RollingCostmap(proj)
    single1.update(c1, d1, T1)
    single2.update(c2, d2, T2)
    m1, g1 = single1.costmap()
    m2, g2 = single2.costmap()
    # Both windows lie on one world lattice: compare on the common cells.
    m2_on_g1 = resample_to_vehicle(m2, g2, np.eye(4), g1)
    both = ~np.isnan(m1) & ~np.isnan(m2_on_g1)
    assert both.sum() > 50
    # Cells are 0.5 m and the field's slope is < 0.12 / m: means agree within ~0.06.
    assert np.nanmax(np.abs(m1[both] - m2_on_g1[both])) < 0.06
    truth = _world_cost(g1.cell_centres())
    assert np.abs(m1[both] - truth[both]).max() < 0.06

    fused = RollingCostmap(proj)
    fused.update(c1, d1, T1)
    fused.update(c2, d2, T2)
    mf, gf = fused.costmap()
    assert gf == g2  # re-centred on the latest pose
    assert fused.frames == 2
    # More cells known than either frame alone; fused = pooled-pixel mean on overlap.
    assert (~np.isnan(mf)).sum() > max((~np.isnan(m1)).sum(), (~np.isnan(m2)).sum())
    w1 = resample_to_vehicle(single1.weights.astype(np.float32), g1, np.eye(4), gf)
    w2 = single2.weights
    m1_on_f = resample_to_vehicle(m1, g1, np.eye(4), gf)
    ov = (np.nan_to_num(w1) > 0) & (w2 > 0)
    with np.errstate(invalid="ignore"):
        pooled = (np.nan_to_num(m1_on_f) * np.nan_to_num(w1) + np.nan_to_num(m2) * w2) / (
            np.nan_to_num(w1) + w2
        )
    np.testing.assert_allclose(mf[ov], pooled[ov], atol=1e-5)


def test_rolling_costmap_shift_and_decay():
    K, T_vc = camera_K(W, H), T_vehicle_camera()
    cfg = CostmapConfig(extent_x=20, extent_y=20, resolution=1.0)
    proj = BevProjector(K, T_vc, vehicle_grid(cfg), (W, H), config=cfg)
    depth = flat_ground_depth(K, T_vc, W, H)
    roll = RollingCostmap(proj, decay=0.5)
    T0 = np.eye(4)
    roll.update(np.full((H, W), 0.2), depth, T0)
    roll.update(np.full((H, W), 1.0), depth, T0)
    m, _ = roll.costmap()
    w = roll.weights
    # Recency weighting: (0.5 * 0.2 * n + 1.0 * n) / (1.5 n) on every observed cell.
    np.testing.assert_allclose(m[w > 0], (0.1 + 1.0) / 1.5, rtol=1e-5)
    # Driving 5 m forward shifts the stored map by 5 cells in the world lattice.
    roll2 = RollingCostmap(proj)
    roll2.update(np.full((H, W), 0.3), depth, T0)
    a, ga = roll2.costmap()
    roll2.update(np.full((H, W), np.nan), depth, make_se3(np.eye(3), [5.0, 0, 0]))
    b, gb = roll2.costmap()
    assert gb.origin[0] == ga.origin[0] + 5
    np.testing.assert_array_equal(np.isnan(b[:, :-5]), np.isnan(a[:, 5:]))
    with pytest.raises(RuntimeError):
        RollingCostmap(proj).costmap()


def test_map_server_round_trip(tmp_path):
    grid = GridSpec(origin=(-3.2, 7.4), resolution=0.25, shape=(6, 9))
    rng = np.random.default_rng(2)
    c = rng.random(grid.shape).astype(np.float32)
    c[0, 0], c[5, 8], c[2, 3] = 0.0, 1.0, np.nan
    c[1, 1] = 50 / 255  # would quantise to 205, the unknown value
    pgm, yml = save_map_server(c, grid, tmp_path / "maps" / "cm")
    assert pgm.name == "cm.pgm" and yml.name == "cm.yaml"
    text = yml.read_text()
    assert "image: cm.pgm" in text and "negate: 0" in text and "origin: [-3.2, 7.4, 0.0]" in text
    raw = pgm.read_bytes()
    assert raw.startswith(b"P5\n")
    # Bottom-left image pixel is grid cell (0, 0): cost 0 -> white 255.
    data = raw[-54:]
    assert data[45] == 255 and data[8] == 0  # last row first col; first row last col
    back, g2 = load_map_server(yml)
    assert g2 == grid
    assert np.isnan(back[2, 3]) and np.isnan(back).sum() == 1
    # Graded costs (below the default lethal probability 0.5) come back within 1.5
    # levels; lethal ones are written black and read back as 1.
    graded = ~np.isnan(c) & (c < 0.5)
    assert np.abs(back[graded] - c[graded]).max() <= 1.5 / 255 + 1e-7
    assert (back[graded] < 0.5).all() and (back[c >= 0.5] == 1.0).all()
    assert back[0, 0] == 0.0 and back[5, 8] == 1.0
    assert "occupied_thresh: 0.5\n" in text and "free_thresh: 0.196\n" in text
    assert not list(tmp_path.glob("maps/.*tmp"))  # atomic writes leave no temp files
    occ = to_occupancy_grid(c)
    assert occ[2, 3] == -1 and occ[5, 8] == 100 and occ[0, 0] == 0
    assert UNKNOWN_PGM == 205


def test_npz_round_trip(tmp_path):
    grid = GridSpec(origin=(1.5, -2.0), resolution=0.2, shape=(4, 5))
    c = np.linspace(0, 1, 20, dtype=np.float32).reshape(4, 5)
    c[1, 2] = np.nan
    p = save_npz(c, grid, tmp_path / "cm.npz", counts=np.arange(20).reshape(4, 5))
    back, g2 = load_npz(p)
    assert g2 == grid
    np.testing.assert_array_equal(back, c)
    with np.load(p) as z:
        np.testing.assert_array_equal(z["counts"], np.arange(20).reshape(4, 5))
    assert (
        save_npz(c, grid, tmp_path / "b.npz").read_bytes()
        == save_npz(c, grid, tmp_path / "c.npz").read_bytes()
    )


def test_rolling_costmap_fuses_the_uncertainty_like_the_cost():
    K, T_vc = camera_K(W, H), T_vehicle_camera()
    cfg = CostmapConfig(extent_x=20, extent_y=20, resolution=1.0)
    proj = BevProjector(K, T_vc, vehicle_grid(cfg), (W, H), config=cfg)
    depth = flat_ground_depth(K, T_vc, W, H)
    rng = np.random.default_rng(0)
    roll = RollingCostmap(proj, decay=0.5)
    u1, u2 = rng.random((H, W)), rng.random((H, W))
    roll.update(np.full((H, W), 0.2), depth, np.eye(4), uncertainty=u1)
    roll.update(np.full((H, W), 0.4), depth, np.eye(4))  # a frame without uncertainty
    roll.update(np.full((H, W), 0.6), depth, np.eye(4), uncertainty=u2)
    # Per cell: the decayed pixel-weighted mean of the frames that had an uncertainty,
    # which is what projecting the cost arrays u1, u2 gives on their own.
    ref = RollingCostmap(proj, decay=0.5)
    ref.update(u1, depth, np.eye(4))
    ref.update(np.full((H, W), np.nan), depth, np.eye(4))
    ref.update(u2, depth, np.eye(4))
    want, _ = ref.costmap()
    got = roll.uncertainty()
    assert np.isfinite(got).sum() > 20
    np.testing.assert_allclose(got, want, rtol=1e-5, equal_nan=True)
    # never observed with an uncertainty: NaN, even where the cost is known
    plain = RollingCostmap(proj)
    plain.update(np.full((H, W), 0.3), depth, np.eye(4))
    assert np.isnan(plain.uncertainty()).all() and np.isfinite(plain.costmap()[0]).any()
