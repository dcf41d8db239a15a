"""Import a RELLIS-3D sequence as a vstrong driving log.

Layout read (``<root>/<sequence>/``, as the dataset publishes it)::

    pylon_camera_node/frameNNNNNN-SECONDS_MILLIS.jpg   RGB, 1920x1200
    pylon_camera_node_label_id/frameNNNNNN-SECONDS_MILLIS.png   class ids (uint8)
    os1_cloud_node_kitti_bin/NNNNNN.bin                float32 x, y, z, intensity
    os1_cloud_node_color_ply/frameNNNNNN-S_MS.ply       optional: gives the scans' times
    poses.txt                                          KITTI rows, one per LiDAR scan (SLAM)
    calib.txt                                          optional: ``Tr:`` (SemanticKITTI)
    camera_info.txt, transforms.yaml                   calibration (also looked up in
                                                       ``<root>/calibration/<sequence>/``,
                                                       ``<root>/calibration/`` and ``<root>/``)

and ``<root>/train.lst`` / ``val.lst`` / ``test.lst`` ("image label" path pairs, relative
to the root) when a split is chosen.

Conventions, each a choice this importer makes and states:

- **Scan timestamps** (the pose table's times). The KITTI ``.bin`` files carry no time. In
  order of preference: the names of ``os1_cloud_node_color_ply/`` (sorted; the k-th name
  is scan k, ``-SECONDS_MILLIS``); a SemanticKITTI ``times.txt`` (one value per scan; used
  only when it holds absolute epoch times, since the images' are); otherwise the images: RELLIS-3D
  numbers each image by the scan it was taken with (``frame000104`` and ``000104.bin``), so
  scan k gets the timestamp of image ``frameNNNNNN`` with N == k, and scans without an image
  are placed by linear interpolation in the scan index between the nearest images (outside
  them: extrapolated at the mean image rate, or at ``lidar_rate_hz`` with a single image).
- **Association.** Each image takes the scan nearest in time; it is dropped (counted in a
  :class:`Rellis3DSyncWarning`) when that is farther than ``sync_tolerance`` or the scan's
  ``.bin`` is missing.
- **Poses.** ``poses.txt`` rows are ``T_world_lidar`` (SLAM in the Ouster frame). If
  ``calib.txt`` has a ``Tr:`` row, the SemanticKITTI convention is applied:
  ``T_world_lidar = Tr^-1 P Tr``.
- **Vehicle frame.** The log's vehicle frame is the LiDAR frame turned about its z axis so
  that x points where the camera looks (the Ouster's own x points backwards on the Warthog:
  the camera's optical axis is about -x in the scan frame) and moved down to the ground by
  the LiDAR height (``lidar_height``, estimated from the scans when not given: a RANSAC
  ground-plane fit of the returns 2-10 m around the vehicle and below the LiDAR, see
  :mod:`vstrong.logs.ground`; the median over up to 20 scans). z stays the LiDAR's z (up). So
  ``T_world_vehicle = T_world_lidar @ T_lidar_vehicle`` and
  ``T_vehicle_camera = T_vehicle_lidar @ T_lidar_camera``, with ``T_lidar_camera`` the
  ``transforms.yaml`` matrix (``os1_cloud_node-pylon_camera_node``: q w,x,y,z and t), whose
  inverse maps LiDAR points into the camera. ``T_vehicle_lidar`` is kept in
  ``log.yaml`` ``source`` for anyone who wants to project scans again.
- **Occlusion depth.** The scan is projected into the camera with the distortion; each
  pixel hit keeps the smallest camera z (a z-buffer). The OS1-64's rings land about 25 px
  apart at full resolution, so pixels within ``fill_radius_px`` (default 13: just over half
  the ring spacing) of a return take the depth of the nearest return; farther pixels are
  unknown (NaN; how labels treat unknown depth is the labels config's
  ``unknown_depth``). The fill bridges the rings on a tree trunk so the trunk occludes what
  is behind it; it spreads depth at most 13 px past an object's edge (on the example
  frame ~1.4% of sky pixels get a depth with the fill, 0.004% without).
- **Depth encoding**: png16 with 2 mm units (range 131 m, beyond the OS1's 120 m).
- **Ontology**: :data:`RELLIS3D_CLASSES` (the dataset's ids and names, including the ids
  29 and 30 (grass) and 32 (water) that occur in the image labels), with the suggested split
  traversable = dirt, grass, asphalt, concrete, puddle, mud; ignored = void, sky; the rest
  non-traversable, lethal for solid obstacles and water. Override with a YAML file
  (:func:`load_ontology_override`) or an :class:`~vstrong.logs.Ontology`.
"""

from __future__ import annotations

import csv
import io
import os
import re
import shutil
import warnings
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Literal

import cv2
import numpy as np
import yaml
from numpy.typing import NDArray

from vstrong.geometry import (
    CameraIntrinsics,
    make_se3,
    project,
    rotation_about_z,
    se3_from_kitti,
    se3_from_quat_trans,
    se3_inverse,
    transform_points,
)
from vstrong.logs.errors import LogError
from vstrong.logs.format import (
    DepthSpec,
    LogMeta,
    Ontology,
    OntologyClass,
    VehicleGeometry,
    ontology_from_plain,
)
from vstrong.logs.ground import GroundFitConfig, fit_ground_plane
from vstrong.logs.imageio import read_image_file
from vstrong.logs.importing import (
    DropCounts,
    ImportWriter,
    first_frames,
    nearest_within,
    spread_indices,
)
from vstrong.utils.atomic import atomic_write_text

#: Radial-tangential distortion (k1, k2, p1, p2, k3) of the Basler camera, from the
#: dataset's projection notebook (the dataset ships it in no file).
RELLIS3D_DISTORTION: tuple[float, ...] = (-0.134313, -0.025905, 0.002181, 0.00084, 0.0)

#: The transforms.yaml key of the LiDAR -> camera extrinsic.
EXTRINSIC_KEY = "os1_cloud_node-pylon_camera_node"

_T, _N, _I = "traversable", "non_traversable", "ignored"

#: Default RELLIS-3D ontology: (id, name, traversability, lethal, RGB colour).
RELLIS3D_CLASSES: tuple[OntologyClass, ...] = (
    OntologyClass(0, "void", _I, False, (0, 0, 0)),
    OntologyClass(1, "dirt", _T, False, (108, 64, 20)),
    OntologyClass(3, "grass", _T, False, (0, 102, 0)),
    OntologyClass(4, "tree", _N, True, (0, 255, 0)),
    OntologyClass(5, "pole", _N, True, (0, 153, 153)),
    OntologyClass(6, "water", _N, True, (0, 128, 255)),
    OntologyClass(7, "sky", _I, False, (0, 0, 255)),
    OntologyClass(8, "vehicle", _N, True, (255, 255, 0)),
    OntologyClass(9, "object", _N, True, (255, 0, 127)),
    OntologyClass(10, "asphalt", _T, False, (64, 64, 64)),
    OntologyClass(12, "building", _N, True, (255, 0, 0)),
    OntologyClass(15, "log", _N, True, (102, 0, 0)),
    OntologyClass(17, "person", _N, True, (204, 153, 255)),
    OntologyClass(18, "fence", _N, True, (102, 0, 204)),
    OntologyClass(19, "bush", _N, False, (255, 153, 204)),
    OntologyClass(23, "concrete", _T, False, (170, 170, 170)),
    OntologyClass(27, "barrier", _N, True, (41, 121, 255)),
    OntologyClass(29, "grass (id 29)", _T, False, (0, 102, 0)),
    OntologyClass(30, "grass (id 30)", _T, False, (0, 102, 0)),
    OntologyClass(31, "puddle", _T, False, (134, 255, 239)),
    OntologyClass(32, "water (id 32)", _N, True, (0, 128, 255)),
    OntologyClass(33, "mud", _T, False, (99, 66, 34)),
    OntologyClass(34, "rubble", _N, False, (110, 22, 138)),
)

_IMAGE_RE = re.compile(r"^frame(\d+)-(\d+)_(\d+)$")
_CALIB_SEARCH = ("{seq}", "calibration/{seq}", "calibration", ".")


class Rellis3DError(LogError):
    """The RELLIS-3D input is missing a file or a file is malformed (names the file)."""


class Rellis3DSyncWarning(UserWarning):
    """Some images were dropped (no scan near in time, no label, outside the poses)."""


@dataclass(frozen=True)
class Rellis3DConfig:
    """What to import from a RELLIS-3D folder, and how."""

    root: Path
    """Dataset root holding the sequence folders (``<root>/00000/...``)."""
    sequence: str = "00000"
    """Sequence folder name."""
    split: str | None = None
    """Only frames of a split list: ``train`` / ``val`` / ``test`` (``<root>/<name>.lst``) or
    the path of a list file of "image label" pairs relative to the root. None: all frames."""
    ontology_yaml: Path | None = None
    """YAML overriding the traversability table (see :func:`load_ontology_override`)."""
    ontology: Ontology | None = None
    """Programmatic ontology; replaces the default table (before ``ontology_yaml``)."""
    max_frames: int | None = None
    """Import at most this many frames (the first ones, in time order)."""
    image_mode: Literal["copy", "link", "png"] = "copy"
    """copy: the source JPEG bytes unchanged; link: hard links to the source JPEGs (no extra
    disk, same filesystem only, falls back to copy); png: lossless re-encode. Symbolic links
    are not used: the log reader rejects paths that resolve outside the log folder."""
    resize: tuple[int, int] | None = None
    """(width, height) to resize images, labels and the camera to (re-encodes as PNG)."""
    fill_radius_px: float = 13.0
    """Depth densification radius in source-image pixels (0: sparse returns only)."""
    max_range: float = 120.0
    """Ignore LiDAR returns farther than this (metres)."""
    min_range: float = 1.0
    """Ignore returns nearer than this (the vehicle itself, no-return zeros)."""
    distortion: tuple[float, ...] = RELLIS3D_DISTORTION
    """Camera distortion k1 k2 p1 p2 k3 (the dataset's value by default)."""
    camera_info: Path | None = None
    """camera_info.txt (``fx fy cx cy``); searched for when None."""
    transforms: Path | None = None
    """transforms.yaml; searched for when None."""
    lidar_height: float | None = None
    """Height of the LiDAR origin above the ground (m); None: estimated from the scans."""
    lidar_rate_hz: float = 10.0
    """Scan rate, used only to extrapolate scan times from a single image."""
    sync_tolerance: float = 0.05
    """Largest image-to-scan time difference (s) for a frame to be kept."""
    require_labels: bool = True
    """Drop frames without a label image (else they are imported without labels)."""
    depth: DepthSpec = field(default_factory=lambda: DepthSpec(encoding="png16", scale=0.002))
    """Depth encoding of the log."""
    vehicle: VehicleGeometry = field(
        default_factory=lambda: VehicleGeometry(
            track_width=1.1, wheelbase=1.0, length=1.52, width=1.38, rear_overhang=0.76
        )
    )
    """Clearpath Warthog (approximate): 1.52 x 1.38 m body, wheel centres ~1.1 m apart
    (outer width minus a tyre); the vehicle origin, below the LiDAR, is taken as the body's
    centre (skid steer: no reference axle)."""
    overwrite: bool = False
    """Replace an existing log at the output path."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "root", Path(self.root))  # accept str paths too


# -- small readers ---------------------------------------------------------------------


def default_ontology() -> Ontology:
    """The documented default RELLIS-3D ontology (:data:`RELLIS3D_CLASSES`)."""
    return Ontology(RELLIS3D_CLASSES)


def load_ontology_override(path: Path, base: Ontology | None = None) -> Ontology:
    """Read a traversability override.

    Two forms are accepted:

    - a list of classes, as in ``log.yaml`` (``- {id: 1, name: dirt, traversability:
      traversable, lethal: false}``): replaces the table;
    - a mapping with any of ``traversable``, ``non_traversable``, ``ignored``, ``lethal``,
      ``not_lethal``, each a list of class ids or names: starts from ``base`` (the default
      table) and reassigns those classes. Ids not in the table are added (named ``id N``).

    Raises:
        Rellis3DError: the file is missing or malformed (names the file).
    """
    path = Path(path)
    base = base or default_ontology()
    try:
        doc = yaml.safe_load(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise Rellis3DError(path, "ontology file does not exist") from None
    except yaml.YAMLError as e:
        raise Rellis3DError(path, f"not valid YAML: {e}") from e
    try:
        if isinstance(doc, list):
            # The log.yaml ontology parser: `lethal: 'false'` is an error, not True.
            return ontology_from_plain(doc, key="")
        if not isinstance(doc, dict):
            raise Rellis3DError(
                path,
                "must be a list of classes or a mapping of "
                "traversable / non_traversable / ignored / lethal lists",
            )
        known = {"traversable", "non_traversable", "ignored", "lethal", "not_lethal"}
        unknown = set(doc) - known
        if unknown:
            raise Rellis3DError(path, f"unknown keys {sorted(unknown)}; expected {sorted(known)}")
        by_id = {c.id: c for c in base.classes}
        names = {c.name: c.id for c in base.classes}

        def ids(key: str) -> list[int]:
            out = []
            for v in doc.get(key) or []:
                if isinstance(v, int):
                    out.append(v)
                elif isinstance(v, str) and v in names:
                    out.append(names[v])
                else:
                    raise Rellis3DError(
                        path,
                        f"{key}: {v!r} is neither a class id nor a name "
                        f"({', '.join(sorted(names))})",
                    )
            return out

        for kind in ("traversable", "non_traversable", "ignored"):
            for i in ids(kind):
                c = by_id.get(i, OntologyClass(i, f"id {i}", kind))  # type: ignore[arg-type]
                by_id[i] = replace(
                    c,
                    traversability=kind,  # type: ignore[arg-type]
                    lethal=c.lethal and kind == "non_traversable",
                )
        for i in ids("not_lethal"):
            if i in by_id:
                by_id[i] = replace(by_id[i], lethal=False)
        for i in ids("lethal"):
            if i not in by_id or by_id[i].traversability != "non_traversable":
                raise Rellis3DError(path, f"lethal: class {i} must be non_traversable")
            by_id[i] = replace(by_id[i], lethal=True)
        return Ontology(tuple(by_id[i] for i in sorted(by_id)))
    except ValueError as e:
        raise Rellis3DError(path, str(e)) from e


def parse_frame_name(path: Path) -> tuple[int, float]:
    """(frame number, timestamp seconds) from ``frameNNNNNN-SECONDS_MILLIS.ext``."""
    m = _IMAGE_RE.match(Path(path).stem)
    if m is None:
        raise Rellis3DError(path, "name is not frameNNNNNN-SECONDS_MILLIS")
    # Millis as written: "149" is .149 s; keep the digits' own precision.
    frac = m.group(3)
    return int(m.group(1)), float(m.group(2)) + int(frac) / 10 ** len(frac)


def read_camera_info(path: Path) -> tuple[float, float, float, float]:
    """``fx fy cx cy`` from a RELLIS-3D camera_info.txt."""
    try:
        vals = [float(v) for v in Path(path).read_text(encoding="utf-8").split()]
    except FileNotFoundError:
        raise Rellis3DError(path, "camera_info.txt does not exist") from None
    except ValueError as e:
        raise Rellis3DError(path, f"expected 4 numbers 'fx fy cx cy': {e}") from e
    if len(vals) != 4 or not all(np.isfinite(vals)) or vals[0] <= 0 or vals[1] <= 0:
        raise Rellis3DError(path, f"expected 4 numbers 'fx fy cx cy', got {vals}")
    return vals[0], vals[1], vals[2], vals[3]


def read_extrinsic(path: Path, key: str = EXTRINSIC_KEY) -> NDArray[np.float64]:
    """The 4x4 matrix of ``key`` in a transforms.yaml (``T_lidar_camera`` for the default
    key: its inverse maps LiDAR points into the camera)."""
    path = Path(path)
    try:
        doc = yaml.safe_load(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise Rellis3DError(path, "transforms.yaml does not exist") from None
    except yaml.YAMLError as e:
        raise Rellis3DError(path, f"not valid YAML: {e}") from e
    if not isinstance(doc, dict) or key not in doc:
        keys = sorted(doc) if isinstance(doc, dict) else []
        raise Rellis3DError(path, f"no key {key!r} (keys: {keys})")
    entry = doc[key]
    try:
        q = [float(entry["q"][k]) for k in "wxyz"]
        t = [float(entry["t"][k]) for k in "xyz"]
    except (KeyError, TypeError, ValueError) as e:
        raise Rellis3DError(path, f"{key} needs q: {{w, x, y, z}} and t: {{x, y, z}} ({e})") from e
    if not np.all(np.isfinite(q + t)) or np.linalg.norm(q) < 1e-6:
        raise Rellis3DError(path, f"{key}: quaternion / translation not finite or zero")
    return se3_from_quat_trans(q, t)


def read_kitti_poses(path: Path) -> NDArray[np.float64]:
    """(N, 4, 4) transforms from a KITTI poses.txt (12 floats a row)."""
    path = Path(path)
    if not path.is_file():
        raise Rellis3DError(path, "poses.txt does not exist")
    rows = []
    for n, line in enumerate(path.read_text(encoding="utf-8").splitlines(), start=1):
        if not line.strip():
            continue
        try:
            vals = [float(v) for v in line.split()]
        except ValueError as e:
            raise Rellis3DError(path, f"not numbers: {e}", n) from e
        if len(vals) != 12 or not all(np.isfinite(vals)):
            raise Rellis3DError(path, f"a KITTI pose row has 12 finite numbers, got {len(vals)}", n)
        rows.append(vals)
    if not rows:
        raise Rellis3DError(path, "no poses")
    T = se3_from_kitti(np.array(rows))
    R = T[:, :3, :3]
    # SLAM output is rounded in the text; re-orthonormalise (SVD) so it passes the log's
    # rigidity check (1e-6) without changing anything visible.
    U, _, Vt = np.linalg.svd(R)
    D = np.ones((len(T), 3))
    D[:, 2] = np.sign(np.linalg.det(U @ Vt))
    T[:, :3, :3] = (U * D[:, None, :]) @ Vt
    err = np.abs(R - T[:, :3, :3]).max(axis=(1, 2))
    if np.any(err > 1e-3):
        bad = int(np.argmax(err))
        raise Rellis3DError(path, f"rotation is not orthonormal (error {err[bad]:.1e})", bad + 1)
    return T


def read_calib_tr(path: Path) -> NDArray[np.float64] | None:
    """The ``Tr:`` row of a SemanticKITTI calib.txt as 4x4, or None when absent."""
    for n, line in enumerate(Path(path).read_text(encoding="utf-8").splitlines(), start=1):
        key, _, rest = line.partition(":")
        if key.strip() == "Tr":
            try:
                vals = [float(v) for v in rest.split()]
            except ValueError as e:
                raise Rellis3DError(path, f"Tr: not numbers: {e}", n) from e
            if len(vals) != 12:
                raise Rellis3DError(path, f"Tr: needs 12 numbers, got {len(vals)}", n)
            return se3_from_kitti(np.array(vals))
    return None


def read_scan(path: Path) -> NDArray[np.float32]:
    """(N, 4) float32 x, y, z, intensity of a KITTI .bin scan."""
    raw = np.fromfile(path, dtype=np.float32)
    if raw.size % 4:
        raise Rellis3DError(path, f"size {raw.size * 4} bytes is not a multiple of 16 (float32 x4)")
    return raw.reshape(-1, 4)


# -- geometry --------------------------------------------------------------------------


def scan_depth(
    points_camera: NDArray[np.floating], camera: CameraIntrinsics, fill_radius_px: float = 0.0
) -> NDArray[np.float32]:
    """Occlusion depth from camera-frame points.

    Args:
        points_camera: (N, 3) points in the camera frame.
        camera: intrinsics (with distortion) of the depth image.
        fill_radius_px: pixels within this distance of a hit take the nearest hit's depth.

    Returns:
        (H, W) float32 z in metres: the nearest return on each pixel hit, NaN elsewhere.
    """
    uv, valid = project(points_camera, camera.K, camera.size, camera.distortion or None)
    depth = np.full((camera.height, camera.width), np.inf)
    rc = np.floor(uv[valid] + 0.5).astype(np.intp)
    np.minimum.at(depth, (rc[:, 1], rc[:, 0]), np.asarray(points_camera)[valid, 2])
    known = np.isfinite(depth)
    if fill_radius_px > 0 and known.any():
        # Nearest return per pixel. OpenCV's labelled distance transform (5x5 mask, within
        # ~2% of the Euclidean distance) is 6x faster than scipy's exact one at 1920x1200;
        # DIST_LABEL_PIXEL numbers the returns in raster order, as boolean indexing does.
        src = np.where(known, 0, 255).astype(np.uint8)
        dist, nearest = cv2.distanceTransformWithLabels(
            src, cv2.DIST_L2, 5, labelType=cv2.DIST_LABEL_PIXEL
        )
        lut = np.concatenate([[np.inf], depth[known]])
        depth = np.where(dist <= fill_radius_px, lut[nearest], np.inf)
    return np.where(np.isfinite(depth), depth, np.nan).astype(np.float32)


#: Ground region of the LiDAR height estimate: all around the Warthog (its body hides the
#: ground under it, so a ring gives the height at the origin by interpolation), below the
#: LiDAR. A percentile of return heights read grass and bushes as ground (1.419 m on the
#: example scan, 11 cm above this fit's 1.307 m).
LIDAR_GROUND = GroundFitConfig(min_range=2.0, max_range=10.0, max_z=0.0)


def estimate_lidar_height(points_lidar: NDArray[np.floating]) -> float | None:
    """Height of the LiDAR above the ground along its z axis: a RANSAC ground-plane fit
    (:data:`LIDAR_GROUND`) of (N, 3) LiDAR-frame points; None when no plane is found."""
    plane = fit_ground_plane(np.asarray(points_lidar, dtype=np.float64)[:, :3], LIDAR_GROUND)
    return None if plane is None else plane.height_along_z


def vehicle_from_lidar(
    T_lidar_camera: NDArray[np.float64], lidar_height: float
) -> NDArray[np.float64]:
    """``T_lidar_vehicle``: LiDAR axes yawed so x follows the camera's optical axis
    (projected on the LiDAR x-y plane), origin ``lidar_height`` below the LiDAR."""
    axis = np.asarray(T_lidar_camera)[:3, 2]
    yaw = float(np.arctan2(axis[1], axis[0])) if np.hypot(axis[0], axis[1]) > 1e-6 else 0.0
    return make_se3(rotation_about_z(yaw), [0.0, 0.0, -lidar_height])


# -- the importer ----------------------------------------------------------------------


@dataclass
class _Frame:
    image: Path
    label: Path | None
    number: int
    time: float


def _find(config: Rellis3DConfig, name: str, given: Path | None) -> Path:
    if given is not None:
        if not Path(given).is_file():
            raise Rellis3DError(given, f"{name} does not exist")
        return Path(given)
    tried = [config.root / p.format(seq=config.sequence) / name for p in _CALIB_SEARCH]
    for p in tried:
        if p.is_file():
            return p
    raise Rellis3DError(
        tried[0],
        f"missing calibration: {name} not found in " + ", ".join(str(p.parent) for p in tried),
    )


def _frames(config: Rellis3DConfig, seq_dir: Path) -> list[_Frame]:
    img_dir = seq_dir / "pylon_camera_node"
    lab_dir = seq_dir / "pylon_camera_node_label_id"
    if config.split is None:
        images = sorted(img_dir.glob("*.jpg")) + sorted(img_dir.glob("*.png"))
        pairs: list[tuple[Path, Path | None]] = []
        for p in images:
            lab = lab_dir / f"{p.stem}.png"
            pairs.append((p, lab if lab.is_file() else None))
        if not pairs:
            raise Rellis3DError(img_dir, "no images (frameNNNNNN-SECONDS_MILLIS.jpg) found")
    else:
        lst = Path(config.split)
        if config.split in ("train", "val", "test"):
            lst = config.root / f"{config.split}.lst"
        if not lst.is_file():
            raise Rellis3DError(lst, "split list does not exist")
        pairs = []
        for n, line in enumerate(lst.read_text(encoding="utf-8").splitlines(), start=1):
            parts = line.split()
            if not parts:
                continue
            if len(parts) != 2:
                raise Rellis3DError(lst, f"expected 'image label', got {line!r}", n)
            img, lab = (config.root / p for p in parts)
            # A list covers all sequences; keep the lines of this one.
            if img.parent.parent.name != config.sequence:
                continue
            if not img.is_file():
                raise Rellis3DError(lst, f"image {parts[0]} does not exist", n)
            pairs.append((img, lab if lab.is_file() else None))
        if not pairs:
            raise Rellis3DError(lst, f"no entries of sequence {config.sequence}")
    frames = [_Frame(img, lab, *parse_frame_name(img)) for img, lab in pairs]
    frames.sort(key=lambda f: f.time)
    return frames


def _scan_times(
    seq_dir: Path, n_scans: int, frames: Sequence[_Frame], rate_hz: float
) -> tuple[NDArray[np.float64], str]:
    ply = sorted((seq_dir / "os1_cloud_node_color_ply").glob("*.ply"))
    if len(ply) >= n_scans:
        return np.array([parse_frame_name(p)[1] for p in ply[:n_scans]]), "ply names"
    times_txt = seq_dir / "times.txt"
    if times_txt.is_file():
        t = np.loadtxt(times_txt, dtype=np.float64, ndmin=1)
        if t.shape[0] >= n_scans and t[0] > 1e8:  # absolute (epoch) times only
            return t[:n_scans], "times.txt"
    # Images are numbered by scan: scan k has the time of image frame k.
    known = sorted({f.number: f.time for f in frames if 0 <= f.number < n_scans}.items())
    if not known:
        raise Rellis3DError(
            seq_dir / "poses.txt", f"no image frame number is a scan index (0..{n_scans - 1})"
        )
    idx = np.array([k for k, _ in known], dtype=np.float64)
    t = np.array([v for _, v in known])
    k = np.arange(n_scans, dtype=np.float64)
    period = (t[-1] - t[0]) / (idx[-1] - idx[0]) if len(idx) > 1 else 1.0 / rate_hz
    out = np.interp(k, idx, t)
    out = np.where(k < idx[0], t[0] + (k - idx[0]) * period, out)
    out = np.where(k > idx[-1], t[-1] + (k - idx[-1]) * period, out)
    if np.any(np.diff(out) <= 0):
        raise Rellis3DError(
            seq_dir / "pylon_camera_node", "image timestamps do not increase with the frame number"
        )
    return out, "image names (frame number = scan index)"


def _imread(path: Path, flags: int) -> np.ndarray:
    # The log reader's decoder: a truncated source JPEG is an error, not grey rows that
    # the import would copy or re-encode into the log.
    try:
        return read_image_file(path, flags)
    except LogError as e:
        raise Rellis3DError(e.path, e.detail) from None


def _check_layout(config: Rellis3DConfig) -> tuple[Path, Path]:
    """The sequence folder and its scan folder, once the layout is known to be there."""
    root = Path(config.root)
    seq_dir = root / config.sequence
    if not root.is_dir():
        raise Rellis3DError(root, "RELLIS-3D root does not exist")
    if not seq_dir.is_dir():
        seqs = sorted(p.name for p in root.iterdir() if p.is_dir() and p.name.isdigit())
        raise Rellis3DError(seq_dir, f"sequence folder does not exist (found: {seqs or 'none'})")
    if not (seq_dir / "pylon_camera_node").is_dir():
        raise Rellis3DError(seq_dir / "pylon_camera_node", "image folder does not exist")
    if config.image_mode not in ("copy", "link", "png"):
        raise ValueError(f"image_mode must be copy, link or png, got {config.image_mode!r}")
    scan_dir = seq_dir / "os1_cloud_node_kitti_bin"
    if not scan_dir.is_dir():
        raise Rellis3DError(scan_dir, "LiDAR scan folder does not exist")
    return seq_dir, scan_dir


def _lidar_poses(seq_dir: Path) -> NDArray[np.float64]:
    """(N, 4, 4) ``T_world_lidar`` of every scan (SemanticKITTI Tr convention if calib.txt
    has one)."""
    T_world_lidar = read_kitti_poses(seq_dir / "poses.txt")
    calib = seq_dir / "calib.txt"
    Tr = read_calib_tr(calib) if calib.is_file() else None
    if Tr is not None:
        T_world_lidar = se3_inverse(Tr) @ T_world_lidar @ Tr
    return T_world_lidar


def _ontology(config: Rellis3DConfig) -> Ontology:
    ontology = config.ontology or default_ontology()
    if config.ontology_yaml is not None:
        ontology = load_ontology_override(config.ontology_yaml, ontology)
    return ontology


def _associate(
    config: Rellis3DConfig, frames: Sequence[_Frame], scan_t: NDArray[np.float64], scan_dir: Path
) -> tuple[list[tuple[_Frame, int]], DropCounts]:
    """Each image with the scan nearest in time, or dropped (and why)."""
    dropped = DropCounts.of(
        "no scan within tolerance", "scan file missing", "no label", "outside pose times"
    )
    kept: list[tuple[_Frame, int]] = []
    for f in frames:
        k = nearest_within(scan_t, f.time, config.sync_tolerance)
        if k is None:
            dropped.drop("no scan within tolerance")
        elif not (scan_dir / f"{k:06d}.bin").is_file():
            dropped.drop("scan file missing")
        elif f.label is None and config.require_labels:
            dropped.drop("no label")
        elif not scan_t[0] <= f.time <= scan_t[-1]:
            dropped.drop("outside pose times")
        else:
            kept.append((f, k))
    return first_frames(kept, config.max_frames), dropped


def _lidar_height(
    config: Rellis3DConfig, kept: Sequence[tuple[_Frame, int]], scan_dir: Path
) -> float:
    """``lidar_height``, or the median ground fit over scans spread across the kept frames."""
    if config.lidar_height is not None:
        return config.lidar_height
    picks = [kept[i][1] for i in spread_indices(len(kept))]
    est = [estimate_lidar_height(read_scan(scan_dir / f"{k:06d}.bin")[:, :3]) for k in picks]
    good = [e for e in est if e is not None]
    if not good:
        raise Rellis3DError(
            scan_dir,
            "cannot estimate the LiDAR height (no ground plane in "
            "the returns 2-10 m away); set lidar_height",
        )
    return float(np.median(good))


@dataclass(frozen=True)
class _Cameras:
    """The source camera, the log's (resized) camera, and the depth fill radius in the log's
    pixels."""

    source: CameraIntrinsics
    log: CameraIntrinsics
    fill: float


def _cameras(
    config: Rellis3DConfig, frames: Sequence[_Frame], fx: float, fy: float, cx: float, cy: float
) -> _Cameras:
    """The camera from the first image (its size) and the requested resize."""
    first = _imread(frames[0].image, cv2.IMREAD_COLOR)
    if first is None:
        raise Rellis3DError(frames[0].image, "not a readable image")
    src_h, src_w = first.shape[:2]
    src_cam = CameraIntrinsics(src_w, src_h, fx, fy, cx, cy, tuple(config.distortion))
    cam = src_cam if config.resize is None else src_cam.scaled(*config.resize)
    return _Cameras(src_cam, cam, config.fill_radius_px * cam.width / src_w)


def _frame_pixels(
    config: Rellis3DConfig, f: _Frame, cams: _Cameras
) -> tuple[NDArray[np.uint8], NDArray[np.uint8] | None]:
    """(H, W, 3) RGB and (H, W) label ids (or None) of a frame, at the log's size."""
    src_w, src_h = cams.source.width, cams.source.height
    bgr = _imread(f.image, cv2.IMREAD_COLOR)
    if bgr is None:
        raise Rellis3DError(f.image, "not a readable image")
    if bgr.shape[:2] != (src_h, src_w):
        raise Rellis3DError(
            f.image, f"is {bgr.shape[1]}x{bgr.shape[0]}, the first image is {src_w}x{src_h}"
        )
    label = None
    if f.label is not None:
        label = _imread(f.label, cv2.IMREAD_UNCHANGED)
        if label is None or label.ndim != 2 or label.shape != (src_h, src_w):
            raise Rellis3DError(
                f.label,
                f"not a single-channel label image of the image's size {src_w}x{src_h}",
            )
    rgb = np.ascontiguousarray(bgr[..., ::-1])
    if config.resize is not None:
        rgb = cv2.resize(rgb, cams.log.size, interpolation=cv2.INTER_AREA)
        if label is not None:
            label = cv2.resize(label, cams.log.size, interpolation=cv2.INTER_NEAREST)
    return rgb, label


def _frame_depth(
    config: Rellis3DConfig,
    scan: Path,
    T_camera_lidar: NDArray[np.float64],
    cams: _Cameras,
) -> NDArray[np.float32]:
    """(H, W) occlusion depth of a frame from its scan."""
    pts = read_scan(scan)[:, :3].astype(np.float64)
    rng = np.linalg.norm(pts, axis=1)
    pts = pts[(rng >= config.min_range) & (rng <= config.max_range)]
    return scan_depth(transform_points(T_camera_lidar, pts), cams.log, cams.fill)


def import_rellis3d(config: Rellis3DConfig, out: Path, progress: bool = True) -> Path:
    """Import one RELLIS-3D sequence as a vstrong log at ``out``; returns ``out``.

    The log holds, per kept image: the RGB (see ``image_mode``), the label ids, and the
    occlusion depth from the associated scan; the pose table holds every scan's
    ``T_world_vehicle``. ``rellis3d_frames.csv`` in the log maps log frames to source files.

    Raises:
        Rellis3DError: wrong root, missing / malformed calibration, poses or images.
        FileExistsError: ``out`` exists and ``overwrite`` is off.
    """
    seq_dir, scan_dir = _check_layout(config)
    fx, fy, cx, cy = read_camera_info(_find(config, "camera_info.txt", config.camera_info))
    T_lidar_camera = read_extrinsic(_find(config, "transforms.yaml", config.transforms))
    T_world_lidar = _lidar_poses(seq_dir)
    ontology = _ontology(config)
    frames = _frames(config, seq_dir)
    scan_t, time_source = _scan_times(seq_dir, len(T_world_lidar), frames, config.lidar_rate_hz)
    cams = _cameras(config, frames, fx, fy, cx, cy)
    kept, dropped = _associate(config, frames, scan_t, scan_dir)
    dropped.warn(f"RELLIS-3D {config.sequence}", len(frames), Rellis3DSyncWarning, stacklevel=2)
    if not kept:
        raise Rellis3DError(seq_dir, f"no frame could be imported ({dropped.counts})")
    # Vehicle frame: yawed LiDAR frame on the ground.
    height = _lidar_height(config, kept, scan_dir)
    T_lidar_vehicle = vehicle_from_lidar(T_lidar_camera, height)
    T_vehicle_lidar = se3_inverse(T_lidar_vehicle)
    T_world_vehicle = T_world_lidar @ T_lidar_vehicle
    _check_motion(T_world_vehicle)
    meta = LogMeta(
        camera=cams.log,
        T_vehicle_camera=T_vehicle_lidar @ T_lidar_camera,
        ontology=ontology,
        vehicle=config.vehicle,
        depth=config.depth,
        name=f"rellis3d-{config.sequence}",
        source={
            "importer": "vstrong.logs.rellis3d",
            "root": str(Path(config.root).resolve()),
            "sequence": config.sequence,
            "split": config.split,
            "scan_time_source": time_source,
            "lidar_height": height,
            "T_vehicle_lidar": T_vehicle_lidar,
            "image_mode": config.image_mode if config.resize is None else "png",
            "fill_radius_px": config.fill_radius_px,
            "dropped": dropped.counts,
        },
    )
    w = _write(
        config,
        out,
        meta,
        kept,
        (scan_t, T_world_vehicle),
        se3_inverse(T_lidar_camera),
        cams,
        progress,
    )
    w.report(dropped.total, f"scan times from {time_source}; LiDAR height {height:.3f} m")
    return Path(out)


def _write(
    config: Rellis3DConfig,
    out: Path,
    meta: LogMeta,
    kept: Sequence[tuple[_Frame, int]],
    poses: tuple[NDArray[np.float64], NDArray[np.float64]],
    T_camera_lidar: NDArray[np.float64],
    cams: _Cameras,
    progress: bool,
) -> ImportWriter:
    """Write the kept frames, the pose table ((N,) scan times, (N, 4, 4) ``T_world_vehicle``)
    and ``rellis3d_frames.csv``."""
    root = Path(config.root)
    scan_dir = root / config.sequence / "os1_cloud_node_kitti_bin"
    scan_t = poses[0]
    reencode = config.image_mode == "png" or config.resize is not None
    rows: list[tuple[int, int, int, float, str, str]] = []
    with ImportWriter(
        out,
        meta,
        total=len(kept),
        desc=f"rellis3d {config.sequence}",
        overwrite=config.overwrite,
        image_format="png" if reencode else "jpg",
        show_progress=progress,
    ) as w:
        for n, (f, k) in enumerate(kept):
            rgb, label = _frame_pixels(config, f, cams)
            depth = _frame_depth(config, scan_dir / f"{k:06d}.bin", T_camera_lidar, cams)
            w.add_frame(f.time, rgb, depth, label)
            if not reencode:
                _replace_image(w.folder / f"images/{n:06d}.jpg", f.image, config.image_mode)
            rows.append(
                (
                    n,
                    f.number,
                    k,
                    f.time - scan_t[k],
                    _rel(f.image, root),
                    _rel(f.label, root) if f.label else "",
                )
            )
        w.set_poses(*poses)
        atomic_write_text(w.folder / "rellis3d_frames.csv", _frames_csv(rows))
    return w


def _replace_image(dst: Path, src: Path, mode: str) -> None:
    """Put the source JPEG at the writer's image path (the writer encoded its own first)."""
    if not dst.is_file():  # the writer's naming changed: keep its re-encoded image
        return
    tmp = dst.with_name(dst.name + ".src")
    if mode == "link":
        try:
            os.link(src, tmp)
        except OSError:  # another filesystem, or links not allowed: copy instead
            shutil.copyfile(src, tmp)
    else:
        shutil.copyfile(src, tmp)
    os.replace(tmp, dst)


def _check_motion(T_world_vehicle: NDArray[np.float64]) -> None:
    """Warn when the vehicle mostly drives backwards in the chosen vehicle frame (then the
    camera's optical axis is not the driving direction)."""
    if len(T_world_vehicle) < 2:
        return
    step = T_world_vehicle[1:, :3, 3] - T_world_vehicle[:-1, :3, 3]
    fwd = np.einsum("nij,ni->nj", T_world_vehicle[:-1, :3, :3], step)[:, 0]
    if np.abs(fwd).sum() > 1.0 and fwd.sum() < -0.5 * np.abs(fwd).sum():
        warnings.warn(
            "the vehicle drives backwards in the imported vehicle frame (x = camera "
            "direction): check the poses and transforms.yaml",
            Rellis3DSyncWarning,
            stacklevel=3,
        )


def _rel(path: Path, root: Path) -> str:
    try:
        return str(Path(path).relative_to(root))
    except ValueError:
        return str(path)


def _frames_csv(rows: Iterable[tuple[int, int, int, float, str, str]]) -> str:
    buf = io.StringIO()
    wr = csv.writer(buf, lineterminator="\n")
    wr.writerow(["log_frame", "source_frame", "scan", "image_minus_scan_time", "image", "label"])
    for r in rows:
        wr.writerow([r[0], r[1], r[2], f"{r[3]:.6f}", r[4], r[5]])
    return buf.getvalue()


def ontology_table(ontology: Ontology) -> list[Mapping[str, Any]]:
    """The ontology as printable rows (id, name, traversability, lethal)."""
    return [
        {"id": c.id, "name": c.name, "traversability": c.traversability, "lethal": c.lethal}
        for c in ontology.classes
    ]
