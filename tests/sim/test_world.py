"""The world generator's fast helpers give the bits of the straightforward numpy code they
replaced (kept here as the reference), so a seed still makes the same world."""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from types import SimpleNamespace

import numpy as np
import pytest

from vstrong.geometry import GridSpec
from vstrong.sim import world
from vstrong.sim.biome import LightingSpec
from vstrong.sim.world import Terrain


def _frustum_reference(p0, p1, r0, r1, sides=8, cap=False, rot=0.0):
    axis = p1 - p0
    axis = axis / np.linalg.norm(axis)
    ref = np.array([0.0, 0.0, 1.0]) if abs(axis[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    e1 = np.cross(axis, ref)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(axis, e1)
    ang = rot + np.arange(sides) * 2 * np.pi / sides
    ring = np.cos(ang)[:, None] * e1 + np.sin(ang)[:, None] * e2
    a, b = p0 + r0 * ring, p1 + r1 * ring
    a2, b2 = np.roll(a, -1, 0), np.roll(b, -1, 0)
    tris = [np.stack([a, a2, b2], 1), np.stack([a, b2, b], 1)]
    if cap:
        tris.append(np.stack([np.repeat(p1[None], sides, 0), b, b2], 1))
        tris.append(np.stack([np.repeat(p0[None], sides, 0), a2, a], 1))
    return np.concatenate(tris)


def _blob_reference(rng, centre, radii, bumpiness, spikes=0.0):
    v, f = world._icosphere()
    r = np.ones(len(v))
    for _ in range(4):
        d = rng.standard_normal(3)
        d /= np.linalg.norm(d)
        r += bumpiness * 0.5 * np.sin(rng.uniform(1.5, 4.0) * (v @ d) + rng.uniform(0, 6.3))
    if spikes:
        r[12::2] *= 1 + spikes
    p = centre + v * r[:, None] * radii
    return p[f]


def test_frustum_and_blob_are_the_reference_bits():
    rng = np.random.default_rng(0)
    for i in range(300):
        p0 = rng.normal(0, 50, 3)
        p1 = p0 + rng.normal(0, 3, 3) * (1.0 if i % 3 else np.array([0.01, 0.01, 1.0]))
        r0, r1 = rng.uniform(0.05, 2, 2)
        args = (p0, p1, r0, r1, int(rng.integers(3, 12)), bool(i % 2), float(rng.uniform(0, 7)))
        assert world._frustum(*args).tobytes() == _frustum_reference(*args).tobytes()
    for seed in range(100):
        centre, radii = rng.normal(0, 50, 3), rng.uniform(0.1, 4, 3)
        bump, spikes = float(rng.uniform(0, 0.6)), float(rng.choice([0.0, 0.9]))
        a = world._blob(np.random.default_rng(seed), centre, radii, bump, spikes)
        b = _blob_reference(np.random.default_rng(seed), centre, radii, bump, spikes)
        assert a.tobytes() == b.tobytes()


def _disc_cells_reference(grid, xy, radius):
    res = grid.resolution
    c0 = max(int(np.floor((xy[0] - radius - grid.origin[0]) / res)), 0)
    c1 = min(int(np.ceil((xy[0] + radius - grid.origin[0]) / res)) + 1, grid.shape[1])
    r0 = max(int(np.floor((xy[1] - radius - grid.origin[1]) / res)), 0)
    r1 = min(int(np.ceil((xy[1] + radius - grid.origin[1]) / res)) + 1, grid.shape[0])
    xs = grid.origin[0] + (np.arange(c0, max(c1, c0)) + 0.5) * res
    ys = grid.origin[1] + (np.arange(r0, max(r1, r0)) + 0.5) * res
    d = np.hypot(xs[None, :] - xy[0], ys[:, None] - xy[1])
    return slice(r0, max(r1, r0)), slice(c0, max(c1, c0)), d


@pytest.fixture
def scene():
    """A 0.25 m grid and objects inside, across its border and outside it."""
    rng = np.random.default_rng(1)
    grid = GridSpec((-4.1, 3.3), 0.25, (90, 120))
    n = 60
    centre = np.column_stack(
        [rng.uniform(-10, 30, n), rng.uniform(-3, 30, n), rng.uniform(-1, 1, n)]
    )
    top = centre[:, 2] + rng.uniform(0.3, 6, n)
    sphere = np.column_stack(
        [centre[:, :2] + rng.normal(0, 0.5, (n, 2)), top, rng.uniform(0.2, 4, n)]
    )
    objects = SimpleNamespace(
        centre=centre,
        sphere=sphere,
        footprint=rng.uniform(0.1, 2.5, n),
        footprint_class=rng.integers(10, 16, n).astype(np.int32),
    )
    return grid, objects


def test_disc_cells_are_the_reference_windows(scene):
    grid, objects = scene
    radius = objects.footprint * 1.7
    cell, disc, d = world._disc_cells(grid, objects.centre[:, :2], radius)
    for k in range(len(radius)):
        rs, cs, dk = _disc_cells_reference(grid, objects.centre[k, :2], radius[k])
        rows, cols = np.meshgrid(np.arange(rs.start, rs.stop), np.arange(cs.start, cs.stop))
        mine = disc == k
        np.testing.assert_array_equal(cell[mine], (rows.T * grid.shape[1] + cols.T).ravel())
        assert d[mine].tobytes() == dk.ravel().tobytes()


def test_shadow_map_and_bev_are_the_per_object_reference(scene):
    grid, objects = scene
    li = LightingSpec(sun_elevation=35.0, sun_azimuth=200.0, shadow_strength=0.6)
    elev, azim = np.radians(li.sun_elevation), np.radians(li.sun_azimuth)
    away = -np.array([np.cos(azim), np.sin(azim)]) / np.tan(elev)
    occ = np.zeros(grid.shape, np.float32)
    for (cx, cy, cz, r), base, foot in zip(
        objects.sphere, objects.centre, objects.footprint, strict=True
    ):
        rr = 0.8 * r
        rs, cs, d = _disc_cells_reference(
            grid, np.array([cx, cy]) + away * (cz - base[2]), rr * 1.5
        )
        occ[rs, cs] = np.maximum(occ[rs, cs], np.clip(1.2 - d / rr, 0, 1))
        rs, cs, d = _disc_cells_reference(grid, base[:2], foot * 2 + 0.5)
        occ[rs, cs] = np.maximum(occ[rs, cs], 0.5 * np.clip(1 - (d - foot) / (foot + 0.5), 0, 1))
    import cv2

    occ = cv2.GaussianBlur(occ, (0, 0), 1.5)
    want = (1.0 - li.shadow_strength * np.clip(occ, 0, 1)).astype(np.float32)
    spec = SimpleNamespace(lighting=li)
    assert world._shadow_map(spec, grid, objects).tobytes() == want.tobytes()  # type: ignore[arg-type]
    with ThreadPoolExecutor(1) as pool:  # half of the objects drawn on another thread
        got = world._shadow_map(spec, grid, objects, pool)  # type: ignore[arg-type]
    assert got.tobytes() == want.tobytes()

    fields = np.random.default_rng(2).normal(0, 1, (2, *grid.shape)).astype(np.float32)
    layer_class = np.array([4, 3, 2], np.int32)
    top = np.zeros(grid.shape, np.int64)
    for k in range(2):
        top[fields[k] > 0] = k + 1
    classes = layer_class[top].astype(np.uint8)
    lethal = np.zeros(grid.shape, bool)
    pad = grid.resolution * 0.7072
    for base, foot, fc in zip(
        objects.centre, objects.footprint, objects.footprint_class, strict=True
    ):
        rs, cs, d = _disc_cells_reference(grid, base[:2], foot + pad)
        hit = d <= foot + pad
        classes[rs, cs][hit] = fc
        lethal[rs, cs] |= hit
    terrain = _terrain()
    bev = world._bev(grid, terrain, fields, layer_class, objects)  # type: ignore[arg-type]
    np.testing.assert_array_equal(bev.classes, classes)
    np.testing.assert_array_equal(bev.lethal, lethal)
    assert lethal.any() and (classes >= 10).any()


def _terrain() -> Terrain:
    h = np.random.default_rng(3).normal(0, 2, (40, 50))
    return Terrain(-6.0, 1.5, 0.5, h, np.zeros((3, 40, 50), np.float32))


def test_terrain_height_is_the_reference_interpolation():
    ter = _terrain()
    xy = np.random.default_rng(4).uniform(-10, 30, (5000, 2))
    R, C = ter.heights.shape
    fx = np.clip((xy[:, 0] - ter.x0) / ter.res, 0, C - 1.000001)
    fy = np.clip((xy[:, 1] - ter.y0) / ter.res, 0, R - 1.000001)
    j, i = fx.astype(np.int64), fy.astype(np.int64)
    u, v = fx - j, fy - i
    h = ter.heights
    ha, hb, hc, hd = h[i, j], h[i, j + 1], h[i + 1, j + 1], h[i + 1, j]
    want = np.where(u >= v, ha + u * (hb - ha) + v * (hc - hb), ha + v * (hd - ha) + u * (hc - hd))
    assert ter.height(xy).tobytes() == want.tobytes()


def test_bounding_spheres_are_the_per_object_reference():
    rng = np.random.default_rng(5)
    counts = rng.integers(1, 30, 40)  # triangles per object
    tris = rng.normal(0, 20, (int(counts.sum()), 3, 3))
    want, start = [], 0
    for n in counts:
        allv = tris[start : start + n].reshape(-1, 3)
        c = 0.5 * (allv.min(0) + allv.max(0))
        want.append([*c, float(np.max(np.linalg.norm(allv - c, axis=1)))])
        start += n
    got = world._bounding_spheres(tris, [3 * int(n) for n in counts])
    assert got.tobytes() == np.array(want).tobytes()
