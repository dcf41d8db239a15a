"""The simulated camera rig: which cameras ``vstrong synth`` renders and where they sit.

``SimConfig.cameras`` names a preset (``front``: the one camera of a one-camera log;
``ring4``, ``ring6``), a comma list of known camera names (:data:`KNOWN_CAMERAS`) or the
path of a rig YAML file: a list of cameras, each with ``name``, ``x``, ``y``, ``z``
(metres, vehicle frame: x forward, y left, z up from the ground), ``yaw_deg`` (about the
vehicle z axis, 0 forward, +90 left), ``pitch_deg`` (downward) and optionally ``width``,
``height`` and ``hfov_deg`` (default: the config's image size and field of view).
"""

from __future__ import annotations

import os
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import yaml
from numpy.typing import NDArray

from vstrong.geometry import make_se3
from vstrong.logs import VehicleGeometry
from vstrong.logs.format import check_camera_name
from vstrong.sim.biome import names_a_file
from vstrong.sim.render import hood_triangles
from vstrong.utils.config import ConfigFieldError, from_plain
from vstrong.utils.errors import ConfigError

FloatArray = NDArray[np.float64]

DECK_HEIGHT = 1.15
"""Height of the body's top (the deck the bonnet continues), metres."""
GROUND_CLEARANCE = 0.35
"""Height of the body's lower edge, metres."""
MAX_CAMERAS = 12

PRESETS: dict[str, tuple[str, ...]] = {
    "front": ("front",),
    "ring4": ("front", "left", "right", "rear"),
    "ring6": ("front", "front_left", "front_right", "rear_left", "rear_right", "rear"),
}
KNOWN_CAMERAS = (
    "front",
    "left",
    "right",
    "rear",
    "front_left",
    "front_right",
    "rear_left",
    "rear_right",
)


@dataclass(frozen=True)
class CameraMount:
    """One camera of the rig: pose on the vehicle and, optionally, its own image."""

    name: str
    """Lower-case letters, digits and ``_`` (names the log's camera folder)."""
    x: float
    """Ahead of the vehicle-frame origin (the rear axle), metres."""
    y: float
    """Left of the centre line, metres."""
    z: float
    """Above the ground, metres."""
    yaw_deg: float
    """Viewing direction about the vehicle z axis: 0 forward, 90 left, -90 right, 180 back."""
    pitch_deg: float
    """Downward tilt, degrees."""
    width: int | None = None
    """Image width, pixels (default: the config's)."""
    height: int | None = None
    """Image height, pixels (default: the config's)."""
    hfov_deg: float | None = None
    """Horizontal field of view, degrees (default: the config's)."""

    def __post_init__(self) -> None:
        check_camera_name(self.name)
        if not 0.3 <= self.z <= 5.0:
            raise ValueError(f"z must be in 0.3..5 m, got {self.z}")
        if not -30 <= self.pitch_deg <= 80:
            raise ValueError(f"pitch_deg must be in -30..80, got {self.pitch_deg}")
        if not -360 <= self.yaw_deg <= 360:
            raise ValueError(f"yaw_deg must be in -360..360, got {self.yaw_deg}")
        if max(abs(self.x), abs(self.y)) > 20:
            raise ValueError("x and y must be within 20 m of the vehicle origin")
        for side in (self.width, self.height):
            if side is not None and not 16 <= side <= 4096:
                raise ValueError(f"image size must be 16..4096 pixels a side, got {side}")
        if self.hfov_deg is not None and not 10 <= self.hfov_deg <= 150:
            raise ValueError(f"hfov_deg must be in 10..150, got {self.hfov_deg}")


def camera_pose(x: float, y: float, z: float, yaw_deg: float, pitch_deg: float) -> FloatArray:
    """T_vehicle_camera (4, 4) of an OpenCV camera (x right, y down, z forward) at
    (x, y, z), turned by ``yaw_deg`` about the vehicle z axis and pitched down by
    ``pitch_deg``. Quarter turns are exact (no 6e-17 in the matrix)."""
    p = np.radians(pitch_deg)
    c, s = np.cos(p), np.sin(p)
    # Columns: camera x (right), y (down), z (forward) of a forward camera, vehicle frame.
    R = np.array([[0.0, -s, c], [-1.0, 0.0, 0.0], [0.0, -c, -s]])
    quarter = {0: (1.0, 0.0), 90: (0.0, 1.0), 180: (-1.0, 0.0), 270: (0.0, -1.0)}
    key = yaw_deg % 360
    cy, sy = quarter.get(key, (np.cos(np.radians(yaw_deg)), np.sin(np.radians(yaw_deg))))  # type: ignore[call-overload]
    Rz = np.array([[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]])
    # No product for a forward camera: it would turn R's -0.0 entries into 0.0, and the
    # front camera of a rig is to match the one-camera log's bit for bit.
    return make_se3(R if key == 0 else Rz @ R, np.array([x, y, z], dtype=np.float64))


def known_mount(name: str, front: CameraMount, vehicle: VehicleGeometry) -> CameraMount:
    """The mount of a known camera (:data:`KNOWN_CAMERAS`): ``front`` is ``front``; the
    others sit on a roof frame above the body (inset 0.45 m from its sides, 0.6 m from its
    back, so each sees a strip of the body as the front camera sees the bonnet), pitched
    down so the image centre meets the ground 2.5-5 m out."""
    if name == "front":
        return front
    body_front = vehicle.length - vehicle.rear_overhang
    mid = 0.5 * (body_front - vehicle.rear_overhang)
    back = -vehicle.rear_overhang + 0.6
    side = max(0.5 * vehicle.width - 0.45, 0.0)
    table = {
        "left": (mid, side, 1.5, 90.0, 26.0),
        "right": (mid, -side, 1.5, -90.0, 26.0),
        "rear": (back, 0.0, 1.8, 180.0, 22.0),
        "front_left": (body_front - 1.0, side, 1.6, 60.0, 22.0),
        "front_right": (body_front - 1.0, -side, 1.6, -60.0, 22.0),
        "rear_left": (back, side, 1.6, 120.0, 22.0),
        "rear_right": (back, -side, 1.6, -120.0, 22.0),
    }
    if name not in table:
        raise ConfigError(_unknown(name))
    x, y, z, yaw, pitch = table[name]
    return CameraMount(name, x, y, z, yaw, pitch)


def _unknown(name: str) -> str:
    return (
        f"cameras: unknown camera {name!r}; known cameras are {', '.join(KNOWN_CAMERAS)}, "
        f"presets {', '.join(PRESETS)}, or pass the path of a rig .yaml file"
    )


def is_rig_file(spec: str) -> bool:
    """Whether ``cameras`` names a rig YAML file rather than a preset or camera list."""
    return names_a_file(spec)


def load_rig_file(path: str | os.PathLike[str]) -> tuple[CameraMount, ...]:
    """The cameras of a rig YAML file (a list of :class:`CameraMount` fields), strictly:
    an unknown or missing key or a bad value is a one-line error naming the file."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: rig file does not exist")
    try:
        doc = yaml.safe_load(path.read_text(encoding="utf-8"))
    except yaml.YAMLError as e:
        raise ConfigError(f"{path}: not valid YAML: {' '.join(str(e).split())}") from e
    except (OSError, UnicodeDecodeError) as e:
        raise ConfigError(f"{path}: cannot read the rig file: {e}") from e
    if not isinstance(doc, list) or not doc:
        raise ConfigFieldError("", "a rig file is a non-empty list of cameras", str(path))
    mounts = tuple(
        from_plain(CameraMount, entry, source=path, key=f"[{i}]") for i, entry in enumerate(doc)
    )
    return check_rig(mounts, str(path))


def check_rig(mounts: tuple[CameraMount, ...], source: str) -> tuple[CameraMount, ...]:
    """``mounts`` if they form a usable rig: 1..12 cameras with distinct names."""
    if len(mounts) > MAX_CAMERAS:
        raise ConfigError(f"{source}: at most {MAX_CAMERAS} cameras, got {len(mounts)}")
    names = [m.name for m in mounts]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise ConfigError(f"{source}: camera names must be distinct, repeated: {', '.join(dup)}")
    return mounts


def parse_cameras(
    spec: str, front: CameraMount, vehicle: VehicleGeometry
) -> tuple[CameraMount, ...]:
    """The rig of ``SimConfig.cameras``: a preset, a comma list of known names or a rig
    YAML path (see the module docstring); ``front`` is the front camera's mount."""
    spec = spec.strip()
    if is_rig_file(spec):
        return load_rig_file(spec)
    names = PRESETS.get(spec) or tuple(n.strip() for n in spec.split(","))
    if not all(names):
        raise ConfigError(f"cameras: empty camera name in {spec!r}")
    for n in names:
        if n not in KNOWN_CAMERAS:
            raise ConfigError(_unknown(n))
    return check_rig(tuple(known_mount(n, front, vehicle) for n in names), "cameras")


def resolved(mount: CameraMount, width: int, height: int, hfov_deg: float) -> CameraMount:
    """``mount`` with its image size and field of view filled in from the defaults."""
    return replace(
        mount,
        width=width if mount.width is None else mount.width,
        height=height if mount.height is None else mount.height,
        hfov_deg=hfov_deg if mount.hfov_deg is None else mount.hfov_deg,
    )


def body_parts(vehicle: VehicleGeometry, hood_start: float) -> tuple[FloatArray, FloatArray]:
    """The own vehicle's body (vehicle frame), as two triangle sets (T, 3, 3): the bonnet
    of :func:`vstrong.sim.render.hood_triangles` from ``hood_start`` (the front camera's
    x minus 0.1 m) and the rest: the deck behind it (the bonnet's cross-section carried
    to the back of the body) and the walls down to the ground clearance around all of it.
    The bonnet stays a set of its own so a front camera renders it with exactly the bits
    of a one-camera log."""
    rear = -vehicle.rear_overhang
    hood_start = float(np.clip(hood_start, rear + 0.05, vehicle.length - vehicle.rear_overhang))
    nx = max(1, int(np.ceil((hood_start - rear) / 0.5)))
    ny = 10
    B = np.linspace(-1.0, 1.0, ny + 1)
    # The bonnet's cross-section where it starts (A = 0 in hood_triangles).
    half, z = 0.5 * vehicle.width * 0.92, DECK_HEIGHT - 0.10 * np.abs(B) ** 3
    X = np.linspace(rear, hood_start, nx + 1)
    deck = np.stack(np.broadcast_arrays(X[:, None], B[None] * half, z[None]), -1)
    hood = hood_triangles(vehicle, hood_start)
    # The bonnet's outline, from hood_triangles' formulas (its edge at |B| = 1).
    a = np.linspace(0.0, 1.0, 9)
    front = vehicle.length - vehicle.rear_overhang
    h_half = 0.5 * vehicle.width * (0.92 - 0.12 * a**3)
    hx = hood_start + (front - hood_start) * a
    hz_edge = DECK_HEIGHT - 0.17 * a**2 - 0.10
    left = np.concatenate([deck[:, -1], np.stack([hx, h_half, hz_edge], -1)[1:]])
    right = left * np.array([1.0, -1.0, 1.0])
    hz_nose = DECK_HEIGHT - 0.17 - 0.10 * np.abs(B) ** 3
    nose = np.stack([np.full_like(B, front), B * h_half[-1], hz_nose], -1)
    tris = [_grid_triangles(deck)]
    for edge in (left, right, deck[0], nose):
        tris.append(_wall(edge))
    return hood, np.concatenate(tris)


def _grid_triangles(V: FloatArray) -> FloatArray:
    """(2 (I-1) (J-1), 3, 3) triangles of a vertex grid V (I, J, 3)."""
    p00, p01 = V[:-1, :-1], V[:-1, 1:]
    p10, p11 = V[1:, :-1], V[1:, 1:]
    t1 = np.stack([p00, p10, p11], -2).reshape(-1, 3, 3)
    t2 = np.stack([p00, p11, p01], -2).reshape(-1, 3, 3)
    return np.concatenate([t1, t2])


def _wall(edge: FloatArray) -> FloatArray:
    """Triangles of a vertical wall hanging from the polyline ``edge`` (K, 3) down to the
    ground clearance."""
    low = edge.copy()
    low[:, 2] = GROUND_CLEARANCE
    return _grid_triangles(np.stack([edge, low], 1))


def inside_body(mount: CameraMount, vehicle: VehicleGeometry) -> bool:
    """Whether the camera would sit inside the body (it would see nothing else)."""
    front = vehicle.length - vehicle.rear_overhang
    return (
        -vehicle.rear_overhang <= mount.x <= front
        and abs(mount.y) <= 0.5 * vehicle.width
        and mount.z <= DECK_HEIGHT
    )
