"""Geometric truth: the local ground surface, its kernels against naive references, and
the labels on analytic scenes (slope, ditch, occlusion) and on the simulator."""

from __future__ import annotations

import math

import numpy as np
import pytest
from labels_scenes import Scene

from vstrong.geometry import make_se3, se3_inverse, transform_points
from vstrong.labels import (
    GROUND,
    IGNORED,
    OBSTACLE,
    GeometricTruthConfig,
    frame_geometric_truth,
    geometric_truth,
    local_ground_surface,
    slope_envelope,
    truth_agreement,
)
from vstrong.labels.errors import FrameIndexError
from vstrong.labels.geometric import (
    cell_percentiles,
    cell_planes,
    local_plane_fill,
    pose_anchors,
    step_components,
    vehicle_body,
)
from vstrong.logs import Log, VehicleGeometry
from vstrong.logs.rellis3d import scan_depth
from vstrong.utils.errors import ConfigError

CFG = GeometricTruthConfig()
VEHICLE = VehicleGeometry(track_width=1.2, wheelbase=1.0, length=1.4, width=1.0, rear_overhang=0.4)
SLOPE_15 = math.tan(math.radians(15.0))
WALL_30 = math.tan(math.radians(30.0))

# -- analytic scenes: a height field and boxes, ray cast from the camera ----------------


def straight_path(f, length: float = 20.0, step: float = 0.25) -> np.ndarray:
    """(M, 4, 4) level poses along x at y = 0 on the ground z = f(x, y)."""
    x = np.arange(0.0, length, step)
    z = f(x, np.zeros_like(x))
    return make_se3(np.broadcast_to(np.eye(3), (len(x), 3, 3)), np.stack([x, 0 * x, z], 1))


def box_hits(o: np.ndarray, d: np.ndarray, box: tuple[float, ...]) -> np.ndarray:
    """Ray parameter of the entry into an axis-aligned box (x0, x1, y0, y1, z0, z1)."""
    lo, hi = np.array(box[0::2]), np.array(box[1::2])
    with np.errstate(divide="ignore", invalid="ignore"):
        t0, t1 = (lo - o) / d, (hi - o) / d
    tmin = np.nanmax(np.minimum(t0, t1), axis=-1)
    tmax = np.nanmin(np.maximum(t0, t1), axis=-1)
    return np.where((tmax >= tmin) & (tmin > 0), tmin, np.inf)


def cast(scene: Scene, f, boxes=(), far: float = 45.0) -> tuple[np.ndarray, np.ndarray]:
    """Depth (H, W) of the height field z = f(x, y) and the boxes seen from the vehicle
    origin, and (H, W) class: 0 ground, k the k-th box, -1 nothing within ``far``."""
    cam = scene.camera
    from vstrong.geometry import pixel_grid, pixel_rays

    T = scene.T_vehicle_camera
    d = pixel_rays(pixel_grid(cam.width, cam.height), cam.K) @ T[:3, :3].T
    o = T[:3, 3]
    # March the camera depth s in 5 cm steps to the first point below the ground, then
    # bisect: exact to well under a millimetre for these smooth fields.
    s_hit = np.full(d.shape[:2], np.inf)
    for s in np.arange(0.35, far, 0.05):
        p = o + s * d
        below = (p[..., 2] < f(p[..., 0], p[..., 1])) & ~np.isfinite(s_hit)
        s_hit[below] = s
        if np.isfinite(s_hit).all():
            break
    lo = np.where(np.isfinite(s_hit), s_hit - 0.05, np.nan)
    hi = s_hit.copy()
    for _ in range(30):
        mid = 0.5 * (lo + hi)
        p = o + mid[..., None] * d
        under = p[..., 2] < f(p[..., 0], p[..., 1])
        hi = np.where(under, mid, hi)
        lo = np.where(under, lo, mid)
    s_ground = hi
    cls = np.where(np.isfinite(s_ground), 0, -1)
    depth = s_ground.copy()
    for k, box in enumerate(boxes, start=1):
        sb = box_hits(o, d, box)
        hit = sb < depth
        depth[hit], cls[hit] = sb[hit], k
    return np.where(np.isfinite(depth), depth, np.nan), cls


def true_heights(scene: Scene, depth: np.ndarray, f) -> np.ndarray:
    from vstrong.labels.geometric import vehicle_points

    _, p = vehicle_points(depth, scene.camera, scene.T_vehicle_camera)
    return p[..., 2] - f(p[..., 0], p[..., 1])


SCENE = Scene(width=160, height=120, fx=100.0, fy=100.0, cam_height=1.3, pitch=0.2)


def _check_ground_and_box(f, box: tuple[float, ...], tol: float) -> None:
    depth, cls = cast(SCENE, f, [box])
    truth = geometric_truth(
        depth, SCENE.camera, SCENE.T_vehicle_camera, straight_path(f), CFG, vehicle=VEHICLE
    )
    h_true = true_heights(SCENE, depth, f)
    from vstrong.labels.geometric import vehicle_points

    _, p = vehicle_points(depth, SCENE.camera, SCENE.T_vehicle_camera)
    r = np.hypot(p[..., 0], p[..., 1])
    in_range = r <= CFG.max_range_m
    body = vehicle_body(p, VEHICLE)  # on the slope the camera sees ground by the bonnet
    ground = (cls == 0) & (r <= CFG.max_ground_range_m) & ~body
    assert ground.sum() > 5000
    # Known heights: every ground pixel within tol of the true ground, all labelled ground.
    err = np.abs(truth.height[ground] - h_true[ground])
    assert np.nanmax(err) < tol, np.nanmax(err)
    assert (truth.label[ground] == GROUND).all()
    # The box: what stands clearly above the ground is an obstacle, and its heights are
    # the true ones to within a decimetre.
    tall = (cls == 1) & (h_true >= CFG.obstacle_height + 0.05)
    assert tall.sum() > 50
    assert (truth.label[tall] == OBSTACLE).all()
    assert np.nanmax(np.abs(truth.height[cls == 1] - h_true[cls == 1])) < 0.1
    # Nothing past the range, without depth or on the vehicle itself is judged, and no
    # ground past the ground range.
    assert (truth.label[~in_range | np.isnan(depth) | body] == IGNORED).all()
    far_ground = (cls == 0) & in_range & ~body & (r > CFG.max_ground_range_m)
    assert far_ground.any() and (truth.label[far_ground] != GROUND).all()


def test_slope_of_15_degrees_is_ground_and_a_box_on_it_an_obstacle():
    # A plane rising 15 deg towards 30 deg left of straight ahead, through the vehicle.
    az = math.radians(30.0)

    def f(x, y):
        return SLOPE_15 * (np.cos(az) * x + np.sin(az) * y)

    z0 = f(9.5, 1.0)
    # A plane is exact: each cell's ground is a plane.
    _check_ground_and_box(f, (9.0, 10.0, 0.5, 1.5, z0 - 1.0, z0 + 0.8), tol=0.03)


def ditch(x, y):
    """A ditch beside the path: 1 m deep, 3 m wide at the bottom (y -6 .. -3), walls of
    30 deg up to y = -1.27 and -7.73."""
    half_top = 1.5 + 1.0 / WALL_30
    return -np.clip((half_top - np.abs(y + 4.5)) * WALL_30, 0.0, 1.0)


def test_ditch_with_30_degree_walls_is_ground_and_a_box_in_it_an_obstacle():
    # Cells across the ditch's edges hold a kink their one plane cannot follow: about an
    # eighth of a cell times the change of slope, plus the low percentile's offset.
    _check_ground_and_box(ditch, (8.0, 9.0, -5.0, -4.0, -1.5, -0.2), tol=0.08)


def test_surface_follows_the_ditch_without_poses_or_images():
    # Points straight on the ditch's surface, a dense 10 cm lattice.
    x, y = np.meshgrid(np.arange(2.0, 20.0, 0.1), np.arange(-9.0, 3.0, 0.1))
    pts = np.stack([x.ravel(), y.ravel(), ditch(x, y).ravel()], 1)
    surf = local_ground_surface(pts, None, CFG)
    assert surf.support[np.isfinite(surf.heights)].mean() > 0.99
    q = np.stack([np.full(50, 10.3), np.linspace(-8.5, 2.5, 50)], 1)
    np.testing.assert_allclose(surf.height_at(q), ditch(q[:, 0], q[:, 1]), atol=0.05)


def test_flat_top_reached_only_over_a_face_is_not_ground():
    # Ground points around a 2 x 2 m block 0.6 m high whose flat top is seen from above:
    # the slope envelope would allow 0.6 m over two cells, the face does not.
    x, y = np.meshgrid(np.arange(2.0, 12.0, 0.1), np.arange(-4.0, 4.0, 0.1))
    top = (x >= 6) & (x < 8) & (y >= -1) & (y < 1)
    pts = np.stack([x.ravel(), y.ravel(), np.where(top, 0.6, 0.0).ravel()], 1)
    surf = local_ground_surface(pts, None, CFG)
    g = surf.height_at(pts[:, :2])
    assert np.nanmax(np.abs(g[~top.ravel()])) < 0.02
    assert np.nanmax(g[top.ravel()]) < 0.1  # the ground under the block: filled in
    r, c = np.floor((np.array([7.0, 0.0]) - surf.origin)[::-1] / surf.cell_m).astype(int)
    assert not surf.support[r, c]


# -- occlusion with a LiDAR projected into the camera ----------------------------------


POST = (5.85, 6.15, 0.85, 1.15, -1.0, 1.6)
WALL = (12.0, 12.5, -20.0, 20.0, -1.0, 3.0)


def lidar_scene(origin: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Returns (N, 3) and the object hit (0 ground, 1 post, 2 wall) of a 90-ring LiDAR
    at ``origin`` over flat ground with a post (a 0.3 m square, 1.6 m high, at x = 6)
    in front of a wall at x = 12."""
    el = np.radians(np.linspace(-20.0, 10.0, 90))
    az = np.radians(np.arange(-60.0, 60.0, 0.15))
    E, A = np.meshgrid(el, az, indexing="ij")
    d = np.stack([np.cos(E) * np.cos(A), np.cos(E) * np.sin(A), np.sin(E)], -1).reshape(-1, 3)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = [
            np.where(d[:, 2] < 0, -origin[2] / d[:, 2], np.inf),
            box_hits(origin, d, POST),
            box_hits(origin, d, WALL),
        ]
    t = np.stack(t)
    which = np.argmin(t, axis=0)
    tt = t[which, np.arange(len(d))]
    ok = np.isfinite(tt)
    return origin + tt[ok, None] * d[ok], which[ok]


def test_post_in_front_of_a_wall_nearest_return_wins():
    from vstrong.geometry.camera import project
    from vstrong.labels.geometric import vehicle_points

    scene = Scene(width=160, height=120, fx=100.0, fy=100.0, cam_height=1.2, pitch=0.1)
    # The LiDAR sits 0.4 m above and 0.3 m beside the camera: it sees the wall where the
    # camera sees the post, and those returns project onto the post's pixels too.
    pts, which = lidar_scene(np.array([0.0, -0.3, 1.6]))
    pc = transform_points(se3_inverse(scene.T_vehicle_camera), pts)
    depth = scan_depth(pc, scene.camera, fill_radius_px=1.5)

    def flat(x, y):
        return np.zeros_like(x)

    exact, cls = cast(scene, flat, [POST, WALL])  # cls 1: post, 2: wall
    uv, ok = project(pc[which == 2], scene.camera.K, scene.camera.size)
    rc = np.floor(uv[ok] + 0.5).astype(int)
    assert (cls[rc[:, 1], rc[:, 0]] == 1).sum() > 10  # wall returns behind the post
    post = (cls == 1) & np.isfinite(depth)
    assert post.sum() > 30
    # Every post pixel with a depth has the post's depth, not the wall's 6 m behind it.
    assert np.abs(depth[post] - exact[post]).max() < 0.1
    truth = geometric_truth(
        depth, scene.camera, scene.T_vehicle_camera, straight_path(flat), CFG, vehicle=VEHICLE
    )
    _, p = vehicle_points(exact, scene.camera, scene.T_vehicle_camera)
    assert (truth.label[post & (p[..., 2] >= 0.45)] == OBSTACLE).all()
    ground = (cls == 0) & np.isfinite(depth)
    assert (truth.label[ground] == GROUND).mean() > 0.99
    wall = (cls == 2) & np.isfinite(depth) & (p[..., 2] >= 0.45)
    assert (truth.label[wall] == OBSTACLE).all()


# -- the simulator ----------------------------------------------------------------------


@pytest.mark.slow  # the shared synthetic log costs a few seconds when not yet built
def test_agrees_with_the_simulators_labels(tiny_forest_log):
    log = Log.open(tiny_forest_log)
    total = None
    for i in range(len(log)):
        truth = frame_geometric_truth(log, i)
        assert (truth.label[log.ego_mask] == IGNORED).all()
        a = truth_agreement(truth.label, log.meta.ontology.traversability(log.load_label(i)))
        total = a if total is None else total + a
    assert total.ground_precision >= 0.95, total
    assert total.obstacle_precision >= 0.95, total
    assert total.obstacle > 0.1 * total.judged and total.ground > 0.3 * total.judged
    assert total.ignored_share < 0.5, total
    with pytest.raises(FrameIndexError):
        frame_geometric_truth(log, len(log))


def test_truth_without_poses_or_depth():
    def flat(x, y):
        return np.zeros_like(x)

    depth, cls = cast(SCENE, flat)
    # Without poses the vehicle origin anchors the ground.
    truth = geometric_truth(depth, SCENE.camera, SCENE.T_vehicle_camera, None)
    from vstrong.labels.geometric import vehicle_points

    _, p = vehicle_points(depth, SCENE.camera, SCENE.T_vehicle_camera)
    r = np.hypot(p[..., 0], p[..., 1])
    assert (truth.label[(cls == 0) & (r <= CFG.max_ground_range_m)] == GROUND).all()
    assert (truth.label[(r > CFG.max_ground_range_m) | np.isnan(r)] == IGNORED).all()
    # A track width alone places the wheel anchors (no vehicle body to leave out).
    with_path = geometric_truth(
        depth, SCENE.camera, SCENE.T_vehicle_camera, straight_path(flat), track_width=1.2
    )
    assert (with_path.label[(cls == 0) & (r <= CFG.max_ground_range_m)] == GROUND).all()
    empty = geometric_truth(np.full((120, 160), np.nan), SCENE.camera, SCENE.T_vehicle_camera, None)
    assert (empty.label == IGNORED).all() and np.isnan(empty.height).all()


def test_pose_anchors_are_wheels_in_the_first_pose_frame():
    T = straight_path(lambda x, y: 0.1 * x, length=2.0, step=1.0)
    T[:, 0, 3] += 5.0  # the same path elsewhere in the world
    a = pose_anchors(T, track_width=2.0)
    np.testing.assert_allclose(a[:2], [[0, 0, 0], [1, 0, 0.1]], atol=1e-12)
    np.testing.assert_allclose(a[2:4], [[0, 1, 0], [1, 1, 0.1]], atol=1e-12)
    np.testing.assert_allclose(a[4:], [[0, -1, 0], [1, -1, 0.1]], atol=1e-12)


# -- kernels against naive references --------------------------------------------------


def naive_envelope(values: np.ndarray, rise: float) -> np.ndarray:
    R, C = values.shape
    e = np.where(np.isfinite(values), values, np.inf)
    changed = True
    while changed:
        changed = False
        for r in range(R):
            for c in range(C):
                for dr in (-1, 0, 1):
                    for dc in (-1, 0, 1):
                        rr, cc = r + dr, c + dc
                        if (dr or dc) and 0 <= rr < R and 0 <= cc < C:
                            v = e[rr, cc] + rise * math.hypot(dr, dc)
                            if v < e[r, c] - 1e-12:
                                e[r, c] = v
                                changed = True
    return np.where(np.isfinite(e), e, np.nan)


def test_slope_envelope_matches_the_naive_relaxation():
    rng = np.random.default_rng(0)
    for shape, rise in (((9, 13), 0.35), ((1, 7), 0.1), ((6, 6), 0.0)):
        v = rng.normal(0, 1, shape)
        v[rng.random(shape) < 0.6] = np.nan
        np.testing.assert_allclose(slope_envelope(v, rise), naive_envelope(v, rise), atol=1e-12)
    assert np.isnan(slope_envelope(np.full((3, 4), np.nan), 0.3)).all()


def test_cell_percentiles_and_planes_match_per_cell_loops():
    rng = np.random.default_rng(1)
    n, cells = 400, rng.integers(0, 30, 400)
    cells[cells == 7] = 8  # an empty cell
    z = rng.normal(0, 1, n)
    low, high = cell_percentiles(cells, z, 30, (5.0, 90.0))
    off = rng.uniform(-0.25, 0.25, (n, 2))
    coef = cell_planes(cells, off, z, 30, ridge=0.01)
    for k in range(30):
        v = np.sort(z[cells == k])
        if len(v) == 0:
            assert np.isnan(low[k]) and np.isnan(high[k]) and (coef[k] == 0).all()
            continue
        assert low[k] == v[math.floor(0.05 * (len(v) - 1))]
        assert high[k] == v[math.floor(0.90 * (len(v) - 1))]
        m = cells == k
        A = np.concatenate([np.stack([np.ones(m.sum()), off[m, 0], off[m, 1]], 1)])
        reg = math.sqrt(0.01 * m.sum()) * np.array([[0, 1.0, 0], [0, 0, 1.0]])
        sol = np.linalg.lstsq(np.concatenate([A, reg]), np.concatenate([z[m], [0, 0]]))[0]
        np.testing.assert_allclose(coef[k], sol, atol=1e-9)


def naive_plane_fill(
    support: np.ndarray, values: np.ndarray, sigma: float, radius: float
) -> np.ndarray:
    from vstrong.labels.geometric import FILL_PLANE_RIDGE

    R, C = support.shape
    k = int(radius + 0.5)
    out = np.full((R, C, 3), np.nan)
    for r in range(R):
        for c in range(C):
            rows, w = [], []
            for rr in range(max(0, r - k), min(R, r + k + 1)):
                for cc in range(max(0, c - k), min(C, c + k + 1)):
                    if support[rr, cc]:
                        rows.append((rr - r, cc - c, values[rr, cc]))
                        w.append(math.exp(-((rr - r) ** 2 + (cc - c) ** 2) / (2 * sigma**2)))
            if not rows:
                continue
            a = np.array(rows)
            sw = np.sqrt(np.array(w))
            X = np.stack([np.ones(len(a)), a[:, 0], a[:, 1]], 1) * sw[:, None]
            reg = math.sqrt(FILL_PLANE_RIDGE * sum(w)) * np.array([[0, 1.0, 0], [0, 0, 1.0]])
            sol = np.linalg.lstsq(np.concatenate([X, reg]), np.concatenate([a[:, 2] * sw, [0, 0]]))
            out[r, c] = sol[0]
    return out


def test_plane_fill_matches_a_per_cell_weighted_fit():
    rng = np.random.default_rng(2)
    support = rng.random((11, 14)) < 0.3
    support[:, 10:] = False  # a region out of reach of the small radius
    values = 0.2 * np.arange(14)[None, :] + rng.normal(0, 0.05, (11, 14))
    for sigma, radius in ((1.0, 2.0), (2.0, 3.4)):
        got = local_plane_fill(support, values, sigma, radius)
        want = naive_plane_fill(support, values, sigma, radius)
        np.testing.assert_allclose(got, want, atol=1e-9)
    # A plane is continued exactly where the support spans it.
    ii, jj = np.mgrid[0:11, 0:14]
    plane = 0.5 + 0.1 * ii - 0.3 * jj
    got = local_plane_fill(np.ones((11, 14), bool), plane, 1.5, 3.0)
    np.testing.assert_allclose(got[3:-3, 3:-3, 0], plane[3:-3, 3:-3], atol=1e-9)
    # Its slope is damped by the ridge, the same share along both axes.
    slope = got[3:-3, 3:-3, 1:] / np.array([0.1, -0.3])
    assert slope.min() > 0.5 and np.ptp(slope) < 1e-9


def test_step_components_match_a_flood_fill():
    rng = np.random.default_rng(3)
    v = np.round(rng.normal(0, 0.3, (10, 12)), 2)
    v[rng.random(v.shape) < 0.2] = np.nan
    rise, tol = 0.2, 0.05
    n, comp = step_components(v, rise, tol)
    R, C = v.shape
    seen = -np.ones((R, C), int)
    k = 0
    for r0 in range(R):
        for c0 in range(C):
            if seen[r0, c0] >= 0:
                continue
            stack, seen[r0, c0] = [(r0, c0)], k
            while stack:
                r, c = stack.pop()
                for dr in (-1, 0, 1):
                    for dc in (-1, 0, 1):
                        rr, cc = r + dr, c + dc
                        if not (0 <= rr < R and 0 <= cc < C) or seen[rr, cc] >= 0:
                            continue
                        limit = rise * math.hypot(dr, dc) + tol
                        if abs(v[r, c] - v[rr, cc]) <= limit:  # False for NaN
                            seen[rr, cc] = k
                            stack.append((rr, cc))
            k += 1
    assert n == k
    # The same partition: ids map one to one.
    pairs = set(zip(comp.ravel().tolist(), seen.ravel().tolist(), strict=True))
    assert len(pairs) == k


# -- configuration ----------------------------------------------------------------------


@pytest.mark.parametrize(
    ("change", "needle"),
    [
        ({"cell_m": 0.0}, "geometric.cell_m must be > 0"),
        ({"ground_tol": -0.1}, "geometric.ground_tol must be >= 0"),
        ({"obstacle_height": 0.05}, "geometric.obstacle_height must be greater than"),
        ({"max_slope": float("nan")}, "geometric.max_slope must be a finite number"),
        ({"min_points": 0}, "geometric.min_points must be an integer >= 1"),
        ({"percentile": 95.0}, "geometric.percentile must be in [0, 90)"),
        ({"max_range_m": "far"}, "geometric.max_range_m must be a finite number"),
        ({"ignore_above_horizon": 1}, "geometric.ignore_above_horizon must be true or false"),
    ],
)
def test_bad_config_is_one_line_naming_the_field(change, needle):
    bad = GeometricTruthConfig(**change)
    with pytest.raises(ConfigError) as e:
        bad.validate()
    assert needle in str(e.value) and "\n" not in str(e.value)
    with pytest.raises(ConfigError):
        geometric_truth(np.ones((4, 4)), SCENE.camera, np.eye(4), None, bad)
    GeometricTruthConfig().validate()
