"""Reading and writing the per-frame files of a log (images, depth, labels, masks).

Encodings: RGB as PNG (lossless) or JPEG; depth as 16-bit PNG with a scale (0 = unknown)
or as float32 ``.npy`` (NaN = unknown); labels and masks as 8- or 16-bit PNG. All are
readable by any image tool or by numpy.
"""

from __future__ import annotations

import struct
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from vstrong.logs.errors import LogError
from vstrong.utils.atomic import atomic_write_bytes

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def image_size(path: Path) -> tuple[int, int]:
    """(width, height) of a PNG, JPEG or NPY file, read from its header only.

    Falls back to a full decode for other formats.
    """
    path = Path(path)
    try:
        if path.suffix.lower() == ".npy":
            arr = np.load(path, mmap_mode="r")
            if arr.ndim < 2:
                raise LogError(path, f"array of shape {arr.shape} is not an image")
            return int(arr.shape[1]), int(arr.shape[0])
        with open(path, "rb") as f:
            head = f.read(32)
            if head[:8] == PNG_MAGIC and head[12:16] == b"IHDR":
                w, h = struct.unpack(">II", head[16:24])
                return int(w), int(h)
            if head[:2] == b"\xff\xd8":
                size = _jpeg_size(f)
                if size is not None:
                    return size
    except OSError as e:
        raise LogError(path, f"cannot read: {e.strerror or e}") from e
    except ValueError as e:
        raise LogError(path, f"not a valid array file: {e}") from e
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise LogError(path, "not a readable image")
    return int(img.shape[1]), int(img.shape[0])


def _jpeg_size(f) -> tuple[int, int] | None:  # noqa: ANN001 - a binary file object
    f.seek(2)
    while True:
        marker = f.read(2)
        if len(marker) < 2 or marker[0] != 0xFF:
            return None
        code = marker[1]
        if code in (0xD8, 0x01) or 0xD0 <= code <= 0xD7:
            continue
        length_bytes = f.read(2)
        if len(length_bytes) < 2:
            return None
        (length,) = struct.unpack(">H", length_bytes)
        # SOF0..SOF15 except DHT (C4), JPG (C8) and DAC (CC) carry the frame size.
        if 0xC0 <= code <= 0xCF and code not in (0xC4, 0xC8, 0xCC):
            data = f.read(5)
            h, w = struct.unpack(">HH", data[1:5])
            return int(w), int(h)
        f.seek(length - 2, 1)


def read_rgb(path: Path) -> NDArray[np.uint8]:
    """(H, W, 3) uint8 RGB image (grayscale is expanded, alpha dropped)."""
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise LogError(path, "not a readable image" if Path(path).exists() else "file is missing")
    return np.ascontiguousarray(img[..., ::-1])


def read_label(path: Path) -> NDArray[np.integer]:
    """(H, W) uint8 or uint16 class-id image (PNG or NPY)."""
    path = Path(path)
    if path.suffix.lower() == ".npy":
        arr = _load_npy(path)
    else:
        arr = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if arr is None:
            raise LogError(path, "not a readable label image")
    if arr.ndim == 3:
        raise LogError(path, f"label image must be single-channel, got {arr.shape[2]} channels")
    if not np.issubdtype(arr.dtype, np.integer):
        raise LogError(path, f"label image must hold integers, got {arr.dtype}")
    return arr


def read_mask(path: Path) -> NDArray[np.bool_]:
    """(H, W) bool mask from a PNG (non-zero = True)."""
    arr = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if arr is None:
        raise LogError(path, "not a readable mask image")
    return arr > 0


def read_depth(path: Path, encoding: str, scale: float) -> NDArray[np.float32]:
    """(H, W) float32 depth in metres, NaN where unknown."""
    path = Path(path)
    if encoding == "npy":
        arr = _load_npy(path)
        if arr.ndim != 2 or not np.issubdtype(arr.dtype, np.floating):
            raise LogError(
                path, f"depth .npy must be a 2-D float array, got {arr.dtype} {arr.shape}"
            )
        d = arr.astype(np.float32, copy=True)
        d[~(d > 0) | ~np.isfinite(d)] = np.nan
        return d
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if raw is None:
        raise LogError(path, "not a readable depth image")
    if raw.ndim != 2 or raw.dtype != np.uint16:
        raise LogError(
            path, f"png16 depth must be single-channel uint16, got {raw.dtype} {raw.shape}"
        )
    d = raw.astype(np.float32) * np.float32(scale)
    d[raw == 0] = np.nan
    return d


def _load_npy(path: Path) -> np.ndarray:
    try:
        return np.load(path, allow_pickle=False)
    except FileNotFoundError as e:
        raise LogError(path, "file is missing") from e
    except (ValueError, OSError) as e:
        raise LogError(path, f"not a valid .npy file: {e}") from e


def encode_png(array: np.ndarray) -> bytes:
    """PNG bytes of an (H, W) uint8/uint16 or (H, W, 3) uint8 RGB array."""
    arr = np.ascontiguousarray(array)
    if arr.ndim == 3:
        arr = np.ascontiguousarray(arr[..., ::-1])
    # Level 1: about 40% faster than OpenCV's default 3 for ~5% larger files; log writing
    # is on the simulator's and importers' hot path.
    ok, buf = cv2.imencode(".png", arr, [cv2.IMWRITE_PNG_COMPRESSION, 1])
    if not ok:
        raise ValueError(f"cannot encode array of {arr.dtype} {arr.shape} as PNG")
    return buf.tobytes()


def encode_jpeg(rgb: np.ndarray, quality: int = 95) -> bytes:
    ok, buf = cv2.imencode(
        ".jpg", np.ascontiguousarray(rgb[..., ::-1]), [cv2.IMWRITE_JPEG_QUALITY, quality]
    )
    if not ok:
        raise ValueError("cannot encode image as JPEG")
    return buf.tobytes()


def encode_depth_png16(depth: np.ndarray, scale: float) -> bytes:
    """16-bit PNG of depth / scale; NaN, <= 0 and out-of-range values become 0 (unknown)."""
    d = np.asarray(depth, dtype=np.float64)
    with np.errstate(invalid="ignore"):
        q = np.round(d / scale)
        ok = np.isfinite(q) & (q >= 1) & (q <= 65535)
    return encode_png(np.where(ok, q, 0).astype(np.uint16))


def write_png(path: Path, array: np.ndarray) -> None:
    atomic_write_bytes(path, encode_png(array))
