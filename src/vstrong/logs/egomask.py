"""Ego masks of real robots: the pixels of each camera that see the robot itself.

Three sources, one result (an (H, W) bool mask per camera, True on the robot):

- **Polygon files** (YAML, drawn by hand on the recorded images; the real robots' are in
  ``data/ego_masks/``)::

      robot: TRADR (2022)
      coordinates: source      # source: pixels of the recorded image; log: of the log's image
      cameras:
        front:
          size: [1232, 1616]   # width, height of the image the polygons were drawn on
          polygons:
            - [[0, 1616], [0, 1545], [1232, 1545], [1232, 1616]]

  Rasterised exactly (:func:`rasterize_polygons`): a pixel (row r, column c) is masked when
  its centre (x = c, y = r) lies inside a polygon by the even-odd rule, edges crossing
  to the right of it; a centre on a left or top edge is inside, on a right or bottom edge
  outside, so polygons that tile an area cover every pixel once. A polygon reaching the
  image border is drawn to x = W / y = H (past the last pixel centre). ``source``
  polygons go through the import's undistortion and resize with the images.
- **A moving drive** (:func:`static_pixel_mask`): while the robot drives, the scene moves
  through every camera but the robot's own body stays where it is in the image, so the
  pixels that do not change over frames spread along the drive are the robot. (A robot
  standing still is no use: then the scene is still too.) Sky and other textureless far
  areas also barely change; only regions touching the image border are kept (the body
  enters every view from its edge) and the result should be checked on an overlay.
- **A PNG** per camera (non-zero on the robot).

:func:`apply_ego_masks` writes them into an existing log (again atomically: the log is
hard-linked into a temporary folder, the masks and ``log.yaml`` written there, the result
opened and then renamed into place).
"""

from __future__ import annotations

import os
import shutil
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Literal

import cv2
import numpy as np
import yaml
from numpy.typing import NDArray

from vstrong.logs.errors import LogError
from vstrong.logs.format import LogMeta
from vstrong.logs.imageio import encode_png
from vstrong.logs.log import META_FILE, read_meta
from vstrong.logs.rig import Rig
from vstrong.utils.atomic import (
    atomic_write_bytes,
    atomic_write_text,
    make_temp_dir,
    output_lock,
    replace_dir,
)

Coordinates = Literal["source", "log"]


class EgoMaskError(LogError):
    """A polygon file, a mask or a drive cannot give an ego mask (names the file)."""


@dataclass(frozen=True)
class CameraPolygons:
    """One camera's polygons of a polygon file."""

    size: tuple[int, int]
    """(width, height) of the image they were drawn on."""
    polygons: tuple[NDArray[np.float64], ...]
    """Each (K, 2) vertices x, y in pixels (K >= 3)."""


@dataclass(frozen=True)
class PolygonFile:
    """A polygon file: per camera the polygons of the robot's body."""

    path: Path
    coordinates: Coordinates
    cameras: Mapping[str, CameraPolygons]
    robot: str = ""

    def camera(self, name: str) -> CameraPolygons:
        """The polygons of camera ``name``.

        Raises:
            EgoMaskError: the file has no such camera (the message lists those it has).
        """
        if name not in self.cameras:
            raise EgoMaskError(
                self.path, f"no camera {name!r} (cameras: {', '.join(self.cameras) or 'none'})"
            )
        return self.cameras[name]

    def mask(self, name: str) -> NDArray[np.bool_]:
        """(H, W) mask of camera ``name`` at the size the polygons were drawn on."""
        c = self.camera(name)
        return rasterize_polygons(c.polygons, c.size)


def _polygon(value: Any, path: Path, where: str) -> NDArray[np.float64]:
    try:
        pts = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise EgoMaskError(path, f"{where}: a polygon is a list of [x, y] numbers") from None
    if pts.ndim != 2 or pts.shape[1] != 2 or len(pts) < 3 or not np.isfinite(pts).all():
        raise EgoMaskError(path, f"{where}: a polygon needs 3 or more finite [x, y] points")
    return pts


def _camera_entry(name: str, entry: Any, path: Path) -> CameraPolygons:
    if not isinstance(entry, dict) or "size" not in entry or "polygons" not in entry:
        raise EgoMaskError(path, f"camera {name}: needs size: [W, H] and polygons: [...]")
    size = entry["size"]
    if not (
        isinstance(size, list)
        and len(size) == 2
        and all(isinstance(v, int) and not isinstance(v, bool) and v > 0 for v in size)
    ):
        raise EgoMaskError(path, f"camera {name}: size must be two positive integers [W, H]")
    polys = entry["polygons"] or []
    if not isinstance(polys, list):
        raise EgoMaskError(path, f"camera {name}: polygons must be a list")
    return CameraPolygons(
        (size[0], size[1]),
        tuple(_polygon(p, path, f"camera {name} polygon {i}") for i, p in enumerate(polys)),
    )


def read_polygon_file(path: Path) -> PolygonFile:
    """Read a polygon file (format in the module docstring).

    Raises:
        EgoMaskError: missing file, not YAML, or a malformed entry (names the camera).
    """
    path = Path(path)
    try:
        doc = yaml.safe_load(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise EgoMaskError(path, "polygon file does not exist") from None
    except (OSError, UnicodeDecodeError, yaml.YAMLError) as e:
        raise EgoMaskError(path, f"not a readable YAML polygon file: {type(e).__name__}") from None
    if not isinstance(doc, dict) or not isinstance(doc.get("cameras"), dict):
        raise EgoMaskError(path, "a polygon file needs a cameras: mapping (name -> polygons)")
    coords = doc.get("coordinates", "source")
    if coords not in ("source", "log"):
        raise EgoMaskError(path, f"coordinates must be source or log, got {coords!r}")
    cams = {str(n): _camera_entry(str(n), e, path) for n, e in doc["cameras"].items()}
    return PolygonFile(path, coords, cams, str(doc.get("robot", "")))


def rasterize_polygons(
    polygons: Sequence[NDArray[np.float64]], size: tuple[int, int]
) -> NDArray[np.bool_]:
    """(H, W) union of polygons: pixel (r, c) is True when its centre (c, r) lies inside
    one (even-odd rule per polygon; left / top edges inside, right / bottom outside).

    Args:
        polygons: each (K, 2) vertices x, y (pixels; closed implicitly).
        size: (W, H).
    """
    W, H = size
    out = np.zeros((H, W), dtype=bool)
    cx = np.arange(W, dtype=np.float64)[None, :]
    for poly in polygons:
        inside = np.zeros((H, W), dtype=bool)
        p = np.asarray(poly, dtype=np.float64)
        for (x0, y0), (x1, y1) in zip(p, np.roll(p, -1, axis=0), strict=True):
            if y0 == y1:
                continue  # a horizontal edge is crossed by no horizontal ray
            lo, hi = min(y0, y1), max(y0, y1)
            # Rows whose centre y is in [lo, hi): the half-open rule counts a vertex once.
            rows = np.arange(max(0, int(np.ceil(lo))), min(H, int(np.ceil(hi))))
            if not rows.size:
                continue
            x_cross = x0 + (rows - y0) * (x1 - x0) / (y1 - y0)
            inside[rows] ^= cx < x_cross[:, None]
        out |= inside
    return out


def rasterize_naive(
    polygons: Sequence[NDArray[np.float64]], size: tuple[int, int]
) -> NDArray[np.bool_]:
    """The same as :func:`rasterize_polygons`, one pixel at a time (the test's reference)."""
    W, H = size
    out = np.zeros((H, W), dtype=bool)
    for r in range(H):
        for c in range(W):
            for poly in polygons:
                inside = False
                n = len(poly)
                for i in range(n):
                    (x0, y0), (x1, y1) = poly[i], poly[(i + 1) % n]
                    crosses = (y0 <= r < y1) or (y1 <= r < y0)
                    if crosses and c < x0 + (r - y0) * (x1 - x0) / (y1 - y0):
                        inside = not inside
                out[r, c] |= inside
    return out


@dataclass(frozen=True)
class StaticMaskConfig:
    """How :func:`static_pixel_mask` finds the pixels a drive does not change."""

    blur_px: float = 2.0
    """Gaussian blur (sigma, pixels) before comparing frames: sensor noise and small
    vibration of the body are not change."""
    threshold: float = 6.0
    """A pixel whose grey level (0..255) varies less than this (standard deviation over
    the frames) is static."""
    min_scene_change: float = 15.0
    """The pixel at the 90th percentile of variation must vary at least this much, else
    the scene did not move (the robot stood still) and nothing can be told apart. (Not
    the median: the body may fill more than half of a view.)"""
    min_area: float = 0.002
    """Static regions smaller than this share of the image are dropped."""
    close_px: int = 7
    """Morphological closing (then opening) kernel size: fills small holes (a reflection
    on the body) and removes specks."""


def static_pixel_mask(
    frames: Sequence[NDArray[np.uint8]], config: StaticMaskConfig = StaticMaskConfig()
) -> NDArray[np.bool_]:
    """(H, W) the robot's own body from frames of a moving drive: the pixels that stay
    the same while the scene moves, in regions that touch the image border.

    Args:
        frames: N >= 3 (H, W, 3) uint8 RGB (or (H, W) grey) images of one camera, spread
            over a drive.

    Raises:
        ValueError: fewer than 3 frames, or the scene barely changed (the robot stood).
    """
    if len(frames) < 3:
        raise ValueError(f"need at least 3 frames of a moving drive, got {len(frames)}")
    grey = np.stack(
        [
            cv2.GaussianBlur(
                cv2.cvtColor(f, cv2.COLOR_RGB2GRAY) if f.ndim == 3 else f,
                (0, 0),
                config.blur_px,
            ).astype(np.float32)
            for f in frames
        ]
    )
    std = grey.std(axis=0)
    change = float(np.percentile(std, 90))
    if change < config.min_scene_change:
        raise ValueError(
            f"the scene barely changed (90th percentile pixel std {change:.1f} grey levels < "
            f"{config.min_scene_change:g}): the robot stood still; use frames of a drive"
        )
    static = (std < config.threshold).astype(np.uint8)
    k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (config.close_px, config.close_px))
    static = cv2.morphologyEx(cv2.morphologyEx(static, cv2.MORPH_CLOSE, k), cv2.MORPH_OPEN, k)
    n, labels, stats, _ = cv2.connectedComponentsWithStats(static, connectivity=8)
    H, W = static.shape
    keep = np.zeros(n, dtype=bool)
    for i in range(1, n):
        x, y, w, h, area = stats[i]
        border = x == 0 or y == 0 or x + w == W or y + h == H
        keep[i] = border and area >= config.min_area * H * W
    # The blur spreads the moving scene about a sigma into the body's outline: grow the
    # kept regions back by that much.
    r = int(np.ceil(config.blur_px))
    grow = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
    return cv2.dilate(keep[labels].astype(np.uint8), grow) > 0


def log_mask(polygons: PolygonFile, name: str, meta: LogMeta) -> NDArray[np.bool_]:
    """(H, W) mask of camera ``name`` at the log camera's size: ``log`` polygons drawn
    there directly; ``source`` ones rasterised at the source size, undistorted as the
    import did (``source.undistorted`` in log.yaml) and resized."""
    cam = meta.rig_camera(name).camera
    entry = polygons.camera(name)
    if polygons.coordinates == "log":
        if entry.size != cam.size:
            raise EgoMaskError(
                polygons.path,
                f"camera {name}: polygons drawn on {entry.size[0]}x{entry.size[1]}, the log's "
                f"image is {cam.width}x{cam.height}",
            )
        return rasterize_polygons(entry.polygons, cam.size)
    # log.yaml does not keep the recorded size, but an import only scales the images: a
    # drawing of another shape is of another camera (or a typo) and would be stretched.
    if abs(entry.size[0] * cam.height - entry.size[1] * cam.width) > max(cam.size + entry.size):
        raise EgoMaskError(
            polygons.path,
            f"camera {name}: polygons drawn on {entry.size[0]}x{entry.size[1]}, not the shape "
            f"of the log's {cam.width}x{cam.height} image (coordinates: source)",
        )
    m = rasterize_polygons(entry.polygons, entry.size).astype(np.uint8)
    und = _undistorted_source(meta, name)
    if und is not None:
        from vstrong.logs.folder import SourceCamera, undistortion

        src = SourceCamera(
            entry.size,
            np.asarray(und["K"], dtype=np.float64),
            tuple(und["coefficients"]),
            "fisheye" if und["model"] in ("equidistant", "fisheye", "kannala_brandt") else "radtan",
            und["model"],
            polygons.path,
        )
        _, mx, my = undistortion(src)
        m = cv2.remap(m, mx, my, cv2.INTER_NEAREST, borderMode=cv2.BORDER_REPLICATE)
    return cv2.resize(m, cam.size, interpolation=cv2.INTER_NEAREST) > 0


def _undistorted_source(meta: LogMeta, name: str) -> Mapping[str, Any] | None:
    src = meta.source or {}
    per = src.get("cameras", {}).get(name, {}) if isinstance(src.get("cameras"), dict) else {}
    und = per.get("undistorted", src.get("undistorted") if not meta.is_rig else None)
    return und if isinstance(und, dict) else None


def read_mask_png(path: Path, size: tuple[int, int]) -> NDArray[np.bool_]:
    """(H, W) mask of a PNG (non-zero: robot) that must be ``size`` (W, H)."""
    from vstrong.logs.imageio import read_image_file

    m = read_image_file(path, cv2.IMREAD_GRAYSCALE, what="ego mask")
    if (m.shape[1], m.shape[0]) != tuple(size):
        raise EgoMaskError(
            path, f"ego mask is {m.shape[1]}x{m.shape[0]}, the camera {size[0]}x{size[1]}"
        )
    return m > 0


def ego_masks(
    log: Path,
    cameras: Sequence[str] | None = None,
    *,
    polygons: Path | None = None,
    png: str | None = None,
    drive: StaticMaskConfig | None = None,
    drive_frames: int = 40,
) -> dict[str, NDArray[np.bool_]]:
    """camera -> (H, W) ego mask at the log's size of each of ``cameras`` (None: all) of
    ``log``, from one source: a polygon file (the cameras it has), PNGs (``{name}`` is the
    camera's name) or, with ``drive``, :func:`static_pixel_mask` of ``drive_frames`` frames
    spread over each camera's drive. No source: {}.

    Raises:
        EgoMaskError: a bad source, a polygon file with none of the log's cameras, or a
            drive that does not move.
    """
    rig = Rig.open(log, cameras)
    out: dict[str, NDArray[np.bool_]] = {}
    pf = read_polygon_file(polygons) if polygons is not None else None
    for lg in rig:
        name = lg.camera_name
        if pf is not None and name in pf.cameras:
            out[name] = log_mask(pf, name, rig.meta)
        elif png is not None:
            out[name] = read_mask_png(Path(png.replace("{name}", name)), lg.meta.camera.size)
        elif drive is not None:
            n = min(drive_frames, len(lg))
            picks = np.unique(np.linspace(0, len(lg) - 1, n).round().astype(int))
            try:
                out[name] = static_pixel_mask([lg.load_image(int(i)) for i in picks], drive)
            except ValueError as e:
                raise EgoMaskError(log, f"camera {name}: {e}") from None
    if pf is not None and not out:
        raise EgoMaskError(
            pf.path, f"no camera of the log ({', '.join(rig.names)}) is in the polygon file"
        )
    return out


def _link_tree(src: Path, dst: Path) -> None:
    """``dst`` a copy of ``src`` whose files are hard links (copies across devices)."""

    def link(a: str, b: str) -> None:
        try:
            os.link(a, b)
        except OSError:
            shutil.copy2(a, b)

    shutil.copytree(src, dst, copy_function=link, dirs_exist_ok=True)


def apply_ego_masks(log: Path, masks: Mapping[str, NDArray[np.bool_]]) -> Path:
    """Write ``masks`` (camera name -> (H, W) bool) as the log's ego masks, replacing any
    it had; the log is rewritten atomically (nothing changes unless it all succeeds).

    Raises:
        EgoMaskError: a camera the log lacks, or a mask of the wrong size.
    """
    log = Path(log)
    meta = read_meta(log)
    for name, m in masks.items():
        if name not in meta.camera_names:
            raise EgoMaskError(
                log / META_FILE, f"no camera {name!r}; the log has {', '.join(meta.camera_names)}"
            )
        cam = meta.rig_camera(name).camera
        if m.shape != (cam.height, cam.width):
            raise EgoMaskError(
                log, f"camera {name}: mask is {m.shape[1]}x{m.shape[0]}, images {cam.size}"
            )
    with output_lock(log):
        tmp = make_temp_dir(log.parent, f".{log.name}.tmp-")
        try:
            _link_tree(log, tmp)
            for name, m in masks.items():
                rel = f"cameras/{name}/ego_mask.png" if meta.is_rig else "ego_mask.png"
                (tmp / rel).parent.mkdir(parents=True, exist_ok=True)
                atomic_write_bytes(tmp / rel, encode_png(m.astype(np.uint8) * 255))
                meta = _with_mask(meta, name, rel)
            atomic_write_text(tmp / META_FILE, meta.to_yaml())
            Rig.open(tmp)  # never publish a log that would not open
            replace_dir(tmp, log)
        finally:
            if tmp.exists():
                shutil.rmtree(tmp, ignore_errors=True)
    return log


def _with_mask(meta: LogMeta, name: str, rel: str) -> LogMeta:
    if not meta.is_rig:
        return replace(meta, ego_mask=rel)
    cams = tuple(replace(c, ego_mask=rel) if c.name == name else c for c in meta.cameras)
    return replace(meta, cameras=cams).for_camera(meta.camera_name)
