"""The driving-log metadata (``log.yaml``) as typed dataclasses, and the BEV map.

See docs/log-format.md for the on-disk layout and the reasons behind each encoding.
"""

from __future__ import annotations

import io
import zipfile
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Literal

import numpy as np
import yaml
from numpy.typing import NDArray

from vstrong.geometry import CameraIntrinsics, GridSpec, rigidity_error
from vstrong.logs.errors import BevMapError, FormatVersionError, LogFormatError
from vstrong.utils.atomic import atomic_write_bytes
from vstrong.utils.config import ConfigFieldError, from_plain
from vstrong.utils.plain import to_plain

FORMAT_NAME = "vstrong-log"
FORMAT_VERSION = 1
RIG_FORMAT_VERSION = 2
"""Logs with several cameras (a ``cameras:`` list) are version 2, so a reader that knows
only one camera refuses them by their version instead of reading one camera of several."""
SUPPORTED_VERSIONS = (1, 2)
SINGLE_CAMERA_NAME = "camera"
"""The camera name of a one-camera log (its frames table and files stay where they were)."""
_CAMERA_NAME_CHARS = frozenset("abcdefghijklmnopqrstuvwxyz0123456789_")

Traversability = Literal["traversable", "non_traversable", "ignored"]
TRAVERSABILITY_KINDS: tuple[str, ...] = ("traversable", "non_traversable", "ignored")

# Values of a traversability image (see Ontology.traversability).
TRAVERSABLE, NON_TRAVERSABLE, IGNORED = 1, 0, -1


@dataclass(frozen=True)
class VehicleGeometry:
    """The vehicle, in metres, in its own frame (x forward, y left, z up, origin on the
    ground between the wheels of the reference axle)."""

    track_width: float = 1.6
    """Distance between the left and right wheel contact points."""
    wheelbase: float = 2.5
    """Distance between the front and rear axles."""
    length: float = 3.5
    """Body length (footprint for collision checks)."""
    width: float = 1.9
    """Body width (footprint for collision checks)."""
    rear_overhang: float = 0.5
    """Body extent behind the vehicle-frame origin."""

    def __post_init__(self) -> None:
        # A negative or zero size passes every later stage silently (a mirrored wheel
        # trace, an inverted collision box) or crashes the planner, so it stops here.
        for name in ("track_width", "wheelbase", "length", "width"):
            _check_number(self, name, positive=True)
        _check_number(self, "rear_overhang")
        if not 0.0 <= self.rear_overhang <= self.length:
            raise ConfigFieldError(
                "rear_overhang",
                f"must be between 0 and length ({self.length}), got {self.rear_overhang}",
            )


@dataclass(frozen=True)
class DepthSpec:
    """How depth maps are stored."""

    encoding: Literal["png16", "npy"] = "png16"
    """png16: uint16 PNG, metres = value * scale, 0 unknown. npy: float32 metres, NaN unknown."""
    scale: float = 0.001
    """Metres per unit for png16 (0.001 = millimetres, range 65.5 m)."""

    def __post_init__(self) -> None:
        if self.encoding not in ("png16", "npy"):
            raise ConfigFieldError(
                "encoding", f"expected one of 'png16', 'npy', got {self.encoding!r}"
            )
        _check_number(self, "scale", positive=True)


@dataclass(frozen=True)
class OntologyClass:
    """One class id of the label images."""

    id: int
    name: str
    traversability: Traversability
    lethal: bool = False
    """Entering this class is a collision (only for non_traversable classes)."""
    color: tuple[int, int, int] | None = None
    """RGB for pictures; a default palette is used when absent."""

    def __post_init__(self) -> None:
        if self.color is not None and (
            len(self.color) != 3 or not all(0 <= int(c) <= 255 for c in self.color)
        ):
            raise ConfigFieldError(
                "color", f"expected three integers in 0..255, got {list(self.color)}"
            )


def _check_number(obj: object, name: str, positive: bool = False) -> None:
    value = getattr(obj, name)
    if isinstance(value, bool) or not isinstance(value, int | float) or not np.isfinite(value):
        raise ConfigFieldError(name, f"expected a finite number, got {value!r}")
    if positive and not value > 0:
        raise ConfigFieldError(name, f"must be positive, got {value}")


@dataclass(frozen=True)
class Ontology:
    """Class ids of the label images and what each means for traversability.

    Ids absent from the ontology are treated as ignored.
    """

    classes: tuple[OntologyClass, ...] = ()

    def __post_init__(self) -> None:
        ids = [c.id for c in self.classes]
        if len(set(ids)) != len(ids):
            dup = sorted({i for i in ids if ids.count(i) > 1})
            raise ValueError(f"duplicate class ids in ontology: {dup}")
        for c in self.classes:
            if c.traversability not in TRAVERSABILITY_KINDS:
                raise ValueError(
                    f"class {c.id} ({c.name}): traversability must be one of "
                    f"{', '.join(TRAVERSABILITY_KINDS)}, got {c.traversability!r}"
                )
            if c.lethal and c.traversability != "non_traversable":
                raise ValueError(f"class {c.id} ({c.name}) is lethal but not non_traversable")
            if not 0 <= c.id < 65536:
                raise ValueError(f"class id {c.id} outside 0..65535")

    def by_id(self, class_id: int) -> OntologyClass | None:
        return next((c for c in self.classes if c.id == class_id), None)

    def id_of(self, name: str) -> int:
        for c in self.classes:
            if c.name == name:
                return c.id
        raise KeyError(f"no class named {name!r} in the ontology")

    def _lut(self, value: Mapping[str, int] | None = None, lethal: bool = False) -> np.ndarray:
        size = max([c.id for c in self.classes], default=0) + 1
        if lethal:
            lut = np.zeros(size, dtype=bool)
            for c in self.classes:
                lut[c.id] = c.lethal
            return lut
        assert value is not None
        lut = np.full(size, IGNORED, dtype=np.int8)
        for c in self.classes:
            lut[c.id] = value[c.traversability]
        return lut

    def traversability(self, label: NDArray[np.integer]) -> NDArray[np.int8]:
        """Map a class-id image (H, W) to 1 traversable / 0 non-traversable / -1 ignored."""
        lut = self._lut(
            {"traversable": TRAVERSABLE, "non_traversable": NON_TRAVERSABLE, "ignored": IGNORED}
        )
        label = np.asarray(label)
        out = np.full(label.shape, IGNORED, dtype=np.int8)
        known = label < lut.shape[0]
        out[known] = lut[label[known]]
        return out

    def lethal(self, label: NDArray[np.integer]) -> NDArray[np.bool_]:
        """Map a class-id image to True where the class is lethal."""
        lut = self._lut(lethal=True)
        label = np.asarray(label)
        out = np.zeros(label.shape, dtype=bool)
        known = label < lut.shape[0]
        out[known] = lut[label[known]]
        return out

    def palette(self) -> NDArray[np.uint8]:
        """(max_id + 1, 3) RGB colour per id, for pictures."""
        size = max([c.id for c in self.classes], default=0) + 1
        rng = np.random.default_rng(0)
        pal = rng.integers(40, 255, size=(size, 3)).astype(np.uint8)
        for c in self.classes:
            if c.color is not None:
                pal[c.id] = c.color
        return pal


@dataclass(frozen=True)
class RigCamera:
    """One camera of a rig log: its calibration and where its frames are."""

    name: str
    """Lower-case letters, digits and ``_`` (used in paths, topics and report columns)."""
    camera: CameraIntrinsics
    T_vehicle_camera: NDArray[np.float64]
    frames: str
    """Relative path of this camera's frame table."""
    ego_mask: str | None = None
    """Relative path of this camera's ego mask PNG."""


def rig_camera(
    name: str, camera: CameraIntrinsics, T_vehicle_camera: NDArray[np.float64]
) -> RigCamera:
    """A camera with the standard layout: its files under ``cameras/<name>/``."""
    return RigCamera(
        check_camera_name(name),
        camera,
        np.asarray(T_vehicle_camera, dtype=np.float64),
        f"cameras/{name}/frames.csv",
    )


def check_camera_name(name: str) -> str:
    """Return ``name`` if it is a valid camera name, else raise ``ValueError``."""
    if not name or not set(name) <= _CAMERA_NAME_CHARS or name[0] == "_":
        raise ValueError(
            f"camera name {name!r} must be lower-case letters, digits and '_' "
            "(it names folders, topics and report columns)"
        )
    return name


@dataclass(frozen=True)
class LogMeta:
    """Everything in ``log.yaml``.

    A rig log (several cameras) lists them in ``cameras``; the top-level ``camera``,
    ``T_vehicle_camera``, ``frames`` and ``ego_mask`` are then those of the camera named
    ``camera_name`` (the first one unless :meth:`for_camera` chose another), so every
    consumer of one camera reads a camera view of a rig exactly like a one-camera log.
    """

    camera: CameraIntrinsics
    T_vehicle_camera: NDArray[np.float64]
    ontology: Ontology = field(default_factory=Ontology)
    vehicle: VehicleGeometry = field(default_factory=VehicleGeometry)
    depth: DepthSpec = field(default_factory=DepthSpec)
    name: str = ""
    ego_mask: str | None = None
    """Relative path of a PNG, non-zero on pixels of the own vehicle."""
    bev_map: str | None = None
    """Relative path of the ground-truth BEV map (.npz), for planning evaluation."""
    frames: str = "frames.csv"
    poses: str = "poses.csv"
    source: Mapping[str, Any] = field(default_factory=dict)
    """Free-form provenance (simulator seed, importer, original paths)."""
    format_version: int = FORMAT_VERSION
    cameras: tuple[RigCamera, ...] = ()
    """Every camera of a rig log, in order; empty for a one-camera log."""
    camera_name: str = SINGLE_CAMERA_NAME
    """The camera the top-level fields describe."""
    group_tolerance_s: float = 0.05
    """Frames of different cameras this close in time form one frame group (rig logs)."""

    def __post_init__(self) -> None:
        if not self.cameras:
            return
        names = [c.name for c in self.cameras]
        for n in names:
            check_camera_name(n)
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise ValueError(f"duplicate camera names {dup}")
        tables = [c.frames for c in self.cameras]
        if len(set(tables)) != len(tables):
            raise ValueError("every camera needs its own frames table")
        if self.camera_name not in names:
            raise ValueError(f"camera_name {self.camera_name!r} is not one of {names}")
        if not (np.isfinite(self.group_tolerance_s) and self.group_tolerance_s >= 0):
            raise ValueError(f"group_tolerance_s must be >= 0, got {self.group_tolerance_s}")

    @property
    def is_rig(self) -> bool:
        """True for a log with a ``cameras:`` list (even of one camera)."""
        return bool(self.cameras)

    @property
    def camera_names(self) -> tuple[str, ...]:
        """Every camera's name, in order (one name for a one-camera log)."""
        return tuple(c.name for c in self.cameras) if self.cameras else (self.camera_name,)

    def rig_camera(self, name: str) -> RigCamera:
        """The camera called ``name`` (a one-camera log has one, :data:`SINGLE_CAMERA_NAME`)."""
        if not self.cameras:
            if name != self.camera_name:
                raise KeyError(f"no camera {name!r}: this one-camera log has {self.camera_name!r}")
            return RigCamera(
                self.camera_name, self.camera, self.T_vehicle_camera, self.frames, self.ego_mask
            )
        for c in self.cameras:
            if c.name == name:
                return c
        raise KeyError(f"no camera {name!r}; the log has {', '.join(self.camera_names)}")

    def for_camera(self, name: str) -> LogMeta:
        """This metadata with the top-level camera fields set to camera ``name``'s."""
        c = self.rig_camera(name)
        return replace(
            self,
            camera=c.camera,
            T_vehicle_camera=c.T_vehicle_camera,
            frames=c.frames,
            ego_mask=c.ego_mask,
            camera_name=c.name,
        )

    def to_yaml(self) -> str:
        doc: dict[str, Any] = {
            "format": FORMAT_NAME,
            "format_version": RIG_FORMAT_VERSION if self.cameras else self.format_version,
            "name": self.name,
        }
        if self.cameras:
            doc["cameras"] = [_rig_camera_doc(c) for c in self.cameras]
            if self.group_tolerance_s != 0.05:
                doc["group_tolerance_s"] = float(self.group_tolerance_s)
        else:
            doc["camera"] = _camera_doc(self.camera)
            doc["T_vehicle_camera"] = _matrix_doc(self.T_vehicle_camera)
        doc.update(
            {
                "vehicle": {
                    "track_width": self.vehicle.track_width,
                    "wheelbase": self.vehicle.wheelbase,
                    "length": self.vehicle.length,
                    "width": self.vehicle.width,
                    "rear_overhang": self.vehicle.rear_overhang,
                },
                "depth": {"encoding": self.depth.encoding, "scale": self.depth.scale},
                "ontology": [
                    {
                        "id": c.id,
                        "name": c.name,
                        "traversability": c.traversability,
                        "lethal": c.lethal,
                        **({"color": list(c.color)} if c.color is not None else {}),
                    }
                    for c in self.ontology.classes
                ],
            }
        )
        if not self.cameras:
            doc["frames"] = self.frames
        doc["poses"] = self.poses
        if self.ego_mask is not None and not self.cameras:
            doc["ego_mask"] = self.ego_mask
        if self.bev_map is not None:
            doc["bev_map"] = self.bev_map
        if self.source:
            doc["source"] = to_plain(self.source)
        return yaml.safe_dump(doc, sort_keys=False, default_flow_style=None, width=100)

    @staticmethod
    def from_yaml(text: str, path: Path) -> LogMeta:
        """Parse and check ``log.yaml`` text; errors name ``path``."""
        try:
            doc = yaml.safe_load(text)
        except yaml.YAMLError as e:
            # One line: the CLI prints an error as one line, and YAML's spans several.
            raise LogFormatError(path, f"not valid YAML: {' '.join(str(e).split())}") from e
        if not isinstance(doc, dict):
            raise LogFormatError(path, "must be a YAML mapping")
        if doc.get("format", FORMAT_NAME) != FORMAT_NAME:
            raise LogFormatError(path, f"format is {doc.get('format')!r}, expected {FORMAT_NAME!r}")
        version = doc.get("format_version")
        if version not in SUPPORTED_VERSIONS:
            raise FormatVersionError(
                path,
                f"unknown format_version {version!r}; this vstrong reads "
                f"{', '.join(map(str, SUPPORTED_VERSIONS))}",
            )
        try:
            return _meta_from_doc(doc, int(version))
        except ConfigFieldError as e:
            raise LogFormatError(path, e.located()) from None


def _camera_doc(cam: CameraIntrinsics) -> dict[str, Any]:
    return {
        "width": cam.width,
        "height": cam.height,
        "fx": float(cam.fx),
        "fy": float(cam.fy),
        "cx": float(cam.cx),
        "cy": float(cam.cy),
        "distortion": [float(c) for c in cam.distortion],
    }


def _matrix_doc(T: NDArray[np.float64]) -> list[list[float]]:
    return [[float(v) for v in row] for row in np.asarray(T)]


def _rig_camera_doc(c: RigCamera) -> dict[str, Any]:
    doc: dict[str, Any] = {
        "name": c.name,
        "camera": _camera_doc(c.camera),
        "T_vehicle_camera": _matrix_doc(c.T_vehicle_camera),
        "frames": c.frames,
    }
    if c.ego_mask is not None:
        doc["ego_mask"] = c.ego_mask
    return doc


@dataclass(frozen=True)
class _LogYaml:
    """The keys of ``log.yaml`` and their types, for the strict builder; the ontology and
    the extrinsic are checked by :func:`_meta_from_doc` (per-class messages, rigidity)."""

    format_version: int
    camera: CameraIntrinsics
    T_vehicle_camera: list[list[float]]
    format: str = FORMAT_NAME
    name: str = ""
    vehicle: VehicleGeometry = field(default_factory=VehicleGeometry)
    depth: DepthSpec = field(default_factory=DepthSpec)
    ontology: list[Any] = field(default_factory=list)
    frames: str = "frames.csv"
    poses: str = "poses.csv"
    ego_mask: str | None = None
    bev_map: str | None = None
    source: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class _RigCameraYaml:
    name: str
    camera: CameraIntrinsics
    T_vehicle_camera: list[list[float]]
    frames: str
    ego_mask: str | None = None


@dataclass(frozen=True)
class _RigLogYaml:
    """``log.yaml`` of a rig (format version 2): ``cameras`` replaces the top-level
    ``camera``, ``T_vehicle_camera``, ``frames`` and ``ego_mask``."""

    format_version: int
    cameras: list[_RigCameraYaml]
    format: str = FORMAT_NAME
    name: str = ""
    vehicle: VehicleGeometry = field(default_factory=VehicleGeometry)
    depth: DepthSpec = field(default_factory=DepthSpec)
    ontology: list[Any] = field(default_factory=list)
    poses: str = "poses.csv"
    bev_map: str | None = None
    group_tolerance_s: float = 0.05
    source: dict[str, Any] = field(default_factory=dict)


def _rig_from_doc(doc: Mapping[str, Any], version: int) -> LogMeta:
    d = from_plain(_RigLogYaml, doc)
    if not d.cameras:
        raise ConfigFieldError("cameras", "a rig log needs at least one camera")
    cams = []
    for i, c in enumerate(d.cameras):
        try:
            check_camera_name(c.name)
        except ValueError as e:
            raise ConfigFieldError(f"cameras[{i}].name", str(e)) from None
        cams.append(
            RigCamera(
                c.name,
                c.camera,
                _rigid_matrix(c.T_vehicle_camera, f"cameras[{i}].T_vehicle_camera"),
                c.frames,
                c.ego_mask,
            )
        )
    first = cams[0]
    try:
        return LogMeta(
            camera=first.camera,
            T_vehicle_camera=first.T_vehicle_camera,
            ego_mask=first.ego_mask,
            frames=first.frames,
            cameras=tuple(cams),
            camera_name=first.name,
            group_tolerance_s=d.group_tolerance_s,
            **_shared_fields(d, version),
        )
    except ValueError as e:
        raise ConfigFieldError("cameras", str(e)) from None


def _meta_from_doc(doc: Mapping[str, Any], version: int) -> LogMeta:
    if version >= RIG_FORMAT_VERSION:
        if "cameras" not in doc:
            raise ConfigFieldError("cameras", f"format_version {version} needs a cameras list")
        return _rig_from_doc(doc, version)
    if "cameras" in doc:
        raise ConfigFieldError(
            "cameras", f"a cameras list needs format_version {RIG_FORMAT_VERSION}, not {version}"
        )
    d = from_plain(_LogYaml, doc)
    return LogMeta(
        camera=d.camera,
        T_vehicle_camera=_rigid_matrix(d.T_vehicle_camera, "T_vehicle_camera"),
        ego_mask=d.ego_mask,
        frames=d.frames,
        **_shared_fields(d, version),
    )


def _shared_fields(d: _LogYaml | _RigLogYaml, version: int) -> dict[str, Any]:
    """The fields of ``log.yaml`` that one camera and a rig's cameras share."""
    return {
        "ontology": ontology_from_plain(d.ontology),
        "vehicle": d.vehicle,
        "depth": d.depth,
        "name": d.name,
        "bev_map": d.bev_map,
        "poses": d.poses,
        "source": d.source,
        "format_version": version,
    }


def ontology_from_plain(entries: Any, key: str = "ontology") -> Ontology:
    """An :class:`Ontology` from its plain-data form (the ``ontology:`` list of ``log.yaml``),
    strictly: ``lethal`` must be a YAML boolean, ``color`` three integers 0..255, and unknown
    keys are errors.

    Raises:
        ConfigFieldError: one line naming the key (``ontology[2].lethal``) and the class.
    """
    if not isinstance(entries, list | tuple):
        raise ConfigFieldError(key, f"expected a list of classes, got {entries!r}")
    classes = []
    for i, entry in enumerate(entries):
        try:
            classes.append(from_plain(OntologyClass, entry, key=f"{key}[{i}]"))
        except ConfigFieldError as e:
            name = entry.get("name") if isinstance(entry, Mapping) else None
            if not isinstance(name, str) or not name:
                raise
            raise ConfigFieldError(e.key, f"{e.problem} (class {name!r})") from None
    try:
        return Ontology(tuple(classes))
    except ValueError as e:
        raise ConfigFieldError(key, str(e)) from None


def _rigid_matrix(rows: list[list[float]], key: str) -> NDArray[np.float64]:
    T = np.asarray(rows, dtype=np.float64) if rows and len({len(r) for r in rows}) == 1 else None
    if T is None or T.shape != (4, 4):
        raise ConfigFieldError(key, f"expected a 4x4 matrix (4 rows of 4 numbers), got {rows!r}")
    err = float(rigidity_error(T))
    if err > 1e-5:
        raise ConfigFieldError(key, f"not a rigid transform (error {err:.2e})")
    return T


@dataclass(frozen=True)
class BevMap:
    """A ground-truth bird's-eye map of the world for planning evaluation."""

    grid: GridSpec
    classes: NDArray[np.integer]
    """(rows, cols) class id of each cell (the log's ontology)."""
    lethal: NDArray[np.bool_]
    """(rows, cols) True where entering the cell is a collision."""
    elevation: NDArray[np.float32] | None = None
    """(rows, cols) ground height in metres, if known."""

    def __post_init__(self) -> None:
        for name in ("classes", "lethal", "elevation"):
            arr = getattr(self, name)
            if arr is not None and arr.shape != self.grid.shape:
                raise ValueError(f"BEV {name} has shape {arr.shape}, grid is {self.grid.shape}")

    def save(self, path: Path) -> None:
        """Write as NPZ (deterministic bytes: fixed zip timestamps)."""
        arrays: dict[str, np.ndarray] = {
            "classes": np.asarray(self.classes),
            "lethal": np.asarray(self.lethal, dtype=bool),
            "origin": np.asarray(self.grid.origin, dtype=np.float64),
            "resolution": np.asarray(self.grid.resolution, dtype=np.float64),
        }
        if self.elevation is not None:
            arrays["elevation"] = np.asarray(self.elevation, dtype=np.float32)
        atomic_write_bytes(path, deterministic_npz(arrays))

    @staticmethod
    def load(path: Path) -> BevMap:
        path = Path(path)
        try:
            with np.load(path, allow_pickle=False) as z:
                missing = [k for k in ("classes", "lethal", "origin", "resolution") if k not in z]
                if missing:
                    raise BevMapError(path, f"missing arrays: {', '.join(missing)}")
                classes, lethal = z["classes"], z["lethal"].astype(bool)
                origin, res = z["origin"], float(z["resolution"])
                elevation = z.get("elevation")
        except FileNotFoundError as e:
            raise BevMapError(path, "file is missing") from e
        except EOFError:
            # np.load of an empty (or cut-off) file: "No data left in file".
            raise BevMapError(path, "not a valid .npz file: it is empty or truncated") from None
        except (ValueError, OSError, zipfile.BadZipFile) as e:
            raise BevMapError(path, f"not a valid .npz file: {e}") from e
        if classes.ndim != 2 or origin.shape != (2,):
            raise BevMapError(
                path, f"classes must be 2-D and origin (2,), got {classes.shape}, {origin.shape}"
            )
        try:
            return BevMap(
                grid=GridSpec((float(origin[0]), float(origin[1])), res, tuple(classes.shape)),  # type: ignore[arg-type]
                classes=classes,
                lethal=lethal,
                elevation=elevation,
            )
        except ValueError as e:
            raise BevMapError(path, str(e)) from e


def deterministic_npz(arrays: Mapping[str, np.ndarray]) -> bytes:
    """NPZ bytes that depend only on the arrays (np.savez stamps the current time)."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for name in sorted(arrays):
            member = io.BytesIO()
            np.lib.format.write_array(member, np.asarray(arrays[name]), allow_pickle=False)
            info = zipfile.ZipInfo(f"{name}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            info.compress_type = zipfile.ZIP_DEFLATED
            zf.writestr(info, member.getvalue())
    return buf.getvalue()
