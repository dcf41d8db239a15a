"""Import an image folder with poses (and optional LiDAR clouds) as a vstrong driving log.

The most common real recording, once unpacked from whatever robot stack made it: a folder
of camera images, the camera's ROS ``camera_info`` YAML, the camera extrinsics, a pose
file, and perhaps one LiDAR cloud per image. Inputs:

- **Images** (``.png``, ``.jpg``, ``.jpeg``): timestamps from a frame CSV (``stamp,filename``,
  header optional, file names relative to the image folder) or parsed from the file names,
  ``<sec>_<nsec>[_anything].png`` (nanoseconds: 9 digits) or ``<sec>.<frac>[_anything].jpg``.
- **Intrinsics**: a ROS ``camera_info`` YAML, either the camera_calibration form
  (``image_width``, ``image_height``, ``camera_matrix: {data}``, ``distortion_model``,
  ``distortion_coefficients: {data}``) or a CameraInfo message dump (``width``, ``height``,
  ``K`` / ``k``, ``D`` / ``d``). The log format holds radial-tangential distortion only
  (OpenCV / ROS ``plumb_bob``, k1 k2 p1 p2 [k3]): ``rational_polynomial`` is accepted when
  its k4..k6 are zero, ``equidistant`` (fisheye) only with zero coefficients; otherwise it is
  an error that says so (undistort the images first).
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
second.
"""

from __future__ import annotations

import csv
import io
import itertools
import re
import warnings
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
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
from vstrong.logs.errors import LogError
from vstrong.logs.format import DepthSpec, LogMeta, Ontology, VehicleGeometry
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
    poses: Path
    """Pose file (csv / tum / kitti, see ``pose_format``)."""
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
    """Optional PNG, non-zero on pixels of the own vehicle (source image size)."""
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


def read_camera_info_yaml(path: Path) -> CameraIntrinsics:
    """Intrinsics from a ROS camera_info YAML (camera_calibration or message form).

    Raises:
        FolderImportError: missing file, not a camera_info, or a distortion the log format
            cannot hold (names the file).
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
    fx, fy, cx, cy = K[0], K[4], K[2], K[5]
    if not (fx > 0 and fy > 0) or abs(K[1]) > 1e-9 * fx or K[8] != 1.0:
        raise FolderImportError(
            path, f"{k_key} is not a pinhole matrix [fx 0 cx; 0 fy cy; 0 0 1]: {K}"
        )
    d_key = next((k for k in ("distortion_coefficients", "D", "d") if k in doc), None)
    D = _numbers(doc[d_key]) if d_key is not None else []
    if D is None or not all(np.isfinite(D)):
        raise FolderImportError(path, f"{d_key} must be a list of numbers")
    model = str(doc.get("distortion_model") or "plumb_bob").lower()
    if model in ("equidistant", "fisheye", "kannala_brandt"):
        if any(D):
            raise FolderImportError(
                path,
                f"distortion_model {model} (fisheye) is not supported "
                "by the log format (radial-tangential k1 k2 p1 p2 "
                "k3 only): undistort the images first",
            )
        D = []
    elif model in ("plumb_bob", "rational_polynomial", "radtan"):
        if any(D[5:]):
            raise FolderImportError(
                path,
                f"{model} coefficients k4..k6 {D[5:8]} are not "
                "supported by the log format (only k1 k2 p1 p2 k3)",
            )
        if 0 < len(D) < 4:
            raise FolderImportError(
                path, f"{d_key} has {len(D)} coefficients; plumb_bob needs k1 k2 p1 p2 [k3]"
            )
        D = [*D, 0.0] if len(D) == 4 else D[:5]
    else:
        raise FolderImportError(
            path,
            f"unknown distortion_model {model!r} (plumb_bob, rational_polynomial, equidistant)",
        )
    return CameraIntrinsics(int(size[0]), int(size[1]), fx, fy, cx, cy, tuple(D) if any(D) else ())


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


def _stamped_files(folder: Path, suffixes: tuple[str, ...], what: str) -> list[tuple[float, Path]]:
    files = sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in suffixes)
    if not files:
        raise FolderImportError(folder, f"no {what} ({', '.join(suffixes)}) in the folder")
    bad = [p.name for p in files if parse_stamp(p.name) is None]
    if bad:
        shown = ", ".join(bad[:5]) + (f" and {len(bad) - 5} more" if len(bad) > 5 else "")
        raise FolderImportError(
            folder,
            f"{len(bad)} of {len(files)} {what} names carry no "
            f"timestamp (<sec>_<nsec>_*.ext or <sec>.<frac>.ext): "
            f"{shown}",
        )
    out = sorted((parse_stamp(p.name), p) for p in files)  # type: ignore[misc]
    _no_duplicates(out, folder)
    return out  # type: ignore[return-value]


def _no_duplicates(items: Sequence[tuple[float, Path]], where: Path) -> None:
    for (t0, a), (t1, b) in itertools.pairwise(items):
        if t1 == t0:
            raise FolderImportError(where, f"{a.name} and {b.name} have the same stamp {t0:.9f}")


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
    config: FolderImportConfig, src_cam: CameraIntrinsics, cam: CameraIntrinsics
) -> NDArray[np.bool_] | None:
    """(H, W) own-vehicle pixels at the log's size, or None without ``ego_mask``."""
    if config.ego_mask is None:
        return None
    m = read_image_file(config.ego_mask, cv2.IMREAD_GRAYSCALE, what="ego mask")
    if (m.shape[1], m.shape[0]) != src_cam.size:
        raise FolderImportError(
            config.ego_mask,
            f"ego mask is {m.shape[1]}x{m.shape[0]}, the camera {src_cam.width}x{src_cam.height}",
        )
    return cv2.resize(m, cam.size, interpolation=cv2.INTER_NEAREST) > 0


def _source(
    config: FolderImportConfig,
    ext: _Extrinsics,
    pose_format: str,
    pose_samples: int,
    height_source: str,
    T_vehicle_base: NDArray[np.float64],
    ground_report: dict[str, Any] | None,
    dropped: DropCounts,
) -> dict[str, Any]:
    """``source`` of log.yaml: where every input came from."""
    return {
        "importer": "vstrong.logs.folder",
        "images": str(Path(config.images).resolve()),
        "camera_info": str(Path(config.camera_info).resolve()),
        "extrinsics": str(Path(config.extrinsics).resolve()),
        "extrinsics_key": config.extrinsics_key,
        "poses": str(Path(config.poses).resolve()),
        "pose_format": pose_format,
        "poses_frame": config.poses_frame,
        "pose_samples": pose_samples,
        "resample_hz": config.resample_hz,
        "clouds": str(Path(config.clouds).resolve()) if config.clouds else None,
        "lidar_key": ext.lidar_key if config.clouds else None,
        "base_height_source": height_source,
        "T_vehicle_base": T_vehicle_base,
        **({"T_vehicle_lidar": T_vehicle_base @ ext.lidar} if ext.lidar is not None else {}),
        "ground_fit": ground_report,
        "fill_radius_px": config.fill_radius_px,
        "dropped": dropped.counts,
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
        FolderImportError: a missing or malformed input (names the file and line).
        FileExistsError: ``out`` exists and ``overwrite`` is off.
    """
    check_import_config(config)
    images_dir = Path(config.images)
    if not images_dir.is_dir():
        raise FolderImportError(images_dir, "image folder does not exist")
    if config.clouds is not None and not Path(config.clouds).is_dir():
        raise FolderImportError(config.clouds, "cloud folder does not exist")
    src_cam = read_camera_info_yaml(config.camera_info)
    ext = _read_all_extrinsics(config)
    frames = (
        read_frames_csv(config.frames_csv, images_dir)
        if config.frames_csv is not None
        else _stamped_files(images_dir, IMAGE_SUFFIXES, "image")
    )
    pose_t, T_world_sensor, pose_format = _read_poses(config, frames[0][0])
    src_pose_count = len(pose_t)
    clouds = (
        _stamped_files(Path(config.clouds), CLOUD_SUFFIXES, "cloud")
        if config.clouds is not None
        else []
    )
    kept, dropped = _synchronise(config, frames, pose_t, clouds)
    spans = time_spans(images=[t for t, _ in frames], poses=pose_t)
    dropped.warn(images_dir.name, len(frames), FolderSyncWarning, f"; {spans}", stacklevel=2)
    if not kept:
        raise FolderImportError(
            images_dir, f"no image could be synchronised ({dropped.counts}); {spans}"
        )
    fit, fits = _ground_fit(config, kept, ext.lidar)
    T_base_vehicle, height_source = _base_height(config, ext.camera, ext.vehicle_key, fit)
    T_vehicle_base = se3_inverse(T_base_vehicle)
    T_world_vehicle = T_world_sensor @ se3_inverse(ext.sensor) @ T_base_vehicle
    if config.resample_hz is not None:
        if not config.resample_hz > 0:
            raise FolderImportError(
                config.poses, f"resample rate must be positive, got {config.resample_hz}"
            )
        pose_t, T_world_vehicle = resample_poses(
            pose_t, T_world_vehicle, config.resample_hz, config.max_pose_gap
        )
    ground_report = _ground_report(fit, fits, T_base_vehicle, ext.camera, height_source)
    cam = src_cam if config.resize is None else src_cam.scaled(*config.resize)
    ego = _ego_mask(config, src_cam, cam)
    meta = LogMeta(
        camera=cam,
        T_vehicle_camera=T_vehicle_base @ ext.camera,
        ontology=config.ontology,
        vehicle=config.vehicle,
        depth=config.depth,
        name=config.name or images_dir.name,
        source=_source(
            config,
            ext,
            pose_format,
            src_pose_count,
            height_source,
            T_vehicle_base,
            ground_report,
            dropped,
        ),
    )
    w = _write(config, out, meta, kept, (pose_t, T_world_vehicle), ext, src_cam, ego, progress)
    g = (
        f"; LiDAR ground fit: base {fit.height:.3f} m above the ground, slope "
        f"{fit.pitch_deg:.1f} deg along x, {fit.roll_deg:.1f} deg along y"
        if fit is not None
        else ""
    )
    w.report(dropped.total, f"base height {-T_base_vehicle[2, 3]:.3f} m from {height_source}{g}")
    return Path(out)


def _write(
    config: FolderImportConfig,
    out: Path,
    meta: LogMeta,
    kept: Sequence[tuple[float, Path, Path | None]],
    poses: tuple[NDArray[np.float64], NDArray[np.float64]],
    ext: _Extrinsics,
    src_cam: CameraIntrinsics,
    ego: NDArray[np.bool_] | None,
    progress: bool,
) -> ImportWriter:
    """Write the kept frames, the pose table ((N,) stamps, (N, 4, 4) ``T_world_vehicle``),
    the ego mask and ``folder_frames.csv``."""
    cam = meta.camera
    fill = config.fill_radius_px * cam.width / src_cam.width
    T_camera_lidar = se3_inverse(ext.camera) @ ext.lidar if ext.lidar is not None else None
    rows: list[tuple[int, float, str, str]] = []
    with ImportWriter(
        out,
        meta,
        total=len(kept),
        desc=f"folder {Path(config.images).name}",
        overwrite=config.overwrite,
        image_format=config.image_format,
        show_progress=progress,
    ) as w:
        for n, (t, img, cloud) in enumerate(kept):
            rgb = _read_rgb(img, src_cam.size)
            if config.resize is not None:
                rgb = cv2.resize(rgb, cam.size, interpolation=cv2.INTER_AREA)
            w.add_frame(t, rgb, _frame_depth(config, cloud, T_camera_lidar, cam, fill))
            rows.append((n, t, img.name, cloud.name if cloud is not None else ""))
        w.set_poses(*poses)
        if ego is not None:
            w.set_ego_mask(ego)
        atomic_write_text(w.folder / "folder_frames.csv", _frames_csv(rows))
    return w


def _frames_csv(rows: Iterable[tuple[int, float, str, str]]) -> str:
    buf = io.StringIO()
    wr = csv.writer(buf, lineterminator="\n")
    wr.writerow(["log_frame", "stamp", "image", "cloud"])
    for r in rows:
        wr.writerow([r[0], format(r[1], ".17g"), r[2], r[3]])
    return buf.getvalue()
