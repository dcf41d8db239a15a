"""Z-buffer triangle rasteriser: a numba kernel and a pure-numpy path with identical output.

Both paths compute, for every pixel centre (u = column, v = row) covered by a triangle,
the screen-space barycentric interpolation of the vertices' inverse depth ``w = 1 / z``
(exact for perspective: 1/z is affine on the screen) with the same float64 operations in
the same order, and keep the largest ``w`` (the nearest surface). Ties go to the lowest
triangle index, which is what a sequential "replace only if strictly nearer" loop gives;
the numpy path resolves its fragments with exactly that rule, so the two agree bit for bit.

Pixel centres on an edge count as inside (edge function >= 0), so shared edges leave no
cracks; the tie rule makes the doubly covered pixels deterministic.
"""

from __future__ import annotations

import math
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from vstrong.sim.kernels import HAVE_NUMBA as _HAVE_NUMBA
from vstrong.sim.kernels import inline, jit

Backend = Literal["auto", "numba", "numpy"]
FloatArray = NDArray[np.float64]


def clip_near(tri_camera: FloatArray, near: float) -> tuple[FloatArray, NDArray[np.int64]]:
    """Clip triangles against the plane z = near (camera frame).

    Args:
        tri_camera: (T, 3, 3) triangle vertices in the camera frame.
        near: near-plane depth, metres (> 0).

    Returns:
        clipped: (T', 3, 3) triangles with every vertex at z >= near (vertex order kept,
            so the winding is unchanged).
        source: (T',) index of the input triangle each output triangle came from.
    """
    z = tri_camera[..., 2]
    zmin = np.minimum(np.minimum(z[:, 0], z[:, 1]), z[:, 2])
    if zmin.size == 0 or zmin.min() >= near:  # the common case: nothing to clip
        return tri_camera, np.arange(len(tri_camera), dtype=np.int64)
    inside = z >= near
    n_in = inside[:, 0].astype(np.int64) + inside[:, 1] + inside[:, 2]
    keep = np.nonzero(n_in == 3)[0]
    out = [tri_camera[keep]]
    src = [keep]
    for count in (1, 2):
        idx = np.nonzero(n_in == count)[0]
        if idx.size == 0:
            continue
        t = tri_camera[idx]
        ins = inside[idx]
        # Rotate each triangle so the odd vertex (the single inside / outside one) is first;
        # a cyclic shift keeps the winding.
        odd = np.argmax(ins if count == 1 else ~ins, axis=1)
        order = (odd[:, None] + np.arange(3)[None, :]) % 3
        t = np.take_along_axis(t, order[:, :, None], axis=1)
        a, b, c = t[:, 0], t[:, 1], t[:, 2]

        def cut(p: FloatArray, q: FloatArray) -> FloatArray:
            s = (near - p[:, 2]) / (q[:, 2] - p[:, 2])
            r = p + s[:, None] * (q - p)
            r[:, 2] = near
            return r

        ab, ac = cut(a, b), cut(a, c)
        if count == 1:  # a inside: one smaller triangle
            out.append(np.stack([a, ab, ac], axis=1))
            src.append(idx)
        else:  # a outside, b and c inside: a quad b, c, ac, ab -> two triangles
            out.append(np.stack([ab, b, c], axis=1))
            out.append(np.stack([ab, c, ac], axis=1))
            src += [idx, idx]
    return np.concatenate(out, axis=0), np.concatenate(src).astype(np.int64)


def _fill_triangle(
    u0: float,
    v0: float,
    u1: float,
    v1: float,
    u2: float,
    v2: float,
    w0: float,
    w1: float,
    w2: float,
    width: int,
    height: int,
    wbuf: FloatArray,
    ids: NDArray[np.integer],
    value: int,
) -> None:
    """Rasterise one screen triangle into wbuf, writing ``value`` into ``ids`` where it is
    nearest (the loop shared by both numba kernels)."""
    area = (u1 - u0) * (v2 - v0) - (v1 - v0) * (u2 - u0)
    if area == 0.0:
        return
    xmin = max(math.ceil(min(u0, u1, u2)), 0)
    xmax = min(math.floor(max(u0, u1, u2)), width - 1)
    ymin = max(math.ceil(min(v0, v1, v2)), 0)
    ymax = min(math.floor(max(v0, v1, v2)), height - 1)
    for r in range(ymin, ymax + 1):
        py = float(r)
        for c in range(xmin, xmax + 1):
            px = float(c)
            e0 = (u2 - u1) * (py - v1) - (v2 - v1) * (px - u1)
            e1 = (u0 - u2) * (py - v2) - (v0 - v2) * (px - u2)
            e2 = (u1 - u0) * (py - v0) - (v1 - v0) * (px - u0)
            if area > 0.0:
                if e0 < 0.0 or e1 < 0.0 or e2 < 0.0:
                    continue
            elif e0 > 0.0 or e1 > 0.0 or e2 > 0.0:
                continue
            ww = (e0 / area) * w0 + (e1 / area) * w1 + (e2 / area) * w2
            if ww > wbuf[r, c]:
                wbuf[r, c] = ww
                ids[r, c] = value


def _raster_loop(
    uv: FloatArray, w: FloatArray, width: int, height: int, wbuf: FloatArray, tri: NDArray[np.int32]
) -> None:
    """The numba backend of :func:`rasterise`: screen triangles uv (T, 3, 2) with inverse
    depths w (T, 3) into wbuf and tri (H, W)."""
    for t in range(uv.shape[0]):
        _fill_triangle(
            uv[t, 0, 0], uv[t, 0, 1], uv[t, 1, 0], uv[t, 1, 1], uv[t, 2, 0], uv[t, 2, 1],
            w[t, 0], w[t, 1], w[t, 2], width, height, wbuf, tri, t,
        )  # fmt: skip


def _raster_camera_loop(
    tris: FloatArray,
    src: NDArray[np.int64],
    fx: float,
    fy: float,
    cx: float,
    cy: float,
    width: int,
    height: int,
    wbuf: FloatArray,
    pix_src: NDArray[np.int64],
) -> None:
    """Project camera-frame triangles (T, 3, 3) (z >= near) with a pinhole and rasterise
    them, writing each pixel's ``src`` entry; the same projection, on-screen test and
    per-triangle loop, in the same order, as ``Renderer.rasterise`` does with numpy and
    :func:`rasterise`, so the buffers are the same bits."""
    for t in range(tris.shape[0]):
        z0, z1, z2 = tris[t, 0, 2], tris[t, 1, 2], tris[t, 2, 2]
        u0 = fx * tris[t, 0, 0] / z0 + cx
        u1 = fx * tris[t, 1, 0] / z1 + cx
        u2 = fx * tris[t, 2, 0] / z2 + cx
        v0 = fy * tris[t, 0, 1] / z0 + cy
        v1 = fy * tris[t, 1, 1] / z1 + cy
        v2 = fy * tris[t, 2, 1] / z2 + cy
        if not (
            max(max(u0, u1), u2) >= -0.5
            and min(min(u0, u1), u2) <= width - 0.5
            and max(max(v0, v1), v2) >= -0.5
            and min(min(v0, v1), v2) <= height - 0.5
        ):
            continue
        _fill_triangle(
            u0, v0, u1, v1, u2, v2, 1.0 / z0, 1.0 / z1, 1.0 / z2, width, height, wbuf, pix_src,
            src[t],
        )  # fmt: skip


# Jitted (compile time counts in every fresh process), the compiled code kept on disk
# between runs (kernels.jit).
if _HAVE_NUMBA:
    _fill_triangle = inline(_fill_triangle)
    raster_numba = jit(_raster_loop)
    raster_camera_numba = jit(_raster_camera_loop)
else:  # pragma: no cover - exercised only where numba is missing
    raster_numba = raster_camera_numba = None


def _raster_numpy(
    uv: FloatArray, w: FloatArray, width: int, height: int, wbuf: FloatArray, tri: NDArray[np.int32]
) -> None:
    u0, v0 = uv[:, 0, 0], uv[:, 0, 1]
    u1, v1 = uv[:, 1, 0], uv[:, 1, 1]
    u2, v2 = uv[:, 2, 0], uv[:, 2, 1]
    area = (u1 - u0) * (v2 - v0) - (v1 - v0) * (u2 - u0)
    with np.errstate(invalid="ignore"):
        xmin = np.maximum(np.ceil(np.minimum(np.minimum(u0, u1), u2)), 0)
        xmax = np.minimum(np.floor(np.maximum(np.maximum(u0, u1), u2)), width - 1)
        ymin = np.maximum(np.ceil(np.minimum(np.minimum(v0, v1), v2)), 0)
        ymax = np.minimum(np.floor(np.maximum(np.maximum(v0, v1), v2)), height - 1)
    ok = (area != 0.0) & (xmax >= xmin) & (ymax >= ymin)
    ids = np.nonzero(ok)[0]
    bw = (xmax[ids] - xmin[ids] + 1).astype(np.int64)
    bh = (ymax[ids] - ymin[ids] + 1).astype(np.int64)
    side = np.maximum(bw, bh)
    frag_pix, frag_w, frag_t = [], [], []

    def fragments(sel: NDArray[np.int64], s: int) -> None:
        t = ids[sel]
        oy, ox = np.divmod(np.arange(s * s), s)
        px = xmin[t][:, None] + ox[None, :]
        py = ymin[t][:, None] + oy[None, :]
        inbox = (px <= xmax[t][:, None]) & (py <= ymax[t][:, None])
        cu0, cv0, cu1, cv1 = u0[t][:, None], v0[t][:, None], u1[t][:, None], v1[t][:, None]
        cu2, cv2 = u2[t][:, None], v2[t][:, None]
        e0 = (cu2 - cu1) * (py - cv1) - (cv2 - cv1) * (px - cu1)
        e1 = (cu0 - cu2) * (py - cv2) - (cv0 - cv2) * (px - cu2)
        e2 = (cu1 - cu0) * (py - cv0) - (cv1 - cv0) * (px - cu0)
        a = area[t][:, None]
        pos = (e0 >= 0.0) & (e1 >= 0.0) & (e2 >= 0.0)
        neg = (e0 <= 0.0) & (e1 <= 0.0) & (e2 <= 0.0)
        inside = inbox & np.where(a > 0.0, pos, neg)
        ww = (e0 / a) * w[t, 0][:, None] + (e1 / a) * w[t, 1][:, None] + (e2 / a) * w[t, 2][:, None]
        r_i, c_i = np.nonzero(inside)
        frag_pix.append((py[r_i, c_i] * width + px[r_i, c_i]).astype(np.int64))
        frag_w.append(ww[r_i, c_i])
        frag_t.append(t[r_i])

    lo = 0
    for s in (1, 2, 4, 8, 16, 32):
        sel = np.nonzero((side > lo) & (side <= s))[0]
        for chunk in np.array_split(sel, max(1, sel.size * s * s // 2_000_000 + 1)):
            if chunk.size:
                fragments(chunk, s)
        lo = s
    for k in np.nonzero(side > lo)[0]:  # few large triangles: one at a time
        fragments(np.array([k]), int(side[k]))
    wflat, tflat = wbuf.reshape(-1), tri.reshape(-1)
    if not frag_pix:
        return
    pix, fw, ft = np.concatenate(frag_pix), np.concatenate(frag_w), np.concatenate(frag_t)
    # The loop path's rule: nearest wins (w > current, buffer starts at its given values),
    # ties to the earliest triangle.
    best = wflat.copy()
    np.maximum.at(best, pix, fw)
    win = (fw == best[pix]) & (fw > wflat[pix])
    first = np.full(wflat.shape, np.iinfo(np.int64).max, dtype=np.int64)
    np.minimum.at(first, pix[win], ft[win])
    hit = first != np.iinfo(np.int64).max
    wflat[hit] = best[hit]
    tflat[hit] = first[hit].astype(np.int32)


def numba_available() -> bool:
    return _HAVE_NUMBA


def rasterise(
    uv: FloatArray, w: FloatArray, width: int, height: int, backend: Backend = "auto"
) -> tuple[FloatArray, NDArray[np.int32]]:
    """Rasterise screen-space triangles into an inverse-depth buffer and a triangle-id buffer.

    Args:
        uv: (T, 3, 2) vertex pixel coordinates (u column, v row; pixel centres at integers).
        w: (T, 3) vertex inverse depths 1 / z (> 0; clip at the near plane first).
        width, height: image size.
        backend: "numba", "numpy" or "auto" (numba when importable). Results are identical.

    Returns:
        wbuf: (H, W) float64 inverse depth of the nearest surface, 0 where nothing is drawn.
        tri: (H, W) int32 index of the triangle seen at each pixel, -1 where none.
    """
    uv = np.ascontiguousarray(uv, dtype=np.float64)
    w = np.ascontiguousarray(w, dtype=np.float64)
    if uv.ndim != 3 or uv.shape[1:] != (3, 2) or w.shape != uv.shape[:2]:
        raise ValueError(f"uv must be (T, 3, 2) and w (T, 3), got {uv.shape} and {w.shape}")
    wbuf = np.zeros((height, width), dtype=np.float64)
    tri = np.full((height, width), -1, dtype=np.int32)
    if backend not in ("auto", "numba", "numpy"):
        raise ValueError(f"backend must be auto, numba or numpy, got {backend!r}")
    if backend == "numba" and not _HAVE_NUMBA:
        raise RuntimeError("backend 'numba' requested but numba is not installed")
    if uv.shape[0] == 0:
        return wbuf, tri
    if backend == "numpy" or not _HAVE_NUMBA:
        _raster_numpy(uv, w, width, height, wbuf, tri)
    else:
        assert raster_numba is not None
        raster_numba(uv, w, width, height, wbuf, tri)
    return wbuf, tri
