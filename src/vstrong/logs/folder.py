"""Import an image folder with poses (and optional LiDAR clouds) as a vstrong driving log.

The most common real recording, once unpacked from whatever robot stack made it: a folder
of camera images, the camera's ROS ``camera_info`` YAML, the camera extrinsics, a pose
file, and perhaps one LiDAR cloud per image. Inputs:

- **Images** (``.png``, ``.jpg``, ``.jpeg``): timestamps from a frame CSV (``stamp,filename``,
  header optional, file names relative to the image folder) or parsed from the file names,
  ``<sec>_<nsec>[_anything].png`` (nanoseconds: 9 digits) or ``<sec>.<frac>[_anything].jpg``.
  ``image_glob`` picks one camera of a folder that holds several (their stamps coincide).
- **Intrinsics**: a ROS ``camera_info`` YAML, either the camera_calibration form
  (``image_width``, ``image_height``, ``camera_matrix: {data}``, ``distortion_model``,
  ``distortion_coefficients: {data}``) or a CameraInfo message dump (``width``, ``height``,
  ``K`` / ``k``, ``D`` / ``d``). The log format holds radial-tangential distortion only
  (OpenCV / ROS ``plumb_bob``, k1 k2 p1 p2 [k3]): ``rational_polynomial`` is accepted when
  its k4..k6 are zero, ``equidistant`` (fisheye) only with zero coefficients; otherwise it is
  an error that says so, unless ``undistort`` remaps the images to a pinhole camera
  (:func:`undistortion`).
- **Extrinsics**: a YAML holding 4x4 transforms ``T_base_<frame>`` that map points of
  ``<frame>`` into the vehicle's base frame: the whole file a plain 4x4 (nested rows or 16
  numbers), or a mapping from keys to matrices, each a 4x4 / 16 numbers, a
  ``{rows, cols, data}`` mapping (numbers or numeric strings, as ROS / OpenCV YAML write
  them) or ``{q: {w, x, y, z}, t: {x, y, z}}``. The camera's key is ``extrinsics_key``,
  the pose sensor's ``poses_frame``, the LiDAR's ``lidar_key``, and an optional ground frame
  (``base_footprint``) ``vehicle_key``. Rotations rounded to a few decimals (as the sample
  calibrations are) are re-orthonormalised; a matrix farther than 1e-2 from a rigid transform
  is an error.
- **Poses**: ``csv`` (``stamp, T00 .. T23``: a stamp and the 3x4 row-major pose, header
  optional), ``tum`` (``t x y z qx qy qz qw``, space separated, ``#`` comments) or ``kitti``
  (12 numbers a row; stamps from a separate file with one stamp a line, or from a rate and a
  start time). The poses are ``T_world_<frame>`` of the ``poses_frame`` sensor (the base
  itself when not given): the vehicle's pose is ``T_world_sensor @ inv(T_base_sensor)``.
- **Clouds** (optional): one per image, matched by the time parsed from its file name
  (within ``sync_tolerance``): ``.npz`` / ``.npy`` with a structured array (fields x, y, z)
  or an (N, 3+) array, ``.bin`` (float32 x y z intensity, KITTI) or ``.pcd`` (ASCII or
  binary; compressed PCD is not read). They give the occlusion depth, exactly as the
  RELLIS-3D importer makes it (:func:`vstrong.logs.rellis3d.scan_depth`), and the ground
  fit below.

Vehicle frame. The log's vehicle frame must lie on the ground (footprints are drawn on its
z = 0 plane). It is the base frame moved down by the base frame's height above the ground,
taken from, in order: ``base_height``; ``camera_height`` (minus the camera's height in the
base frame); the ``vehicle_key`` transform (e.g. ``T_base_link__base_footprint``, used as
it is); a RANSAC ground-plane fit of the clouds in the base frame
(:func:`vstrong.logs.ground.fit_ground_plane`); else 0 (the base frame is on the ground).
With clouds, the fit is always made and reported (``source.ground_fit`` in ``log.yaml``) and
a warning says when the chosen height is more than 10 cm from it. The ground's slope is
reported, not applied: a robot stands on the ground it drives on, so its base is parallel
to the ground under it, and the fitted slope is mostly the terrain around it.

Synchronisation. An image is kept when it lies inside the pose table's time span and a
pose sample lies within ``sync_tolerance`` of it, or it lies between two samples at most
``max_pose_gap`` apart (poses are interpolated, never extrapolated: an image past either
end is dropped however near), and, with clouds, a cloud lies within ``sync_tolerance``;
the rest are dropped and counted in a :class:`FolderSyncWarning` ("dropped N of M images
(...)").
Sparse key-frame poses can be resampled (``resample_hz``) between samples at most
``max_pose_gap`` apart, since the footprint labels stop their horizon at pose gaps over a
second. Images a little before the first pose can be given it (``hold_first_pose``: the
robot is assumed to have stood there, and the warning and ``source.held_first_pose`` say
so); images no pose reaches can be imported without a trajectory (``no_trajectory``:
stand-in poses, ``source.trajectory: none``, no future path).
"""

from __future__ import annotations

import csv
import fnmatch
import io
import itertools
import re
import warnings
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Literal

import cv2
import numpy as np
import yaml
from numpy.typing import NDArray

from vstrong.geometry import (
    CameraIntrinsics,
    interpolate_poses,
    make_se3,
    rigidity_error,
    se3_from_quat_trans,
    se3_inverse,
    transform_points,
)
from vstrong.logs.egomask import PolygonFile, rasterize_polygons, read_polygon_file
from vstrong.logs.errors import LogError
from vstrong.logs.format import (
    DepthSpec,
    LogMeta,
    Ontology,
    RigCamera,
    VehicleGeometry,
    check_camera_name,
    rig_camera,
)
from vstrong.logs.ground import GroundFitConfig, GroundPlane, fit_ground_plane
from vstrong.logs.imageio import read_image_file
from vstrong.logs.importing import (
    DropCounts,
    ImportWriter,
    check_import_config,
    first_frames,
    nearest_within,
    spread_indices,
    time_spans,
)
from vstrong.logs.rellis3d import scan_depth
from vstrong.utils.atomic import atomic_write_text
from vstrong.utils.errors import ConfigError

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")
CLOUD_SUFFIXES = (".npz", ".npy", ".bin", ".pcd")
PoseFormat = Literal["auto", "csv", "tum", "kitti"]

# Rotations printed with 3 decimals (as the TRADR sample's) are ~1e-3 from orthonormal; a
# scaled, sheared or transposed-translation matrix is far more than 1e-2 off.
RIGID_TOLERANCE = 1e-2
# A unit quaternion printed with 4+ decimals has a norm within ~1e-3 of 1.
QUAT_TOLERANCE = 1e-2

_SEC_NSEC = re.compile(r"^(\d+)_(\d{9})(?:_.*)?$")
_SEC_FRAC = re.compile(r"^(\d+)\.(\d+)(?:[_-].*)?$")


class FolderImportError(LogError):
    """An input of the folder importer is missing or malformed (names the file and line)."""


class FolderSyncWarning(UserWarning):
    """Some images were dropped (no pose or no cloud near enough in time), or the base
    height is far from what the LiDAR ground fit says."""


@dataclass(frozen=True)
class FolderImportConfig:
    """What to import from an image folder with poses, and how."""

    images: Path
    """Folder of the camera images (.png / .jpg)."""
    camera_info: Path
    """ROS camera_info YAML of that camera."""
    extrinsics: Path
    """YAML with the camera's 4x4 ``T_base_camera`` (the whole file or under a key)."""
    poses: Path | None = None
    """Pose file (csv / tum / kitti, see ``pose_format``); may be left out only with
    ``no_trajectory``."""
    extrinsics_key: str | None = None
    """Key of ``T_base_camera`` in the extrinsics YAML (None: the file is a plain 4x4)."""
    poses_frame: str | None = None
    """Extrinsics key of the frame the poses are of (``T_base_sensor``), e.g. the LiDAR's;
    None: the poses are of the base frame."""
    pose_format: PoseFormat = "auto"
    """auto: by extension (.csv) or by the column count of the first row (8 tum, 12 kitti,
    13 csv)."""
    pose_stamps: Path | None = None
    """KITTI: file with one stamp a line (seconds), one per pose row."""
    pose_rate_hz: float | None = None
    """KITTI without a stamps file: pose k is at ``pose_start + k / rate``."""
    pose_start: float | None = None
    """KITTI with a rate: time of the first pose (default: the first image's time)."""
    frames_csv: Path | None = None
    """``stamp,filename`` table of the images (default: stamps parsed from the names)."""
    image_glob: str | None = None
    """Only the images whose file name matches this glob (``*_camera_front.png``): one
    camera of a folder that holds several, whose images share their stamps."""
    undistort: bool = False
    """Remap the images to a pinhole camera without distortion (any OpenCV model:
    plumb_bob, rational_polynomial with k4..k6, equidistant), for distortions the log
    format cannot hold; see :func:`undistortion`."""
    hold_first_pose: float | None = None
    """Images up to this many seconds before the first pose get the first pose: the robot
    is assumed to have stood there (a recording whose pose table starts late). A warning and
    ``source.held_first_pose`` say so, with how long the poses show it standing after."""
    no_trajectory: bool = False
    """Import without a trajectory: the frames get stand-in poses (each image's vehicle
    frame is the world frame, the robot standing still), so the log has images, depth and
    calibration but no future path (``source.trajectory: none``): no footprint labels, no
    training; evaluation against geometry still works. The poses, when given, are read
    only to say how they relate to the images."""
    clouds: Path | None = None
    """Folder of LiDAR clouds, one per image, stamps in the names (.npz .npy .bin .pcd)."""
    lidar_key: str | None = None
    """Extrinsics key of the LiDAR (``T_base_lidar``); default ``poses_frame``."""
    vehicle_key: str | None = None
    """Extrinsics key of a frame on the ground (``T_base_footprint``), the log's vehicle
    frame."""
    base_height: float | None = None
    """Height of the base frame above the ground (m); overrides everything else."""
    camera_height: float | None = None
    """Height of the camera above the ground (m); sets the base height from the camera's
    place in the base frame."""
    vehicle: VehicleGeometry = field(default_factory=VehicleGeometry)
    """Vehicle geometry written to log.yaml (track width for the footprints)."""
    resize: tuple[int, int] | None = None
    """(width, height) to resize the images and the camera to."""
    fill_radius_px: float = 13.0
    """Depth densification radius in source-image pixels (0: sparse returns only)."""
    min_range: float = 0.5
    """Ignore LiDAR returns nearer than this (the robot itself, no-return zeros)."""
    max_range: float = 120.0
    """Ignore LiDAR returns farther than this (metres)."""
    ground_range: tuple[float, float] | None = None
    """Horizontal distance band (m) of the ground fit around the base origin; default from
    the vehicle: half its length plus 0.3 m, to that plus 5 m."""
    sync_tolerance: float = 0.05
    """Largest image-to-pose-sample and image-to-cloud time difference (s)."""
    max_pose_gap: float = 0.5
    """Images between pose samples at most this far apart (s) are kept (interpolated)."""
    resample_hz: float | None = None
    """Resample the pose table at this rate between samples at most ``max_pose_gap`` apart
    (the source samples are kept)."""
    max_frames: int | None = None
    """Import at most this many frames (the first ones in time)."""
    image_format: Literal["png", "jpg"] = "png"
    """How the log stores images."""
    depth: DepthSpec = field(default_factory=lambda: DepthSpec(encoding="png16", scale=0.002))
    """Depth encoding of the log (2 mm units: 131 m range)."""
    ontology: Ontology = field(default_factory=Ontology)
    """The folder carries no labels; an ontology only documents later ones."""
    ego_mask: Path | None = None
    """Optional PNG, non-zero on pixels of the own vehicle (source image size), or a
    polygon YAML (:mod:`vstrong.logs.egomask`: per camera, e.g. ``data/ego_masks/``)."""
    cameras: tuple[str, ...] | None = None
    """Import several cameras as one rig log (format version 2): their names (``front``,
    ``left``; comma-separated lists are split) or ``all`` (every ``*_camera_<name>.*``
    name in the image folder). A ``{name}`` in ``images``, ``camera_info``,
    ``frames_csv``, ``image_glob``, ``extrinsics_key`` or ``ego_mask`` (a PNG) is
    replaced by each camera's name; the defaults follow the monoforce layout: a
    ``camera_info`` folder holds ``camera_<name>.yaml``, ``image_glob`` is
    ``*_camera_<name>.*`` (one folder, one image per camera per stamp) and
    ``extrinsics_key`` is ``T_base_link__camera_<name>``. The first camera listed is the
    log's default view and the one ``camera_height`` refers to."""
    name: str | None = None
    """Log name (default: the image folder's name)."""
    overwrite: bool = False
    """Replace an existing log at the output path."""


# -- small readers -----------------------------------------------------------------------


def _load_yaml(path: Path, what: str) -> Any:
    path = Path(path)
    try:
        return yaml.safe_load(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise FolderImportError(path, f"{what} does not exist") from None
    except IsADirectoryError:
        raise FolderImportError(path, f"{what} is a folder, expected a YAML file") from None
    except UnicodeDecodeError:
        raise FolderImportError(path, f"{what} is not a text (YAML) file") from None
    except yaml.YAMLError as e:
        first = str(e).splitlines()[0] if str(e) else type(e).__name__
        raise FolderImportError(path, f"{what} is not valid YAML: {first}") from None


def _numbers(value: Any) -> list[float] | None:
    """A flat list of floats from a list (nested lists and numeric strings allowed), or
    a ``{data: [...]}`` mapping; None when it is not one."""
    if isinstance(value, dict) and "data" in value:
        value = value["data"]
    if not isinstance(value, list):
        return None
    flat: list[Any] = []
    for v in value:
        if isinstance(v, list):
            flat.extend(v)
        else:
            flat.append(v)
    try:
        out = [float(v) for v in flat]
    except (TypeError, ValueError):
        return None
    if any(isinstance(v, bool) for v in flat):
        return None
    return out


@dataclass(frozen=True)
class SourceCamera:
    """A camera as its camera_info YAML describes it, distortion model included (what
    :func:`undistortion` needs; the log itself holds :class:`CameraIntrinsics`)."""

    size: tuple[int, int]
    """(width, height) of the source images."""
    K: NDArray[np.float64]
    """(3, 3) pinhole matrix."""
    D: tuple[float, ...]
    """Distortion coefficients in OpenCV's order: radial-tangential k1 k2 p1 p2 [k3 [k4 k5
    k6]] (plumb_bob, rational_polynomial), or fisheye k1 k2 k3 k4 (equidistant)."""
    model: Literal["radtan", "fisheye"]
    """Which OpenCV model ``D`` belongs to."""
    name: str
    """The distortion model as the YAML names it (lower case)."""
    path: Path
    """The camera_info YAML it was read from."""


_FISHEYE_MODELS = ("equidistant", "fisheye", "kannala_brandt")
_RADTAN_MODELS = ("plumb_bob", "rational_polynomial", "radtan")


def read_source_camera(path: Path) -> SourceCamera:
    """The camera of a ROS camera_info YAML (camera_calibration or message form) with its
    full distortion model, whether or not the log format can hold it.

    Raises:
        FolderImportError: missing file, not a camera_info, not a pinhole matrix, or an
            unknown distortion model (names the file).
    """
    path = Path(path)
    doc = _load_yaml(path, "camera_info YAML")
    if not isinstance(doc, dict):
        raise FolderImportError(
            path,
            "not a camera_info YAML: expected a mapping with "
            "camera_matrix (or K), image_width and image_height",
        )
    k_key = next((k for k in ("camera_matrix", "K", "k") if k in doc), None)
    if k_key is None:
        raise FolderImportError(
            path,
            "not a camera_info YAML: no camera_matrix (or K) "
            f"entry (keys: {', '.join(map(str, doc)) or 'none'})",
        )
    K = _numbers(doc[k_key])
    if K is None or len(K) != 9 or not all(np.isfinite(K)):
        raise FolderImportError(path, f"{k_key} must hold 9 numbers (3x3 row-major)")
    size = [
        doc.get(a, doc.get(b)) for a, b in (("image_width", "width"), ("image_height", "height"))
    ]
    if not all(isinstance(v, int) and not isinstance(v, bool) and v > 0 for v in size):
        raise FolderImportError(
            path,
            "camera_info needs a positive integer image_width and "
            f"image_height (or width / height), got {size}",
        )
    fx, fy = K[0], K[4]
    if not (fx > 0 and fy > 0) or abs(K[1]) > 1e-9 * fx or K[8] != 1.0:
        raise FolderImportError(
            path, f"{k_key} is not a pinhole matrix [fx 0 cx; 0 fy cy; 0 0 1]: {K}"
        )
    d_key = next((k for k in ("distortion_coefficients", "D", "d") if k in doc), None)
    D = _numbers(doc[d_key]) if d_key is not None else []
    if D is None or not all(np.isfinite(D)):
        raise FolderImportError(path, f"{d_key} must be a list of numbers")
    name = str(doc.get("distortion_model") or "plumb_bob").lower()
    if name in _FISHEYE_MODELS:
        if any(D) and len(D) != 4:
            raise FolderImportError(
                path, f"{name} (fisheye) needs 4 coefficients k1 k2 k3 k4, got {len(D)}"
            )
        D = D if any(D) else []
        model: Literal["radtan", "fisheye"] = "fisheye"
    elif name in _RADTAN_MODELS:
        if 0 < len(D) < 4 or len(D) > 14:
            raise FolderImportError(
                path,
                f"{d_key} has {len(D)} coefficients; {name} needs k1 k2 p1 p2 [k3 [k4 k5 k6]]",
            )
        # OpenCV takes 4, 5, 8, 12 or 14 coefficients: pad with zeros (which change nothing).
        D = [*D, *[0.0] * (next(n for n in (0, 4, 5, 8, 12, 14) if n >= len(D)) - len(D))]
        model = "radtan"
    else:
        raise FolderImportError(
            path,
            f"unknown distortion_model {name!r} (plumb_bob, rational_polynomial, equidistant)",
        )
    return SourceCamera(
        (int(size[0]), int(size[1])),
        np.array(K, dtype=np.float64).reshape(3, 3),
        tuple(float(v) for v in D),
        model,
        name,
        path,
    )


def read_camera_info_yaml(path: Path) -> CameraIntrinsics:
    """Intrinsics from a ROS camera_info YAML (camera_calibration or message form).

    Raises:
        FolderImportError: missing file, not a camera_info, or a distortion the log format
            cannot hold (names the file; :func:`undistortion` can remove it).
    """
    src = read_source_camera(path)
    D = list(src.D)
    if src.model == "fisheye":
        if any(D):
            raise FolderImportError(
                path,
                f"distortion_model {src.name} (fisheye) is not supported "
                "by the log format (radial-tangential k1 k2 p1 p2 "
                "k3 only): undistort the images first (--undistort)",
            )
        D = []
    else:
        if any(D[5:]):
            # ROS calls any radial-tangential model plumb_bob; OpenCV reads 8 coefficients
            # as its rational model, whose k4..k6 (the denominator) the log cannot hold.
            what = (
                f"{src.name} with {len(D)} coefficients (OpenCV's rational model)"
                if src.name != "rational_polynomial"
                else src.name
            )
            raise FolderImportError(
                path,
                f"{what}: coefficients k4..k6 {D[5:8]}"
                + (f" (and thin-prism / tilt {D[8:]})" if any(D[8:]) else "")
                + " are not supported by the log format (only k1 k2 p1 p2 k3): "
                "import with --undistort",
            )
        D = [*D, 0.0] if len(D) == 4 else D[:5]
    K = src.K
    return CameraIntrinsics(
        src.size[0],
        src.size[1],
        float(K[0, 0]),
        float(K[1, 1]),
        float(K[0, 2]),
        float(K[1, 2]),
        tuple(D) if any(D) else (),
    )


def _distort(src: SourceCamera, rays: NDArray[np.float64]) -> NDArray[np.float64]:
    """(N, 2) source pixels of (N, 3) camera-frame rays (z > 0) under ``src``'s model."""
    pts = np.ascontiguousarray(rays, dtype=np.float64).reshape(-1, 1, 3)
    zero = np.zeros(3)
    if src.model == "fisheye":
        D = np.array(src.D or (0.0,) * 4, dtype=np.float64)
        uv, _ = cv2.fisheye.projectPoints(pts, zero, zero, src.K, D)
    else:
        uv, _ = cv2.projectPoints(pts, zero, zero, src.K, np.array(src.D, dtype=np.float64))
    return uv.reshape(-1, 2)


def _border_inside(src: SourceCamera, f: float) -> bool:
    """Whether every border pixel of a pinhole camera with focal ``f`` (and the source's
    size and principal point) sees a ray that lands inside the source image."""
    W, H = src.size
    cx, cy = src.K[0, 2], src.K[1, 2]
    u = np.linspace(0.0, W - 1.0, max(2, W // 8))
    v = np.linspace(0.0, H - 1.0, max(2, H // 8))
    border = np.concatenate(
        [
            np.stack([u, np.zeros_like(u)], 1),
            np.stack([u, np.full_like(u, H - 1.0)], 1),
            np.stack([np.zeros_like(v), v], 1),
            np.stack([np.full_like(v, W - 1.0), v], 1),
        ]
    )
    rays = np.concatenate([(border - [cx, cy]) / f, np.ones((len(border), 1))], axis=1)
    uv = _distort(src, rays)
    # Pixel centres, not edges: a border pixel sampled past the last centre would be
    # half the border value (the no-distortion camera must come out as it went in).
    tol = 1e-6
    inside = bool(
        np.all(np.isfinite(uv))
        and np.all((uv >= -tol) & (uv <= np.array([W - 1.0, H - 1.0]) + tol))
    )
    # A polynomial model folds back beyond some radius (r - 0.2 r^3 peaks at r = 1.3):
    # rays past the fold land inside the image again, so the distorted radius must grow
    # all the way from the centre to each corner.
    s = np.linspace(0.0, 1.0, 65)[1:, None]
    corners = np.array([[0.0, 0.0], [W - 1.0, 0.0], [0.0, H - 1.0], [W - 1.0, H - 1.0]])
    for c in corners:
        xy = s * (c - [cx, cy]) / f
        r = np.linalg.norm(
            _distort(src, np.concatenate([xy, np.ones((len(xy), 1))], 1)) - [cx, cy], axis=1
        )
        if not np.all(np.diff(r) > 0):
            return False
    return inside


def undistortion(
    src: SourceCamera,
) -> tuple[CameraIntrinsics, NDArray[np.float32], NDArray[np.float32]]:
    """The pinhole camera the images are undistorted to, and the remap tables.

    The undistorted camera keeps the source's size and principal point and gets one focal
    length for both axes: the smallest (the widest view) for which every border pixel still
    sees the source image, so the result has no empty (black) margin and square pixels.
    (The calibrated focal length itself would cut a barrel-distorted image's periphery: on
    a 1232x1616 TRADR camera with OpenCV's 8-coefficient model, 10 % of its rows at the
    top and at the bottom, where the ground next to the robot is.)

    Returns:
        (the log's camera, no distortion), map_x and map_y: (H, W) float32 source pixel
        coordinates of each undistorted pixel (for ``cv2.remap``).
    """
    f_cal = float(max(src.K[0, 0], src.K[1, 1]))
    lo, hi = 0.05 * f_cal, 20.0 * f_cal
    if not _border_inside(src, hi):
        raise FolderImportError(
            src.path, "cannot undistort: even a narrow view leaves the source image"
        )
    for _ in range(40):  # bisection to ~1e-12 of the range: far below a pixel
        mid = 0.5 * (lo + hi)
        lo, hi = (lo, mid) if _border_inside(src, mid) else (mid, hi)
    W, H = src.size
    cam = CameraIntrinsics(W, H, hi, hi, float(src.K[0, 2]), float(src.K[1, 2]))
    if src.model == "fisheye":
        D = np.array(src.D or (0.0,) * 4, dtype=np.float64)
        mx, my = cv2.fisheye.initUndistortRectifyMap(
            src.K, D, np.eye(3), cam.K, (W, H), cv2.CV_32FC1
        )
    else:
        mx, my = cv2.initUndistortRectifyMap(
            src.K, np.array(src.D, dtype=np.float64), None, cam.K, (W, H), cv2.CV_32FC1
        )
    return cam, mx, my


def _rigid(
    M: NDArray[np.float64], path: Path, what: str, lines: Sequence[int] | None = None
) -> NDArray[np.float64]:
    """Transforms (..., 4, 4) with their rotations made exactly orthonormal (SVD), or an
    error naming the first one (its line from ``lines``) that is not close to rigid."""
    M = np.asarray(M, dtype=np.float64)
    flat = M.reshape(-1, 4, 4)
    finite = np.isfinite(flat).all(axis=(1, 2))
    err = np.where(finite, rigidity_error(np.where(finite[:, None, None], flat, 0.0)), np.inf)
    bad = np.nonzero(err > RIGID_TOLERANCE)[0]
    if bad.size:
        k = int(bad[0])
        line = None if lines is None else lines[k]
        if not finite[k]:
            raise FolderImportError(path, f"{what} is not finite", line)
        raise FolderImportError(
            path,
            f"{what} is not a rigid transform (rotation / bottom-row "
            f"error {err[k]:.2g}, tolerance {RIGID_TOLERANCE:g})",
            line,
        )
    U, _, Vt = np.linalg.svd(flat[:, :3, :3])
    D = np.ones((len(flat), 3))
    D[:, 2] = np.sign(np.linalg.det(U @ Vt))
    out = make_se3((U * D[:, None, :]) @ Vt, flat[:, :3, 3])
    return out.reshape(M.shape)


def _matrix_entry(value: Any, path: Path, what: str) -> NDArray[np.float64]:
    if isinstance(value, dict) and "q" in value and "t" in value:
        try:
            q = [float(value["q"][k]) for k in "wxyz"]
            t = [float(value["t"][k]) for k in "xyz"]
        except (KeyError, TypeError, ValueError):
            raise FolderImportError(
                path, f"{what} needs q: {{w, x, y, z}} and t: {{x, y, z}}"
            ) from None
        n = float(np.linalg.norm(q))
        if not np.all(np.isfinite(q + t)) or abs(n - 1.0) > QUAT_TOLERANCE:
            raise FolderImportError(path, f"{what}: quaternion norm {n:.4g} is not 1")
        return se3_from_quat_trans(q, t)
    vals = _numbers(value)
    if vals is None or len(vals) != 16:
        got = "no numbers" if vals is None else f"{len(vals)} numbers"
        raise FolderImportError(path, f"{what} must be a 4x4 matrix (16 numbers, rows), got {got}")
    return _rigid(np.array(vals, dtype=np.float64).reshape(4, 4), path, what)


def read_extrinsics(path: Path, key: str | None = None) -> NDArray[np.float64]:
    """The 4x4 transform of ``key`` in an extrinsics YAML (the whole file when None).

    Raises:
        FolderImportError: missing file or key (the message lists the keys), not a 4x4,
            not rigid.
    """
    path = Path(path)
    doc = _load_yaml(path, "extrinsics YAML")
    if key is None:
        if isinstance(doc, dict) and not ({"data", "q"} & set(doc)):
            keys = ", ".join(map(str, doc)) or "none"
            raise FolderImportError(
                path, f"holds several transforms; choose one with --extrinsics-key (keys: {keys})"
            )
        return _matrix_entry(doc, path, "the extrinsics")
    if not isinstance(doc, dict) or key not in doc:
        keys = ", ".join(map(str, doc)) if isinstance(doc, dict) else "none: a plain matrix"
        raise FolderImportError(path, f"no key {key!r} (keys: {keys})")
    return _matrix_entry(doc[key], path, key)


def _data_lines(path: Path, what: str) -> list[tuple[int, str]]:
    """(line number, text) of the non-empty, non-comment lines of a text file."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise FolderImportError(path, f"{what} does not exist") from None
    except IsADirectoryError:
        raise FolderImportError(path, f"{what} is a folder, expected a file") from None
    except UnicodeDecodeError:
        raise FolderImportError(path, f"{what} is not a text file") from None
    out = []
    for n, line in enumerate(text.splitlines(), start=1):
        s = line.strip()
        if s and not s.startswith("#"):
            out.append((n, s))
    if not out:
        raise FolderImportError(path, f"{what} has no rows")
    return out


def _split(text: str) -> list[str]:
    return [c for c in re.split(r"[,\s]+", text.strip()) if c]


def _floats(cells: Sequence[str], path: Path, line: int) -> list[float]:
    try:
        vals = [float(c) for c in cells]
    except ValueError:
        bad = next(c for c in cells if not _is_number(c))
        raise FolderImportError(path, f"{bad!r} is not a number", line) from None
    if not all(np.isfinite(vals)):
        raise FolderImportError(path, "values must be finite", line)
    return vals


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def _check_increasing(t: NDArray[np.float64], lines: Sequence[int], path: Path) -> None:
    bad = np.nonzero(np.diff(t) <= 0)[0]
    if bad.size:
        i = int(bad[0]) + 1
        kind = "duplicate" if t[i] == t[i - 1] else "decreasing"
        raise FolderImportError(
            path,
            f"{kind} stamp {t[i]:.9f} (line {lines[i - 1]} has "
            f"{t[i - 1]:.9f}); stamps must strictly increase",
            lines[i],
        )


def read_pose_csv(path: Path) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Stamps (N,) and poses (N, 4, 4) of a ``stamp, T00 .. T23`` CSV (header optional)."""
    path = Path(path)
    rows = _data_lines(path, "pose CSV")
    if not _is_number(_split(rows[0][1])[0]):
        rows = rows[1:]  # the header
        if not rows:
            raise FolderImportError(path, "pose CSV has a header but no rows")
    t, T, lines = [], [], []
    for n, text in rows:
        cells = _split(text)
        if len(cells) != 13:
            raise FolderImportError(
                path,
                f"a pose row has 13 columns (stamp, T00 .. T23: a "
                f"3x4 row-major pose), got {len(cells)}",
                n,
            )
        vals = _floats(cells, path, n)
        t.append(vals[0])
        T.append(vals[1:])
        lines.append(n)
    times = np.array(t)
    _check_increasing(times, lines, path)
    return times, _rigid(_rows_to_se3(T), path, "the pose", lines)


def _rows_to_se3(rows: Sequence[Sequence[float]]) -> NDArray[np.float64]:
    """(N, 4, 4) from N rows of 12 numbers (3x4 row-major), bottom row 0 0 0 1."""
    T = np.broadcast_to(np.eye(4), (len(rows), 4, 4)).copy()
    T[:, :3, :4] = np.asarray(rows, dtype=np.float64).reshape(-1, 3, 4)
    return T


def read_tum(path: Path) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Stamps (N,) and poses (N, 4, 4) of a TUM trajectory (``t x y z qx qy qz qw``)."""
    path = Path(path)
    t, T, lines = [], [], []
    for n, text in _data_lines(path, "TUM pose file"):
        cells = _split(text)
        if len(cells) != 8:
            raise FolderImportError(
                path, f"a TUM row has 8 columns (t x y z qx qy qz qw), got {len(cells)}", n
            )
        v = _floats(cells, path, n)
        q = np.array([v[7], v[4], v[5], v[6]])  # w x y z
        norm = float(np.linalg.norm(q))
        if abs(norm - 1.0) > QUAT_TOLERANCE:
            raise FolderImportError(
                path,
                f"quaternion (qx qy qz qw) = ({v[4]:g} {v[5]:g} "
                f"{v[6]:g} {v[7]:g}) has norm {norm:.4g}, not 1",
                n,
            )
        t.append(v[0])
        T.append(v[1:])
        lines.append(n)
    times = np.array(t)
    _check_increasing(times, lines, path)
    v = np.asarray(T)
    q = v[:, [6, 3, 4, 5]]  # w x y z
    return times, se3_from_quat_trans(q / np.linalg.norm(q, axis=1, keepdims=True), v[:, :3])


def read_kitti(
    path: Path, stamps: Path | None, rate_hz: float | None, start: float
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Stamps (N,) and poses (N, 4, 4) of a KITTI pose file (12 numbers a row), with the
    stamps from a file (one a line) or from ``start + k / rate_hz``."""
    path = Path(path)
    T, lines = [], []
    for n, text in _data_lines(path, "KITTI pose file"):
        cells = _split(text)
        if len(cells) != 12:
            raise FolderImportError(
                path, f"a KITTI pose row has 12 numbers (3x4 row-major), got {len(cells)}", n
            )
        T.append(_floats(cells, path, n))
        lines.append(n)
    poses = _rigid(_rows_to_se3(T), path, "the pose", lines)
    if stamps is not None:
        srows = _data_lines(Path(stamps), "pose stamps file")
        t = []
        for n, text in srows:
            cells = _split(text)
            if len(cells) != 1:
                raise FolderImportError(
                    stamps, f"expected one stamp a line, got {len(cells)} values", n
                )
            t.append(_floats(cells, Path(stamps), n)[0])
        if len(t) != len(T):
            raise FolderImportError(
                stamps, f"has {len(t)} stamps for the {len(T)} poses of {path.name}"
            )
        times = np.array(t)
        _check_increasing(times, [n for n, _ in srows], Path(stamps))
    elif rate_hz is not None:
        if not rate_hz > 0:
            raise FolderImportError(path, f"pose rate must be positive, got {rate_hz}")
        times = start + np.arange(len(T)) / rate_hz
    else:
        raise FolderImportError(
            path,
            "KITTI poses carry no stamps: give a stamps file "
            "(--pose-stamps) or a rate (--pose-rate-hz)",
        )
    return times, poses


def detect_pose_format(path: Path) -> Literal["csv", "tum", "kitti"]:
    """csv for a ``.csv`` file, else by the column count of the first data row."""
    path = Path(path)
    if path.suffix.lower() == ".csv":
        return "csv"
    rows = _data_lines(path, "pose file")
    cells = _split(rows[0][1])
    if not _is_number(cells[0]) and len(rows) > 1:
        cells = _split(rows[1][1])  # a header
    by_count: dict[int, Literal["csv", "tum", "kitti"]] = {8: "tum", 12: "kitti", 13: "csv"}
    if len(cells) not in by_count:
        raise FolderImportError(
            path,
            f"cannot tell the pose format from {len(cells)} columns "
            "(tum: 8, kitti: 12, csv: 13); set --pose-format",
            rows[0][0],
        )
    return by_count[len(cells)]


def parse_stamp(name: str) -> float | None:
    """Seconds from a file name ``<sec>_<nsec>[_...].ext`` (9-digit nanoseconds) or
    ``<sec>.<frac>[_...].ext``; None when it has neither form."""
    stem = Path(name).stem
    m = _SEC_NSEC.match(stem)
    if m:
        return int(m.group(1)) + int(m.group(2)) * 1e-9
    m = _SEC_FRAC.match(stem)
    if m:
        return float(f"{m.group(1)}.{m.group(2)}")
    return None


def _stamped_files(
    folder: Path, suffixes: tuple[str, ...], what: str, pattern: str | None = None
) -> list[tuple[float, Path]]:
    """(stamp, path) of the files of ``folder`` with one of ``suffixes`` (and a name that
    matches the glob ``pattern``), sorted by the stamp in their names."""
    files = sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in suffixes)
    if not files:
        raise FolderImportError(folder, f"no {what} ({', '.join(suffixes)}) in the folder")
    if pattern is not None:
        matching = [p for p in files if fnmatch.fnmatchcase(p.name, pattern)]
        if not matching:
            raise FolderImportError(
                folder,
                f"no {what} name matches --image-glob {pattern!r} (of {len(files)}: "
                f"{_first_names([p.name for p in files])})",
            )
        files = matching
    bad = [p.name for p in files if parse_stamp(p.name) is None]
    if bad:
        raise FolderImportError(
            folder,
            f"{len(bad)} of {len(files)} {what} names carry no "
            f"timestamp (<sec>_<nsec>_*.ext or <sec>.<frac>.ext): "
            f"{_first_names(bad)}",
        )
    out = sorted((parse_stamp(p.name), p) for p in files)  # type: ignore[misc]
    _no_duplicates(out, folder, several_cameras=what == "image" and pattern is None)
    return out  # type: ignore[return-value]


def _first_names(names: Sequence[str]) -> str:
    return ", ".join(names[:5]) + (f" and {len(names) - 5} more" if len(names) > 5 else "")


_STAMP_PREFIX = re.compile(r"^\d+[_.]\d+")


def _no_duplicates(
    items: Sequence[tuple[float, Path]], where: Path, several_cameras: bool = False
) -> None:
    for (t0, a), (t1, b) in itertools.pairwise(items):
        if t1 == t0:
            hint = ""
            if several_cameras:
                # Cameras of one robot share a stamp and differ in what follows it:
                # 1666877643_267394304_camera_front.png -> *_camera_front.png.
                tail = _STAMP_PREFIX.sub("", a.name)
                example = f"*{tail}" if tail and tail != a.name else "*_front.png"
                hint = (
                    f" (several cameras in one folder? import each on its own with "
                    f"--image-glob '{example}')"
                )
            raise FolderImportError(
                where, f"{a.name} and {b.name} have the same stamp {t0:.9f}{hint}"
            )


def read_frames_csv(path: Path, images: Path) -> list[tuple[float, Path]]:
    """(stamp, image path) pairs of a ``stamp,filename`` CSV (header optional), sorted."""
    path = Path(path)
    rows = _data_lines(path, "frames CSV")
    if not _is_number(next(csv.reader([rows[0][1]]))[0]):
        rows = rows[1:]
    out = []
    for n, text in rows:
        cells = [c.strip() for c in next(csv.reader([text]))]
        if len(cells) != 2:
            raise FolderImportError(
                path, f"a frame row is 'stamp,filename', got {len(cells)} columns", n
            )
        t = _floats(cells[:1], path, n)[0]
        img = Path(cells[1]) if Path(cells[1]).is_absolute() else images / cells[1]
        if not img.is_file():
            raise FolderImportError(path, f"image {cells[1]} does not exist in {images}", n)
        out.append((t, img))
    if not out:
        raise FolderImportError(path, "frames CSV has no rows")
    out.sort(key=lambda r: r[0])
    _no_duplicates(out, path)
    return out


# -- clouds ------------------------------------------------------------------------------


def _xyz_from_array(arr: np.ndarray, path: Path) -> NDArray[np.float64]:
    if arr.dtype.names:
        missing = [f for f in "xyz" if f not in arr.dtype.names]
        if missing:
            raise FolderImportError(
                path, f"structured cloud lacks fields {missing} (has {', '.join(arr.dtype.names)})"
            )
        xyz = np.stack([np.asarray(arr[f], dtype=np.float64).ravel() for f in "xyz"], axis=1)
    else:
        if arr.ndim < 2 or arr.shape[-1] < 3 or not np.issubdtype(arr.dtype, np.number):
            raise FolderImportError(
                path, f"cloud array of shape {arr.shape} and type {arr.dtype} is not Nx3+ numbers"
            )
        xyz = np.asarray(arr, dtype=np.float64).reshape(-1, arr.shape[-1])[:, :3]
    return xyz[np.isfinite(xyz).all(axis=1)]


def _read_pcd(path: Path) -> NDArray[np.float64]:
    data = path.read_bytes()
    header: dict[str, list[str]] = {}
    pos = 0
    while True:
        end = data.find(b"\n", pos)
        if end < 0:
            raise FolderImportError(path, "PCD header has no DATA line")
        line = data[pos:end].decode("ascii", "replace").strip()
        pos = end + 1
        if not line or line.startswith("#"):
            continue
        key, *vals = line.split()
        header[key.upper()] = vals
        if key.upper() == "DATA":
            break
    try:
        fields = header["FIELDS"]
        sizes = [int(s) for s in header["SIZE"]]
        types = header["TYPE"]
        counts = [int(c) for c in header.get("COUNT", ["1"] * len(fields))]
        n = (
            int(header["POINTS"][0])
            if "POINTS" in header
            else (int(header["WIDTH"][0]) * int(header.get("HEIGHT", ["1"])[0]))
        )
    except (KeyError, ValueError, IndexError):
        raise FolderImportError(path, "PCD header lacks FIELDS / SIZE / TYPE / POINTS") from None
    kind = header["DATA"][0].lower()
    if not {"x", "y", "z"} <= set(fields):
        raise FolderImportError(path, f"PCD has no x y z fields ({' '.join(fields)})")
    if kind == "ascii":
        try:
            vals = np.loadtxt(io.BytesIO(data[pos:]), dtype=np.float64, ndmin=2)
        except ValueError as e:
            raise FolderImportError(path, f"PCD ASCII data does not parse: {e}") from None
        col = np.cumsum([0, *counts])
        xyz = np.stack([vals[:, col[fields.index(f)]] for f in "xyz"], axis=1)
    elif kind == "binary":
        codes = {"F": "f", "I": "i", "U": "u"}
        try:
            dtype = np.dtype(
                [
                    (f"{f}_{i}", f"<{codes[t.upper()]}{s}", (c,) if c > 1 else ())
                    for i, (f, s, t, c) in enumerate(zip(fields, sizes, types, counts, strict=True))
                ]
            )
        except (KeyError, TypeError, ValueError):
            raise FolderImportError(path, "PCD has an unsupported field type") from None
        if len(data) - pos < n * dtype.itemsize:
            raise FolderImportError(path, f"PCD binary data is shorter than {n} points")
        arr = np.frombuffer(data, dtype=dtype, count=n, offset=pos)
        xyz = np.stack([arr[f"{f}_{fields.index(f)}"].astype(np.float64) for f in "xyz"], axis=1)
    else:
        raise FolderImportError(path, f"PCD DATA {kind} is not supported (ascii or binary)")
    return xyz[np.isfinite(xyz).all(axis=1)]


def read_cloud(path: Path) -> NDArray[np.float64]:
    """(N, 3) finite points of a cloud file (.npz, .npy, .bin float32 xyzi, .pcd).

    Raises:
        FolderImportError: unreadable or not a point cloud (names the file).
    """
    path = Path(path)
    suffix = path.suffix.lower()
    try:
        if suffix == ".bin":
            # The byte size, not the float count: fromfile drops a torn last float silently.
            size = path.stat().st_size
            if size % 16:
                raise FolderImportError(
                    path,
                    f"size {size} bytes is not a multiple of 16 (float32 x y z intensity "
                    "per point): the file is torn or not a KITTI cloud",
                )
            raw = np.fromfile(path, dtype=np.float32)
            return _xyz_from_array(raw.reshape(-1, 4), path)
        if suffix == ".pcd":
            return _read_pcd(path)
        if suffix == ".npy":
            return _xyz_from_array(np.load(path, allow_pickle=False), path)
        if suffix == ".npz":
            with np.load(path, allow_pickle=False) as z:
                names = list(z.files)
                key = next(
                    (k for k in ("cloud", "points", "xyz", "pcd") if k in names),
                    names[0] if len(names) == 1 else None,
                )
                if key is None:
                    raise FolderImportError(
                        path,
                        f"cannot tell which array is the cloud "
                        f"({', '.join(names)}); name it 'cloud'",
                    )
                return _xyz_from_array(z[key], path)
    except FolderImportError:
        raise
    except (OSError, ValueError, EOFError) as e:
        raise FolderImportError(path, f"not a readable {suffix} cloud: {e}") from None
    raise FolderImportError(path, f"unknown cloud type {suffix} ({', '.join(CLOUD_SUFFIXES)})")


# -- geometry ----------------------------------------------------------------------------


def resample_poses(
    times: NDArray[np.float64], T: NDArray[np.float64], rate_hz: float, max_gap: float
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Pose samples at a fixed rate between source samples at most ``max_gap`` apart.

    Args:
        times: (N,) strictly increasing stamps.
        T: (N, 4, 4) poses.
        rate_hz: output rate.
        max_gap: longer source gaps stay gaps (no samples are made up inside them).

    Returns:
        (M,) stamps and (M, 4, 4) poses: the source samples plus the grid points
        ``k / rate_hz`` inside the short gaps (linear translation, slerp rotation).
    """
    step = 1.0 / rate_hz
    grid = np.arange(np.ceil(times[0] / step), np.floor(times[-1] / step) + 1) * step
    j = np.clip(np.searchsorted(times, grid), 1, len(times) - 1)
    gap = times[j] - times[j - 1]
    near = np.minimum(np.abs(grid - times[j - 1]), np.abs(times[j] - grid))
    grid = grid[(gap <= max_gap) & (near > 1e-3 * step)]
    t = np.concatenate([times, grid])
    order = np.argsort(t, kind="stable")
    poses = np.concatenate([T, interpolate_poses(times, T, grid)]) if grid.size else T
    return t[order], poses[order]


def keep_mask(
    image_t: NDArray[np.float64], pose_t: NDArray[np.float64], tolerance: float, max_gap: float
) -> NDArray[np.bool_]:
    """(M,) images inside the pose table's time span with a pose sample within
    ``tolerance`` or between two samples at most ``max_gap`` apart.

    An image past either end is never kept, however near the end sample: a log's frames
    must lie inside its pose table (poses are interpolated, never extrapolated).
    """
    inside = (image_t >= pose_t[0]) & (image_t <= pose_t[-1])
    if len(pose_t) == 1:
        return inside
    j = np.clip(np.searchsorted(pose_t, image_t), 1, len(pose_t) - 1)
    near = np.minimum(np.abs(image_t - pose_t[j - 1]), np.abs(image_t - pose_t[j]))
    return inside & ((near <= tolerance) | (pose_t[j] - pose_t[j - 1] <= max_gap))


def fit_base_ground(
    clouds: Iterable[NDArray[np.float64]],
    T_base_lidar: NDArray[np.float64],
    config: GroundFitConfig,
) -> tuple[GroundPlane, list[GroundPlane]] | None:
    """Ground planes of clouds in the base frame; the one of median height (and all).

    Args:
        clouds: (N_i, 3) LiDAR-frame points of a few frames.
        T_base_lidar: (4, 4) LiDAR extrinsics.
        config: region and fit settings, in the base frame.

    Returns:
        (median plane, every plane found), or None when no cloud gives a plane.
    """
    planes = [
        g
        for g in (fit_ground_plane(transform_points(T_base_lidar, c), config) for c in clouds)
        if g is not None
    ]
    if not planes:
        return None
    order = np.argsort([g.height for g in planes])
    return planes[int(order[len(order) // 2])], planes


# -- the importer ------------------------------------------------------------------------


def _read_poses(
    config: FolderImportConfig, first_image_t: float
) -> tuple[NDArray[np.float64], NDArray[np.float64], str]:
    assert config.poses is not None  # checked up front (_check_folder_config)
    path = Path(config.poses)
    if not path.is_file():
        raise FolderImportError(path, "pose file does not exist")
    fmt = config.pose_format if config.pose_format != "auto" else detect_pose_format(path)
    if fmt == "csv":
        t, T = read_pose_csv(path)
    elif fmt == "tum":
        t, T = read_tum(path)
    elif fmt == "kitti":
        start = config.pose_start if config.pose_start is not None else first_image_t
        t, T = read_kitti(path, config.pose_stamps, config.pose_rate_hz, start)
    else:
        raise FolderImportError(
            path, f"pose format must be auto, csv, tum or kitti, got {config.pose_format!r}"
        )
    return t, T, fmt


def _check_folder_config(config: FolderImportConfig) -> None:
    """Refuse the folder importer's own impossible settings before any input is read,
    naming the flag."""
    h = config.hold_first_pose
    if h is not None and not (
        isinstance(h, int | float) and not isinstance(h, bool) and np.isfinite(h) and h > 0
    ):
        raise ConfigError(f"--hold-first-pose must be a positive number of seconds, got {h!r}")
    if config.image_glob is not None and not config.image_glob.strip():
        raise ConfigError("--image-glob is empty: give a pattern such as '*_camera_front.png'")
    if config.poses is None and not config.no_trajectory:
        raise ConfigError(
            "--poses is missing: give the pose file, or --no-trajectory to import the images "
            "without a trajectory (stand-in poses, no future path)"
        )


@dataclass(frozen=True)
class _Camera:
    """The camera of the images as the log stores them (before any resize)."""

    cam: CameraIntrinsics
    """Intrinsics at the source size: the camera_info's, or the undistorted pinhole's."""
    source: SourceCamera | None = None
    """With ``undistort``: the camera_info's model the images are remapped from."""
    maps: tuple[NDArray[np.float32], NDArray[np.float32]] | None = None
    """With ``undistort``: (H, W) source x and y of each undistorted pixel."""

    def undistort(self, image: NDArray[Any], interpolation: int) -> NDArray[Any]:
        """``image`` (H, W[, C]) at the source size, remapped to ``cam`` (unchanged
        without undistortion)."""
        if self.maps is None:
            return image
        # Replicate, not black: a border pixel may sample a hair past the last pixel centre.
        return cv2.remap(image, *self.maps, interpolation, borderMode=cv2.BORDER_REPLICATE)


def _source_camera(config: FolderImportConfig) -> _Camera:
    if not config.undistort:
        return _Camera(read_camera_info_yaml(config.camera_info))
    src = read_source_camera(config.camera_info)
    cam, mx, my = undistortion(src)
    return _Camera(cam, src, (mx, my))


def _image_files(config: FolderImportConfig) -> list[tuple[float, Path]]:
    """(stamp, path) of the images to import, sorted by stamp."""
    images_dir = Path(config.images)
    if config.frames_csv is None:
        return _stamped_files(images_dir, IMAGE_SUFFIXES, "image", config.image_glob)
    frames = read_frames_csv(config.frames_csv, images_dir)
    if config.image_glob is None:
        return frames
    picked = [(t, p) for t, p in frames if fnmatch.fnmatchcase(p.name, config.image_glob)]
    if not picked:
        raise FolderImportError(
            config.frames_csv, f"no image of the table matches --image-glob {config.image_glob!r}"
        )
    return picked


@dataclass(frozen=True)
class _Trajectory:
    """The pose table the frames are synchronised against, before the vehicle frame."""

    times: NDArray[np.float64]
    """(N,) stamps."""
    T_world_sensor: NDArray[np.float64] | None
    """(N, 4, 4) poses of the pose sensor; None: stand-ins (no trajectory)."""
    pose_format: str | None
    """Format of the pose file read (None: none read)."""
    samples: int
    """Pose rows in the file (before any held first pose or resampling)."""
    held: dict[str, Any] | None = None
    """``source.held_first_pose``: what ``hold_first_pose`` assumed, or None."""
    note: str | None = None
    """Why there is no trajectory (``no_trajectory``), for the log and the warning."""


def pose_coverage(image_t: NDArray[np.float64], pose_t: NDArray[np.float64]) -> str:
    """How a pose table's span relates to image stamps (M,), in words:
    ``"the poses end 1815.883 s before the first image"``, ``"the first pose comes 7.001 s
    after the last image"`` or ``"the poses span 3 of the 4 images"``."""
    if image_t.min() > pose_t[-1]:
        return f"the poses end {image_t.min() - pose_t[-1]:.3f} s before the first image"
    if image_t.max() < pose_t[0]:
        return f"the first pose comes {pose_t[0] - image_t.max():.3f} s after the last image"
    inside = int(np.count_nonzero((image_t >= pose_t[0]) & (image_t <= pose_t[-1])))
    return f"the poses span {inside} of the {len(image_t)} images"


def _no_pose_hint(
    config: FolderImportConfig, image_t: NDArray[np.float64], pose_t: NDArray[np.float64]
) -> str:
    """What to do when no image has a pose: the flag that imports them anyway."""
    if config.no_trajectory:
        return ""
    if image_t.max() < pose_t[0]:
        # The gap rounded up to a tenth of a second (less a float's noise: 7.2000000001).
        hold = np.ceil((pose_t[0] - image_t.min()) * 10 - 1e-6) / 10
        return (
            f": {pose_coverage(image_t, pose_t)}; if the robot stood still at the first pose "
            f"until it, --hold-first-pose {hold:g} gives them that pose (an assumption the "
            "log records), else --no-trajectory imports them without one"
        )
    if image_t.min() > pose_t[-1]:
        return (
            f": {pose_coverage(image_t, pose_t)}, so no future path can be projected into "
            "them; --no-trajectory imports them without one (stand-in poses: images, depth "
            "and calibration for evaluation against geometry; no footprint labels, no training)"
        )
    return ""


def _trajectory(config: FolderImportConfig, image_t: NDArray[np.float64]) -> _Trajectory:
    """The pose table: the file's (with the first pose held back in time when asked), or
    stand-ins at the image stamps without a trajectory."""
    given = _read_poses(config, float(image_t[0])) if config.poses is not None else None
    if config.no_trajectory:
        why = (
            "no pose file was given"
            if given is None
            else f"imported with --no-trajectory ({pose_coverage(image_t, given[0])})"
        )
        note = (
            f"no trajectory: {why}. The poses are stand-ins (each frame's vehicle frame is "
            "the world frame, the robot standing still), so the log has no future path: "
            "footprint labels find nothing to label and training needs another log; the "
            "images, depth and calibration are real (evaluation against geometry works)"
        )
        # Level 3: the caller of import_folder.
        warnings.warn(note, FolderSyncWarning, stacklevel=3)
        return _Trajectory(
            image_t.copy(),
            None,
            given[2] if given else None,
            len(given[0]) if given else 0,
            note=note,
        )
    assert given is not None  # _check_folder_config
    pose_t, T, fmt = given
    held_t, held_T, held = _hold_first_pose(config, image_t, pose_t, T)
    return _Trajectory(held_t, held_T, fmt, len(pose_t), held)


def _still_for(pose_t: NDArray[np.float64], T: NDArray[np.float64], radius: float) -> float:
    """Seconds after the first pose that every pose stays within ``radius`` metres of it
    (up to the last such sample; the whole span when it never leaves)."""
    moved = np.linalg.norm(T[:, :3, 3] - T[0, :3, 3], axis=1) > radius
    k = int(np.argmax(moved)) if moved.any() else len(pose_t)
    return float(pose_t[k - 1] - pose_t[0])


# How far the sensor may move and still count as standing at the first pose (SLAM jitter
# is millimetres; a robot that starts driving leaves this within a second).
STILL_RADIUS_M = 0.02


def _hold_first_pose(
    config: FolderImportConfig,
    image_t: NDArray[np.float64],
    pose_t: NDArray[np.float64],
    T: NDArray[np.float64],
) -> tuple[NDArray[np.float64], NDArray[np.float64], dict[str, Any] | None]:
    """With ``hold_first_pose``: copies of the first pose from the earliest image up to
    ``hold_first_pose`` seconds before it, spaced at most the table's median interval (so
    the held stretch has no gap the footprint horizon would stop at), and what that
    assumed. Unchanged (and None) when no image lies in that stretch.

    Args:
        image_t: (M,) image stamps.
        pose_t: (N,) pose stamps.
        T: (N, 4, 4) poses.
    """
    hold = config.hold_first_pose
    if hold is None:
        return pose_t, T, None
    early = image_t[(image_t < pose_t[0]) & (image_t >= pose_t[0] - hold)]
    if not early.size:
        return pose_t, T, None
    t0 = float(early.min())
    gap = float(pose_t[0] - t0)
    step = float(np.median(np.diff(pose_t))) if len(pose_t) > 1 else gap
    n = max(1, int(np.ceil(gap / step - 1e-9)))
    new_t = t0 + gap * np.arange(n) / n
    still = _still_for(pose_t, T, STILL_RADIUS_M)
    held = {
        "seconds": round(gap, 4),
        "images": int(early.size),
        "still_after_s": round(still, 2),
        "still_radius_m": STILL_RADIUS_M,
        "assumption": "the robot stood at the first pose from the image until that pose",
    }
    warnings.warn(
        f"poses: the first pose comes {gap:.3f} s after the first image; "
        f"{early.size} image(s) before it get that pose (--hold-first-pose {hold:g}), "
        f"assuming the robot stood there. The poses show it within {STILL_RADIUS_M * 100:g} "
        f"cm of that pose for {still:.1f} s after it; every footprint projected into these "
        "frames rests on that assumption",
        FolderSyncWarning,
        stacklevel=4,
    )
    return (
        np.concatenate([new_t, pose_t]),
        np.concatenate([np.broadcast_to(T[0], (n, 4, 4)), T]),
        held,
    )


def _read_rgb(path: Path, size: tuple[int, int]) -> NDArray[np.uint8]:
    # The one checked reader: a truncated or corrupt image is an error naming the file.
    bgr = read_image_file(path, cv2.IMREAD_COLOR)
    if (bgr.shape[1], bgr.shape[0]) != size:
        raise FolderImportError(
            path, f"image is {bgr.shape[1]}x{bgr.shape[0]} but camera_info says {size[0]}x{size[1]}"
        )
    return np.ascontiguousarray(bgr[..., ::-1])


def _base_height(
    config: FolderImportConfig,
    T_base_camera: NDArray[np.float64],
    T_base_vehicle_key: NDArray[np.float64] | None,
    fit: GroundPlane | None,
) -> tuple[NDArray[np.float64], str]:
    """``T_base_vehicle`` and where its height came from."""
    if config.base_height is not None:
        return make_se3(np.eye(3), [0.0, 0.0, -config.base_height]), "base_height"
    if config.camera_height is not None:
        h = config.camera_height - float(T_base_camera[2, 3])
        return make_se3(np.eye(3), [0.0, 0.0, -h]), "camera_height"
    if T_base_vehicle_key is not None:
        return T_base_vehicle_key, f"extrinsics {config.vehicle_key}"
    if fit is not None:
        return make_se3(np.eye(3), [0.0, 0.0, -fit.height]), "ground fit"
    return np.eye(4), "none (base frame taken to be on the ground)"


@dataclass(frozen=True)
class _Extrinsics:
    """The transforms read from the extrinsics file, all ``T_base_<frame>``."""

    camera: NDArray[np.float64]
    sensor: NDArray[np.float64]
    """Of the pose sensor (identity when the poses are the base's)."""
    lidar: NDArray[np.float64] | None
    vehicle_key: NDArray[np.float64] | None
    lidar_key: str | None


def _read_all_extrinsics(config: FolderImportConfig) -> _Extrinsics:
    T_base_camera = read_extrinsics(config.extrinsics, config.extrinsics_key)
    T_base_sensor = (
        read_extrinsics(config.extrinsics, config.poses_frame) if config.poses_frame else np.eye(4)
    )
    lidar_key = config.lidar_key or config.poses_frame
    T_base_lidar: NDArray[np.float64] | None = None
    if config.clouds is not None:
        if lidar_key is None:
            raise FolderImportError(
                config.extrinsics,
                "clouds are given but no LiDAR key: set --lidar-key (T_base_lidar)",
            )
        T_base_lidar = read_extrinsics(config.extrinsics, lidar_key)
    T_base_vehicle_key = (
        read_extrinsics(config.extrinsics, config.vehicle_key) if config.vehicle_key else None
    )
    return _Extrinsics(T_base_camera, T_base_sensor, T_base_lidar, T_base_vehicle_key, lidar_key)


def _synchronise(
    config: FolderImportConfig,
    frames: Sequence[tuple[float, Path]],
    pose_t: NDArray[np.float64],
    clouds: Sequence[tuple[float, Path]],
) -> tuple[list[tuple[float, Path, Path | None]], DropCounts]:
    """The images with a pose (and a cloud) near enough in time; count the rest."""
    img_t = np.array([t for t, _ in frames])
    cloud_t = np.array([t for t, _ in clouds])
    has_pose = keep_mask(img_t, pose_t, config.sync_tolerance, config.max_pose_gap)
    inside = (img_t >= pose_t[0]) & (img_t <= pose_t[-1])
    dropped = DropCounts.of(
        "outside the pose times", "no pose within tolerance", "no cloud within tolerance"
    )
    kept: list[tuple[float, Path, Path | None]] = []
    for (t, img), ok, within in zip(frames, has_pose, inside, strict=True):
        cloud = None
        if clouds:
            k = nearest_within(cloud_t, t, config.sync_tolerance)
            cloud = clouds[k][1] if k is not None else None
        if not within:
            dropped.drop("outside the pose times")
        elif not ok:
            dropped.drop("no pose within tolerance")
        elif clouds and cloud is None:
            dropped.drop("no cloud within tolerance")
        else:
            kept.append((t, img, cloud))
    return first_frames(kept, config.max_frames), dropped


def _ground_fit(
    config: FolderImportConfig,
    kept: Sequence[tuple[float, Path, Path | None]],
    T_base_lidar: NDArray[np.float64] | None,
) -> tuple[GroundPlane | None, list[GroundPlane]]:
    """The ground under the base from up to 20 clouds spread over the kept frames: the
    plane of median height and every plane found (None and [] without clouds or planes)."""
    if T_base_lidar is None:
        return None, []
    lo = 0.5 * config.vehicle.length + 0.3
    g_lo, g_hi = config.ground_range or (lo, lo + 5.0)
    gcfg = GroundFitConfig(min_range=g_lo, max_range=g_hi, max_z=float(T_base_lidar[2, 3]))
    picks = np.unique(spread_indices(len(kept)))
    found = fit_base_ground(
        (read_cloud(kept[i][2]) for i in picks),  # type: ignore[arg-type]
        T_base_lidar,
        gcfg,
    )
    return (None, []) if found is None else found


def _ground_report(
    fit: GroundPlane | None,
    fits: Sequence[GroundPlane],
    T_base_vehicle: NDArray[np.float64],
    T_base_camera: NDArray[np.float64],
    height_source: str,
) -> dict[str, Any] | None:
    """``source.ground_fit`` of log.yaml; warns when the chosen base height is more than
    10 cm from the fit."""
    if fit is None:
        return None
    base_h = -float(T_base_vehicle[2, 3])
    if abs(base_h - fit.height) > 0.1:
        # Level 3: the caller of import_folder.
        warnings.warn(
            f"the base frame is {base_h:.3f} m above the ground ({height_source}) "
            f"but the LiDAR ground fit says {fit.height:.3f} m: check the "
            "calibration or set --base-height",
            FolderSyncWarning,
            stacklevel=3,
        )
    return {
        **fit.summary(),
        "frames_fitted": len(fits),
        "camera_height": round(float(fit.height_of(T_base_camera[:3, 3])), 4),
        "chosen_base_height": round(base_h, 4),
    }


def _ego_mask(
    config: FolderImportConfig, camera: _Camera, cam: CameraIntrinsics, name: str | None = None
) -> NDArray[np.bool_] | None:
    """(H, W) own-vehicle pixels at the log's size, or None without ``ego_mask``: a PNG
    drawn on the source images (undistorted with them) or a polygon file's camera
    ``name`` (:mod:`vstrong.logs.egomask`; None: its only camera)."""
    if config.ego_mask is None:
        return None
    if Path(config.ego_mask).suffix.lower() in (".yaml", ".yml"):
        return _polygon_mask(read_polygon_file(Path(config.ego_mask)), name, camera, cam)
    m = read_image_file(config.ego_mask, cv2.IMREAD_GRAYSCALE, what="ego mask")
    src = camera.cam
    if (m.shape[1], m.shape[0]) != src.size:
        raise FolderImportError(
            config.ego_mask,
            f"ego mask is {m.shape[1]}x{m.shape[0]}, the camera {src.width}x{src.height}",
        )
    m = camera.undistort(m, cv2.INTER_NEAREST)
    return cv2.resize(m, cam.size, interpolation=cv2.INTER_NEAREST) > 0


def _polygon_mask(
    polygons: PolygonFile, name: str | None, camera: _Camera, cam: CameraIntrinsics
) -> NDArray[np.bool_]:
    """(H, W) mask at the log's size of camera ``name`` of a polygon file: ``log``
    polygons drawn there, ``source`` ones on the recorded image and then undistorted and
    resized exactly as the images are."""
    if name is None:
        if len(polygons.cameras) != 1:
            raise FolderImportError(
                polygons.path,
                f"holds cameras {', '.join(polygons.cameras)}: choose them with --cameras",
            )
        name = next(iter(polygons.cameras))
    entry = polygons.camera(name)
    want = cam.size if polygons.coordinates == "log" else camera.cam.size
    if entry.size != want:
        raise FolderImportError(
            polygons.path,
            f"camera {name}: polygons drawn on {entry.size[0]}x{entry.size[1]} "
            f"({polygons.coordinates} coordinates), the image is {want[0]}x{want[1]}",
        )
    if polygons.coordinates == "log":
        return rasterize_polygons(entry.polygons, cam.size)
    m = camera.undistort(
        rasterize_polygons(entry.polygons, entry.size).astype(np.uint8), cv2.INTER_NEAREST
    )
    return cv2.resize(m, cam.size, interpolation=cv2.INTER_NEAREST) > 0


@dataclass(frozen=True)
class _SourceFacts:
    """What the import found out, for ``source`` in log.yaml."""

    height_source: str
    ground_report: dict[str, Any] | None
    dropped: DropCounts
    traj: _Trajectory
    camera: _Camera


def _source(
    config: FolderImportConfig,
    ext: _Extrinsics,
    T_vehicle_base: NDArray[np.float64],
    facts: _SourceFacts,
) -> dict[str, Any]:
    """``source`` of log.yaml: where every input came from, and what was assumed."""
    traj, src = facts.traj, facts.camera.source
    return {
        "importer": "vstrong.logs.folder",
        "images": str(Path(config.images).resolve()),
        "image_glob": config.image_glob,
        "camera_info": str(Path(config.camera_info).resolve()),
        **(
            {
                "undistorted": {
                    "model": src.name,
                    "coefficients": list(src.D),
                    "K": src.K,
                    "focal_px": round(facts.camera.cam.fx, 4),
                }
            }
            if src is not None
            else {}
        ),
        "extrinsics": str(Path(config.extrinsics).resolve()),
        "extrinsics_key": config.extrinsics_key,
        "poses": str(Path(config.poses).resolve()) if config.poses is not None else None,
        "pose_format": traj.pose_format,
        "poses_frame": config.poses_frame,
        "pose_samples": traj.samples,
        "resample_hz": config.resample_hz,
        "trajectory": "none" if traj.T_world_sensor is None else "poses",
        **({"trajectory_note": traj.note} if traj.note else {}),
        **({"held_first_pose": traj.held} if traj.held else {}),
        "clouds": str(Path(config.clouds).resolve()) if config.clouds else None,
        "lidar_key": ext.lidar_key if config.clouds else None,
        "base_height_source": facts.height_source,
        "T_vehicle_base": T_vehicle_base,
        **({"T_vehicle_lidar": T_vehicle_base @ ext.lidar} if ext.lidar is not None else {}),
        "ground_fit": facts.ground_report,
        "fill_radius_px": config.fill_radius_px,
        "dropped": facts.dropped.counts,
    }


def _frame_depth(
    config: FolderImportConfig,
    cloud: Path | None,
    T_camera_lidar: NDArray[np.float64] | None,
    cam: CameraIntrinsics,
    fill: float,
) -> NDArray[np.float32]:
    """(H, W) occlusion depth from a frame's cloud; unknown (NaN) without one."""
    if cloud is None or T_camera_lidar is None:
        return np.full((cam.height, cam.width), np.nan, np.float32)
    pts = read_cloud(cloud)
    rng = np.linalg.norm(pts, axis=1)
    pts = pts[(rng >= config.min_range) & (rng <= config.max_range)]
    return scan_depth(transform_points(T_camera_lidar, pts), cam, fill)


def import_folder(config: FolderImportConfig, out: Path, progress: bool = True) -> Path:
    """Import an image folder with poses as a vstrong log at ``out``; returns ``out``.

    ``folder_frames.csv`` in the log maps log frames to the source images (and clouds).

    Raises:
        FolderImportError: a missing or malformed input (names the file and line), or no
            image with a pose (the message says how the poses and the images relate and
            which flag imports them anyway).
        FileExistsError: ``out`` exists and ``overwrite`` is off.
    """
    check_import_config(config)
    _check_folder_config(config)
    if config.cameras is not None:
        return _import_rig(config, out, progress)
    images_dir = Path(config.images)
    if not images_dir.is_dir():
        raise FolderImportError(images_dir, "image folder does not exist")
    if config.clouds is not None and not Path(config.clouds).is_dir():
        raise FolderImportError(config.clouds, "cloud folder does not exist")
    camera = _source_camera(config)
    ext = _read_all_extrinsics(config)
    frames = _image_files(config)
    traj = _trajectory(config, np.array([t for t, _ in frames]))
    clouds = (
        _stamped_files(Path(config.clouds), CLOUD_SUFFIXES, "cloud")
        if config.clouds is not None
        else []
    )
    kept, dropped = _synchronise(config, frames, traj.times, clouds)
    spans = time_spans(images=[t for t, _ in frames], poses=traj.times)
    dropped.warn(images_dir.name, len(frames), FolderSyncWarning, f"; {spans}", stacklevel=2)
    if not kept:
        raise FolderImportError(
            images_dir,
            f"no image could be synchronised ({dropped.counts}); {spans}"
            + _no_pose_hint(config, np.array([t for t, _ in frames]), traj.times),
        )
    fit, fits = _ground_fit(config, kept, ext.lidar)
    T_base_vehicle, height_source = _base_height(config, ext.camera, ext.vehicle_key, fit)
    ground_report = _ground_report(fit, fits, T_base_vehicle, ext.camera, height_source)
    poses = _vehicle_poses(config, traj, ext, T_base_vehicle)
    cam = camera.cam if config.resize is None else camera.cam.scaled(*config.resize)
    facts = _SourceFacts(height_source, ground_report, dropped, traj, camera)
    meta = LogMeta(
        camera=cam,
        T_vehicle_camera=se3_inverse(T_base_vehicle) @ ext.camera,
        ontology=config.ontology,
        vehicle=config.vehicle,
        depth=config.depth,
        name=config.name or images_dir.name,
        source=_source(config, ext, se3_inverse(T_base_vehicle), facts),
    )
    ego = _ego_mask(config, camera, cam)
    w = _write(config, out, meta, kept, poses, ext, camera, ego, progress)
    g = _fit_words(fit)
    extra = "; no trajectory (stand-in poses)" if config.no_trajectory else ""
    w.report(
        dropped.total, f"base height {-T_base_vehicle[2, 3]:.3f} m from {height_source}{g}{extra}"
    )
    return Path(out)


def _fit_words(fit: GroundPlane | None) -> str:
    """The ground fit for the import's summary line (empty without one)."""
    if fit is None:
        return ""
    return (
        f"; LiDAR ground fit: base {fit.height:.3f} m above the ground, slope "
        f"{fit.pitch_deg:.1f} deg along x, {fit.roll_deg:.1f} deg along y"
    )


def _vehicle_poses(
    config: FolderImportConfig,
    traj: _Trajectory,
    ext: _Extrinsics,
    T_base_vehicle: NDArray[np.float64],
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The log's pose table: (N,) stamps and (N, 4, 4) ``T_world_vehicle`` =
    ``T_world_sensor @ inv(T_base_sensor) @ T_base_vehicle``, resampled when asked; the
    stand-ins of a log without a trajectory are the identity (the vehicle frame of each
    frame is the world frame)."""
    if traj.T_world_sensor is None:
        return traj.times, np.broadcast_to(np.eye(4), (len(traj.times), 4, 4)).copy()
    T_world_vehicle = traj.T_world_sensor @ se3_inverse(ext.sensor) @ T_base_vehicle
    if config.resample_hz is None:
        return traj.times, T_world_vehicle
    return resample_poses(traj.times, T_world_vehicle, config.resample_hz, config.max_pose_gap)


def _write(
    config: FolderImportConfig,
    out: Path,
    meta: LogMeta,
    kept: Sequence[tuple[float, Path, Path | None]],
    poses: tuple[NDArray[np.float64], NDArray[np.float64]],
    ext: _Extrinsics,
    camera: _Camera,
    ego: NDArray[np.bool_] | None,
    progress: bool,
) -> ImportWriter:
    """Write the kept frames, the pose table ((N,) stamps, (N, 4, 4) ``T_world_vehicle``),
    the ego mask and ``folder_frames.csv``."""
    with ImportWriter.of(
        config,
        out,
        meta,
        total=len(kept),
        desc=f"folder {Path(config.images).name}",
        progress=progress,
    ) as w:
        rows = _write_frames(w, config, kept, ext, camera, meta.camera, None)
        w.set_poses(*poses)
        if ego is not None:
            w.set_ego_mask(ego)
        atomic_write_text(w.folder / "folder_frames.csv", _frames_csv(rows))
    return w


def _write_frames(
    w: ImportWriter,
    config: FolderImportConfig,
    kept: Sequence[tuple[float, Path, Path | None]],
    ext: _Extrinsics,
    camera: _Camera,
    cam: CameraIntrinsics,
    name: str | None,
) -> list[tuple[int, float, str, str]]:
    """Write one camera's kept frames (undistorted, resized, with the depth of their
    clouds projected into that camera); their ``folder_frames.csv`` rows."""
    src_cam = camera.cam
    fill = config.fill_radius_px * cam.width / src_cam.width
    T_camera_lidar = se3_inverse(ext.camera) @ ext.lidar if ext.lidar is not None else None
    rows: list[tuple[int, float, str, str]] = []
    for n, (t, img, cloud) in enumerate(kept):
        rgb = camera.undistort(_read_rgb(img, src_cam.size), cv2.INTER_LINEAR)
        if config.resize is not None:
            rgb = cv2.resize(rgb, cam.size, interpolation=cv2.INTER_AREA)
        w.add_frame(t, rgb, _frame_depth(config, cloud, T_camera_lidar, cam, fill), camera=name)
        rows.append((n, t, img.name, cloud.name if cloud is not None else ""))
    return rows


def _frames_csv(rows: Iterable[tuple[int, float, str, str]]) -> str:
    buf = io.StringIO()
    wr = csv.writer(buf, lineterminator="\n")
    wr.writerow(["log_frame", "stamp", "image", "cloud"])
    for r in rows:
        wr.writerow([r[0], format(r[1], ".17g"), r[2], r[3]])
    return buf.getvalue()


# -- several cameras (a rig log) ---------------------------------------------------------

_MONOFORCE_NAME = re.compile(r"_camera_([a-z0-9_]+)\.(?:png|jpe?g)$", re.IGNORECASE)


def rig_camera_names(config: FolderImportConfig) -> list[str]:
    """The cameras ``config.cameras`` names (``all``: every ``*_camera_<name>.*`` in the
    image folder, ``front`` first, then in alphabetical order).

    Raises:
        ConfigError: an empty list, a name twice or one the log format cannot hold.
        FolderImportError: ``all`` finds no monoforce-style image name.
    """
    names = [n.strip() for c in config.cameras or () for n in c.split(",") if n.strip()]
    if names == ["all"]:
        folder = Path(config.images)
        if "{name}" in str(folder) or not folder.is_dir():
            raise FolderImportError(
                folder, "--cameras all needs one image folder of <stamp>_camera_<name>.png"
            )
        found = {m.group(1) for p in folder.iterdir() if (m := _MONOFORCE_NAME.search(p.name))}
        if not found:
            raise FolderImportError(folder, "--cameras all: no <stamp>_camera_<name>.png image")
        names = sorted(found, key=lambda n: (n != "front", n))
    if not names or len(set(names)) != len(names):
        raise ConfigError(f"--cameras needs distinct camera names, got {config.cameras!r}")
    for n in names:
        try:
            check_camera_name(n)
        except ValueError as e:
            raise ConfigError(f"--cameras: {e}") from None
    return names


def camera_config(config: FolderImportConfig, name: str) -> FolderImportConfig:
    """The one-camera import config of camera ``name`` of a rig import (``{name}``
    replaced, the monoforce defaults filled in; see ``FolderImportConfig.cameras``)."""

    def sub(value: Any) -> Any:
        return None if value is None else type(value)(str(value).replace("{name}", name))

    info = Path(sub(config.camera_info))
    if info.is_dir():
        info, folder = info / f"camera_{name}.yaml", info
        if not info.is_file():
            have = sorted(p.stem.removeprefix("camera_") for p in folder.glob("camera_*.yaml"))
            raise FolderImportError(
                info, f"--cameras {name}: no such camera_info (it has {', '.join(have) or 'none'})"
            )
    key = config.extrinsics_key
    if key is not None and "{name}" not in key:
        raise ConfigError(
            f"--extrinsics-key {key!r} names one camera: write it with {{name}} "
            "(T_base_link__camera_{name}) or leave it out"
        )
    one_folder = "{name}" not in str(config.images)
    glob = sub(config.image_glob) or (f"*_camera_{name}.*" if one_folder else None)
    ego = config.ego_mask
    is_png = ego is not None and Path(ego).suffix.lower() not in (".yaml", ".yml")
    return replace(
        config,
        cameras=None,
        images=Path(sub(config.images)),
        camera_info=info,
        frames_csv=sub(config.frames_csv),
        image_glob=glob if config.frames_csv is None or config.image_glob else None,
        extrinsics_key=sub(key) if key else f"T_base_link__camera_{name}",
        ego_mask=sub(ego) if is_png else ego,
    )


@dataclass(frozen=True)
class _RigPart:
    """One camera of a rig import: its config, camera, extrinsics and kept frames."""

    name: str
    config: FolderImportConfig
    camera: _Camera
    ext: _Extrinsics
    frames: list[tuple[float, Path]]
    kept: list[tuple[float, Path, Path | None]] = field(default_factory=list)
    dropped: DropCounts | None = None


def _rig_parts(config: FolderImportConfig) -> list[_RigPart]:
    parts = []
    for name in rig_camera_names(config):
        cc = camera_config(config, name)
        if not Path(cc.images).is_dir():
            raise FolderImportError(cc.images, f"image folder of camera {name} does not exist")
        parts.append(
            _RigPart(name, cc, _source_camera(cc), _read_all_extrinsics(cc), _image_files(cc))
        )
    return parts


def _sync_rig(
    parts: list[_RigPart], traj: _Trajectory, clouds: Sequence[tuple[float, Path]]
) -> list[_RigPart]:
    """Each camera's frames synchronised on its own (cameras may run at other rates)."""
    out = []
    for p in parts:
        kept, dropped = _synchronise(p.config, p.frames, traj.times, clouds)
        spans = time_spans(images=[t for t, _ in p.frames], poses=traj.times)
        what = f"{Path(p.config.images).name} camera {p.name}"
        dropped.warn(what, len(p.frames), FolderSyncWarning, f"; {spans}", stacklevel=4)
        if not kept:
            raise FolderImportError(
                p.config.images,
                f"camera {p.name}: no image could be synchronised ({dropped.counts}); {spans}"
                + _no_pose_hint(p.config, np.array([t for t, _ in p.frames]), traj.times),
            )
        out.append(replace(p, kept=kept, dropped=dropped))
    return out


def _total_drops(parts: Sequence[_RigPart]) -> DropCounts:
    """The images every camera dropped, per reason."""
    counts = [p.dropped.counts for p in parts if p.dropped is not None]
    return DropCounts({k: sum(c[k] for c in counts) for k in counts[0]})


def _rig_cameras(
    config: FolderImportConfig, parts: Sequence[_RigPart], T_vehicle_base: NDArray[np.float64]
) -> tuple[RigCamera, ...]:
    return tuple(
        rig_camera(
            p.name,
            p.camera.cam if config.resize is None else p.camera.cam.scaled(*config.resize),
            T_vehicle_base @ p.ext.camera,
        )
        for p in parts
    )


_PER_CAMERA_SOURCE = (
    "images",
    "image_glob",
    "camera_info",
    "undistorted",
    "extrinsics_key",
    "dropped",
)


def _rig_source(
    parts: Sequence[_RigPart], T_vehicle_base: NDArray[np.float64], facts: _SourceFacts
) -> dict[str, Any]:
    """``source`` of a rig log: the shared inputs once, each camera's under ``cameras``."""
    cams = {}
    for p in parts:
        assert p.dropped is not None
        one = _source(
            p.config, p.ext, T_vehicle_base, replace(facts, dropped=p.dropped, camera=p.camera)
        )
        cams[p.name] = {k: one[k] for k in _PER_CAMERA_SOURCE if k in one}
    top = _source(parts[0].config, parts[0].ext, T_vehicle_base, facts)
    return {
        **{k: v for k, v in top.items() if k not in _PER_CAMERA_SOURCE},
        "cameras": cams,
    }


def _import_rig(config: FolderImportConfig, out: Path, progress: bool) -> Path:
    """:func:`import_folder` of several cameras: one rig log sharing the poses."""
    if config.clouds is not None and not Path(config.clouds).is_dir():
        raise FolderImportError(config.clouds, "cloud folder does not exist")
    parts = _rig_parts(config)
    all_t = np.unique(np.concatenate([[t for t, _ in p.frames] for p in parts]))
    traj = _trajectory(config, all_t)
    clouds = (
        _stamped_files(Path(config.clouds), CLOUD_SUFFIXES, "cloud")
        if config.clouds is not None
        else []
    )
    parts = _sync_rig(parts, traj, clouds)
    first = parts[0]
    fit, fits = _ground_fit(config, first.kept, first.ext.lidar)
    T_base_vehicle, height_source = _base_height(
        config, first.ext.camera, first.ext.vehicle_key, fit
    )
    ground_report = _ground_report(fit, fits, T_base_vehicle, first.ext.camera, height_source)
    poses = _vehicle_poses(config, traj, first.ext, T_base_vehicle)
    T_vehicle_base = se3_inverse(T_base_vehicle)
    total = _total_drops(parts)
    facts = _SourceFacts(height_source, ground_report, total, traj, first.camera)
    rig = _rig_cameras(config, parts, T_vehicle_base)
    meta = LogMeta(
        camera=rig[0].camera,
        T_vehicle_camera=rig[0].T_vehicle_camera,
        ontology=config.ontology,
        vehicle=config.vehicle,
        depth=config.depth,
        name=config.name or Path(str(config.images).replace("{name}", first.name)).name,
        source=_rig_source(parts, T_vehicle_base, facts),
        cameras=rig,
        camera_name=first.name,
    )
    w, masked = _write_rig(config, out, meta, parts, poses, progress)
    extra = "; no trajectory (stand-in poses)" if config.no_trajectory else ""
    w.report(
        total.total,
        f"{len(parts)} cameras ({masked} with an ego mask); base height "
        f"{-T_base_vehicle[2, 3]:.3f} m from {height_source}{_fit_words(fit)}{extra}",
    )
    return Path(out)


def _write_rig(
    config: FolderImportConfig,
    out: Path,
    meta: LogMeta,
    parts: Sequence[_RigPart],
    poses: tuple[NDArray[np.float64], NDArray[np.float64]],
    progress: bool,
) -> tuple[ImportWriter, int]:
    """Write every camera's frames and ego mask, the poses and ``folder_frames.csv``
    (with a ``camera`` column); the writer and how many cameras got an ego mask."""
    masked = 0
    rows: list[tuple[str, tuple[int, float, str, str]]] = []
    with ImportWriter.of(
        config,
        out,
        meta,
        total=sum(len(p.kept) for p in parts),
        desc=f"folder {Path(str(config.images).replace('{name}', parts[0].name)).name}",
        progress=progress,
    ) as w:
        for p, rc in zip(parts, meta.cameras, strict=True):
            got = _write_frames(w, p.config, p.kept, p.ext, p.camera, rc.camera, p.name)
            rows.extend((p.name, r) for r in got)
            ego = _ego_mask(p.config, p.camera, rc.camera, p.name)
            if ego is not None:
                w.set_ego_mask(ego, camera=p.name)
                masked += 1
        w.set_poses(*poses)
        atomic_write_text(w.folder / "folder_frames.csv", _rig_frames_csv(rows))
    return w, masked


def _rig_frames_csv(rows: Iterable[tuple[str, tuple[int, float, str, str]]]) -> str:
    buf = io.StringIO()
    wr = csv.writer(buf, lineterminator="\n")
    wr.writerow(["camera", "log_frame", "stamp", "image", "cloud"])
    for name, r in rows:
        wr.writerow([name, r[0], format(r[1], ".17g"), r[2], r[3]])
    return buf.getvalue()
