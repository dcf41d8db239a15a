"""Surface textures: real grass / gravel photos (scikit-image) and procedural noise tiles,
with mip pyramids so distant surfaces are filtered instead of sparkling.

Every texture is a (512, 512) float32 tile in [0, 1] with mean about 0.5. Lookups mirror
the tile at its borders (u -> triangle wave), so even the non-periodic photos tile
without seams.
"""

from __future__ import annotations

import threading

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage

from vstrong.sim.biome import TEXTURES

SIZE = 512
LEVELS = 8  # 512 .. 4 texels

FloatArray = NDArray[np.float32]


def _normalise(t: NDArray[np.floating]) -> FloatArray:
    t = t.astype(np.float64)
    t = (t - t.mean()) / (t.std() + 1e-9)
    return np.clip(0.5 + 0.18 * t, 0.0, 1.0).astype(np.float32)


def _noise(
    rng: np.random.Generator,
    sigmas: tuple[float, ...],
    weights: tuple[float, ...],
    aspect: float = 1.0,
) -> NDArray[np.float64]:
    out = np.zeros((SIZE, SIZE))
    f = np.fft.fftfreq(SIZE)
    fy, fx = f[:, None], f[None, :]
    for s, wt in zip(sigmas, weights, strict=True):
        # Gaussian blur as a product in the Fourier domain: periodic, so tiles repeat cleanly.
        sy, sx = s * aspect, s
        gain = np.exp(-2 * np.pi**2 * ((sy * fy) ** 2 + (sx * fx) ** 2))
        n = np.fft.irfft2(
            np.fft.rfft2(rng.standard_normal((SIZE, SIZE))) * gain[:, : SIZE // 2 + 1],
            s=(SIZE, SIZE),
        )
        out += wt * n / (n.std() + 1e-12)
    return out


def _make(name: str) -> FloatArray:
    # Fixed seeds: textures are part of the simulator, not of a world's randomness.
    rng = np.random.default_rng(TEXTURES.index(name) + 101)
    from skimage import data

    if name == "grass":
        photo = data.grass().astype(np.float64)
        return _normalise(photo + 0.3 * photo.std() * _noise(rng, (24.0,), (1.0,)))
    if name == "gravel":
        return _normalise(data.gravel().astype(np.float64))
    if name == "rock":
        g = ndimage.gaussian_filter(data.gravel().astype(np.float64), 2.0)
        return _normalise(g / g.std() + 0.8 * _noise(rng, (40.0, 6.0, 1.0), (1.0, 0.6, 0.3)))
    if name == "sand":
        y, x = np.mgrid[0:SIZE, 0:SIZE] / SIZE
        warp = _noise(rng, (30.0,), (1.0,))
        ripples = np.sin(2 * np.pi * (6 * y + 0.6 * x + 0.08 * warp))
        grain = _noise(rng, (0.7, 3.0), (1.0, 0.5))
        return _normalise(0.6 * ripples + grain + 0.8 * _noise(rng, (60.0,), (1.0,)))
    if name == "dirt":
        n = _noise(rng, (48.0, 12.0, 3.0, 0.8), (1.0, 0.7, 0.5, 0.35))
        pebbles = (_noise(rng, (1.5,), (1.0,)) > 1.2).astype(float)
        return _normalise(n + 1.2 * pebbles)
    if name == "bark":
        n = _noise(rng, (1.5, 5.0), (1.0, 0.6), aspect=12.0)
        cracks = np.abs(_noise(rng, (4.0,), (1.0,), aspect=8.0)) < 0.25
        return _normalise(n - 1.5 * cracks)
    if name == "leaves":
        # Leaf clusters with dark gaps between them: structure at several scales, so
        # foliage stays textured at the coarser mip levels seen from a distance.
        n = _noise(rng, (3.0, 8.0, 20.0), (0.6, 1.0, 0.8))
        blobs = np.tanh(2.5 * n)
        return _normalise(blobs + 0.35 * _noise(rng, (0.8,), (1.0,)))
    if name == "smooth":
        return _normalise(_noise(rng, (60.0, 20.0), (1.0, 0.5)))
    raise ValueError(f"unknown texture {name!r}; known: {', '.join(TEXTURES)}")


Pyramid = tuple[FloatArray, NDArray[np.int64], NDArray[np.int64]]
_pyramids: dict[str, Pyramid] = {}
_pyramid_locks: dict[str, threading.Lock] = {}
_locks_guard = threading.Lock()


def texture_pyramid(name: str) -> Pyramid:
    """A texture's mip pyramid, packed: (flat texels, level offsets (LEVELS,), sizes (LEVELS,)).

    Made once per process; thread-safe (a second caller waits for the first instead of
    making it again), so a background thread can make them while the world is built."""
    hit = _pyramids.get(name)
    if hit is not None:
        return hit
    with _locks_guard:
        lock = _pyramid_locks.setdefault(name, threading.Lock())
    with lock:
        hit = _pyramids.get(name)
        if hit is None:
            hit = _pyramids[name] = _pyramid(name)
    return hit


def _pyramid(name: str) -> Pyramid:
    level = _make(name)
    flats, offsets, sizes, off = [], [], [], 0
    for _ in range(LEVELS):
        flats.append(level.reshape(-1))
        offsets.append(off)
        sizes.append(level.shape[0])
        off += level.size
        level = 0.25 * (
            level[0::2, 0::2] + level[1::2, 0::2] + level[0::2, 1::2] + level[1::2, 1::2]
        )
    return (
        np.concatenate(flats).astype(np.float32),
        np.array(offsets, dtype=np.int64),
        np.array(sizes, dtype=np.int64),
    )


def _mirror_index(s: NDArray[np.floating], size: NDArray[np.int64]) -> NDArray[np.int64]:
    """Texel index of tile coordinate s (1.0 = one tile) with mirrored repeat."""
    i = np.floor(s * size).astype(np.int64) % (2 * size)
    return np.where(i < size, i, 2 * size - 1 - i)


def sample(
    name: str,
    s: NDArray[np.floating],
    t: NDArray[np.floating],
    texels_per_pixel: NDArray[np.floating],
) -> FloatArray:
    """Texture values at tile coordinates (s, t) (1.0 = one tile), shape (N,).

    ``texels_per_pixel`` (N,) is how many level-0 texels one pixel covers; it picks the
    mip level (nearest level, nearest texel).
    """
    flat, offsets, sizes = texture_pyramid(name)
    # frexp's exponent is floor(log2(x)) + 1; x * sqrt(2) turns that into rounding.
    _, e = np.frexp(np.maximum(texels_per_pixel, 1.0) * 1.4142135)
    lvl = np.clip(e - 1, 0, LEVELS - 1)
    size = np.take(sizes, lvl)
    return np.take(flat, offsets[lvl] + _mirror_index(t, size) * size + _mirror_index(s, size))
