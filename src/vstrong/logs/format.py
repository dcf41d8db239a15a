"""The driving-log metadata (``log.yaml``) as typed dataclasses, and the BEV map.

See docs/log-format.md for the on-disk layout and the reasons behind each encoding.
"""

from __future__ import annotations

import io
import zipfile
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import yaml
from numpy.typing import NDArray

from vstrong.geometry import CameraIntrinsics, GridSpec, rigidity_error
from vstrong.logs.errors import BevMapError, FormatVersionError, LogFormatError
from vstrong.utils.atomic import atomic_write_bytes
from vstrong.utils.plain import to_plain

FORMAT_NAME = "vstrong-log"
FORMAT_VERSION = 1
SUPPORTED_VERSIONS = (1,)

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


@dataclass(frozen=True)
class DepthSpec:
    """How depth maps are stored."""

    encoding: Literal["png16", "npy"] = "png16"
    """png16: uint16 PNG, metres = value * scale, 0 unknown. npy: float32 metres, NaN unknown."""
    scale: float = 0.001
    """Metres per unit for png16 (0.001 = millimetres, range 65.5 m)."""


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
class LogMeta:
    """Everything in ``log.yaml``."""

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

    def to_yaml(self) -> str:
        cam = self.camera
        doc: dict[str, Any] = {
            "format": FORMAT_NAME,
            "format_version": self.format_version,
            "name": self.name,
            "camera": {
                "width": cam.width,
                "height": cam.height,
                "fx": float(cam.fx),
                "fy": float(cam.fy),
                "cx": float(cam.cx),
                "cy": float(cam.cy),
                "distortion": [float(c) for c in cam.distortion],
            },
            "T_vehicle_camera": [
                [float(v) for v in row] for row in np.asarray(self.T_vehicle_camera)
            ],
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
            "frames": self.frames,
            "poses": self.poses,
        }
        if self.ego_mask is not None:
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
            raise LogFormatError(path, f"not valid YAML: {e}") from e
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
        f = _Fields(doc, path)
        cam_doc = f.mapping("camera")
        cf = _Fields(cam_doc, path, "camera.")
        try:
            camera = CameraIntrinsics(
                width=cf.integer("width"),
                height=cf.integer("height"),
                fx=cf.number("fx"),
                fy=cf.number("fy"),
                cx=cf.number("cx"),
                cy=cf.number("cy"),
                distortion=tuple(float(c) for c in cf.sequence("distortion", default=[])),
            )
        except (ValueError, TypeError) as e:
            raise LogFormatError(path, f"camera: {e}") from e
        T = f.matrix4("T_vehicle_camera")
        vf = _Fields(f.mapping("vehicle", default={}), path, "vehicle.")
        defaults = VehicleGeometry()
        vehicle = VehicleGeometry(
            **{
                k: vf.number(k, default=getattr(defaults, k))
                for k in ("track_width", "wheelbase", "length", "width", "rear_overhang")
            }
        )
        if not vehicle.track_width > 0:
            raise LogFormatError(
                path, f"vehicle.track_width must be positive, got {vehicle.track_width}"
            )
        df = _Fields(f.mapping("depth", default={}), path, "depth.")
        encoding = df.string("encoding", default="png16")
        if encoding not in ("png16", "npy"):
            raise LogFormatError(path, f"depth.encoding must be png16 or npy, got {encoding!r}")
        depth = DepthSpec(encoding=encoding, scale=df.number("scale", default=0.001))  # type: ignore[arg-type]
        if not depth.scale > 0:
            raise LogFormatError(path, f"depth.scale must be positive, got {depth.scale}")
        classes = []
        for i, entry in enumerate(f.sequence("ontology", default=[])):
            if not isinstance(entry, dict):
                raise LogFormatError(path, f"ontology[{i}] must be a mapping")
            ef = _Fields(entry, path, f"ontology[{i}].")
            color = ef.sequence("color", default=None)
            classes.append(
                OntologyClass(
                    id=ef.integer("id"),
                    name=ef.string("name"),
                    traversability=ef.string("traversability"),  # type: ignore[arg-type]
                    lethal=bool(entry.get("lethal", False)),
                    color=tuple(int(c) for c in color) if color is not None else None,  # type: ignore[arg-type]
                )
            )
        try:
            ontology = Ontology(tuple(classes))
        except ValueError as e:
            raise LogFormatError(path, f"ontology: {e}") from e
        source = doc.get("source", {})
        return LogMeta(
            camera=camera,
            T_vehicle_camera=T,
            ontology=ontology,
            vehicle=vehicle,
            depth=depth,
            name=str(doc.get("name", "")),
            ego_mask=f.string("ego_mask", default=None),
            bev_map=f.string("bev_map", default=None),
            frames=f.string("frames", default="frames.csv"),
            poses=f.string("poses", default="poses.csv"),
            source=source if isinstance(source, dict) else {},
            format_version=int(version),
        )


_MISSING = object()


class _Fields:
    """Typed access to a YAML mapping with errors that name the file and key."""

    def __init__(self, doc: Mapping[str, Any], path: Path, prefix: str = "") -> None:
        self.doc, self.path, self.prefix = doc, path, prefix

    def _get(self, key: str, default: Any) -> Any:
        if key in self.doc and self.doc[key] is not None:
            return self.doc[key]
        if default is _MISSING:
            raise LogFormatError(self.path, f"missing field {self.prefix}{key}")
        return default

    def _bad(self, key: str, want: str, got: Any) -> LogFormatError:
        return LogFormatError(self.path, f"{self.prefix}{key} must be {want}, got {got!r}")

    def number(self, key: str, default: Any = _MISSING) -> float:
        v = self._get(key, default)
        if isinstance(v, bool) or not isinstance(v, int | float) or not np.isfinite(v):
            raise self._bad(key, "a finite number", v)
        return float(v)

    def integer(self, key: str, default: Any = _MISSING) -> int:
        v = self._get(key, default)
        if isinstance(v, bool) or not isinstance(v, int):
            raise self._bad(key, "an integer", v)
        return int(v)

    def string(self, key: str, default: Any = _MISSING) -> Any:
        v = self._get(key, default)
        if v is not None and not isinstance(v, str):
            raise self._bad(key, "a string", v)
        return v

    def mapping(self, key: str, default: Any = _MISSING) -> Mapping[str, Any]:
        v = self._get(key, default)
        if not isinstance(v, dict):
            raise self._bad(key, "a mapping", v)
        return v

    def sequence(self, key: str, default: Any = _MISSING) -> Any:
        v = self._get(key, default)
        if v is not None and not isinstance(v, list):
            raise self._bad(key, "a list", v)
        return v

    def matrix4(self, key: str) -> NDArray[np.float64]:
        v = self._get(key, _MISSING)
        try:
            T = np.asarray(v, dtype=np.float64)
        except (TypeError, ValueError) as e:
            raise self._bad(key, "a 4x4 matrix of numbers", v) from e
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise self._bad(key, "a finite 4x4 matrix", v)
        err = float(rigidity_error(T))
        if err > 1e-5:
            raise LogFormatError(
                self.path, f"{self.prefix}{key} is not a rigid transform (error {err:.2e})"
            )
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
