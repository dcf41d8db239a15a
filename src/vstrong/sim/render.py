"""Rendering a world from a camera pose: RGB (textured, lit, hazed), depth and labels.

The rasteriser (raster.py) decides which triangle each pixel sees; shading then works out
each pixel's surface (ground layer or object part), texture, light and haze. Both steps
have a numpy path (the reference, and the fallback without numba) and numba kernels
(raster.py, kernels.py) that repeat its arithmetic exactly, so the backends give
identical images; the matrix products and exp stay numpy in both.
"""

from __future__ import annotations

import copy
import threading
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from vstrong.geometry import CameraIntrinsics, make_se3, se3_inverse
from vstrong.logs import VehicleGeometry
from vstrong.sim import kernels, textures
from vstrong.sim.biome import BiomeSpec, Material
from vstrong.sim.classes import EGO, SKY
from vstrong.sim.raster import Backend, clip_near, numba_available, raster_camera_numba, rasterise
from vstrong.sim.world import CHUNK, EDGE_JITTER, Terrain, World

FloatArray = NDArray[np.float64]
NEAR = 0.05
SHADE_BLOCK = 16384  # pixels shaded at once
PUDDLE_TILE = 14.0  # metres per tile of the puddle field: puddles of a few metres
PATCH_TILE = 23.0  # metres per tile of the ground's colour variation
SOFT_CLASSES = (10, 12)  # bush and foliage: they scatter light (wrapped lighting)
HOOD_MATERIAL = Material(
    color=(38, 44, 40), color2=(58, 64, 60), texture="smooth", texture_scale=3.0, contrast=0.3
)


def default_intrinsics(width: int, height: int, hfov_deg: float = 80.0) -> CameraIntrinsics:
    """A distortion-free pinhole with square pixels and the given horizontal field of view."""
    fx = 0.5 * width / np.tan(np.radians(hfov_deg) / 2)
    return CameraIntrinsics(width, height, float(fx), float(fx), (width - 1) / 2, (height - 1) / 2)


def camera_mount(x: float, height: float, pitch_deg: float) -> FloatArray:
    """T_vehicle_camera (4, 4) of an OpenCV camera at (x, 0, height), looking forward and
    pitched down by ``pitch_deg``."""
    p = np.radians(pitch_deg)
    c, s = np.cos(p), np.sin(p)
    # Columns: camera x (right), y (down), z (forward) expressed in the vehicle frame.
    R = np.array([[0.0, -s, c], [-1.0, 0.0, 0.0], [0.0, -c, -s]])
    return make_se3(R, np.array([x, 0.0, height]))


def hood_triangles(vehicle: VehicleGeometry, x_start: float) -> FloatArray:
    """(T, 3, 3) triangles of the ego vehicle's bonnet in the vehicle frame: a gently
    domed surface from ``x_start`` to the front of the body, narrowing at the nose."""
    front = vehicle.length - vehicle.rear_overhang
    nx, ny = 8, 10
    a = np.linspace(0.0, 1.0, nx + 1)
    b = np.linspace(-1.0, 1.0, ny + 1)
    A, B = np.meshgrid(a, b, indexing="ij")
    half = 0.5 * vehicle.width * (0.92 - 0.12 * A**3)
    X = x_start + (front - x_start) * A
    Y = B * half
    Z = 1.15 - 0.17 * A**2 - 0.10 * np.abs(B) ** 3
    V = np.stack([X, Y, Z], -1)
    quads = []
    for i in range(nx):
        for j in range(ny):
            p00, p01, p10, p11 = V[i, j], V[i, j + 1], V[i + 1, j], V[i + 1, j + 1]
            quads += [[p00, p10, p11], [p00, p11, p01]]
    return np.array(quads)


def _xform(p: FloatArray, R: FloatArray, t: FloatArray | None = None) -> FloatArray:
    """R p + t for points (..., 3).

    In blocks of rows with a contiguous R^T: numpy's matmul is ~30x slower with a
    transposed view, and large blocks fall out of the cache."""
    shp = p.shape
    flat = np.ascontiguousarray(p).reshape(-1, 3)
    Rt = np.ascontiguousarray(np.asarray(R, dtype=flat.dtype).T)
    out = np.empty_like(flat)
    for b0 in range(0, len(flat), SHADE_BLOCK):
        blk = flat[b0 : b0 + SHADE_BLOCK] @ Rt
        if t is not None:
            blk += t
        out[b0 : b0 + SHADE_BLOCK] = blk
    return out.reshape(shp)


def _lin(rgb: tuple[int, int, int] | NDArray[np.floating]) -> FloatArray:
    return (np.asarray(rgb, dtype=np.float64) / 255.0) ** 2.2


_SRGB_LUT = np.clip(np.rint(255.0 * np.linspace(0, 1, 4096) ** (1 / 2.2)), 0, 255).astype(np.uint8)


@dataclass
class RenderOutput:
    rgb: NDArray[np.uint8]
    """(H, W, 3) sRGB."""
    depth: NDArray[np.float32]
    """(H, W) metres along the optical axis; NaN where nothing is seen (sky)."""
    label: NDArray[np.uint8]
    """(H, W) class ids (classes.SIM_ONTOLOGY)."""


@dataclass(frozen=True)
class Look:
    """Everything about a frame's appearance that is not geometry: light, sky, haze,
    material colours and puddles (built by :meth:`Renderer.look` from a biome spec of the
    same world, so domain randomisation can vary it from frame to frame)."""

    spec: BiomeSpec
    sun_lin: NDArray[np.float32]
    ambient_lin: NDArray[np.float32]
    haze_lin: NDArray[np.float32]
    mat_lin: tuple[tuple[NDArray[np.float32], NDArray[np.float32]], ...]
    puddle_threshold: float
    """Puddle-field value above which the trail is under water (inf: no puddles)."""
    shadow_scale: float
    """This look's shadow strength relative to the one baked into the world's shadows."""
    overgrown_threshold: float = float("inf")
    """Overgrowth-field value above which the trail shows the base ground."""
    two_track: float = 0.0
    """Rut half-width of a two-track trail, metres (0: none)."""


@dataclass(frozen=True)
class _KernelTables:
    """The materials and their textures packed for the numba kernels (kernels.py)."""

    flat: NDArray[np.float32]
    """All needed textures' mip pyramids, one after the other."""
    offsets: NDArray[np.int64]
    """(T, LEVELS) start of each texture's level in ``flat``."""
    sizes: NDArray[np.int64]
    """(T, LEVELS) side of each level."""
    mat_tex: NDArray[np.int64]
    """(M,) row of each material's texture in offsets / sizes."""
    mat_inv: NDArray[np.float32]
    """(M,) 1 / texture_scale."""
    mat_tpp: NDArray[np.float32]
    """(M,) texels of level 0 per metre: SIZE / texture_scale."""
    mat_contrast: NDArray[np.float32]
    """(M,) contrast."""
    dirt: int
    """Row of the dirt texture (the ground layers' edge jitter)."""


def _kernel_tables(materials: tuple[Material, ...]) -> _KernelTables | None:
    """Tables for the kernels, or None where they would not match the numpy path bit for
    bit: a contrast that is not a plain Python number (numpy would compute its albedo in
    float64) or a texture side that is not a power of two."""
    if not all(type(m.contrast) in (int, float) for m in materials):
        return None
    names = list(dict.fromkeys([m.texture for m in materials] + ["dirt"]))
    flats, offsets, sizes, base = [], [], [], 0
    for name in names:
        flat, off, size = textures.texture_pyramid(name)
        if np.any(size & (size - 1)):
            return None
        flats.append(flat)
        offsets.append(off + base)
        sizes.append(size)
        base += len(flat)
    return _KernelTables(
        flat=np.concatenate(flats),
        offsets=np.stack(offsets),
        sizes=np.stack(sizes),
        mat_tex=np.array([names.index(m.texture) for m in materials], np.int64),
        mat_inv=np.array([np.float32(1.0 / m.texture_scale) for m in materials], np.float32),
        mat_tpp=np.array(
            [np.float32(textures.SIZE / m.texture_scale) for m in materials], np.float32
        ),
        mat_contrast=np.array([np.float32(m.contrast) for m in materials], np.float32),
        dirt=names.index("dirt"),
    )


def _frustum_planes(camera: CameraIntrinsics) -> FloatArray:
    """(4, 3) unit inward normals of the frustum's side planes in the camera frame (through
    the camera centre), for sphere culling."""
    W_, H_ = camera.width, camera.height
    planes = np.array(
        [
            [camera.fx, 0, camera.cx + 0.5],
            [-camera.fx, 0, W_ - 0.5 - camera.cx],
            [0, camera.fy, camera.cy + 0.5],
            [0, -camera.fy, H_ - 0.5 - camera.cy],
        ]
    )
    return planes / np.linalg.norm(planes, axis=1, keepdims=True)


class Renderer:
    """Renders a :class:`World` through a camera rigidly mounted on the vehicle."""

    def __init__(
        self,
        world: World,
        camera: CameraIntrinsics,
        T_vehicle_camera: FloatArray,
        vehicle: VehicleGeometry,
        ego_hood: bool = True,
        backend: Backend = "auto",
        image_noise: float = 2.0,
        noise_seed: int = 0,
        patch_tint: float = 0.0,
        ego_parts: Sequence[FloatArray] | None = None,
        noise_stream: int = 0,
    ) -> None:
        """``ego_parts``: the own vehicle's triangle sets (T, 3, 3) in the vehicle frame
        (default, with ``ego_hood``: the bonnet ahead of this camera); ``noise_stream``
        gives each camera of a rig its own sensor noise (0: that of a one-camera log)."""
        self.world, self.backend, self.vehicle = world, backend, vehicle
        self.image_noise, self.noise_seed = image_noise, noise_seed
        spec = world.spec
        self._chunk_terrain(world.terrain)
        if ego_parts is None and ego_hood:
            ego_parts = [hood_triangles(vehicle, float(T_vehicle_camera[0, 3]) - 0.1)]
        self._set_camera(camera, T_vehicle_camera, ego_parts or [], noise_stream)
        li_ = spec.lighting
        el, az = np.radians(li_.sun_elevation), np.radians(li_.sun_azimuth)
        # The sun's direction is the world's (its shadows are baked into the ground).
        self.sun = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
        self.materials = (*world.materials, HOOD_MATERIAL)
        self.hood_material = len(self.materials) - 1
        self.patch_tint = float(patch_tint)
        self.rut_offset = 0.5 * vehicle.track_width  # the trail driver keeps near the centre
        self.trail_layer = len(world.ground_layers) - 1 if spec.trail.present else -1
        self.default_look = self.look(spec)
        # One holder, shared by the renderers of a rig's cameras (for_camera copies the
        # reference): the tables depend on the materials only.
        self._tables: dict[str, _KernelTables | None] = {}
        self._tables_lock = threading.Lock()

    def _set_camera(
        self,
        camera: CameraIntrinsics,
        T_vehicle_camera: FloatArray,
        ego_parts: Sequence[FloatArray],
        noise_stream: int,
    ) -> None:
        """Everything that belongs to the camera: rays, frustum, the own vehicle in its
        frame and its sensor noise."""
        if camera.has_distortion:
            raise ValueError("the simulator renders distortion-free pinhole images")
        self.camera = camera
        self.T_vehicle_camera = np.asarray(T_vehicle_camera, dtype=np.float64)
        W, H = camera.width, camera.height
        u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
        self.rays = np.stack(
            [(u - camera.cx) / camera.fx, (v - camera.cy) / camera.fy, np.ones_like(u)], -1
        )
        self.ray_norm = np.linalg.norm(self.rays, axis=-1)
        T_cv = se3_inverse(self.T_vehicle_camera)
        # Part by part: a front camera's bonnet then gets the bits of a one-camera log.
        parts = [_xform(p, T_cv[:3, :3], T_cv[:3, 3]) for p in ego_parts if len(p)]
        self.hood_cam = np.concatenate(parts) if parts else np.zeros((0, 3, 3))
        self.planes = _frustum_planes(camera)
        key = [self.noise_seed, 0x1A6E] + ([noise_stream] if noise_stream else [])
        rng = np.random.default_rng(np.random.SeedSequence(key))
        self.noise_field = (
            np.rint(rng.normal(0, self.image_noise, (H + 32, W + 32, 3))).astype(np.int16)
            if self.image_noise > 0
            else None
        )

    def for_camera(
        self,
        camera: CameraIntrinsics,
        T_vehicle_camera: FloatArray,
        ego_parts: Sequence[FloatArray],
        noise_stream: int,
    ) -> Renderer:
        """A renderer of the same world, look and kernel tables through another camera of
        the rig (the terrain chunks and materials are shared, not rebuilt)."""
        other = copy.copy(self)
        other._set_camera(camera, T_vehicle_camera, ego_parts, noise_stream)
        return other

    def _chunk_terrain(self, ter: Terrain) -> None:
        """Terrain chunks (the culling unit): a vertex template and a triangle template
        shared by all chunks, each chunk's first vertex and its bounding sphere."""
        R, C = ter.heights.shape
        self.vertices = ter.vertices
        self.n_cr, self.n_cc = (R - 1) // CHUNK, (C - 1) // CHUNK
        ii, jj = np.meshgrid(np.arange(CHUNK + 1), np.arange(CHUNK + 1), indexing="ij")
        self.v_template = (ii * C + jj).reshape(-1)
        li, lj = np.meshgrid(np.arange(CHUNK), np.arange(CHUNK), indexing="ij")
        a = (li * (CHUNK + 1) + lj).reshape(-1)
        b, c, d = a + 1, a + CHUNK + 2, a + CHUNK + 1
        self.t_template = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
        ci, cj = np.meshgrid(np.arange(self.n_cr), np.arange(self.n_cc), indexing="ij")
        self.chunk_base = (ci * CHUNK * C + cj * CHUNK).reshape(-1)
        hv = ter.heights[: self.n_cr * CHUNK + 1, : self.n_cc * CHUNK + 1]
        # Chunk height ranges (blocks share their border rows / columns).
        zmin = np.empty((self.n_cr, self.n_cc))
        zmax = np.empty((self.n_cr, self.n_cc))
        for i in range(self.n_cr):
            rows = hv[i * CHUNK : (i + 1) * CHUNK + 1]
            for j in range(self.n_cc):
                block = rows[:, j * CHUNK : (j + 1) * CHUNK + 1]
                zmin[i, j], zmax[i, j] = block.min(), block.max()
        # The sphere is centred at mid-range height, so it bounds every vertex.
        zc = (0.5 * (zmin + zmax)).reshape(-1)
        zr = (zmax - zmin).reshape(-1)
        half = 0.5 * CHUNK * ter.res
        self.chunk_sphere = np.stack(
            [
                ter.x0 + (cj.reshape(-1) * CHUNK) * ter.res + half,
                ter.y0 + (ci.reshape(-1) * CHUNK) * ter.res + half,
                zc,
                np.sqrt(2 * half**2 + (0.5 * zr) ** 2),
            ],
            1,
        )

    def look(self, spec: BiomeSpec) -> Look:
        """The appearance of ``spec``, which must be this world's spec or a re-coloured
        copy of it (same ground layers and object kinds: only colours and light differ)."""
        li_ = spec.lighting
        sky = 0.5 * _lin(li_.sky_zenith) + 0.5 * _lin(li_.sky_horizon)
        mats = [g.material for g in spec.ground[: len(self.world.ground_layers)]]
        if spec.trail.present and spec.trail.layer is not None:
            mats = [*mats[: len(self.world.ground_layers) - 1], spec.trail.layer.material]
        for o in spec.objects:
            mats += [o.material] + ([o.trunk] if o.trunk is not None else [])
        mats.append(HOOD_MATERIAL)
        if len(mats) != len(self.materials):
            raise ValueError("a look's spec must have the world's ground layers and objects")
        # The puddle field is ~N(0.5, 0.18) (textures._normalise): this threshold puts the
        # asked-for fraction of the trail under water.
        from scipy.special import ndtri

        p, og = spec.trail.puddles, spec.trail.overgrown
        baked = self.world.spec.lighting.shadow_strength
        return Look(
            spec=spec,
            sun_lin=(_lin(li_.sun_color) * li_.sun_intensity).astype(np.float32),
            ambient_lin=(li_.ambient * sky / max(float(np.mean(sky)), 1e-6)).astype(np.float32),
            haze_lin=_lin(spec.haze.color).astype(np.float32),
            mat_lin=tuple(
                (_lin(m.color).astype(np.float32), _lin(m.color2).astype(np.float32)) for m in mats
            ),
            puddle_threshold=float(0.5 + 0.18 * ndtri(1.0 - p)) if p > 0 else float("inf"),
            shadow_scale=li_.shadow_strength / baked if baked > 0 else 1.0,
            overgrown_threshold=float(0.5 + 0.18 * ndtri(1.0 - og)) if og > 0 else float("inf"),
            two_track=spec.trail.two_track if spec.trail.present else 0.0,
        )

    def use_kernels(self) -> bool:
        """Whether to shade with the numba kernels: backend numba (waits for them to load),
        or auto once they have loaded (until then numpy shades the same bits); never with
        backend numpy or without numba."""
        if self.backend == "numpy" or not numba_available():
            return False
        if self.backend == "numba":
            kernels.warm_up()
            return True
        return kernels.ready(start=True)

    def _use_raster_kernel(self) -> bool:
        """Whether to rasterise with the numba kernel (waiting for it to load): backend
        numba or auto, with numba."""
        if self.backend == "numpy" or not numba_available():
            return False
        kernels.wait_for_rasteriser()
        return True

    def kernel_tables(self) -> _KernelTables | None:
        """The numba kernels' tables (built once, thread-safe), or None where the numpy
        path shades (see :meth:`use_kernels`, and materials the kernels cannot match)."""
        if not self.use_kernels():
            return None
        if "built" not in self._tables:
            with self._tables_lock:
                if "built" not in self._tables:
                    self._tables["built"] = _kernel_tables(self.materials)
        return self._tables["built"]

    # -- geometry ----------------------------------------------------------------------
    def _visible_spheres(self, spheres: FloatArray, T_cw: FloatArray) -> NDArray[np.bool_]:
        c = _xform(spheres[:, :3], T_cw[:3, :3], T_cw[:3, 3])
        r = spheres[:, 3]
        ok = (c[:, 2] > -r) & (np.linalg.norm(c, axis=1) < self.world.spec.view_distance + r)
        for p in self.planes:
            ok &= c @ p > -r
        return ok

    def triangles(
        self, T_world_camera: FloatArray
    ) -> tuple[FloatArray, NDArray[np.int64], int, int]:
        """Camera-frame triangles (T, 3, 3) of everything possibly visible: terrain, then
        objects, then the own vehicle; with the object triangle indices and the two counts."""
        T_cw = se3_inverse(T_world_camera)
        R, t = T_cw[:3, :3], T_cw[:3, 3]
        chunks = np.nonzero(self._visible_spheres(self.chunk_sphere, T_cw))[0]
        vidx = self.chunk_base[chunks][:, None] + self.v_template[None]
        vc = _xform(np.take(self.vertices, vidx, axis=0), R, t)  # (n, 289, 3)
        ter = np.take(vc, self.t_template, axis=1).reshape(-1, 3, 3)
        obj = self.world.objects
        vis = self._visible_spheres(obj.sphere, T_cw) if len(obj.sphere) else np.zeros(0, bool)
        oidx = np.nonzero(vis[obj.tri_object])[0] if len(obj.tri_object) else np.zeros(0, np.int64)
        oc = _xform(np.take(obj.tris, oidx, axis=0), R, t)
        return np.concatenate([ter, oc, self.hood_cam]), oidx, len(ter), len(oc)

    def rasterise(
        self, T_world_camera: FloatArray
    ) -> tuple[FloatArray, NDArray[np.int64], NDArray[np.int64], int, int]:
        """Inverse depth (H, W) and, per pixel, the index into :meth:`triangles`' list (-1 none)."""
        cam = self.camera
        tris, oidx, n_ter, n_obj = self.triangles(T_world_camera)
        tris, src = clip_near(tris, NEAR)
        if self._use_raster_kernel():
            # Projection, on-screen test and rasterisation in one pass (the same bits as
            # the numpy steps below).
            assert raster_camera_numba is not None
            wbuf = np.zeros((cam.height, cam.width))
            pix_src = np.full((cam.height, cam.width), -1, np.int64)
            raster_camera_numba(
                np.ascontiguousarray(tris), src, cam.fx, cam.fy, cam.cx, cam.cy,
                cam.width, cam.height, wbuf, pix_src,
            )  # fmt: skip
            return wbuf, pix_src, oidx, n_ter, n_obj
        z = tris[..., 2]
        u = cam.fx * tris[..., 0] / z + cam.cx
        v = cam.fy * tris[..., 1] / z + cam.cy
        # Reductions over a length-3 axis are slow in numpy; pairwise max / min are not.
        umax = np.maximum(np.maximum(u[:, 0], u[:, 1]), u[:, 2])
        umin = np.minimum(np.minimum(u[:, 0], u[:, 1]), u[:, 2])
        vmax = np.maximum(np.maximum(v[:, 0], v[:, 1]), v[:, 2])
        vmin = np.minimum(np.minimum(v[:, 0], v[:, 1]), v[:, 2])
        on = np.nonzero(
            (umax >= -0.5) & (umin <= cam.width - 0.5) & (vmax >= -0.5) & (vmin <= cam.height - 0.5)
        )[0]
        uv = np.empty((len(on), 3, 2))
        uv[..., 0] = np.take(u, on, axis=0)
        uv[..., 1] = np.take(v, on, axis=0)
        wbuf, tri = rasterise(uv, 1.0 / np.take(z, on, axis=0), cam.width, cam.height, self.backend)
        src_on = src[on]
        pix_src = np.where(tri >= 0, src_on[np.maximum(tri, 0)], -1)
        return wbuf, pix_src, oidx, n_ter, n_obj

    # -- shading -----------------------------------------------------------------------
    def _albedo(
        self,
        mat: NDArray[np.int64],
        st: NDArray[np.float32],
        texels: NDArray[np.float32],
        macro_too: NDArray[np.bool_],
        look: Look,
    ) -> NDArray[np.float32]:
        """Linear albedo (N, 3) of points with material ids (N,) and tile coordinates in
        metres (N, 2); ``macro_too`` (N,) adds a second, larger sample (for the ground)."""
        out = np.empty((len(mat), 3), np.float32)
        for m in np.unique(mat):
            sel = np.nonzero(mat == m)[0]
            M = self.materials[m]
            inv = np.float32(1.0 / M.texture_scale)
            s, t = st[sel, 0] * inv, st[sel, 1] * inv
            tp = texels[sel] * np.float32(textures.SIZE / M.texture_scale)
            k = textures.sample(M.texture, s, t, tp) - np.float32(0.5)
            mac = np.nonzero(macro_too[sel])[0]
            if mac.size:
                # A second, rotated and larger sample breaks up the tiling.
                sm, tm = s[mac], t[mac]
                macro = textures.sample(
                    M.texture,
                    0.23 * (0.8 * sm - 0.6 * tm) + 0.37,
                    0.23 * (0.6 * sm + 0.8 * tm) + 0.11,
                    tp[mac] * 0.23,
                )
                k[mac] = 0.7 * k[mac] + 0.5 * (macro - 0.5)
            k = np.clip(0.5 + M.contrast * k, 0.0, 1.0)
            c1, c2 = look.mat_lin[m]
            out[sel] = (c1[None] + (c2 - c1)[None] * k[:, None]) * (0.75 + 0.5 * k)[:, None]
        return out

    def _albedo_numba(
        self,
        mat: NDArray[np.int64],
        st: NDArray[np.float32],
        texels: FloatArray,
        macro_too: NDArray[np.bool_],
        look: Look,
        tables: _KernelTables,
    ) -> NDArray[np.float32]:
        """:meth:`_albedo` in one numba pass (the same bits)."""
        assert kernels.albedo_numba is not None
        out = np.empty((len(mat), 3), np.float32)
        kernels.albedo_numba(
            mat, st, texels, macro_too, tables.mat_tex, tables.mat_inv, tables.mat_tpp,
            tables.mat_contrast, np.stack([c1 for c1, _ in look.mat_lin]),
            np.stack([c2 for _, c2 in look.mat_lin]), tables.flat, tables.offsets,
            tables.sizes, out,
        )  # fmt: skip
        return out

    def _shade_numba(
        self,
        surf: NDArray[np.int64],
        flat_src: NDArray[np.int64],
        zf: FloatArray,
        T_wc: FloatArray,
        oidx: NDArray[np.int64],
        n_ter: int,
        n_obj: int,
        look: Look,
    ) -> tuple[NDArray[np.float32], NDArray[np.uint8]]:
        """:meth:`_shade` with its per-pixel passes fused into numba kernels (the same bits;
        the matrix products, exp and the randomisation's extras stay numpy)."""
        tables = self.kernel_tables()
        assert tables is not None and kernels.surface_numba is not None
        assert kernels.light_numba is not None
        world, cam, spec = self.world, self.camera, look.spec
        rays = self.rays.reshape(-1, 3)
        Rwc, twc = T_wc[:3, :3], T_wc[:3, 3]
        rays_s = np.take(rays, surf, axis=0)
        z_s = np.take(zf, surf)
        p_cam = rays_s * z_s[:, None]
        p_w = _xform(p_cam, Rwc, twc)
        n = len(surf)
        kind, layer = np.empty(n, np.int64), np.empty(n, np.int64)
        cls, mat = np.empty(n, np.int64), np.empty(n, np.int64)
        n_w, tint = np.empty((n, 3), np.float32), np.empty((n, 3), np.float32)
        st, shadow = np.empty((n, 2), np.float32), np.empty(n, np.float32)
        obj, grid = world.objects, world.ground_grid
        kernels.surface_numba(
            p_w, p_cam, np.take(flat_src, surf), n_ter, n_obj,
            (oidx, obj.tri_normal, obj.tri_class, obj.tri_material, obj.tri_object, obj.tint),
            (world.ground_stack, world.ground_fields.shape[0], world.layer_class,
             world.layer_material, float(grid.origin[0]), float(grid.origin[1]),
             float(grid.resolution), np.float32(EDGE_JITTER * 2.0)),
            (tables.flat, tables.offsets, tables.sizes, tables.dirt),
            (Rwc @ np.array([0.0, -0.97, -0.25]), self.hood_material, EGO),
            (kind, layer, cls, mat, n_w, tint, st, shadow),
        )  # fmt: skip
        extras = (
            look.shadow_scale != 1.0
            or self.patch_tint > 0
            or np.isfinite(look.puddle_threshold)
            or (
                self.trail_layer >= 0
                and (look.two_track > 0 or np.isfinite(look.overgrown_threshold))
            )
        )
        tp, xy = np.zeros(0, np.int64), p_w[:0, :2]
        if extras:  # the randomisation's extras, on the terrain pixels (as in _shade)
            tp = np.nonzero(kind == 0)[0]
            xy, layer = p_w[tp, :2], layer[tp]
            if look.shadow_scale != 1.0:
                shadow[tp] = 1.0 - np.minimum(look.shadow_scale * (1.0 - shadow[tp]), 1.0)
            if self.trail_layer >= 0 and (
                look.two_track > 0 or np.isfinite(look.overgrown_threshold)
            ):
                self._grassy_trail(mat, tp, xy, layer, look)
        n_cam = _xform(n_w, Rwc.T.astype(np.float32))
        inv_norm = (1.0 / np.take(self.ray_norm.reshape(-1), surf)).astype(np.float32)
        cos_view = (
            np.abs(n_cam[:, 0] * rays_s[:, 0] + n_cam[:, 1] * rays_s[:, 1] + n_cam[:, 2]) * inv_norm
        )
        texels = (z_s / cam.fx).astype(np.float32) / np.maximum(cos_view, np.float32(0.2))
        if self.patch_tint > 0 and tp.size:
            tint[tp] *= self._patch_tint(xy)
        albedo = self._albedo_numba(mat, st, texels, kind == 0, look, tables)
        c = np.empty((n, 3), np.float32)
        kernels.light_numba(
            albedo, tint, n_w @ self.sun.astype(np.float32), cls, shadow, n_w, look.sun_lin,
            look.ambient_lin, SOFT_CLASSES[0], SOFT_CLASSES[1], c,
        )  # fmt: skip
        if np.isfinite(look.puddle_threshold) and tp.size:
            self._puddles(c, tp, xy, layer, rays_s[tp], Rwc, look)
        hp = np.nonzero(kind == 2)[0]
        if hp.size:  # a faint sky reflection on the paint
            c[hp] += 0.08 * look.haze_lin[None]
        fog = (1.0 - np.exp(-(z_s / inv_norm) / spec.haze.distance)).astype(np.float32)[:, None]
        c += (look.haze_lin[None] - c) * fog
        return c, cls.astype(np.uint8)

    def render(
        self, T_world_vehicle: FloatArray, frame_seed: int = 0, look: Look | None = None
    ) -> RenderOutput:
        """Render one frame at vehicle pose T_world_vehicle (4, 4), in ``look`` (default:
        the world's spec as it is).

        Thread-safe: reads the renderer's state only (frames can render in parallel)."""
        look = self.default_look if look is None else look
        spec = look.spec
        T_wc = np.asarray(T_world_vehicle, dtype=np.float64) @ self.T_vehicle_camera
        wbuf, src, oidx, n_ter, n_obj = self.rasterise(T_wc)
        H, W = wbuf.shape
        with np.errstate(divide="ignore"):
            z = np.where(src >= 0, 1.0 / wbuf, np.nan)
        with np.errstate(invalid="ignore"):
            far = z * self.ray_norm > spec.view_distance
        src = np.where(far, -1, src)
        z[far] = np.nan
        flat_src = src.reshape(-1)
        zf = z.reshape(-1)
        rays = self.rays.reshape(-1, 3)
        Rwc = T_wc[:3, :3]

        colour = np.empty((H * W, 3), np.float32)
        label = np.full(H * W, SKY, np.uint8)
        surf_all = np.nonzero(flat_src >= 0)[0]
        # Shade in blocks of pixels: the temporaries then stay in cache, which matters
        # more than anything else at 640x480 (elementwise, so the result is the same).
        shade = self._shade if self.kernel_tables() is None else self._shade_numba
        for b0 in range(0, len(surf_all), SHADE_BLOCK):
            surf = surf_all[b0 : b0 + SHADE_BLOCK]
            colour[surf], label[surf] = shade(surf, flat_src, zf, T_wc, oidx, n_ter, n_obj, look)
        # Sky.
        sky = np.nonzero(flat_src < 0)[0]
        d = _xform(np.take(rays, sky, axis=0), Rwc)
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        colour[sky] = self._sky(d, look)
        q = np.clip((colour * np.float32(4095.0)).astype(np.int32), 0, 4095)
        rgb = np.take(_SRGB_LUT, q).reshape(H, W, 3)
        if self.noise_field is not None:
            r = np.random.default_rng(frame_seed)
            oy, ox = (int(v) for v in r.integers(0, 32, 2))
            rgb = np.clip(
                rgb.astype(np.int16) + self.noise_field[oy : oy + H, ox : ox + W], 0, 255
            ).astype(np.uint8)
        return RenderOutput(rgb=rgb, depth=z.astype(np.float32), label=label.reshape(H, W))

    def _shade(
        self,
        surf: NDArray[np.int64],
        flat_src: NDArray[np.int64],
        zf: FloatArray,
        T_wc: FloatArray,
        oidx: NDArray[np.int64],
        n_ter: int,
        n_obj: int,
        look: Look,
    ) -> tuple[NDArray[np.float32], NDArray[np.uint8]]:
        """Linear colour (N, 3) and class (N,) of the surface pixels ``surf`` (flat indices)."""
        world, cam, spec = self.world, self.camera, look.spec
        rays = self.rays.reshape(-1, 3)
        Rwc, twc = T_wc[:3, :3], T_wc[:3, 3]
        rays_s = np.take(rays, surf, axis=0)
        z_s = np.take(zf, surf)
        p_cam = rays_s * z_s[:, None]
        p_w = _xform(p_cam, Rwc, twc)
        s_idx = np.take(flat_src, surf)
        n = len(surf)
        kind = np.where(s_idx < n_ter, 0, np.where(s_idx < n_ter + n_obj, 1, 2))
        n_w = np.empty((n, 3), np.float32)
        mat = np.empty(n, np.int64)
        cls = np.empty(n, np.int64)
        st = np.empty((n, 2), np.float32)
        tint = np.ones((n, 3), np.float32)
        shadow = np.ones(n, np.float32)
        # Terrain: class and material from the ground layers at the pixel's ground point.
        tp = np.nonzero(kind == 0)[0]
        xy = p_w[tp, :2]
        layer, shadow[tp], n_w[tp] = world.ground_sample(xy)
        if look.shadow_scale != 1.0:
            shadow[tp] = 1.0 - np.minimum(look.shadow_scale * (1.0 - shadow[tp]), 1.0)
        cls[tp] = world.layer_class[layer]
        mat[tp] = world.layer_material[layer]
        if self.trail_layer >= 0 and (look.two_track > 0 or np.isfinite(look.overgrown_threshold)):
            self._grassy_trail(mat, tp, xy, layer, look)
        st[tp] = xy
        # Objects: per-triangle attributes.
        op = np.nonzero(kind == 1)[0]
        ot = np.take(oidx, s_idx[op] - n_ter)
        cls[op], mat[op], n_w[op], tint[op], st[op] = self._object_surface(ot, p_w[op])
        # Hood.
        hp = np.nonzero(kind == 2)[0]
        cls[hp] = EGO
        mat[hp] = self.hood_material
        n_w[hp] = Rwc @ np.array([0.0, -0.97, -0.25])  # roughly up in the camera's view
        st[hp] = p_cam[hp, :2] * 3.0
        # Lighting (float32 from here: colours need no more).
        n_cam = _xform(n_w, Rwc.T.astype(np.float32))
        inv_norm = (1.0 / np.take(self.ray_norm.reshape(-1), surf)).astype(np.float32)
        cos_view = (
            np.abs(n_cam[:, 0] * rays_s[:, 0] + n_cam[:, 1] * rays_s[:, 1] + n_cam[:, 2]) * inv_norm
        )
        texels = (z_s / cam.fx).astype(np.float32) / np.maximum(cos_view, np.float32(0.2))
        if self.patch_tint > 0 and tp.size:
            tint[tp] *= self._patch_tint(xy)
        albedo = self._albedo(mat, st, texels, kind == 0, look)
        albedo *= tint
        c = albedo * self._light(n_w, cls, shadow, look)
        if np.isfinite(look.puddle_threshold) and tp.size:
            self._puddles(c, tp, xy, layer, rays_s[tp], Rwc, look)
        if hp.size:  # a faint sky reflection on the paint
            c[hp] += 0.08 * look.haze_lin[None]
        fog = (1.0 - np.exp(-(z_s / inv_norm) / spec.haze.distance)).astype(np.float32)[:, None]
        c += (look.haze_lin[None] - c) * fog
        return c, cls.astype(np.uint8)

    def _object_surface(
        self, ot: NDArray[np.int64], pw_o: FloatArray
    ) -> tuple[
        NDArray[np.int64],
        NDArray[np.int64],
        NDArray[np.float32],
        NDArray[np.float32],
        NDArray[np.float32],
    ]:
        """Class, material, world normal, tint and texture coordinates (K, 2) of object
        pixels, from their triangles ``ot`` (K,) and world points ``pw_o`` (K, 3): tops
        are textured in x-y, sides along the face and up."""
        obj = self.world.objects
        no = np.take(obj.tri_normal, ot, axis=0)
        nh = np.maximum(np.hypot(no[:, 0], no[:, 1]), 1e-9)
        side = (-no[:, 1] * pw_o[:, 0] + no[:, 0] * pw_o[:, 1]) / nh
        top = np.abs(no[:, 2]) > 0.7
        st = np.stack([np.where(top, pw_o[:, 0], side), np.where(top, pw_o[:, 1], pw_o[:, 2])], 1)
        return (
            np.take(obj.tri_class, ot),
            np.take(obj.tri_material, ot),
            no,
            np.take(obj.tint, np.take(obj.tri_object, ot), axis=0),
            st,
        )

    def _patch_tint(self, xy: FloatArray) -> NDArray[np.float32]:
        """(K, 3) colour factors of ground pixels at world points ``xy`` (K, 2): a
        low-frequency drift (wetter, drier, greener patches), so no ground class has one
        exact colour."""
        one = np.ones(len(xy), np.float32)
        a = np.float32(2.0 * self.patch_tint)
        v1 = textures.sample("smooth", xy[:, 0] / PATCH_TILE, xy[:, 1] / PATCH_TILE, one)
        v2 = textures.sample(
            "smooth", xy[:, 1] / PATCH_TILE + 0.41, 0.63 - xy[:, 0] / PATCH_TILE, one
        )
        bright = a * (v1 - np.float32(0.5))
        warm = a * (v2 - np.float32(0.5))
        return np.exp(np.stack([bright + warm, bright + 0.2 * warm, bright - warm], 1)).astype(
            np.float32
        )

    def _light(
        self,
        n_w: NDArray[np.float32],
        cls: NDArray[np.int64],
        shadow: NDArray[np.float32],
        look: Look,
    ) -> NDArray[np.float32]:
        """(N, 3) light reaching surfaces of world normals ``n_w`` (N, 3): sun (wrapped on
        foliage, which scatters light) times the shadow, plus the sky's ambient."""
        ndl = n_w @ self.sun.astype(np.float32)
        soft = (cls == SOFT_CLASSES[0]) | (cls == SOFT_CLASSES[1])  # wrap lighting
        diffuse = np.where(soft, np.clip((ndl + 0.35) / 1.35, 0, 1), np.clip(ndl, 0, 1)) * shadow
        sky_fac = 0.55 + 0.45 * np.clip(n_w[:, 2], -1, 1)
        return diffuse[:, None] * look.sun_lin[None] + sky_fac[:, None] * look.ambient_lin[None]

    def _grassy_trail(
        self,
        mat: NDArray[np.int64],
        tp: NDArray[np.int64],
        xy: FloatArray,
        layer: NDArray[np.int64],
        look: Look,
    ) -> None:
        """The base ground's material (grass) on parts of the trail (in place on ``mat``):
        overgrown patches and, on a two-track, everywhere but the wheel ruts. The class
        stays the trail's: the vehicle drives there, so grass too is seen as driven on."""
        on = np.nonzero(layer == self.trail_layer)[0]
        if not on.size:
            return
        pts = xy[on]
        grass = np.zeros(on.size, bool)
        if np.isfinite(look.overgrown_threshold):
            one = np.ones(on.size, np.float32)
            f = textures.sample("smooth", 0.71 - pts[:, 1] / 19.0, pts[:, 0] / 19.0, one)
            grass |= f > look.overgrown_threshold
        if look.two_track > 0:
            off = self.world.trail_offset(pts)
            grass |= np.abs(np.abs(off) - self.rut_offset) > look.two_track
        mat[tp[on[grass]]] = self.world.layer_material[0]

    def _puddles(
        self,
        c: NDArray[np.float32],
        tp: NDArray[np.int64],
        xy: FloatArray,
        layer: NDArray[np.int64],
        rays_s: FloatArray,
        Rwc: FloatArray,
        look: Look,
    ) -> None:
        """Standing water on the trail pixels ``tp`` (in place on ``c``; ``xy``, ``layer``
        and ``rays_s`` are per terrain pixel): flat, muddy, and mirroring the
        sky, more so at grazing angles (Fresnel); a dark rim of wet mud around it."""
        on = layer == self.trail_layer
        if not on.any():
            return
        one = np.ones(len(xy), np.float32)
        f = textures.sample("smooth", xy[:, 0] / PUDDLE_TILE, xy[:, 1] / PUDDLE_TILE, one)
        f = f + 0.25 * (textures.sample("dirt", xy[:, 0] / 2.3, xy[:, 1] / 2.3, one) - 0.5)
        wet = on & (f > look.puddle_threshold)
        rim = on & ~wet & (f > look.puddle_threshold - 0.04)
        if rim.any():
            c[tp[rim]] *= np.float32(0.55)
        if not wet.any():
            return
        idx = tp[wet]
        d = _xform(rays_s[wet], Rwc)
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        cos = np.clip(-d[:, 2], 0.0, 1.0)
        d[:, 2] = np.abs(d[:, 2])  # the mirror image of the view ray in flat water
        k = np.clip(0.45 + 0.55 * (1.0 - cos) ** 2, 0.0, 0.95).astype(np.float32)[:, None]
        refl = self._sky(d, look).astype(np.float32)
        c[idx] = (1.0 - k) * np.float32(0.3) * c[idx] + k * refl

    def _sky(self, d: FloatArray, look: Look) -> FloatArray:
        li = look.spec.lighting
        e = np.clip(d[:, 2], 0.0, 1.0)
        t = np.sqrt(e)[:, None]
        c = look.haze_lin[None] * (1 - t) + _lin(li.sky_zenith)[None] * t
        c = 0.6 * c + 0.4 * (_lin(li.sky_horizon)[None] * (1 - t) + _lin(li.sky_zenith)[None] * t)
        if li.clouds > 0:
            k = 0.35 / (d[:, 2] + 0.08)
            s, tt = d[:, 0] * k, d[:, 1] * k
            n = textures.sample("smooth", s, tt, np.ones_like(s))
            cover = np.clip((n - (1.0 - li.clouds) * 0.8 - 0.2) * 4.0, 0, 1) * np.clip(e * 8, 0, 1)
            cloud = 0.85 * _lin(li.sun_color)[None] * (0.8 + 0.4 * n[:, None])
            c = c * (1 - cover[:, None]) + cloud * cover[:, None]
        glow = np.exp((d @ self.sun - 1.0) * 60.0)
        return c + 0.4 * glow[:, None] * look.sun_lin[None]

    def ego_mask(self) -> NDArray[np.bool_]:
        """(H, W) True on pixels of the own vehicle (its triangles alone, rasterised: the
        bonnet of a one-camera log, the whole body for a rig's camera)."""
        cam = self.camera
        if len(self.hood_cam) == 0:
            return np.zeros((cam.height, cam.width), bool)
        tris, src = clip_near(self.hood_cam, NEAR)
        if self._use_raster_kernel():
            # The frames' kernel (the same coverage as below; one kernel less to load).
            assert raster_camera_numba is not None
            wbuf = np.zeros((cam.height, cam.width))
            pix = np.full((cam.height, cam.width), -1, np.int64)
            raster_camera_numba(
                np.ascontiguousarray(tris), src, cam.fx, cam.fy, cam.cx, cam.cy,
                cam.width, cam.height, wbuf, pix,
            )  # fmt: skip
            return pix >= 0
        z = tris[..., 2]
        uv = np.stack([cam.fx * tris[..., 0] / z + cam.cx, cam.fy * tris[..., 1] / z + cam.cy], -1)
        _, tri = rasterise(uv, 1.0 / z, cam.width, cam.height, self.backend)
        return tri >= 0
