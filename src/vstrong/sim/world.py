"""Procedural worlds: terrain, ground materials, trail, obstacles, the driven path and the
ground-truth BEV map, all generated from a biome spec and a seed.

Everything random is drawn from one ``numpy.random.Generator`` in a fixed order, so a
(spec, seed, path length) triple always gives the same world.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable
from concurrent.futures import Executor, ThreadPoolExecutor
from dataclasses import dataclass
from functools import lru_cache
from typing import NamedTuple

import cv2
import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from vstrong.geometry import GridSpec
from vstrong.logs import BevMap, VehicleGeometry
from vstrong.sim.biome import BiomeSpec, GroundLayer, Material, ObjectSpec
from vstrong.sim.classes import SIM_ONTOLOGY
from vstrong.sim.drive import (
    arc_length,
    guide_curve,
    plan_route,
    resample,
    smooth_path,
    wander_offsets,
)

FloatArray = NDArray[np.float64]
CHUNK = 16  # terrain cells per chunk side (culling unit)
VEHICLE_HEIGHT = 2.5  # object parts below this height above their base are obstacles
START_BACK = 30.0  # metres of guide curve behind the start (visible terrain behind)
EDGE_JITTER = 0.25  # metres: how ragged ground-layer edges are in the images


def smooth_noise(
    rng: np.random.Generator, shape: tuple[int, int], cell: float, feature: float
) -> FloatArray:
    """Zero-mean, unit-std smooth noise on a grid of ``cell`` metres with features about
    ``feature`` metres across (cubic upsampling of coarse white noise; fast on big grids)."""
    coarse_cell = max(feature / 3.0, cell)
    cshape = (
        int(np.ceil(shape[0] * cell / coarse_cell)) + 4,
        int(np.ceil(shape[1] * cell / coarse_cell)) + 4,
    )
    coarse = rng.standard_normal(cshape).astype(np.float32)
    coarse = cv2.GaussianBlur(coarse, (0, 0), 0.8, borderType=cv2.BORDER_REFLECT)
    scale = coarse_cell / cell
    up = cv2.resize(
        coarse,
        (int(cshape[1] * scale) + 1, int(cshape[0] * scale) + 1),
        interpolation=cv2.INTER_CUBIC,
    )[: shape[0], : shape[1]].astype(np.float64)
    return (up - up.mean()) / (up.std() + 1e-12)


def bilinear(grid: NDArray[np.floating], rc: FloatArray) -> FloatArray:
    """Sample (..., R, C) grids at fractional (row, col) points (N, 2) -> (..., N), clamped."""
    R, C = grid.shape[-2:]
    r = np.clip(rc[:, 0], 0, R - 1.000001)
    c = np.clip(rc[:, 1], 0, C - 1.000001)
    r0, c0 = r.astype(np.int64), c.astype(np.int64)
    fr, fc = r - r0, c - c0
    flat = grid.reshape(*grid.shape[:-2], R * C)
    i00 = r0 * C + c0
    g00, g01 = flat[..., i00], flat[..., i00 + 1]
    g10, g11 = flat[..., i00 + C], flat[..., i00 + C + 1]
    return (g00 * (1 - fc) + g01 * fc) * (1 - fr) + (g10 * (1 - fc) + g11 * fc) * fr


def bilinear_rows(grid: NDArray[np.floating], rc: FloatArray) -> NDArray[np.floating]:
    """Sample a channel-last grid (R, C, K) at fractional (row, col) points (N, 2) -> (N, K).

    Gathers whole rows of K values at once (much faster than K separate lookups)."""
    R, C, K = grid.shape
    r = np.clip(rc[:, 0], 0, R - 1.000001)
    c = np.clip(rc[:, 1], 0, C - 1.000001)
    r0, c0 = r.astype(np.int64), c.astype(np.int64)
    fr = (r - r0).astype(grid.dtype)[:, None]
    fc = (c - c0).astype(grid.dtype)[:, None]
    flat = grid.reshape(R * C, K)
    i00 = r0 * C + c0
    # np.take is several times faster than fancy indexing for row gathers.
    top = np.take(flat, i00, axis=0) * (1 - fc) + np.take(flat, i00 + 1, axis=0) * fc
    bot = np.take(flat, i00 + C, axis=0) * (1 - fc) + np.take(flat, i00 + C + 1, axis=0) * fc
    return top * (1 - fr) + bot * fr


@dataclass
class Terrain:
    """A heightfield mesh: vertex (i, j) at (x0 + j*res, y0 + i*res, heights[i, j]).

    Cell (i, j) is split along its (i, j)-(i+1, j+1) diagonal; :meth:`height` interpolates
    on exactly these triangles, so poses computed from it sit on the rendered surface.
    """

    x0: float
    y0: float
    res: float
    heights: FloatArray
    """(R, C) vertex heights; R and C are multiples of CHUNK plus one."""
    normals: NDArray[np.float32]
    """(3, R, C) smooth vertex normals."""

    def height(self, xy: FloatArray) -> FloatArray:
        """Ground height (...,) at world points (..., 2)."""
        xy = np.asarray(xy, dtype=np.float64)
        shp = xy.shape[:-1]
        xy = xy.reshape(-1, 2)
        R, C = self.heights.shape
        fx = np.clip((xy[:, 0] - self.x0) / self.res, 0, C - 1.000001)
        fy = np.clip((xy[:, 1] - self.y0) / self.res, 0, R - 1.000001)
        j, i = fx.astype(np.int64), fy.astype(np.int64)
        u, v = fx - j, fy - i
        h = self.heights.reshape(-1)
        k = i * C + j  # np.take on the flat grid: several times faster than h[i, j]
        ha, hb, hc, hd = np.take(h, k), np.take(h, k + 1), np.take(h, k + C + 1), np.take(h, k + C)
        upper = u >= v  # triangle (a, b, c)
        out = np.where(
            upper, ha + u * (hb - ha) + v * (hc - hb), ha + v * (hd - ha) + u * (hc - hd)
        )
        return out.reshape(shp)

    def normal(self, xy: FloatArray) -> FloatArray:
        """(3, N) smooth unit normals at world points (N, 2)."""
        rc = np.stack([(xy[:, 1] - self.y0) / self.res, (xy[:, 0] - self.x0) / self.res], 1)
        n = bilinear(self.normals, rc)
        return n / np.linalg.norm(n, axis=0, keepdims=True)

    @property
    def vertices(self) -> FloatArray:
        """(R*C, 3) vertex positions."""
        R, C = self.heights.shape
        jj, ii = np.meshgrid(np.arange(C), np.arange(R))
        return np.stack(
            [self.x0 + jj * self.res, self.y0 + ii * self.res, self.heights], -1
        ).reshape(-1, 3)


@dataclass
class ObjectMeshes:
    """All obstacle triangles of the world, grouped by object."""

    tris: FloatArray
    """(T, 3, 3) world vertices."""
    tri_class: NDArray[np.int32]
    """(T,) ontology class id."""
    tri_material: NDArray[np.int32]
    """(T,) index into World.materials."""
    tri_object: NDArray[np.int32]
    """(T,) object index."""
    tri_normal: FloatArray
    """(T, 3) unit face normals (outward)."""
    centre: FloatArray
    """(N, 3) base point of each object (on the ground)."""
    sphere: FloatArray
    """(N, 4) bounding sphere (x, y, z, r) of each object, for culling."""
    footprint: FloatArray
    """(N,) horizontal radius of the object's parts below VEHICLE_HEIGHT."""
    footprint_class: NDArray[np.int32]
    """(N,) class id of each object's ground-level part (BEV)."""
    tint: NDArray[np.float32]
    """(N, 3) per-object colour multiplier."""


@dataclass
class World:
    """A generated world, ready to render and drive."""

    spec: BiomeSpec
    terrain: Terrain
    ground_grid: GridSpec
    """Grid of the ground fields, the shadow map and the BEV map (cell centres = nodes)."""
    ground_fields: NDArray[np.float32]
    """(L, R, C) signed fields of the ground layers above the base (last = trail, when
    present); a layer covers the ground where its field is > 0, later layers on top."""
    ground_layers: tuple[GroundLayer, ...]
    """The layers of ``ground_fields``, plus the base layer first (len L + 1)."""
    shadow: NDArray[np.float32]
    """(R, C) sun visibility on the ground, 0..1."""
    objects: ObjectMeshes
    materials: tuple[Material, ...]
    layer_material: NDArray[np.int32]
    """(L + 1,) material index of each ground layer (base first)."""
    layer_class: NDArray[np.int32]
    """(L + 1,) class id of each ground layer."""
    path: FloatArray
    """(M, 2) the driven path, 0.1 m spacing, starting at the vehicle's start."""
    trail: FloatArray | None
    """(K, 2) trail centre line, if the biome has a trail."""
    bev: BevMap
    ground_stack: NDArray[np.float32]
    """(R, C, L + 3) channel-last copy of [ground fields..., shadow, normal x, normal y]
    on the ground grid, so the renderer samples everything with one lookup."""

    def ground_sample(self, xy: FloatArray) -> tuple[NDArray[np.int64], FloatArray, FloatArray]:
        """Top ground layer (N,), sun visibility (N,) and terrain normal (N, 3) at world
        points (N, 2).

        Layer edges are roughened by a fine texture (up to EDGE_JITTER metres), as grass
        straggles over a trail's edge; the BEV map classifies its cell centres without
        that sub-cell detail (all ground classes are traversable, so lethal cells agree).
        """
        g = bilinear_rows(self.ground_stack, self.ground_grid.world_to_continuous(xy))
        L = self.ground_fields.shape[0]
        layer = np.zeros(len(xy), dtype=np.int64)
        if L:
            from vstrong.sim import textures

            one = np.ones(len(xy), np.float32)
            jitter = (
                EDGE_JITTER
                * 2.0
                * (textures.sample("dirt", xy[:, 0] / 0.7, xy[:, 1] / 0.7, one) - 0.5)
            )
            for k in range(L):
                layer[g[:, k] + jitter > 0] = k + 1
        nxy = g[:, L + 1 : L + 3].astype(np.float64)
        nz = np.sqrt(np.clip(1.0 - (nxy * nxy).sum(1), 0.01, 1.0))
        return layer, g[:, L].astype(np.float64), np.concatenate([nxy, nz[:, None]], 1)

    def trail_offset(self, xy: FloatArray) -> FloatArray:
        """Approximate lateral distance (N,) of world points (N, 2) from the trail's centre
        line, metres (the trail field without its edge noise); needs a trail."""
        L = self.ground_fields.shape[0]
        g = bilinear_rows(self.ground_stack, self.ground_grid.world_to_continuous(xy))
        return 0.5 * self.spec.trail.width - g[:, L - 1].astype(np.float64)


# -- meshes ----------------------------------------------------------------------------
@lru_cache(maxsize=1)
def _icosphere() -> tuple[FloatArray, NDArray[np.int64]]:
    """Unit icosphere subdivided once: (42, 3) vertices, (80, 3) faces (outward, ccw)."""
    t = (1 + 5**0.5) / 2
    v = [
        [-1, t, 0],
        [1, t, 0],
        [-1, -t, 0],
        [1, -t, 0],
        [0, -1, t],
        [0, 1, t],
        [0, -1, -t],
        [0, 1, -t],
        [t, 0, -1],
        [t, 0, 1],
        [-t, 0, -1],
        [-t, 0, 1],
    ]
    f = [
        [0, 11, 5],
        [0, 5, 1],
        [0, 1, 7],
        [0, 7, 10],
        [0, 10, 11],
        [1, 5, 9],
        [5, 11, 4],
        [11, 10, 2],
        [10, 7, 6],
        [7, 1, 8],
        [3, 9, 4],
        [3, 4, 2],
        [3, 2, 6],
        [3, 6, 8],
        [3, 8, 9],
        [4, 9, 5],
        [2, 4, 11],
        [6, 2, 10],
        [8, 6, 7],
        [9, 8, 1],
    ]
    verts = [np.array(p, float) / np.linalg.norm(p) for p in v]
    cache: dict[tuple[int, int], int] = {}

    def mid(a: int, b: int) -> int:
        key = (min(a, b), max(a, b))
        if key not in cache:
            m = verts[a] + verts[b]
            verts.append(m / np.linalg.norm(m))
            cache[key] = len(verts) - 1
        return cache[key]

    faces = []
    for a, b, c in f:
        ab, bc, ca = mid(a, b), mid(b, c), mid(c, a)
        faces += [[a, ab, ca], [b, bc, ab], [c, ca, bc], [ab, bc, ca]]
    return np.array(verts), np.array(faces, dtype=np.int64)


def _blob(
    rng: np.random.Generator,
    centre: FloatArray,
    radii: FloatArray,
    bumpiness: float,
    spikes: float = 0.0,
) -> FloatArray:
    """A displaced ellipsoid: (80, 3, 3) triangles."""
    v, f = _icosphere()
    r = np.ones(len(v))
    for _ in range(4):
        d = rng.standard_normal(3)
        d /= _norm(d)
        r += bumpiness * 0.5 * np.sin(rng.uniform(1.5, 4.0) * (v @ d) + rng.uniform(0, 6.3))
    if spikes:
        r[12::2] *= 1 + spikes  # every other subdivision vertex pushed out: spiky crowns
    p = centre + v * r[:, None] * radii
    return np.take(p, f, axis=0)


def _norm(v: FloatArray) -> float:
    """``np.linalg.norm`` of a 1-D float64 vector, the same bits (it is ``sqrt(v.dot(v))``)
    without its argument handling, which costs more than the norm of three numbers."""
    return math.sqrt(v.dot(v))


def _cross(a: FloatArray, b: FloatArray) -> FloatArray:
    """``np.cross`` of two 3-vectors, the same bits (the same products and differences)."""
    a0, a1, a2 = float(a[0]), float(a[1]), float(a[2])
    b0, b1, b2 = float(b[0]), float(b[1]), float(b[2])
    return np.array([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0])


def _frustum(
    p0: FloatArray,
    p1: FloatArray,
    r0: float,
    r1: float,
    sides: int = 8,
    cap: bool = False,
    rot: float = 0.0,
) -> FloatArray:
    """A truncated cone from p0 (radius r0) to p1 (radius r1): (T, 3, 3) triangles."""
    axis = p1 - p0
    axis = axis / _norm(axis)
    ref = np.array([0.0, 0.0, 1.0]) if abs(axis[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    e1 = _cross(axis, ref)
    e1 /= _norm(e1)
    e2 = _cross(axis, e1)
    ang = rot + np.arange(sides) * 2 * np.pi / sides
    ring = np.cos(ang)[:, None] * e1 + np.sin(ang)[:, None] * e2
    a, b = p0 + r0 * ring, p1 + r1 * ring
    # Side quads (a, a2, b2) and (a, b2, b), a2 / b2 the next ring vertex; then the caps
    # (p1, b, b2) and (p0, a2, a). Filled in place: np.stack / np.roll cost more here.
    n = sides
    tris = np.empty((4 * n if cap else 2 * n, 3, 3))
    a2, b2 = tris[:n, 1], tris[:n, 2]  # views: the next ring vertex of a and b
    tris[:n, 0] = a
    a2[:-1], a2[-1] = a[1:], a[0]
    b2[:-1], b2[-1] = b[1:], b[0]
    tris[n : 2 * n, 0], tris[n : 2 * n, 1], tris[n : 2 * n, 2] = a, b2, b
    if cap:
        tris[2 * n : 3 * n, 0], tris[2 * n : 3 * n, 1], tris[2 * n : 3 * n, 2] = p1, b, b2
        tris[3 * n :, 0], tris[3 * n :, 1], tris[3 * n :, 2] = p0, a2, a
    return tris


#: One object part: (T, 3, 3) triangles, class name, and "body" or "trunk" (the part that
#: takes the object's trunk material).
Part = tuple[FloatArray, str, str]
_UP = np.array([0.0, 0.0, 1.0])


def _tree_parts(
    rng: np.random.Generator, base: FloatArray, height: float, radius: float, yaw: float
) -> list[Part]:
    up = _UP
    # Crowns start above the vehicle's height: a car can pass under a tree's branches.
    crown_h = min(height * rng.uniform(0.45, 0.6), height - VEHICLE_HEIGHT - 0.6)
    trunk_top = base + up * (height - 0.5 * crown_h)
    rt = max(0.12, 0.035 * height)
    parts = [(_frustum(base - 0.3 * up, trunk_top, rt, 0.6 * rt, rot=yaw), "tree_trunk", "trunk")]
    for _ in range(3):
        off = rng.normal(0, 0.3 * radius, 3) * np.array([1, 1, 0.5])
        c = base + up * (height - 0.5 * crown_h) + off
        rr = radius * rng.uniform(0.65, 0.9) * np.array([1.0, 1.0, crown_h / (2 * radius) * 1.1])
        parts.append((_blob(rng, c, rr, 0.35), "foliage", "body"))
    return parts


def _conifer_parts(
    rng: np.random.Generator, base: FloatArray, height: float, radius: float, yaw: float
) -> list[Part]:
    up = _UP
    rt = max(0.1, 0.03 * height)
    trunk = _frustum(base - 0.3 * up, base + up * height * 0.9, rt, 0.3 * rt, rot=yaw)
    parts = [(trunk, "tree_trunk", "trunk")]
    lo = height * rng.uniform(0.08, 0.2)
    levels = 4
    for i in range(levels):
        z0 = lo + (height - lo) * i / levels * 0.85
        r = radius * (1 - i / (levels + 0.5))
        tip = base + up * (z0 + (height - lo) * 0.45)
        cone = _frustum(base + up * z0, tip, r, 0.05, sides=9, cap=True, rot=yaw + i)
        parts.append((cone, "foliage", "body"))
    return parts


def _bush_parts(
    rng: np.random.Generator, base: FloatArray, height: float, radius: float, yaw: float
) -> list[Part]:
    parts = []
    for _ in range(int(rng.integers(1, 4))):
        off = rng.normal(0, 0.35 * radius, 3) * np.array([1, 1, 0])
        rr = radius * rng.uniform(0.6, 0.95) * np.array([1.0, 1.0, height / radius * 0.55])
        parts.append((_blob(rng, base + off + _UP * rr[2] * 0.7, rr, 0.45), "bush", "body"))
    return parts


def _rock_parts(
    rng: np.random.Generator, base: FloatArray, height: float, radius: float, yaw: float
) -> list[Part]:
    rr = radius * np.array([1.0, rng.uniform(0.6, 1.0), height / radius])
    return [(_blob(rng, base + _UP * rr[2] * 0.45, rr, 0.5), "rock", "body")]


def _log_parts(
    rng: np.random.Generator, base: FloatArray, height: float, radius: float, yaw: float
) -> list[Part]:
    up = _UP
    d = np.array([np.cos(yaw), np.sin(yaw), 0.0])
    L = height
    r = radius
    p0, p1 = base - 0.5 * L * d + up * r * 0.8, base + 0.5 * L * d + up * r * 0.8
    parts = [(_frustum(p0, p1, r, 0.85 * r, sides=9, cap=True), "log", "body")]
    stub = base + rng.uniform(-0.3, 0.3) * L * d + up * r
    branch_tip = stub + 0.5 * r * 4 * np.array([-d[1], d[0], 0.6])
    branch = _frustum(stub, branch_tip, 0.3 * r, 0.2 * r, sides=6, cap=True)
    parts.append((branch, "log", "body"))
    return parts


def _cactus_parts(
    rng: np.random.Generator, base: FloatArray, height: float, radius: float, yaw: float
) -> list[Part]:
    up = _UP
    r = radius * 0.35
    stem = _frustum(base - 0.2 * up, base + up * height, r, 0.8 * r, sides=10, cap=True, rot=yaw)
    parts = [(stem, "cactus", "body")]
    for _ in range(int(rng.integers(0, 3))):
        a = rng.uniform(0, 2 * np.pi)
        d = np.array([np.cos(a), np.sin(a), 0.0])
        z = height * rng.uniform(0.35, 0.6)
        elbow = base + up * z + d * radius * 0.8
        parts.append((_frustum(base + up * z, elbow, 0.6 * r, 0.6 * r, sides=8), "cactus", "body"))
        arm_tip = elbow + up * height * rng.uniform(0.2, 0.35)
        arm = _frustum(elbow, arm_tip, 0.6 * r, 0.5 * r, sides=8, cap=True)
        parts.append((arm, "cactus", "body"))
    return parts


def _joshua_tree_parts(
    rng: np.random.Generator, base: FloatArray, height: float, radius: float, yaw: float
) -> list[Part]:
    up = _UP
    rt = max(0.12, 0.05 * height)
    fork = base + up * height * rng.uniform(0.35, 0.5)
    parts = [(_frustum(base - 0.2 * up, fork, rt, 0.8 * rt, rot=yaw), "tree_trunk", "trunk")]
    for _ in range(int(rng.integers(2, 5))):
        a = rng.uniform(0, 2 * np.pi)
        tip = base + np.array(
            [
                np.cos(a) * radius * rng.uniform(0.5, 0.9),
                np.sin(a) * radius * rng.uniform(0.5, 0.9),
                height * rng.uniform(0.75, 0.95),
            ]
        )
        parts.append((_frustum(fork, tip, 0.7 * rt, 0.45 * rt, sides=6), "tree_trunk", "trunk"))
        crown = _blob(rng, tip, np.full(3, 0.35 * radius + 0.2), 0.2, spikes=0.9)
        parts.append((crown, "foliage", "body"))
    return parts


#: Object kind -> builder of its parts from (rng, base, height, radius, yaw).
_OBJECT_BUILDERS: dict[str, Callable[..., list[Part]]] = {
    "tree": _tree_parts,
    "conifer": _conifer_parts,
    "bush": _bush_parts,
    "rock": _rock_parts,
    "log": _log_parts,
    "cactus": _cactus_parts,
    "joshua_tree": _joshua_tree_parts,
}


def _object_parts(
    rng: np.random.Generator, spec: ObjectSpec, base: FloatArray, height: float, radius: float
) -> list[Part]:
    """Triangles of one object as (tris, class name, part) with part in {"body", "trunk"}."""
    yaw = rng.uniform(0, 2 * np.pi)
    builder = _OBJECT_BUILDERS.get(spec.kind)
    if builder is None:
        raise ValueError(f"unknown object kind {spec.kind!r}")
    return builder(rng, base, height, radius, yaw)


# -- generation ------------------------------------------------------------------------
def _terrain(
    rng: np.random.Generator, spec: BiomeSpec, x0: float, y0: float, rows: int, cols: int
) -> Terrain:
    res = spec.terrain_resolution
    h = np.zeros((rows, cols))
    for o in spec.relief:
        h += o.amplitude * smooth_noise(rng, (rows, cols), res, o.wavelength)
    gy, gx = np.gradient(h, res)
    n = np.stack([-gx, -gy, np.ones_like(h)])
    n /= np.linalg.norm(n, axis=0, keepdims=True)
    return Terrain(x0, y0, res, h, n.astype(np.float32))


def _polyline_distance(points: FloatArray, query: FloatArray, cap: float) -> FloatArray:
    """Distance (N,) from query points (N, 2) to a densely sampled polyline, capped."""
    # workers=-1: the queries split over all cores (each point's answer is the same).
    d, _ = cKDTree(points).query(query, distance_upper_bound=cap, workers=-1)
    return np.minimum(d, cap)


def _grid_polyline_distance(points: FloatArray, grid: GridSpec, cap: float) -> FloatArray:
    """Distance (R, C) from every cell centre of ``grid`` to a dense polyline, capped.

    A Euclidean distance transform of the rasterised polyline finds the cells near it
    cheaply; only those get the exact nearest-point distance."""
    from scipy.ndimage import distance_transform_edt

    rc, inside = grid.world_to_cell(points)
    occupied = np.zeros(grid.shape, bool)
    occupied[rc[inside, 0], rc[inside, 1]] = True
    if not occupied.any():
        return np.full(grid.shape, cap)
    approx = distance_transform_edt(~occupied) * grid.resolution
    out = np.full(grid.shape, cap)
    near = approx < cap + grid.resolution
    out[near] = _polyline_distance(points, grid.cell_centres()[near], cap)
    return out


class _Built(NamedTuple):
    """One object built for the world, before the meshes of all are packed together."""

    kind: int
    """Index of its kind in the spec's objects."""
    base: FloatArray
    """(3,) foot point on the terrain."""
    parts: list[Part]
    vertices: FloatArray
    """(V, 3) all its triangle corners."""
    footprint: float
    """Horizontal reach of the parts below VEHICLE_HEIGHT (the obstacle radius), metres."""


def _build_object(
    rng: np.random.Generator,
    spec: BiomeSpec,
    terrain: Terrain,
    kind_i: int,
    p: FloatArray,
    hgt: float,
    rad: float,
    ground: float | None = None,
) -> _Built:
    """An object of ``spec.objects[kind_i]`` standing on the terrain at ``p`` (2,);
    ``ground``: the terrain height there, if already known."""
    z = float(terrain.height(p[None])[0]) if ground is None else ground
    base = np.array([p[0], p[1], z])
    parts = _object_parts(rng, spec.objects[kind_i], base, hgt, rad)
    tris = np.concatenate([t for t, _, _ in parts])
    allv = tris.reshape(-1, 3)
    # Corners of the triangles reaching below the vehicle's height (their order does not
    # matter: only the largest distance is kept).
    low = tris[(tris[:, :, 2] < base[2] + VEHICLE_HEIGHT).any(1)].reshape(-1, 3)
    foot = float(np.max(np.linalg.norm(low[:, :2] - base[:2], axis=1), initial=0.1))
    return _Built(kind_i, base, parts, allv, max(foot, 0.1))


def _clear_of(
    line: FloatArray, built: list[_Built], margin: Callable[[_Built], float]
) -> list[_Built]:
    """The objects whose base is farther than ``margin(object)`` from the polyline (N, 2)."""
    if not built:
        return built
    d = _polyline_distance(line, np.array([b.base[:2] for b in built]).reshape(-1, 2), 1e3)
    return [b for b, di in zip(built, d, strict=True) if di > margin(b)]


@dataclass(frozen=True)
class _Layout:
    """Where the world lies: the guide curve the path follows and the world's extent."""

    guide: FloatArray
    """(N, 2) coarse guide curve."""
    dense_guide: FloatArray
    """(M, 2) the guide resampled every 0.1 m."""
    s_guide: FloatArray
    """(M,) arc length along the dense guide."""
    lo: FloatArray
    """(2,) lower corner of the world, metres."""
    hi: FloatArray
    """(2,) upper corner."""


def _layout(rng: np.random.Generator, spec: BiomeSpec, path_length: float) -> _Layout:
    view = spec.view_distance
    # Off-trail routes cut the guide's corners, so the guide runs well past the goal.
    total = START_BACK + 1.5 * (path_length + 15.0) + view + 20.0
    guide = guide_curve(rng, total, spec.trail.curviness)
    dense_guide = resample(guide, 0.1)
    lo = guide.min(0) - view - 10.0
    hi = guide.max(0) + view + 10.0
    return _Layout(guide, dense_guide, arc_length(dense_guide), lo, hi)


def _ground_layers(
    rng: np.random.Generator,
    spec: BiomeSpec,
    grid: GridSpec,
    dense_guide: FloatArray,
    trail_distance: Callable[[], FloatArray] | None = None,
) -> tuple[list[GroundLayer], NDArray[np.float32], FloatArray | None]:
    """The ground layers, their (L - 1, R, C) fields on the BEV grid (positive inside a
    layer's patches, roughly metres from the patch edge; the first layer is everywhere
    else) and the trail's polyline (None without a trail). ``trail_distance`` gives
    :func:`_trail_distance` if it is being computed elsewhere already."""
    g_shape = grid.shape
    layers: list[GroundLayer] = [spec.ground[0]]
    fields = []
    for layer in spec.ground[1:]:
        n = smooth_noise(rng, g_shape, grid.resolution, layer.patch_size)
        thr = np.quantile(n, 1.0 - layer.coverage) if layer.coverage < 1 else -np.inf
        # Scale so the field is roughly metres from the patch edge (used for soft edges).
        fields.append(((n - thr) * layer.patch_size * 0.25).astype(np.float32))
        layers.append(layer)
    trail_pts = None
    if spec.trail.present:
        assert spec.trail.layer is not None
        trail_pts = dense_guide
        d = _trail_distance(spec, grid, dense_guide) if trail_distance is None else trail_distance()
        edge = (
            spec.trail.edge_noise
            * np.clip(smooth_noise(rng, g_shape, grid.resolution, 2.0), -2, 2)
            / 2
        )
        fields.append((0.5 * spec.trail.width + edge - d).astype(np.float32))
        layers.append(spec.trail.layer)
    ground_fields = np.stack(fields) if fields else np.zeros((0, *g_shape), np.float32)
    return layers, ground_fields, trail_pts


def _trail_distance(spec: BiomeSpec, grid: GridSpec, dense_guide: FloatArray) -> FloatArray:
    """(R, C) distance of the ground grid's cells from the trail's centre line, capped at
    three trail widths."""
    return _grid_polyline_distance(dense_guide, grid, spec.trail.width * 3)


def _scatter_objects(
    rng: np.random.Generator, spec: BiomeSpec, lay: _Layout
) -> list[tuple[int, FloatArray, float, float]]:
    """Obstacle candidates over the whole world, thinned by a clumping field: (kind index,
    (2,) position, height, radius) of each kept one."""
    lo, hi = lay.lo, lay.hi
    area = (hi[0] - lo[0]) * (hi[1] - lo[1])
    placements: list[tuple[int, FloatArray, float, float]] = []
    for kind_i, ospec in enumerate(spec.objects):
        n = int(rng.poisson(ospec.density / 100.0 * area))
        xy = rng.uniform(lo, hi, size=(n, 2))
        clump = smooth_noise(rng, (64, 64), 1.0, 6.0)
        rc = ((xy - lo) / (hi - lo) * 63).astype(int)
        p_keep = (1 - ospec.clumping) + ospec.clumping * np.clip(
            0.5 + 0.5 * clump[rc[:, 1], rc[:, 0]], 0, 1
        ) ** 2
        keep = rng.uniform(size=n) < p_keep
        heights = rng.uniform(*ospec.height, size=n)
        radii = rng.uniform(*ospec.radius, size=n)
        # Only objects that can ever be seen are built: near the guide curve.
        near = _polyline_distance(lay.guide, xy, 1e4) < spec.view_distance + 15.0
        keep &= near
        for p, hgt, rad in zip(xy[keep], heights[keep], radii[keep], strict=True):
            placements.append((kind_i, p, float(hgt), float(rad)))
    return placements


def _trail_path(
    rng: np.random.Generator, spec: BiomeSpec, lay: _Layout, length: float
) -> FloatArray:
    """(P, 2) a smoothed path wandering about the guide curve's first ``length`` metres
    (after ``START_BACK``)."""
    sel = (lay.s_guide >= START_BACK) & (lay.s_guide <= START_BACK + length)
    centre = lay.dense_guide[sel]
    tangent = np.gradient(centre, axis=0)
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    normal = np.stack([-tangent[:, 1], tangent[:, 0]], 1)
    off = wander_offsets(rng, len(centre), 0.1, spec.driving.wander)
    off -= off[0]  # start on the centre line
    off = np.clip(off, -spec.driving.wander, spec.driving.wander)
    return smooth_path(centre + off[:, None] * normal, 2.0)


def _drive(
    rng: np.random.Generator,
    spec: BiomeSpec,
    lay: _Layout,
    built: list[_Built],
    trail_pts: FloatArray | None,
    half_body: float,
    path_total: float,
) -> tuple[FloatArray, list[_Built]]:
    """The driver's path (P, 2), at least ``path_total`` long, and the objects left once
    it is clear of them by ``half_body`` plus the spec's clearance."""
    clearance = spec.driving.clearance
    if spec.driving.mode == "trail":
        # Smoothing cuts corners, so on a winding guide the smoothed path can come out a
        # little shorter than the guide stretch it follows; only then is a longer stretch
        # taken (worlds that were long enough at first are unchanged).
        for extra in (0.0, 10.0, 30.0):
            path = _trail_path(rng, spec, lay, path_total + extra)
            if arc_length(path)[-1] >= path_total - 1.0:
                break
    else:
        inflate = half_body + clearance
        args = (lay.dense_guide, lay.s_guide, trail_pts, lay.lo, lay.hi, inflate, path_total)
        try:
            path = _plan_off_trail(spec, built, *args)
        except RuntimeError:
            # Blocked: clear a lane along the guide curve (always passable) and replan.
            built = _clear_of(lay.dense_guide, built, lambda b: b.footprint + inflate + 1.0)
            path = _plan_off_trail(spec, built, *args)
    s_path = arc_length(path)
    if s_path[-1] < path_total - 1.0:
        raise RuntimeError(
            f"driven path is {s_path[-1]:.0f} m, shorter than the {path_total:.0f} m needed"
        )
    path = path[: int(np.searchsorted(s_path, path_total)) + 1]
    # Guarantee: remove any obstacle the (smoothed) path passes too close to.
    return path, _clear_of(path, built, lambda b: b.footprint + half_body + clearance)


def _side_draws(
    rng: np.random.Generator,
    ospec: ObjectSpec,
    per_10m: float,
    length: float,
    extra: tuple[float, float],
) -> list[tuple[float, float, float, float, float]]:
    """Objects beside a path of ``length`` metres, ``per_10m`` on average: per object its
    arc length, side (-1 / +1), height, radius and extra lateral distance (uniform in
    ``extra``). One draw order for every caller, so a world is the same for a seed."""
    n = int(rng.poisson(per_10m * length / 10.0))
    s = rng.uniform(0, length, n)
    sgn = rng.choice([-1.0, 1.0], n)
    heights = rng.uniform(*ospec.height, size=n)
    radii = rng.uniform(*ospec.radius, size=n)
    ex = rng.uniform(*extra, n)
    return [
        (float(a), float(b), float(c), float(d), float(e))
        for a, b, c, d, e in zip(s, sgn, heights, radii, ex, strict=True)
    ]


def _path_side_objects(
    rng: np.random.Generator,
    spec: BiomeSpec,
    path: FloatArray,
    trail_pts: FloatArray | None,
    half_body: float,
    build: Callable[[int, FloatArray, float, float], _Built],
) -> list[_Built]:
    """Obstacles lining the path, so every frame shows some near the vehicle."""
    clearance = spec.driving.clearance
    side: list[_Built] = []
    s_path = arc_length(path)
    for kind_i, ospec in enumerate(spec.objects):
        if ospec.path_side <= 0:
            continue
        draws = _side_draws(rng, ospec, ospec.path_side, float(s_path[-1]), (0.3, 4.0))
        for si, sg, hg, rd, ex in draws:
            i = min(int(np.searchsorted(s_path, si)), len(path) - 2)
            t = path[i + 1] - path[i]
            t /= np.linalg.norm(t)
            nrm = np.array([-t[1], t[0]])
            lateral = half_body + clearance + rd * 1.3 + ex
            if trail_pts is not None and spec.driving.mode == "trail":
                lateral = max(
                    lateral, 0.5 * spec.trail.width + spec.trail.edge_noise + 0.3 + rd * 1.3 + ex
                )
            side.append(build(kind_i, path[i] + sg * lateral * nrm, float(hg), float(rd)))
    return _clear_of(path, side, lambda b: b.footprint + half_body + clearance)


SWERVE_RAMP = 9.0
"""Metres of path over which the driver moves out to pass an ``on_path`` object, and back
(a lane change of 2-3 m over 9 m: curvature up to about 0.15 /m)."""


def _steer_around(
    spec: BiomeSpec,
    seed: int,
    path: FloatArray,
    half_body: float,
    build: Callable[[int, FloatArray, float, float], _Built],
) -> tuple[FloatArray, list[_Built]]:
    """Objects of the kinds with ``on_path`` on the driven path (P, 2), and the path
    bent around each: (the new path, 0.1 m spacing; the objects)."""
    kinds = [(i, o) for i, o in enumerate(spec.objects) if o.on_path > 0]
    if not kinds:
        return path, []
    # A stream of their own: the worlds of biomes without such objects stay the same.
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0x57EE2]))
    clearance = spec.driving.clearance
    s_path = arc_length(path)
    first, last = SWERVE_RAMP + 4.0, s_path[-1] - SWERVE_RAMP - 4.0
    draws: list[tuple[float, int]] = []
    for kind_i, ospec in kinds:
        n = int(rng.poisson(ospec.on_path * s_path[-1] / 10.0))
        draws += [(float(si), kind_i) for si in rng.uniform(first, max(first, last), n)]
    placed: list[_Built] = []
    for si, kind_i in sorted(draws):
        # Swerves never overlap: each needs its ramps and its own stretch of path.
        if placed and si - float(arc_length(path)[_nearest(path, placed[-1].base)]) < 30.0:
            continue
        ospec = spec.objects[kind_i]
        hg, rd = rng.uniform(*ospec.height), rng.uniform(*ospec.radius)
        side = rng.uniform(-0.6, 0.6)
        s_now = arc_length(path)
        normal = _normals(path)
        i = min(int(np.searchsorted(s_now, si)), len(path) - 1)
        obj = build(kind_i, path[i] + side * normal[i], float(hg), float(rd))
        need = obj.footprint + half_body + clearance + 0.3
        # Out to the side away from the object, flat while passing it, cosine ramps.
        away = -1.0 if side > 0 else 1.0
        shift = away * (need - abs(side))
        d = np.abs(s_now - s_now[i]) - (obj.footprint + 1.0)
        w = np.where(d <= 0, 1.0, 0.5 * (1 + np.cos(np.pi * np.clip(d / SWERVE_RAMP, 0, 1))))
        bent = resample(path + (shift * w)[:, None] * normal, 0.1)
        if _clear_of(bent, [obj], lambda b: b.footprint + half_body + clearance):
            path = bent
            placed.append(obj)
    return path, placed


def _nearest(path: FloatArray, p: FloatArray) -> int:
    """Index of the path's (P, 2) point nearest to ``p`` (2+,)."""
    return int(np.argmin(np.linalg.norm(path - p[None, :2], axis=1)))


def _normals(path: FloatArray) -> FloatArray:
    """(P, 2) unit left normals of a polyline (P, 2)."""
    tangent = np.gradient(path, axis=0)
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    return np.stack([-tangent[:, 1], tangent[:, 0]], 1)


def _close_side_objects(
    spec: BiomeSpec,
    seed: int,
    path: FloatArray,
    half_body: float,
    build: Callable[[int, FloatArray, float, float], _Built],
) -> list[_Built]:
    """Obstacles of the kinds with ``close_side`` right outside the driven path's (P, 2)
    clearance, on either side."""
    kinds = [(i, o) for i, o in enumerate(spec.objects) if o.close_side > 0]
    if not kinds:
        return []
    # A stream of their own: the worlds of biomes without such objects stay the same.
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0xC105E]))
    clearance = spec.driving.clearance
    s_path = arc_length(path)
    normal = _normals(path)
    placed: list[_Built] = []
    for kind_i, ospec in kinds:
        draws = _side_draws(rng, ospec, ospec.close_side, float(s_path[-1]), (0.1, 0.6))
        for si, sg, hg, rd, ex in draws:
            i = min(int(np.searchsorted(s_path, si)), len(path) - 1)
            # rd * 1.3 stands in for the footprint (as for path_side) until it is built.
            lateral = half_body + clearance + rd * 1.3 + ex
            placed.append(build(kind_i, path[i] + sg * lateral * normal[i], float(hg), float(rd)))
    return _clear_of(path, placed, lambda b: b.footprint + half_body + clearance)


def _ground_normals(terrain: Terrain, grid: GridSpec) -> NDArray[np.float32]:
    """(2, R, C) the terrain normal's x, y at the ground grid's cell centres."""
    res = terrain.res
    centres = grid.cell_centres().reshape(-1, 2)
    n_rows = np.ascontiguousarray(terrain.normals[:2].transpose(1, 2, 0))
    rc = np.stack([(centres[:, 1] - terrain.y0) / res, (centres[:, 0] - terrain.x0) / res], 1)
    return bilinear_rows(n_rows, rc).T.reshape(2, *grid.shape).astype(np.float32)


def _ground_stack(
    ground_fields: NDArray[np.float32], shadow: NDArray[np.float32], normals: NDArray[np.float32]
) -> NDArray[np.float32]:
    """(R, C, L - 1 + 3) channel-last ground fields, shadow and the terrain normal's x, y
    (:func:`_ground_normals`) at the BEV cell centres: what the renderer samples per
    ground pixel."""
    stack = np.concatenate([ground_fields, shadow[None], normals])
    return np.ascontiguousarray(stack.transpose(1, 2, 0))


def generate_world(
    spec: BiomeSpec,
    seed: int,
    path_length: float,
    vehicle: VehicleGeometry | None = None,
    bev_resolution: float = 0.25,
) -> World:
    """Generate a world with a driven path of at least ``path_length`` metres.

    ``vehicle`` (default: VehicleGeometry()) sets the body width kept clear of obstacles.

    Raises:
        RuntimeError: when no collision-free path can be found (a spec with obstacles so
            dense that the driver cannot pass).
    """
    vehicle = VehicleGeometry() if vehicle is None else vehicle
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0x5157]))
    lay = _layout(rng, spec, path_length)
    terrain, grid = _terrain_and_grid(rng, spec, lay, bev_resolution)
    # What depends only on the terrain, the grid and the guide curve (nothing random) runs
    # on a second core while this thread draws the random parts (the same results).
    with ThreadPoolExecutor(max_workers=1, thread_name_prefix="vstrong-world") as pool:
        trail_d = (
            pool.submit(_trail_distance, spec, grid, lay.dense_guide).result
            if spec.trail.present
            else None
        )
        normals = pool.submit(_ground_normals, terrain, grid)
        elevation = pool.submit(_elevation, terrain, grid)
        layers, ground_fields, trail_pts = _ground_layers(rng, spec, grid, lay.dense_guide, trail_d)
        materials: list[Material] = [layer.material for layer in layers]
        layer_class = np.array(
            [SIM_ONTOLOGY.id_of(layer.class_name) for layer in layers], dtype=np.int32
        )
        path, built = _objects_and_drive(
            rng, spec, seed, lay, terrain, trail_pts, vehicle, path_length
        )
        objects = _pack_objects(rng, spec, built, materials)
        shadow = _shadow_map(spec, grid, objects, pool)
        return World(
            spec=spec,
            terrain=terrain,
            ground_grid=grid,
            ground_fields=ground_fields,
            ground_layers=tuple(layers),
            shadow=shadow,
            objects=objects,
            materials=tuple(materials),
            layer_material=np.arange(len(layers), dtype=np.int32),
            layer_class=layer_class,
            path=path,
            trail=trail_pts,
            bev=_bev(grid, terrain, ground_fields, layer_class, objects, elevation.result()),
            ground_stack=_ground_stack(ground_fields, shadow, normals.result()),
        )


def _terrain_and_grid(
    rng: np.random.Generator, spec: BiomeSpec, lay: _Layout, bev_resolution: float
) -> tuple[Terrain, GridSpec]:
    """The terrain mesh over the layout's extent (whole chunks) and the ground grid (the
    BEV map's, nodes at cell centres) over the same area."""
    lo, hi = lay.lo, lay.hi
    res = spec.terrain_resolution
    n_chunks = np.ceil((hi - lo) / (CHUNK * res)).astype(int)
    cols, rows = int(n_chunks[0]) * CHUNK + 1, int(n_chunks[1]) * CHUNK + 1
    terrain = _terrain(rng, spec, float(lo[0]), float(lo[1]), rows, cols)
    g_shape = (
        int(np.ceil((rows - 1) * res / bev_resolution)),
        int(np.ceil((cols - 1) * res / bev_resolution)),
    )
    return terrain, GridSpec((float(lo[0]), float(lo[1])), bev_resolution, g_shape)


def _objects_and_drive(
    rng: np.random.Generator,
    spec: BiomeSpec,
    seed: int,
    lay: _Layout,
    terrain: Terrain,
    trail_pts: FloatArray | None,
    vehicle: VehicleGeometry,
    path_length: float,
) -> tuple[FloatArray, list[_Built]]:
    """Scatter and build the obstacles, drive the path (P, 2) through them, and add the
    ones lining it: the path and the objects that stay."""
    placements = _scatter_objects(rng, spec, lay)
    rng_obj = np.random.default_rng(np.random.SeedSequence([seed, 0x0B1E]))

    def build(
        kind_i: int, p: FloatArray, hgt: float, rad: float, ground: float | None = None
    ) -> _Built:
        return _build_object(rng_obj, spec, terrain, kind_i, p, hgt, rad, ground)

    # The terrain heights of all placements in one call (elementwise: the same values).
    grounds = terrain.height(np.array([p for _, p, _, _ in placements]).reshape(-1, 2))
    built = [build(*pl, float(z)) for pl, z in zip(placements, grounds, strict=True)]
    if trail_pts is not None:
        keep_out = 0.5 * spec.trail.width + spec.trail.edge_noise + 0.3
        built = _clear_of(trail_pts, built, lambda b: keep_out + b.footprint)
    start_xy = np.array(
        [
            np.interp(START_BACK, lay.s_guide, lay.dense_guide[:, 0]),
            np.interp(START_BACK, lay.s_guide, lay.dense_guide[:, 1]),
        ]
    )
    d0 = np.array([_norm(b.base[:2] - start_xy) for b in built])
    built = [b for b, di in zip(built, d0, strict=True) if di > b.footprint + 6.0]
    half_body = 0.5 * vehicle.width
    path, built = _drive(rng, spec, lay, built, trail_pts, half_body, path_length + 15.0)
    path, on_path = _steer_around(spec, seed, path, half_body, build)
    if on_path:
        # The bent path keeps the guarantee: what it now passes too close to goes.
        clearance = spec.driving.clearance
        built = _clear_of(path, built, lambda b: b.footprint + half_body + clearance)
        built += on_path
    built += _path_side_objects(rng, spec, path, trail_pts, half_body, build)
    built += _close_side_objects(spec, seed, path, half_body, build)
    return path, built


def _plan_off_trail(
    spec: BiomeSpec,
    built: list[_Built],
    guide: FloatArray,
    s_guide: FloatArray,
    trail_pts: FloatArray | None,
    lo: FloatArray,
    hi: FloatArray,
    inflate: float,
    path_total: float,
) -> FloatArray:
    res = 0.5
    shape = (int(np.ceil((hi[1] - lo[1]) / res)), int(np.ceil((hi[0] - lo[0]) / res)))
    grid = GridSpec((float(lo[0]), float(lo[1])), res, shape)
    d_guide = _grid_polyline_distance(guide, grid, 40.0)
    cost = 1.0 + 0.03 * np.minimum(d_guide, 30.0) ** 2
    cost[d_guide >= 25.0] = np.inf  # a corridor keeps the route near the guide
    free = np.full(shape, 1e3)
    for b in built:
        base, foot = b.base, b.footprint
        reach = foot + inflate + 6.0
        r0, c0 = grid.world_to_cell(base[:2] - reach)[0]
        r1, c1 = grid.world_to_cell(base[:2] + reach)[0] + 1
        if r1 <= r0 or c1 <= c0:
            continue
        ys = grid.origin[1] + (np.arange(r0, r1) + 0.5) * res
        xs = grid.origin[0] + (np.arange(c0, c1) + 0.5) * res
        d = np.hypot(xs[None, :] - base[0], ys[:, None] - base[1]) - foot
        free[r0:r1, c0:c1] = np.minimum(free[r0:r1, c0:c1], d)
    cost = cost + 4.0 * np.exp(-np.maximum(free - inflate, 0.0) / 1.5)
    cost[free < inflate + 0.5] = np.inf
    if trail_pts is not None and spec.driving.trail_preference > 0:
        d_trail = _grid_polyline_distance(trail_pts, grid, 10.0)
        on = d_trail < 0.5 * spec.trail.width - 1.0
        cost[on] *= 1.0 - 0.7 * spec.driving.trail_preference
    # Route between waypoints along the guide, each leg in a window around its stretch of
    # the guide: a long, looping guide then cannot be short-cut where it passes itself,
    # and each leg's search stays small.
    leg = 40.0
    s_stop = min(START_BACK + path_total * 1.4, s_guide[-1] - 1.0)
    s_way = np.append(np.arange(START_BACK, s_stop, leg), s_stop)
    way_idx = []
    for k, sw in enumerate(s_way):
        i = int(np.searchsorted(s_guide, sw))
        if k > 0:  # a waypoint inside an obstacle's inflation moves along the guide
            j_end = min(int(np.searchsorted(s_guide, sw + 20.0)), len(guide) - 1)
            while i < j_end and not np.isfinite(cost[tuple(grid.world_to_cell(guide[i])[0])]):
                i += 1
        way_idx.append(min(i, len(guide) - 1))
    pieces = [guide[way_idx[0]][None]]
    for a, b in itertools.pairwise(way_idx):
        seg = guide[a : b + 1]
        lo_rc = np.floor((seg.min(0)[::-1] - 30.0 - np.array(grid.origin)[::-1]) / res)
        hi_rc = np.ceil((seg.max(0)[::-1] + 30.0 - np.array(grid.origin)[::-1]) / res)
        r0, c0 = (int(v) for v in np.maximum(lo_rc, 0))
        r1, c1 = (int(v) for v in np.minimum(hi_rc, np.array(shape)))
        sub = cost[r0:r1, c0:c1].copy()
        rc_a = tuple(int(v) for v in grid.world_to_cell(guide[a])[0] - (r0, c0))
        rc_b = tuple(int(v) for v in grid.world_to_cell(guide[b])[0] - (r0, c0))
        sub[rc_a] = sub[rc_b] = 1.0
        route = plan_route(sub, rc_a, rc_b) + np.array([r0, c0])  # type: ignore[arg-type]
        xy = np.stack(
            [
                grid.origin[0] + (route[:, 1] + 0.5) * res,
                grid.origin[1] + (route[:, 0] + 0.5) * res,
            ],
            1,
        )
        pieces.append(xy[1:])
    xy = np.concatenate(pieces)
    # Smooth like a driver (~3 m).
    return smooth_path(xy, 3.0)


def _pack_objects(
    rng: np.random.Generator, spec: BiomeSpec, built: list[_Built], materials: list[Material]
) -> ObjectMeshes:
    body_mat, trunk_mat = [], []
    for ospec in spec.objects:
        materials.append(ospec.material)
        body_mat.append(len(materials) - 1)
        if ospec.trunk is not None:
            materials.append(ospec.trunk)
            trunk_mat.append(len(materials) - 1)
        else:
            trunk_mat.append(body_mat[-1])
    tris, part_len, part_cls, part_mat, part_obj = [], [], [], [], []
    for i, (kind_i, _, parts, _, _) in enumerate(built):
        for t, cname, part in parts:
            tris.append(t)
            part_len.append(len(t))
            part_cls.append(SIM_ONTOLOGY.id_of(cname))
            part_mat.append(trunk_mat[kind_i] if part == "trunk" else body_mat[kind_i])
            part_obj.append(i)
    n = len(built)
    tint = (1.0 + rng.normal(0, 0.08, (n, 3)) + rng.normal(0, 0.12, (n, 1))).astype(np.float32)
    if tris:
        T = np.concatenate(tris)
        nrm = np.cross(T[:, 1] - T[:, 0], T[:, 2] - T[:, 0])
        nrm /= np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-12)

        def per_triangle(values: list[int]) -> NDArray[np.int32]:
            return np.repeat(np.array(values, np.int32), part_len)

        return ObjectMeshes(
            T,
            per_triangle(part_cls),
            per_triangle(part_mat),
            per_triangle(part_obj),
            nrm,
            np.array([b.base for b in built]),
            _bounding_spheres(T, [len(b.vertices) for b in built]),
            np.array([b.footprint for b in built]),
            np.array([SIM_ONTOLOGY.id_of(b.parts[0][1]) for b in built], np.int32),
            tint,
        )
    z = np.zeros
    return ObjectMeshes(
        z((0, 3, 3)),
        z(0, np.int32),
        z(0, np.int32),
        z(0, np.int32),
        z((0, 3)),
        z((0, 3)),
        z((0, 4)),
        z(0),
        z(0, np.int32),
        z((0, 3), np.float32),
    )


def _bounding_spheres(tris: FloatArray, n_vertices: list[int]) -> FloatArray:
    """(N, 4) sphere (x, y, z, r) around each object's vertices: centred on its bounding
    box, radius to the farthest vertex; the objects' vertices are ``tris`` (T, 3, 3) in
    runs of ``n_vertices``."""
    v = tris.reshape(-1, 3)
    start = np.cumsum(n_vertices) - n_vertices
    c = 0.5 * (np.minimum.reduceat(v, start, axis=0) + np.maximum.reduceat(v, start, axis=0))
    dist = np.linalg.norm(v - np.repeat(c, n_vertices, axis=0), axis=1)
    return np.concatenate([c, np.maximum.reduceat(dist, start)[:, None]], axis=1)


def _disc_cells(
    grid: GridSpec, xy: FloatArray, radius: FloatArray
) -> tuple[NDArray[np.int64], NDArray[np.int64], FloatArray]:
    """The grid cells in the square window around each of K discs (centres (K, 2), radii
    (K,)), all discs at once: (N,) flat cell index, (N,) disc index and (N,) distance of
    the cell centre to its disc's centre. Discs come in order, each window row by row."""
    res = grid.resolution
    ox, oy = grid.origin
    R, C = grid.shape
    x, y = xy[:, 0], xy[:, 1]
    c0 = np.maximum(np.floor((x - radius - ox) / res), 0).astype(np.int64)
    c1 = np.minimum(np.ceil((x + radius - ox) / res) + 1, C).astype(np.int64)
    r0 = np.maximum(np.floor((y - radius - oy) / res), 0).astype(np.int64)
    r1 = np.minimum(np.ceil((y + radius - oy) / res) + 1, R).astype(np.int64)
    w, h = np.maximum(c1 - c0, 0), np.maximum(r1 - r0, 0)
    # One run of w cells per window row: the run's disc and row, then its cells.
    run_disc = np.repeat(np.arange(len(xy)), h)
    run_row = r0[run_disc] + (np.arange(len(run_disc)) - np.repeat(np.cumsum(h) - h, h))
    run_w = w[run_disc]
    run_start = np.cumsum(run_w) - run_w
    disc = np.repeat(run_disc, run_w)
    col = np.arange(len(disc)) - np.repeat(run_start - c0[run_disc], run_w)
    dy = np.repeat((oy + (run_row + 0.5) * res) - y[run_disc], run_w)
    d = np.hypot((ox + (col + 0.5) * res) - x[disc], dy)
    return np.repeat(run_row * C, run_w) + col, disc, d


def _shadow_map(
    spec: BiomeSpec, grid: GridSpec, objects: ObjectMeshes, pool: Executor | None = None
) -> NDArray[np.float32]:
    """Soft object shadows and contact darkening on the ground (1 = fully lit); with a
    ``pool``, half of the objects are drawn on its thread."""
    li = spec.lighting
    elev, azim = np.radians(li.sun_elevation), np.radians(li.sun_azimuth)
    away = -np.array([np.cos(azim), np.sin(azim)]) / np.tan(elev)

    def occlusion(sel: slice) -> NDArray[np.float32]:
        # Each object darkens a disc where its bulk shades the ground and a smaller one at
        # its foot; overlaps keep the darkest (a maximum: neither the order nor the split
        # matters, and rounding to float32 first gives the same maximum).
        occ = np.zeros(grid.shape, np.float32)
        occ_flat = occ.reshape(-1)
        sphere, centre, foot = objects.sphere[sel], objects.centre[sel], objects.footprint[sel]
        h = sphere[:, 2] - centre[:, 2]
        rr = 0.8 * sphere[:, 3]
        cell, k, d = _disc_cells(grid, sphere[:, :2] + away * h[:, None], rr * 1.5)
        np.maximum.at(occ_flat, cell, np.clip(1.2 - d / rr[k], 0, 1).astype(np.float32))
        cell, k, d = _disc_cells(grid, centre[:, :2], foot * 2 + 0.5)
        contact = 0.5 * np.clip(1 - (d - foot[k]) / (foot[k] + 0.5), 0, 1)
        np.maximum.at(occ_flat, cell, contact.astype(np.float32))
        return occ

    half = len(objects.centre) // 2
    if pool is None:
        occ = occlusion(slice(None))
    else:
        first = pool.submit(occlusion, slice(0, half))
        occ = np.maximum(occlusion(slice(half, None)), first.result())
    occ = cv2.GaussianBlur(occ, (0, 0), 1.5)
    return (1.0 - li.shadow_strength * np.clip(occ, 0, 1)).astype(np.float32)


def _elevation(terrain: Terrain, grid: GridSpec) -> NDArray[np.float32]:
    """(R, C) terrain height at the ground grid's cell centres (the BEV map's elevation)."""
    return terrain.height(grid.cell_centres()).astype(np.float32)


def _bev(
    grid: GridSpec,
    terrain: Terrain,
    fields: NDArray[np.float32],
    layer_class: NDArray[np.int32],
    objects: ObjectMeshes,
    elevation: NDArray[np.float32] | None = None,
) -> BevMap:
    top = np.zeros(grid.shape, np.int64)
    for k in range(fields.shape[0]):
        top[fields[k] > 0] = k + 1
    classes = layer_class[top].astype(np.uint8)
    # A cell is lethal when any part of an object's footprint disc overlaps it: cell
    # centres within radius + half a cell diagonal. It gets the class of the last such
    # object (the objects' order decides overlaps).
    pad = grid.resolution * 0.7072
    reach = objects.footprint + pad
    cell, k, d = _disc_cells(grid, objects.centre[:, :2], reach)
    hit = d <= reach[k]
    last = np.full(classes.size, -1, np.int64)
    np.maximum.at(last, cell[hit], k[hit])
    lethal = (last >= 0).reshape(grid.shape)
    classes.reshape(-1)[lethal.reshape(-1)] = objects.footprint_class[last[last >= 0]]
    if elevation is None:
        elevation = _elevation(terrain, grid)
    return BevMap(grid=grid, classes=classes, lethal=lethal, elevation=elevation)
