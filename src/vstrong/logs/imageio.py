"""Reading and writing the per-frame files of a log (images, depth, labels, masks).

Encodings: RGB as PNG (lossless) or JPEG; depth as 16-bit PNG with a scale (0 = unknown)
or as float32 ``.npy`` (NaN = unknown); labels and masks as 8- or 16-bit PNG. All are
readable by any image tool or by numpy.

Every decode goes through :func:`decode_image_bytes`: a truncated or corrupt PNG / JPEG
raises :class:`CorruptImageError` naming the file, instead of the partly grey image that
libjpeg makes of it, and nothing the C decoders print reaches the terminal.
"""

from __future__ import annotations

import atexit
import os
import re
import struct
import sys
import tempfile
import threading
import zlib
from pathlib import Path
from typing import IO

import cv2
import numpy as np
from numpy.typing import NDArray

from vstrong.logs.errors import CorruptImageError, LogError, MissingFileError
from vstrong.utils.atomic import atomic_write_bytes

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
JPEG_SOI = b"\xff\xd8"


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
    except EOFError:
        raise LogError(path, "not a valid array file: it is empty or truncated") from None
    except ValueError as e:
        raise LogError(path, f"not a valid array file: {e}") from e
    img = read_image_file(path, cv2.IMREAD_UNCHANGED)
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


# -- checked decoding ------------------------------------------------------------------


def check_png_complete(data: bytes | memoryview, name: str | Path) -> None:
    """Raise :class:`CorruptImageError` unless every PNG chunk is whole, its CRC matches and
    the IEND chunk is reached: libpng would otherwise print on stderr (and libjpeg-style
    decoders fill the rest grey)."""
    view = memoryview(data)
    n = len(view)
    pos = len(PNG_MAGIC)
    while pos + 8 <= n:
        length, ctype = struct.unpack(">I4s", view[pos : pos + 8])
        kind = ctype.decode("latin-1")
        end = pos + 12 + length
        if end > n:
            raise CorruptImageError(
                name,
                f"truncated PNG: the {kind} chunk at byte {pos} ends at byte {end}, "
                f"past the end of the file ({n} bytes)",
            )
        (crc,) = struct.unpack(">I", view[end - 4 : end])
        if zlib.crc32(view[pos + 4 : end - 4]) != crc:
            raise CorruptImageError(
                name, f"corrupt PNG: the {kind} chunk at byte {pos} fails its CRC check"
            )
        if ctype == b"IEND":
            return  # bytes after IEND are ignored, as every decoder does
        pos = end
    raise CorruptImageError(name, f"truncated PNG: the file ({n} bytes) ends before IEND")


def check_jpeg_complete(data: bytes, name: str | Path) -> None:
    """Raise :class:`CorruptImageError` unless the JPEG's marker segments are whole and its
    end-of-image marker (FFD9) is reached: libjpeg decodes a truncated file with the
    missing rows grey and only a warning on stderr."""
    n = len(data)
    pos = 2
    while True:
        if pos >= n:
            raise _jpeg_truncated(name, data)
        if data[pos] != 0xFF:
            raise CorruptImageError(name, f"corrupt JPEG: no marker at byte {pos}")
        while pos < n and data[pos] == 0xFF:  # fill bytes may precede a marker
            pos += 1
        if pos >= n:
            raise _jpeg_truncated(name, data)
        code = data[pos]
        pos += 1
        if code == 0xD9:
            return  # EOI; trailers after it (some cameras add them) are ignored
        if code == 0x01 or 0xD0 <= code <= 0xD8:
            continue  # markers without a length
        if pos + 2 > n:
            raise _jpeg_truncated(name, data)
        length = (data[pos] << 8) | data[pos + 1]
        if length < 2:
            raise CorruptImageError(name, f"corrupt JPEG: bad segment length at byte {pos}")
        pos += length
        if pos > n:
            raise _jpeg_truncated(name, data)
        if code == 0xDA:
            pos = _skip_entropy_data(data, pos, name)
            after = data[pos + 1]
            if not (after in _AFTER_SCAN or 0xE0 <= after <= 0xEF):
                raise CorruptImageError(
                    name,
                    f"corrupt JPEG: unexpected marker FF{after:02X} in the image data "
                    f"at byte {pos}",
                )


def _skip_entropy_data(data: bytes, pos: int, name: str | Path) -> int:
    # Scan data runs to the next marker other than a stuffed 0xFF00 or a restart marker.
    n = len(data)
    while True:
        k = data.find(b"\xff", pos)
        if k < 0 or k + 1 >= n:
            raise _jpeg_truncated(name, data)
        nxt = data[k + 1]
        if nxt == 0x00 or 0xD0 <= nxt <= 0xD7:
            pos = k + 2
        elif nxt == 0xFF:
            pos = k + 1
        else:
            return k


# Markers that may follow a scan: DHT, DAC, SOS, DQT, DNL, DRI, EOI, COM (and APPn).
_AFTER_SCAN = frozenset((0xC4, 0xCC, 0xDA, 0xDB, 0xDC, 0xDD, 0xD9, 0xFE))


def _jpeg_truncated(name: str | Path, data: bytes) -> CorruptImageError:
    if data.rstrip(b"\0").endswith(b"\xff\xd9"):
        # The end is there, so a segment length or marker in between is damaged.
        return CorruptImageError(name, "corrupt JPEG: a segment runs past the end-of-image")
    return CorruptImageError(
        name,
        f"truncated JPEG: the file ({len(data)} bytes) ends before the end-of-image marker FFD9",
    )


# What libjpeg and libpng print on stderr while decoding. The first group means the data
# is damaged (libjpeg then fills in grey); the rest is chatter about files that decode fine.
_DAMAGED = re.compile(
    r"Corrupt JPEG data|Premature end of JPEG file|Invalid SOS parameters|"
    r"Inconsistent progression sequence|libpng error"
)
_CHATTER = re.compile(
    r"libpng warning|Warning: unknown JFIF revision|Unknown Adobe color transform|"
    r"Application transferred too many scanlines|^\[ ?(WARN|ERROR|INFO)"
)
_stderr_guard = threading.Lock()
_capture: tuple[int, IO[bytes]] | None = None  # (pid, file) so a forked child makes its own


def _imdecode(buf: NDArray[np.uint8], flags: int) -> np.ndarray | None:
    """cv2.imdecode, None where OpenCV raises instead of returning None (its asserts on
    odd buffers): the caller turns None into an error naming the file."""
    try:
        return cv2.imdecode(buf, flags)
    except cv2.error:
        return None


def _decode_watching_stderr(buf: NDArray[np.uint8], flags: int) -> tuple[np.ndarray | None, str]:
    """cv2.imdecode with file descriptor 2 sent to a temp file; returns the image and what
    the decoders printed. libjpeg and libpng print with fprintf(stderr), which neither
    OpenCV's log level nor Python's sys.stderr controls."""
    global _capture
    with _stderr_guard:
        try:
            if _capture is None or _capture[0] != os.getpid():
                # Kept open for the life of the process, reused by every decode; closed
                # at exit so that no "unclosed file" ResourceWarning reaches stderr.
                _capture = (os.getpid(), tempfile.TemporaryFile())  # noqa: SIM115
                atexit.register(_capture[1].close)
            f = _capture[1]
            f.seek(0)
            f.truncate()
            if sys.stderr is not None:
                sys.stderr.flush()
            saved = os.dup(2)
        except (OSError, ValueError):  # no usable fd 2 (a daemon): decode as is
            return _imdecode(buf, flags), ""
        try:
            os.dup2(f.fileno(), 2)
            try:
                img = _imdecode(buf, flags)
            finally:
                os.dup2(saved, 2)
        finally:
            os.close(saved)
        f.seek(0)
        text = f.read().decode("utf-8", "replace")
    return img, text


def decode_image_bytes(
    data: bytes, flags: int, name: str | Path, what: str = "image"
) -> np.ndarray:
    """Decode an encoded image (PNG, JPEG or anything OpenCV reads) with ``cv2`` flags.

    Raises :class:`CorruptImageError` (naming ``name``) for a truncated or corrupt PNG or
    JPEG and :class:`LogError` for data that is no image; prints nothing.
    """
    if len(data) == 0:
        # cv2.imdecode asserts on an empty buffer (a cv2.error traceback, not a None).
        raise CorruptImageError(name, f"empty file (0 bytes), no {what} in it")
    head = data[:8]
    if head == PNG_MAGIC:
        check_png_complete(data, name)
    elif head[:2] == JPEG_SOI:
        check_jpeg_complete(data, name)
    img, text = _decode_watching_stderr(np.frombuffer(data, np.uint8), flags)
    damaged, passed_on = [], []
    for line in text.splitlines():
        if _DAMAGED.search(line):
            damaged.append(line.strip())
        elif line.strip() and not _CHATTER.search(line):
            passed_on.append(line)  # not the decoder's: some other thread's output
    if passed_on:
        os.write(2, ("\n".join(passed_on) + "\n").encode())
    if damaged:
        kind = "JPEG" if head[:2] == JPEG_SOI else "PNG" if head == PNG_MAGIC else "image"
        said = re.sub(r"^(Corrupt JPEG data: |libpng error: )", "", damaged[0])
        lib = "libjpeg" if kind == "JPEG" else "libpng" if kind == "PNG" else "decoder"
        raise CorruptImageError(name, f"corrupt {kind} data ({lib}: {said})")
    if img is None:
        raise LogError(name, f"not a readable {what}")
    return img


def read_image_file(path: Path, flags: int, what: str = "image") -> np.ndarray:
    """Read and decode one image file (see :func:`decode_image_bytes`); the single reader
    behind :func:`read_rgb`, :func:`read_label`, :func:`read_mask` and :func:`read_depth`."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise MissingFileError(path, "file is missing") from None
    except OSError as e:
        raise LogError(path, f"cannot read: {e.strerror or e}") from e
    return decode_image_bytes(data, flags, path, what)


def read_rgb(path: Path) -> NDArray[np.uint8]:
    """(H, W, 3) uint8 RGB image (grayscale is expanded, alpha dropped)."""
    img = read_image_file(path, cv2.IMREAD_COLOR)
    return np.ascontiguousarray(img[..., ::-1])


def read_label(path: Path) -> NDArray[np.integer]:
    """(H, W) uint8 or uint16 class-id image (PNG or NPY)."""
    path = Path(path)
    if path.suffix.lower() == ".npy":
        arr = _load_npy(path)
    else:
        arr = read_image_file(path, cv2.IMREAD_UNCHANGED, "label image")
    if arr.ndim == 3:
        raise LogError(path, f"label image must be single-channel, got {arr.shape[2]} channels")
    if not np.issubdtype(arr.dtype, np.integer):
        raise LogError(path, f"label image must hold integers, got {arr.dtype}")
    return arr


def read_mask(path: Path) -> NDArray[np.bool_]:
    """(H, W) bool mask from a PNG (non-zero = True)."""
    return read_image_file(path, cv2.IMREAD_GRAYSCALE, "mask image") > 0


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
    raw = read_image_file(path, cv2.IMREAD_UNCHANGED, "depth image")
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
    except EOFError:
        raise LogError(path, "not a valid .npy file: it is empty or truncated") from None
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
