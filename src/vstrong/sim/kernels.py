"""Numba kernels of the renderer's per-pixel work (texture lookups, ground and object
surfaces, albedo, light), each giving the same bits as the numpy code it stands in for.

The numpy code (``textures.sample``, ``World.ground_sample``, ``Renderer._shade`` and its
helpers) stays the reference and the fallback without numba. The kernels repeat its
arithmetic operation for operation: the same float32 / float64 precision at every step
(numpy turns a Python scalar into the array's dtype; here constants are cast
explicitly), the same order, no fused multiply-adds (numba emits none without
``fastmath``), and only operations that are exactly rounded everywhere (+ - * /, sqrt,
floor, comparisons) or the same C library call in both (hypot), so the results agree bit
for bit. Matrix products (BLAS) and exp stay numpy. Texture tiles have power-of-two
sizes, so the mirrored repeat's ``i mod 2n`` is ``i & (2n - 1)`` for any sign of ``i``.

All kernels release the GIL, so frames rendering on several threads run in parallel.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable
from typing import Any, TypeVar

import numpy as np

try:  # numba is a dependency, but the numpy paths keep the simulator usable without it
    import numba

    HAVE_NUMBA = True
except ImportError:  # pragma: no cover - exercised only where numba is missing
    HAVE_NUMBA = False

F = TypeVar("F", bound=Callable[..., Any])


def jit(fn: F) -> F:
    """``numba.njit(nogil=True)`` with the compiled code cached on disk (compiling costs
    every fresh process about a second otherwise).

    numba writes the cache to ``__pycache__`` beside this file, or to its user-wide cache
    folder where that is read-only; where neither is writable it raises on decoration,
    so the kernel is then compiled in memory on first use instead."""
    # error_model="numpy": a division by zero gives inf / NaN instead of raising, so no
    # checks are compiled in (no kernel divides by zero; the quotients are the same).
    options = dict(nogil=True, error_model="numpy")
    try:
        return numba.njit(cache=True, **options)(fn)  # type: ignore[no-any-return]
    except RuntimeError:  # "cannot cache function ...: no locator available"
        return numba.njit(**options)(fn)  # type: ignore[no-any-return]


def inline(fn: F) -> F:
    """A helper of the kernels, compiled into each kernel that calls it (numba's IR
    inlining): a call to a separately compiled function costs reference counting of its
    array arguments on every pixel, several times the work of the helper itself."""
    return numba.njit(inline="always", error_model="numpy")(fn)  # type: ignore[no-any-return]


def _clip(x: float, lo: float, hi: float) -> float:
    """``np.clip`` of one value (NaN stays NaN)."""
    if x < lo:
        return lo
    if x > hi:
        return hi
    return x


def _level(x: float, n_levels: int) -> int:
    """``textures.sample``'s mip level from ``x = max(texels_per_pixel, 1) * 1.4142135``
    (computed by the caller in the precision numpy uses there)."""
    if not math.isfinite(x):  # numpy's frexp gives exponent 0 for inf / NaN: level 0
        return 0
    return min(max(math.frexp(x)[1] - 1, 0), n_levels - 1)


def _texel(
    flat: np.ndarray,
    offsets: np.ndarray,
    sizes: np.ndarray,
    tex: int,
    s: float,
    t: float,
    lvl: int,
) -> np.float32:
    """One ``textures.sample`` lookup of texture ``tex`` (its row in offsets / sizes
    (T, LEVELS)) at tile coordinates s, t on mip level ``lvl``; s and t as float64 (numpy
    forms ``s * size`` in float64 from float32 coordinates too)."""
    n = sizes[tex, lvl]
    it = np.int64(math.floor(t * n)) & (2 * n - 1)
    if it >= n:
        it = 2 * n - 1 - it
    i_s = np.int64(math.floor(s * n)) & (2 * n - 1)
    if i_s >= n:
        i_s = 2 * n - 1 - i_s
    return flat[offsets[tex, lvl] + it * n + i_s]  # type: ignore[no-any-return]


def _bilinear(
    stack: np.ndarray, r0: int, c0: int, fr: np.float32, fc: np.float32, k: int
) -> np.float32:
    """``bilinear_rows``' float32 interpolation of channel k of stack (R, C, K)."""
    one = np.float32(1.0)
    top = stack[r0, c0, k] * (one - fc) + stack[r0, c0 + 1, k] * fc
    bot = stack[r0 + 1, c0, k] * (one - fc) + stack[r0 + 1, c0 + 1, k] * fc
    return top * (one - fr) + bot * fr  # type: ignore[no-any-return]


def _surface_loop(
    p_w: np.ndarray,
    p_cam: np.ndarray,
    s_idx: np.ndarray,
    n_ter: int,
    n_obj: int,
    objects: tuple,
    ground: tuple,
    textures: tuple,
    hood: tuple,
    out: tuple,
) -> None:
    """The surface attributes of ``Renderer._shade`` (its numpy steps up to the lighting,
    ``World.ground_sample`` and ``Renderer._object_surface``) for N pixels, from their
    world / camera points p_w, p_cam (N, 3) and triangle list entries s_idx (N,).

    objects: (oidx, tri_normal, tri_class, tri_material, tri_object, tint) of the world's
    objects; ground: (ground_stack, n_fields, layer_class, layer_material, origin x, y and
    resolution of the ground grid, edge jitter amplitude); textures: (flat, offsets,
    sizes, dirt row) as in :func:`_texel`; hood: (world normal (3,), material, class).
    out: kind (0 terrain, 1 object, 2 hood), ground layer (terrain only), class, material
    (N,) int64, world normal, tint (N, 3), texture coordinates (N, 2), sun visibility (N,)
    float32. (The tuples are unpacked once, here: per pixel, in a helper, they cost.)"""
    oidx, tri_normal, tri_class, tri_material, tri_object, obj_tint = objects
    stack, n_fields, layer_class, layer_material, origin_x, origin_y, res, jitter = ground
    flat, offsets, sizes, dirt = textures
    hood_normal, hood_material, hood_class = hood
    kind, layer, cls, mat, n_w, tint, st, shadow = out
    r_hi, c_hi = stack.shape[0] - 1.000001, stack.shape[1] - 1.000001
    for i in range(s_idx.shape[0]):
        s = s_idx[i]
        for ch in range(3):
            tint[i, ch] = 1.0
        shadow[i] = 1.0
        if s < n_ter:  # World.ground_sample and bilinear_rows
            kind[i] = 0
            x, y = p_w[i, 0], p_w[i, 1]
            r = min(max((y - origin_y) / res - 0.5, 0.0), r_hi)
            c = min(max((x - origin_x) / res - 0.5, 0.0), c_hi)
            r0, c0 = np.int64(r), np.int64(c)
            fr, fc = np.float32(r - r0), np.float32(c - c0)
            lay = 0
            if n_fields > 0:  # edge jitter: one texel per pixel (float32), level 0
                tex = _texel(flat, offsets, sizes, dirt, x / 0.7, y / 0.7, 0)
                edge = jitter * (tex - np.float32(0.5))
                for k in range(n_fields):
                    if _bilinear(stack, r0, c0, fr, fc, k) + edge > 0:
                        lay = k + 1
            layer[i], cls[i], mat[i] = lay, layer_class[lay], layer_material[lay]
            shadow[i] = _bilinear(stack, r0, c0, fr, fc, n_fields)
            nx = np.float64(_bilinear(stack, r0, c0, fr, fc, n_fields + 1))
            ny = np.float64(_bilinear(stack, r0, c0, fr, fc, n_fields + 2))
            n_w[i, 0], n_w[i, 1] = nx, ny
            n_w[i, 2] = math.sqrt(min(max(1.0 - (nx * nx + ny * ny), 0.01), 1.0))
            st[i, 0], st[i, 1] = x, y
        elif s < n_ter + n_obj:  # Renderer._object_surface
            kind[i] = 1
            t = oidx[s - n_ter]
            n0, n1, n2 = tri_normal[t, 0], tri_normal[t, 1], tri_normal[t, 2]
            if abs(n2) > 0.7:  # tops are textured in x-y, sides along the face and up
                st[i, 0], st[i, 1] = p_w[i, 0], p_w[i, 1]
            else:
                nh = max(math.hypot(n0, n1), 1e-9)
                st[i, 0], st[i, 1] = (-n1 * p_w[i, 0] + n0 * p_w[i, 1]) / nh, p_w[i, 2]
            cls[i], mat[i] = tri_class[t], tri_material[t]
            n_w[i, 0], n_w[i, 1], n_w[i, 2] = n0, n1, n2
            o = tri_object[t]
            for ch in range(3):
                tint[i, ch] = obj_tint[o, ch]
        else:
            kind[i] = 2
            cls[i], mat[i] = hood_class, hood_material
            for ch in range(3):
                n_w[i, ch] = hood_normal[ch]
            st[i, 0], st[i, 1] = p_cam[i, 0] * 3.0, p_cam[i, 1] * 3.0


def _light_loop(
    albedo: np.ndarray,
    tint: np.ndarray,
    ndl: np.ndarray,
    cls: np.ndarray,
    shadow: np.ndarray,
    n_w: np.ndarray,
    sun_lin: np.ndarray,
    ambient_lin: np.ndarray,
    soft_a: int,
    soft_b: int,
    out: np.ndarray,
) -> None:
    """``albedo * tint * Renderer._light(...)`` (N, 3) float32 into ``out``, from the
    sun's cosine ``ndl`` (N,) float32 (numpy's matrix product, not repeated here)."""
    zero = np.float32(0.0)
    one = np.float32(1.0)
    for i in range(albedo.shape[0]):
        d = ndl[i]
        if cls[i] == soft_a or cls[i] == soft_b:  # foliage scatters light: wrap lighting
            d = (d + np.float32(0.35)) / np.float32(1.35)
        d = _clip(d, zero, one) * shadow[i]
        sky = np.float32(0.55) + np.float32(0.45) * _clip(n_w[i, 2], -one, one)
        for ch in range(3):
            out[i, ch] = (albedo[i, ch] * tint[i, ch]) * (d * sun_lin[ch] + sky * ambient_lin[ch])


def _albedo_loop(
    mat: np.ndarray,
    st: np.ndarray,
    texels: np.ndarray,
    macro_too: np.ndarray,
    mat_tex: np.ndarray,
    mat_inv: np.ndarray,
    mat_tpp: np.ndarray,
    mat_contrast: np.ndarray,
    c1: np.ndarray,
    c2: np.ndarray,
    flat: np.ndarray,
    offsets: np.ndarray,
    sizes: np.ndarray,
    out: np.ndarray,
) -> None:
    """``Renderer._albedo``: linear albedo (N, 3) float32 into ``out``, from float32 st
    and float64 texels (as the renderer passes them); per material m its texture's row in
    offsets / sizes (T, LEVELS), 1 / scale, SIZE / scale, contrast (float32) and colours
    c1, c2 (M, 3) float32."""
    half = np.float32(0.5)
    zero = np.float32(0.0)
    one = np.float32(1.0)
    n_levels = sizes.shape[1]
    for i in range(mat.shape[0]):
        m = mat[i]
        tx = mat_tex[m]
        inv = mat_inv[m]
        s = st[i, 0] * inv
        t = st[i, 1] * inv
        tp = texels[i] * np.float64(mat_tpp[m])  # float64, like numpy's
        lvl = _level(max(tp, 1.0) * 1.4142135, n_levels)
        k = _texel(flat, offsets, sizes, tx, np.float64(s), np.float64(t), lvl) - half
        if macro_too[i]:
            # Rotated, larger second sample (see Renderer._albedo).
            ms = np.float32(0.23) * (np.float32(0.8) * s - np.float32(0.6) * t) + np.float32(0.37)
            mt = np.float32(0.23) * (np.float32(0.6) * s + np.float32(0.8) * t) + np.float32(0.11)
            lvl = _level(max(tp * 0.23, 1.0) * 1.4142135, n_levels)
            macro = _texel(flat, offsets, sizes, tx, np.float64(ms), np.float64(mt), lvl)
            k = np.float32(0.7) * k + half * (macro - half)
        k = _clip(half + mat_contrast[m] * k, zero, one)
        shade = np.float32(0.75) + half * k
        for ch in range(3):
            out[i, ch] = (c1[m, ch] + (c2[m, ch] - c1[m, ch]) * k) * shade


_raster_loaded = threading.Event()  # the rasteriser's kernel is loaded (or compiled)
_loaded = threading.Event()  # every kernel is
_started = threading.Event()  # a thread is loading them, or has
_load_lock = threading.Lock()
_start_lock = threading.Lock()


def _start() -> None:
    if HAVE_NUMBA and not _started.is_set():
        with _start_lock:
            if not _started.is_set():
                _started.set()
                threading.Thread(target=warm_up, name="vstrong-kernels", daemon=True).start()


def ready(start: bool = False) -> bool:
    """Whether the shading kernels are loaded; with ``start``, begin loading them on a
    background thread (once per process) if nobody has.

    The renderer's ``auto`` backend shades with numpy until then: the two give the same
    bits, so which one shades a frame never shows in the output, and the first frames
    need not wait for numba (loading takes a few tenths of a second from the disk cache,
    compiling a few seconds the first time)."""
    if start:
        _start()
    return _loaded.is_set()


def wait_for_rasteriser() -> None:
    """Return once the rasteriser's kernel is loaded, loading it if nobody is. It loads
    first, before the shading kernels: the numpy rasteriser is ten times slower, so
    frames wait for this one (about a second when it compiles)."""
    _start()
    _raster_loaded.wait()


def warm_up() -> None:
    """Load every kernel the renderer calls from numba's disk cache, or compile it,
    for exactly the argument types the renderer passes, by calling each on empty input;
    returns once they are loaded (at once after the first time; thread-safe).

    :func:`vstrong.sim.build_simulation` has this done on a background thread while it
    builds the world. Any error is left to the real call to raise."""
    if not HAVE_NUMBA or _loaded.is_set():
        return
    _started.set()
    with _load_lock:
        if not _loaded.is_set():
            try:
                _load_rasteriser()
            finally:
                _raster_loaded.set()
            _load_shading()
            _loaded.set()


def _load_rasteriser() -> None:
    from vstrong.sim import raster

    try:
        # Not raster.raster_numba: the renderer uses the camera kernel (ego mask too).
        assert raster.raster_camera_numba is not None
        raster.raster_camera_numba(
            np.zeros((0, 3, 3)), np.zeros(0, np.int64), 1.0, 1.0, 0.0, 0.0, 1, 1,
            np.zeros((1, 1)), np.zeros((1, 1), np.int64),
        )  # fmt: skip
    except Exception:  # the renderer's own call reports it
        pass


def _load_shading() -> None:
    f32, f64, i64 = np.float32, np.float64, np.int64
    try:
        tex, rows, sizes = np.zeros(4, f32), np.zeros((1, 2), i64), np.full((1, 2), 2, i64)
        assert surface_numba is not None and albedo_numba is not None
        assert light_numba is not None
        e1, e2, e3 = np.zeros(0, i64), np.zeros((0, 3), f32), np.zeros((0, 3))
        i32 = np.zeros(1, np.int32)
        surface_numba(
            e3, e3, e1, 0, 0, (e1, np.zeros((1, 3)), i32, i32, i32, np.zeros((1, 3), f32)),
            (np.zeros((2, 2, 3), f32), 0, i32, i32, 0.0, 0.0, 1.0, f32(0.5)),
            (tex, rows, sizes, 0), (np.zeros(3), 0, 1),
            (e1, e1, e1, e1, e2, e2, np.zeros((0, 2), f32), np.zeros(0, f32)),
        )  # fmt: skip
        one = np.zeros(1, f32)
        albedo_numba(
            e1, np.zeros((0, 2), f32), np.zeros(0, f64), np.zeros(0, bool), np.zeros(1, i64),
            one, one, one, np.zeros((1, 3), f32), np.zeros((1, 3), f32), tex, rows, sizes, e2,
        )  # fmt: skip
        light_numba(e2, e2, np.zeros(0, f32), e1, np.zeros(0, f32), e2, one, one, 0, 1, e2)
    except Exception:  # the renderer's own call reports it
        pass


if HAVE_NUMBA:
    _clip = inline(_clip)
    _level = inline(_level)
    _texel = inline(_texel)
    _bilinear = inline(_bilinear)
    surface_numba: Callable[..., None] | None = jit(_surface_loop)
    albedo_numba: Callable[..., None] | None = jit(_albedo_loop)
    light_numba: Callable[..., None] | None = jit(_light_loop)
else:  # pragma: no cover - exercised only where numba is missing
    surface_numba = albedo_numba = light_numba = None
