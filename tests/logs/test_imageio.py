"""The one image reader: incomplete or corrupt files raise an error naming the file instead
of decoding partly grey, and the C decoders print nothing."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from vstrong.logs import LogError
from vstrong.logs.imageio import encode_jpeg, encode_png, read_depth, read_label, read_rgb


def smooth_rgb(h: int = 120, w: int = 160) -> np.ndarray:
    yy, xx = np.mgrid[0:h, 0:w]
    return np.stack([xx * 1.5, yy * 2, xx + yy], axis=-1).astype(np.uint8)


def noisy_rgb(h: int = 120, w: int = 160) -> np.ndarray:
    return np.random.default_rng(0).integers(0, 256, (h, w, 3), dtype=np.uint8)


def flip_middle(data: bytes, n: int = 50) -> bytes:
    b = bytearray(data)
    mid = len(b) // 2
    for k in range(mid, mid + n):
        b[k] ^= 0x5A
    return bytes(b)


@pytest.mark.parametrize("make", [smooth_rgb, noisy_rgb])
def test_truncated_jpeg_is_an_error_not_grey_rows(tmp_path: Path, capfd, make) -> None:
    data = encode_jpeg(make())
    path = tmp_path / "half.jpg"
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(LogError, match="truncated JPEG") as e:
        read_rgb(path)
    assert e.value.path == path
    assert capfd.readouterr().err == ""


def test_corrupt_jpeg_data_is_an_error(tmp_path: Path, capfd) -> None:
    path = tmp_path / "bad.jpg"
    path.write_bytes(flip_middle(encode_jpeg(noisy_rgb())))
    with pytest.raises(LogError, match="corrupt JPEG") as e:
        read_rgb(path)
    assert e.value.path == path
    assert capfd.readouterr().err == ""


@pytest.mark.parametrize("make", [smooth_rgb, noisy_rgb])
def test_truncated_png_is_an_error(tmp_path: Path, capfd, make) -> None:
    data = encode_png(make())
    path = tmp_path / "half.png"
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(LogError, match="truncated PNG") as e:
        read_rgb(path)
    assert e.value.path == path
    assert capfd.readouterr().err == ""


def test_corrupt_png_is_an_error_for_images_labels_and_depth(tmp_path: Path, capfd) -> None:
    path = tmp_path / "bad.png"
    path.write_bytes(flip_middle(encode_png(noisy_rgb())))
    with pytest.raises(LogError, match="corrupt PNG"):
        read_rgb(path)
    label = tmp_path / "label.png"
    label.write_bytes(
        flip_middle(encode_png((np.arange(120 * 160) % 251).astype(np.uint8).reshape(120, 160)))
    )
    with pytest.raises(LogError, match="corrupt PNG"):
        read_label(label)
    depth = tmp_path / "depth.png"
    raw = np.random.default_rng(1).integers(1, 60000, (120, 160)).astype(np.uint16)
    depth.write_bytes(encode_png(raw)[:-20])
    with pytest.raises(LogError, match="truncated PNG"):
        read_depth(depth, "png16", 0.001)
    assert capfd.readouterr().err == ""


def test_good_files_decode_exactly(tmp_path: Path, capfd) -> None:
    rgb = noisy_rgb()
    png = tmp_path / "a.png"
    png.write_bytes(encode_png(rgb))
    np.testing.assert_array_equal(read_rgb(png), rgb)
    jpg = tmp_path / "a.jpg"
    jpg.write_bytes(encode_jpeg(rgb))
    np.testing.assert_array_equal(read_rgb(jpg), cv2.imread(str(jpg))[..., ::-1])
    # Bytes after the end-of-image marker (camera trailers) are ignored, as decoders do.
    trailer = tmp_path / "trailer.jpg"
    trailer.write_bytes(encode_jpeg(rgb) + b"\x00\x00trailer")
    np.testing.assert_array_equal(read_rgb(trailer), read_rgb(jpg))
    label = np.arange(120 * 160, dtype=np.uint16).reshape(120, 160)
    lpath = tmp_path / "l.png"
    lpath.write_bytes(encode_png(label))
    np.testing.assert_array_equal(read_label(lpath), label)
    assert capfd.readouterr().err == ""


def test_missing_and_garbage_files(tmp_path: Path) -> None:
    with pytest.raises(LogError, match="missing"):
        read_rgb(tmp_path / "nope.png")
    (tmp_path / "g.png").write_bytes(b"garbage")
    with pytest.raises(LogError, match="not a readable image"):
        read_rgb(tmp_path / "g.png")


def test_stderr_of_other_writers_is_kept(tmp_path: Path, capfd) -> None:
    """Text that is not decoder chatter and reaches fd 2 around a decode is passed on."""
    import os

    path = tmp_path / "a.jpg"
    path.write_bytes(encode_jpeg(noisy_rgb()))
    os.write(2, b"before\n")
    read_rgb(path)
    os.write(2, b"after\n")
    assert capfd.readouterr().err == "before\nafter\n"
