"""Import a ROS 1 or ROS 2 bag as a vstrong driving log, with the ``rosbags`` package
(no ROS install). ``rosbags`` is optional (``pip install 'vstrong[ros]'``).

Read: ROS 1 ``.bag`` files and ROS 2 bag folders (sqlite3 ``.db3`` or ``.mcap``), through
``rosbags.highlevel.AnyReader``:

- images: ``sensor_msgs/Image`` (rgb8, bgr8, rgba8, bgra8, mono8, mono16, bayer_*8) or
  ``sensor_msgs/CompressedImage`` (JPEG / PNG);
- intrinsics: the first ``sensor_msgs/CameraInfo`` (K, size, ``plumb_bob`` /
  ``rational_polynomial`` distortion: the first five coefficients, the rest must be zero);
- poses: ``odom:TOPIC`` (``nav_msgs/Odometry``: ``T_<header.frame_id>_<child_frame_id>``) or
  ``tf:PARENT:CHILD`` (the chain PARENT -> CHILD through ``/tf`` and ``/tf_static``);
- ``T_vehicle_camera``: the tf chain from the vehicle frame (the odometry child frame or
  CHILD, or ``vehicle_frame``) to the camera frame (the camera_info / image
  ``header.frame_id``, or ``camera_frame``), from ``/tf_static`` (dynamic ``/tf`` links on
  that chain are taken at their first sample, with a warning). The camera frame is taken to be
  the optical frame (REP-103: z forward, x right), as ``camera_info``'s frame is; set
  ``camera_frame_convention="body"`` for an x-forward camera link;
- optional depth: ``sensor_msgs/Image`` 16UC1 (millimetres, REP-118) or 32FC1 (metres), or
  ``CompressedImage`` ``compressedDepth`` PNG; registered to the colour image (same size).

Timestamps are ``header.stamp`` (the bag's receive time where the stamp is zero). Each image
is kept when the pose table brackets it with samples at most ``max_pose_gap`` apart
(poses are interpolated), and, with a depth topic, a depth image lies within
``sync_tolerance``; the rest are dropped and counted in a :class:`RosbagSyncWarning`.
Without a depth topic the depth is unknown (NaN) everywhere.

Damaged bags. An image (or depth) message whose bytes do not deserialise (a write cut
short, a length field past the end) loses its frame only: it is skipped, named in a
:class:`RosbagSyncWarning` (topic, message index, receive time) and counted as an
``undecodable message`` in the summary and ``source.dropped``, as an image without a pose
is. Such a message on the camera_info, odometry or tf topics is refused (a
:class:`RosbagImportError` naming the bag, topic, message index and time): those are not
per frame, and a log without them would be wrong rather than one frame shorter. Damage to
the bag's own framing (a record length past the end of the file) is refused too, naming
the last message read before it.
"""

from __future__ import annotations

import warnings
from collections import deque
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Literal

import cv2
import numpy as np
from numpy.typing import NDArray

from vstrong.geometry import CameraIntrinsics, interpolate_poses, se3_from_quat_trans, se3_inverse
from vstrong.logs.errors import LogError
from vstrong.logs.format import (
    DepthSpec,
    LogMeta,
    Ontology,
    VehicleGeometry,
    check_camera_name,
    rig_camera,
)
from vstrong.logs.imageio import decode_image_bytes
from vstrong.logs.importing import (
    DropCounts,
    ImportWriter,
    check_import_config,
    first_frames,
    nearest_within,
    time_spans,
)
from vstrong.logs.writer import check_output
from vstrong.utils.atomic import output_lock
from vstrong.utils.errors import ConfigError
from vstrong.utils.optional import require

# REP-103: T_body_optical for a camera link with x forward, y left, z up.
_T_BODY_OPTICAL = np.array(
    [[0.0, 0.0, 1.0, 0.0], [-1.0, 0.0, 0.0, 0.0], [0.0, -1.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]]
)


class RosbagImportError(LogError):
    """The bag cannot be imported: unreadable, a topic or tf frame is missing, bad data."""


class RosbagSyncWarning(UserWarning):
    """Some images were dropped because no pose or depth was close enough in time."""


@dataclass(frozen=True)
class RosbagImportConfig:
    """What to read from a bag, and how."""

    bag: Path
    """A ROS 1 ``.bag`` file or a ROS 2 bag folder (or its ``.db3`` / ``.mcap`` file)."""
    image_topic: str | None = None
    """sensor_msgs/Image or sensor_msgs/CompressedImage topic of the camera (one camera;
    with ``cameras`` leave it out)."""
    camera_info_topic: str | None = None
    """sensor_msgs/CameraInfo topic of that camera."""
    pose_source: str = ""
    """``odom:TOPIC`` (nav_msgs/Odometry) or ``tf:PARENT:CHILD`` (tf chain); required."""
    cameras: tuple[str, ...] = ()
    """Several cameras into one rig log (format version 2): each
    ``NAME=IMAGE_TOPIC,INFO_TOPIC[,DEPTH_TOPIC]``. Each camera keeps its own frames (its
    rate, its stamps; frame groups are formed when the log is read), its intrinsics and
    its ``T_vehicle_camera`` from its camera_info's frame; the poses are shared."""
    depth_topic: str | None = None
    """Optional registered depth images (16UC1 mm, 32FC1 m, or compressedDepth)."""
    camera_frame: str | None = None
    """tf frame of the camera; default: camera_info's (or the image's) header.frame_id."""
    camera_frame_convention: Literal["optical", "body"] = "optical"
    """optical: the camera frame is z forward, x right (ROS optical frame); body: x forward."""
    vehicle_frame: str | None = None
    """tf frame used as the log's vehicle frame (ideally on the ground, e.g. base_footprint);
    default: the pose's child frame. Poses are moved to it through /tf_static."""
    sync_tolerance: float = 0.05
    """Largest image-to-depth time difference (s)."""
    max_pose_gap: float = 0.5
    """Drop images whose bracketing pose samples are farther apart than this (s)."""
    max_frames: int | None = None
    """Import at most this many frames (the first ones)."""
    depth_scale_16u: float = 0.001
    """Metres per unit of 16UC1 depth (REP-118: millimetres)."""
    image_format: Literal["png", "jpg"] = "png"
    """How the log stores images."""
    depth: DepthSpec = field(default_factory=lambda: DepthSpec(encoding="png16", scale=0.001))
    """Depth encoding of the log."""
    vehicle: VehicleGeometry = field(default_factory=VehicleGeometry)
    """Vehicle geometry written to log.yaml."""
    ontology: Ontology = field(default_factory=Ontology)
    """Bags carry no labels; an ontology only documents later labels."""
    overwrite: bool = False
    """Replace an existing log at the output path."""


# -- pose source -------------------------------------------------------------------------


@dataclass(frozen=True)
class PoseSource:
    """A parsed ``--pose-source``."""

    kind: Literal["odom", "tf"]
    topic: str = ""
    parent: str = ""
    child: str = ""

    @staticmethod
    def parse(text: str) -> PoseSource:
        kind, _, rest = text.partition(":")
        if kind == "odom" and rest:
            return PoseSource("odom", topic=rest)
        if kind == "tf":
            parent, _, child = rest.partition(":")
            if parent and child:
                return PoseSource("tf", parent=_frame(parent), child=_frame(child))
        raise ValueError(f"pose source must be odom:TOPIC or tf:PARENT:CHILD, got {text!r}")


def _frame(name: str) -> str:
    # ROS 1 frame ids may carry a leading slash; tf2 ignores it.
    return name.strip().lstrip("/")


def _stamp(msg: Any, fallback_ns: int) -> float:
    st = msg.header.stamp
    t = float(st.sec) + float(st.nanosec) * 1e-9
    return t if t > 0 else fallback_ns * 1e-9


def _rigid(q: Any, p: Any, bag: Path, where: str) -> NDArray[np.float64]:
    """T from a geometry_msgs quaternion and point / vector; a zero or non-finite one is
    an error naming the message, not a traceback from the maths."""
    quat = np.array([q.w, q.x, q.y, q.z], dtype=np.float64)
    trans = np.array([p.x, p.y, p.z], dtype=np.float64)
    if not (np.isfinite(quat).all() and np.isfinite(trans).all()):
        raise RosbagImportError(
            bag,
            f"{where}: non-finite pose (quaternion w, x, y, z = {quat.tolist()}, "
            f"translation {trans.tolist()})",
        )
    if not np.linalg.norm(quat) > 1e-9:
        raise RosbagImportError(
            bag, f"{where}: orientation quaternion is (0, 0, 0, 0), which is no rotation"
        )
    return se3_from_quat_trans(quat, trans)


def _transform(tr: Any, bag: Path, where: str) -> NDArray[np.float64]:
    return _rigid(tr.rotation, tr.translation, bag, where)


def _pose(pose: Any, bag: Path, where: str) -> NDArray[np.float64]:
    return _rigid(pose.orientation, pose.position, bag, where)


# -- tf tree -----------------------------------------------------------------------------


@dataclass
class TfTree:
    """Static transforms and dynamic transform time series, keyed (parent, child)."""

    static: dict[tuple[str, str], NDArray[np.float64]] = field(default_factory=dict)
    dynamic: dict[tuple[str, str], list[tuple[float, NDArray[np.float64]]]] = field(
        default_factory=dict
    )

    def add(self, msg: Any, fallback_ns: int, is_static: bool, bag: Path, where: str) -> None:
        for ts in msg.transforms:
            key = (_frame(ts.header.frame_id), _frame(ts.child_frame_id))
            T = _transform(ts.transform, bag, f"{where}, transform {key[0]} -> {key[1]}")
            if is_static:
                self.static[key] = T
            else:
                self.dynamic.setdefault(key, []).append((_stamp(ts, fallback_ns), T))

    def frames(self) -> list[str]:
        return sorted({f for key in (*self.static, *self.dynamic) for f in key})

    def path(self, a: str, b: str) -> list[tuple[str, str, bool]] | None:
        """Edges (parent, child, forward) from frame a to frame b, or None."""
        edges: dict[str, list[tuple[str, tuple[str, str], bool]]] = {}
        for p, c in (*self.static, *self.dynamic):
            edges.setdefault(p, []).append((c, (p, c), True))
            edges.setdefault(c, []).append((p, (p, c), False))
        prev: dict[str, tuple[str, tuple[str, str], bool] | None] = {a: None}
        todo = deque([a])
        while todo:
            f = todo.popleft()
            if f == b:
                out = []
                while prev[f] is not None:
                    g, key, fwd = prev[f]  # type: ignore[misc]
                    out.append((*key, fwd))
                    f = g
                return out[::-1]
            for g, key, fwd in edges.get(f, []):
                if g not in prev:
                    prev[g] = (f, key, fwd)
                    todo.append(g)
        return None

    def _series(self, key: tuple[str, str]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        items = sorted(self.dynamic[key], key=lambda s: s[0])
        t = np.array([s[0] for s in items])
        T = np.stack([s[1] for s in items])
        keep = np.append(np.diff(t) > 0, True)  # duplicate stamps: keep the last
        return t[keep], T[keep]

    def static_chain(self, a: str, b: str, where: Path) -> tuple[NDArray[np.float64], list[str]]:
        """``T_a_b`` through the tree; dynamic links at their first sample (named in the
        second return value)."""
        edges = self.path(a, b)
        if edges is None:
            raise RosbagImportError(
                where,
                f"no tf chain from {a!r} to {b!r}; frames in /tf and "
                f"/tf_static: {', '.join(self.frames()) or 'none'}",
            )
        T = np.eye(4)
        dynamic_links = []
        for p, c, fwd in edges:
            if (p, c) in self.static:
                E = self.static[(p, c)]
            else:
                E = self._series((p, c))[1][0]
                dynamic_links.append(f"{p}->{c}")
            T = T @ (E if fwd else se3_inverse(E))
        return T, dynamic_links

    def dynamic_chain(
        self, a: str, b: str, where: Path
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Time series of ``T_a_b``: at the samples of the chain's busiest dynamic link, within
        the time range all dynamic links cover; the other links are interpolated."""
        edges = self.path(a, b)
        if edges is None:
            raise RosbagImportError(
                where,
                f"no tf chain from {a!r} to {b!r}; frames in /tf and "
                f"/tf_static: {', '.join(self.frames()) or 'none'}",
            )
        series = {(p, c): self._series((p, c)) for p, c, _ in edges if (p, c) not in self.static}
        if not series:
            raise RosbagImportError(where, f"the tf chain {a!r} -> {b!r} is static: no motion")
        busiest = max(series, key=lambda k: len(series[k][0]))
        t = series[busiest][0]
        lo = max(s[0][0] for s in series.values())
        hi = min(s[0][-1] for s in series.values())
        t = t[(t >= lo) & (t <= hi)]
        if t.size == 0:
            raise RosbagImportError(
                where, f"the dynamic links of {a!r} -> {b!r} never overlap in time"
            )
        T = np.broadcast_to(np.eye(4), (t.size, 4, 4)).copy()
        for p, c, fwd in edges:
            if (p, c) in self.static:
                E = np.broadcast_to(self.static[(p, c)], (t.size, 4, 4))
            else:
                st, sT = series[(p, c)]
                # The busiest link is sampled at its own times; the others interpolated.
                E = (
                    sT[np.searchsorted(st, t)]
                    if (p, c) == busiest
                    else interpolate_poses(st, sT, t)
                )
            T = T @ (E if fwd else se3_inverse(E))
        return t, T


# -- message decoding --------------------------------------------------------------------


# ROS Bayer names -> OpenCV codes. OpenCV names a pattern by the second row's first two
# pixels, so ROS rggb is OpenCV's BayerBG (the mapping cv_bridge uses).
_BAYER = {
    "bayer_rggb8": cv2.COLOR_BayerBG2RGB,
    "bayer_bggr8": cv2.COLOR_BayerRG2RGB,
    "bayer_gbrg8": cv2.COLOR_BayerGR2RGB,
    "bayer_grbg8": cv2.COLOR_BayerGB2RGB,
}
_RGB_ENCODINGS = ("rgb8", "bgr8", "rgba8", "bgra8", "mono8", "mono16", "8uc1", "8uc3", *_BAYER)


def decode_image(msg: Any, msgtype: str, where: str) -> NDArray[np.uint8]:
    """(H, W, 3) uint8 RGB from a sensor_msgs Image or CompressedImage."""
    if msgtype.endswith("CompressedImage"):
        try:
            bgr = decode_image_bytes(bytes(msg.data), cv2.IMREAD_COLOR, where)
        except LogError as e:
            raise ValueError(
                f"{where}: cannot decode compressed image (format {msg.format!r}): {e.detail}"
            ) from None
        return np.ascontiguousarray(bgr[..., ::-1])
    enc = msg.encoding.lower()
    if enc not in _RGB_ENCODINGS:
        raise ValueError(
            f"{where}: image encoding {msg.encoding!r} is not supported "
            f"(supported: {', '.join(_RGB_ENCODINGS)})"
        )
    if enc in _BAYER:
        return cv2.cvtColor(_raw_array(msg, ("u1", 1))[..., 0], _BAYER[enc])
    arr = _raw_array(
        msg,
        {"mono16": (">u2" if msg.is_bigendian else "<u2", 1)}.get(
            enc, ("u1", {"rgb8": 3, "bgr8": 3, "8uc3": 3, "rgba8": 4, "bgra8": 4}.get(enc, 1))
        ),
    )
    if enc == "mono16":
        arr = (arr >> 8).astype(np.uint8)
    if arr.shape[2] == 1:
        arr = np.repeat(arr, 3, axis=2)
    if enc in ("bgr8", "bgra8", "8uc3"):
        arr = arr[..., 2::-1]
    return np.ascontiguousarray(arr[..., :3])


def decode_depth(msg: Any, msgtype: str, scale_16u: float, where: str) -> NDArray[np.float32]:
    """(H, W) float32 metres (NaN unknown) from a depth Image (16UC1 / 32FC1) or a
    compressedDepth CompressedImage."""
    if msgtype.endswith("CompressedImage"):
        raw = bytes(msg.data)
        fmt = msg.format.lower()
        if "compresseddepth" in fmt:
            if "16uc1" not in fmt and "mono16" not in fmt:
                raise ValueError(
                    f"{where}: only 16UC1 compressedDepth is supported, got {msg.format!r}"
                )
            raw = raw[12:]  # compressedDepth prefixes a 12-byte config header
        try:
            img = decode_image_bytes(raw, cv2.IMREAD_UNCHANGED, where)
        except LogError as e:
            raise ValueError(f"{where}: cannot decode compressed depth: {e.detail}") from None
        if img.ndim != 2 or img.dtype != np.uint16:
            raise ValueError(f"{where}: compressed depth is not a 16-bit single-channel PNG")
        d = img.astype(np.float32) * np.float32(scale_16u)
    else:
        enc = msg.encoding.upper()
        if enc in ("16UC1", "MONO16"):
            d = _raw_array(msg, (">u2" if msg.is_bigendian else "<u2", 1))[..., 0]
            d = d.astype(np.float32) * np.float32(scale_16u)
        elif enc == "32FC1":
            d = _raw_array(msg, (">f4" if msg.is_bigendian else "<f4", 1))[..., 0]
            d = d.astype(np.float32)
        else:
            raise ValueError(f"{where}: depth encoding {msg.encoding!r} is not 16UC1 or 32FC1")
    d = np.array(d, dtype=np.float32)
    d[~np.isfinite(d) | (d <= 0)] = np.nan
    return d


def _raw_array(msg: Any, dtype_channels: tuple[str, int]) -> np.ndarray:
    dtype, ch = np.dtype(dtype_channels[0]), dtype_channels[1]
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    data = np.frombuffer(bytes(msg.data), np.uint8)
    row = w * ch * dtype.itemsize
    if step < row or data.size < step * h:
        raise ValueError(f"image data too short: {data.size} bytes for {w}x{h}, step {step}")
    # Rows may be padded to `step` bytes.
    rows = data[: step * h].reshape(h, step)[:, :row]
    return np.ascontiguousarray(rows).view(dtype).reshape(h, w, ch)


def camera_from_info(msg: Any, where: str) -> CameraIntrinsics:
    """Intrinsics from a sensor_msgs/CameraInfo (ROS 1 ``K``/``D`` or ROS 2 ``k``/``d``)."""
    K = np.asarray(msg.k if hasattr(msg, "k") else msg.K, dtype=np.float64)
    D = [float(v) for v in (msg.d if hasattr(msg, "d") else msg.D)]
    model = (msg.distortion_model or "plumb_bob").lower()
    if model not in ("plumb_bob", "rational_polynomial", ""):
        if any(D):
            raise ValueError(
                f"{where}: distortion model {msg.distortion_model!r} is not supported "
                "(plumb_bob / rational_polynomial)"
            )
        D = []
    if any(D[5:]):
        raise ValueError(
            f"{where}: rational_polynomial coefficients k4..k6 {D[5:]} are not "
            "supported (only k1 k2 p1 p2 k3)"
        )
    D = (D + [0.0] * 5)[:5] if any(D) else []
    K = K.reshape(3, 3)
    return CameraIntrinsics(
        int(msg.width),
        int(msg.height),
        float(K[0, 0]),
        float(K[1, 1]),
        float(K[0, 2]),
        float(K[1, 2]),
        tuple(D),
    )


# -- the importer ------------------------------------------------------------------------


def _bag_paths(bag: Path) -> list[Path]:
    bag = Path(bag)
    if not bag.exists():
        raise RosbagImportError(bag, "bag does not exist")
    ros2_file = bag.is_file() and bag.suffix in (".db3", ".mcap")
    if ros2_file and (bag.parent / "metadata.yaml").is_file():
        return [bag.parent]  # a ROS 2 bag is its folder
    return [bag]


def _topics_summary(reader: Any) -> str:
    rows = sorted((c.topic, c.msgtype, c.msgcount) for c in reader.connections)
    return "; ".join(f"{t} ({ty}, {n} msgs)" for t, ty, n in rows) or "none"


def import_rosbag(config: RosbagImportConfig, out: Path, progress: bool = True) -> Path:
    """Import a bag as a vstrong log at ``out``; returns ``out``.

    Raises:
        RosbagImportError: unreadable bag, a missing topic (the message lists the topics the
            bag has, with their types), no tf chain, no camera_info, bad image data, a zero
            or non-finite pose (naming the topic, message number and stamp).
        OutputExistsError (a FileExistsError): ``out`` exists and ``overwrite`` is off, or
            it is not a vstrong log. OutputBusyError: another writer holds ``out``.
    """
    require("rosbags", "ROS bag import")
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    check_import_config(config)
    bag = Path(config.bag)
    _check_topics(config, bag)
    try:
        src = PoseSource.parse(config.pose_source)
    except ValueError as e:
        raise RosbagImportError(bag, str(e)) from None
    try:
        reader = AnyReader(_bag_paths(bag), default_typestore=get_typestore(Stores.LATEST))
        reader.open()
    except RosbagImportError:
        raise
    except Exception as e:  # rosbags raises several unrelated types for unreadable bags
        raise RosbagImportError(bag, f"cannot open bag: {e}") from e
    try:
        check_output(out, config.overwrite)
        # Held for the whole import, so a second import into the same folder stops now
        # rather than after reading the bag.
        with output_lock(out):
            if config.cameras:
                return _import_rig(reader, config, src, bag, Path(out), progress)
            return _import(reader, config, src, bag, Path(out), progress)
    finally:
        reader.close()


# What each stream is called in messages, and the ``vstrong import rosbag`` flag naming it.
_FLAGS = {
    "image": "--image-topic",
    "camera_info": "--camera-info-topic",
    "depth": "--depth-topic",
    "odometry": "--pose-source",
}


def _connections(
    reader: Any, topic: str, bag: Path, what: str, types: Sequence[str], flag: str
) -> list[Any]:
    conns = [c for c in reader.connections if c.topic == topic]
    if not conns:
        raise RosbagImportError(
            bag,
            f"{what} topic {topic!r} ({flag}) is not in the bag; topics: {_topics_summary(reader)}",
        )
    bad = [c.msgtype for c in conns if not any(c.msgtype.endswith(t) for t in types)]
    if bad:
        raise RosbagImportError(
            bag,
            f"{what} topic {topic!r} ({flag}) has type {bad[0]}, expected {' or '.join(types)}",
        )
    return conns


@dataclass
class _Topics:
    """The bag's connections of each stream the import reads."""

    images: list[Any]
    info: list[Any]
    depth: list[Any]
    odom: list[Any]
    tf: list[Any]
    static: list[Any]


def _find_topics(reader: Any, config: RosbagImportConfig, src: PoseSource, bag: Path) -> _Topics:
    """Every topic the import needs, with the expected types, or an error listing the bag's."""
    image_types = ("sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage")

    def find(topic: str, what: str, types: Sequence[str]) -> list[Any]:
        # A rig's camera topics come from --cameras, not the one-camera flags.
        flag = "--cameras" if config.cameras and what != "odometry" else _FLAGS[what]
        return _connections(reader, topic, bag, what, types, flag)

    topics = _Topics(
        images=find(str(config.image_topic), "image", image_types),
        info=find(str(config.camera_info_topic), "camera_info", ("sensor_msgs/msg/CameraInfo",)),
        depth=[] if config.depth_topic is None else find(config.depth_topic, "depth", image_types),
        odom=(
            [] if src.kind != "odom" else find(src.topic, "odometry", ("nav_msgs/msg/Odometry",))
        ),
        tf=[c for c in reader.connections if c.topic in ("/tf", "tf")],
        static=[c for c in reader.connections if c.topic in ("/tf_static", "tf_static")],
    )
    if src.kind == "tf" and not topics.tf:
        raise RosbagImportError(
            bag,
            f"pose source {config.pose_source!r} needs /tf, which is "
            f"not in the bag; topics: {_topics_summary(reader)}",
        )
    return topics


@dataclass
class _Scan:
    """Everything but pixels, from the first pass over the bag."""

    tree: TfTree = field(default_factory=TfTree)
    info: Any = None
    odom: list[tuple[float, NDArray[np.float64]]] = field(default_factory=list)
    odom_frames: tuple[str, str] | None = None
    image_times: list[float] = field(default_factory=list)
    image_frame: str = ""
    depth_times: list[float] = field(default_factory=list)
    broken_images: set[int] = field(default_factory=set)
    """Positions (in bag order) of image messages that do not deserialise."""
    broken: list[str] = field(default_factory=list)
    """``"TOPIC message N (received at T s): WHY"`` of each skipped image / depth message."""


# What a deserialiser raises for bytes that are not a message of the connection's type (a
# write cut short, a length field past the end): rosbags' own error, and the Python errors
# its generated code can let through.
_SERDE_ERRORS: tuple[type[BaseException], ...] = (
    ValueError,
    IndexError,
    KeyError,
    OverflowError,
    MemoryError,
    UnicodeDecodeError,
)


def _serde_errors() -> tuple[type[BaseException], ...]:
    from rosbags.highlevel import AnyReaderError
    from rosbags.serde import SerdeError

    return (AnyReaderError, SerdeError, *_SERDE_ERRORS)


def _messages(reader: Any, conns: list[Any], bag: Path) -> Iterator[tuple[Any, int, bytes]]:
    """``reader.messages`` of ``conns``; damage to the bag's container (a chunk or record
    that does not parse) is a :class:`RosbagImportError` naming the bag."""
    from rosbags.highlevel import AnyReaderError
    from rosbags.rosbag1 import ReaderError as Ros1ReaderError
    from rosbags.rosbag2 import ReaderError as Ros2ReaderError

    damaged = (AnyReaderError, Ros1ReaderError, Ros2ReaderError, *_SERDE_ERRORS, OSError)
    it = reader.messages(connections=conns)
    after = "at its first message"
    while True:
        try:
            item = next(it)
        except StopIteration:
            return
        except damaged as e:
            # The broken record's topic is unknown (its header is what broke): name the last
            # message read, so the damage can be found.
            raise RosbagImportError(
                bag, f"cannot read the bag {after}: {' '.join(str(e).split())}"
            ) from None
        after = f"after {item[0].topic} message received at {item[1] * 1e-9:.3f} s"
        yield item


def _scan_bag(reader: Any, topics: _Topics, bag: Path) -> _Scan:
    """Pass 1: camera_info, poses, tf, and the image / depth times (no pixels decoded)."""
    scan = _Scan()
    img_ids = {c.id for c in topics.images}
    depth_ids = {c.id for c in topics.depth}
    info_ids = {c.id for c in topics.info}
    odom_ids = {c.id for c in topics.odom}
    static_ids = {c.id for c in topics.static}
    conns = [
        *topics.info,
        *topics.odom,
        *topics.tf,
        *topics.static,
        *topics.images,
        *topics.depth,
    ]
    seen: dict[str, int] = {}  # messages read per topic, to name a bad one
    errors = _serde_errors()
    for conn, t_ns, raw in _messages(reader, conns, bag):
        n_msg = seen.get(conn.topic, 0)
        seen[conn.topic] = n_msg + 1
        try:
            msg = reader.deserialize(raw, conn.msgtype)
        except errors as e:
            where = f"{conn.topic} message {n_msg} (received at {t_ns * 1e-9:.3f} s)"
            why = " ".join(str(e).split()) or type(e).__name__
            if conn.id not in img_ids and conn.id not in depth_ids:
                # Calibration, poses and tf are not per frame: without them the log would
                # be wrong, not one frame shorter.
                raise RosbagImportError(
                    bag, f"{where}: not a valid {conn.msgtype} message ({why})"
                ) from None
            # A damaged image (or depth) message loses that frame only: skipped and
            # counted, as an image without a pose is, rather than the whole bag refused.
            scan.broken.append(f"{where}: {why}")
            if conn.id in img_ids:
                scan.broken_images.add(len(scan.image_times))
                scan.image_times.append(t_ns * 1e-9)
            else:
                # Never the nearest depth of any image.
                scan.depth_times.append(np.inf)
            continue
        if conn.id in img_ids:
            scan.image_times.append(_stamp(msg, t_ns))
            scan.image_frame = scan.image_frame or _frame(msg.header.frame_id)
        elif conn.id in depth_ids:
            scan.depth_times.append(_stamp(msg, t_ns))
        elif conn.id in info_ids:
            scan.info = scan.info or msg
        elif conn.id in odom_ids:
            t = _stamp(msg, t_ns)
            where = f"odometry topic {conn.topic} message {n_msg} (stamp {t:.3f} s)"
            scan.odom.append((t, _pose(msg.pose.pose, bag, where)))
            scan.odom_frames = scan.odom_frames or (
                _frame(msg.header.frame_id),
                _frame(msg.child_frame_id),
            )
        else:
            where = f"{conn.topic} message {n_msg} (received at {t_ns * 1e-9:.3f} s)"
            scan.tree.add(msg, t_ns, conn.id in static_ids, bag, where)
    return scan


@dataclass
class _Poses:
    """The pose table in the vehicle frame, and the frames it was made from."""

    t: NDArray[np.float64]
    T: NDArray[np.float64]
    world: str
    vehicle: str


def _vehicle_poses(scan: _Scan, src: PoseSource, config: RosbagImportConfig, bag: Path) -> _Poses:
    """Poses in the pose source's child frame, then moved to the vehicle frame."""
    if src.kind == "odom":
        if not scan.odom:
            raise RosbagImportError(bag, f"odometry topic {src.topic!r} has no messages")
        odom = sorted(scan.odom, key=lambda s: s[0])
        pose_t = np.array([s[0] for s in odom])
        pose_T = np.stack([s[1] for s in odom])
        keep = np.append(np.diff(pose_t) > 0, True)
        pose_t, pose_T = pose_t[keep], pose_T[keep]
        world, child = scan.odom_frames or ("odom", "base_link")
    else:
        pose_t, pose_T = scan.tree.dynamic_chain(src.parent, src.child, bag)
        world, child = src.parent, src.child
    vehicle = _frame(config.vehicle_frame) if config.vehicle_frame else child
    if vehicle != child:
        T_child_vehicle, _ = scan.tree.static_chain(child, vehicle, bag)
        pose_T = pose_T @ T_child_vehicle
    return _Poses(pose_t, pose_T, world, vehicle)


def _camera_extrinsics(
    scan: _Scan, vehicle: str, config: RosbagImportConfig, bag: Path
) -> tuple[NDArray[np.float64], str]:
    """``T_vehicle_camera`` (the optical frame) and the camera's tf frame."""
    camera_frame = _frame(config.camera_frame or scan.info.header.frame_id or scan.image_frame)
    if not camera_frame:
        raise RosbagImportError(
            bag,
            "camera frame unknown: camera_info and images have no "
            "header.frame_id; set camera_frame",
        )
    T_vehicle_camera, dyn = scan.tree.static_chain(vehicle, camera_frame, bag)
    if dyn:
        # Level 4: the caller of import_rosbag (through _import and import_rosbag).
        warnings.warn(
            f"T_vehicle_camera uses dynamic tf links at their first sample: {', '.join(dyn)}",
            RosbagSyncWarning,
            stacklevel=4,
        )
    if config.camera_frame_convention == "body":
        T_vehicle_camera = T_vehicle_camera @ _T_BODY_OPTICAL
    return T_vehicle_camera, camera_frame


@dataclass
class _Sync:
    """Which images are kept (positions in bag order, in time order) and their depth."""

    img_t: NDArray[np.float64]
    keep: list[int]
    depth_for: dict[int, int]
    dropped: DropCounts


def _synchronise(
    scan: _Scan, pose_t: NDArray[np.float64], config: RosbagImportConfig, with_depth: bool
) -> _Sync:
    """Keep each image the pose table brackets with samples at most ``max_pose_gap`` apart
    and, with a depth topic, that has a depth image within ``sync_tolerance``."""
    img_t = np.array(scan.image_times)
    dt = np.array(scan.depth_times)
    dropped = DropCounts.of(
        "undecodable message",
        "outside the pose times",
        "pose gap too long",
        "no depth within tolerance",
        "duplicate timestamp",
    )
    keep: list[int] = []
    depth_for: dict[int, int] = {}
    last = -np.inf
    for i in np.argsort(img_t, kind="stable"):
        t = img_t[i]
        if int(i) in scan.broken_images:
            dropped.drop("undecodable message")
            continue
        if not pose_t[0] <= t <= pose_t[-1]:
            dropped.drop("outside the pose times")
            continue
        j = int(np.searchsorted(pose_t, t))
        gap = 0.0 if pose_t[min(j, len(pose_t) - 1)] == t else pose_t[j] - pose_t[j - 1]
        if gap > config.max_pose_gap:
            dropped.drop("pose gap too long")
            continue
        if with_depth:
            k = nearest_within(dt, t, config.sync_tolerance)
            if k is None:
                dropped.drop("no depth within tolerance")
                continue
            depth_for[int(i)] = k
        if not t > last:
            dropped.drop("duplicate timestamp")
            continue
        last = t
        keep.append(int(i))
    return _Sync(img_t, first_frames(keep, config.max_frames), depth_for, dropped)


def _meta(
    config: RosbagImportConfig,
    bag: Path,
    camera: CameraIntrinsics,
    T_vehicle_camera: NDArray[np.float64],
    poses: _Poses,
    camera_frame: str,
    dropped: DropCounts,
) -> LogMeta:
    return LogMeta(
        camera=camera,
        T_vehicle_camera=T_vehicle_camera,
        ontology=config.ontology,
        vehicle=config.vehicle,
        depth=config.depth,
        name=bag.stem,
        source={
            "importer": "vstrong.logs.rosbag",
            "bag": str(bag.resolve()),
            "image_topic": config.image_topic,
            "camera_info_topic": config.camera_info_topic,
            "pose_source": config.pose_source,
            "depth_topic": config.depth_topic,
            "world_frame": poses.world,
            "vehicle_frame": poses.vehicle,
            "camera_frame": camera_frame,
            "dropped": dropped.counts,
        },
    )


def _scan_camera(
    reader: Any, config: RosbagImportConfig, src: PoseSource, bag: Path
) -> tuple[_Topics, _Scan, CameraIntrinsics]:
    """Pass 1 for one camera (its image / camera_info / depth topics, the poses and tf)."""
    topics = _find_topics(reader, config, src, bag)
    scan = _scan_bag(reader, topics, bag)
    if not scan.image_times:
        raise RosbagImportError(bag, f"image topic {config.image_topic!r} has no messages")
    if scan.info is None:
        raise RosbagImportError(
            bag, f"camera_info topic {config.camera_info_topic!r} has no messages"
        )
    try:
        camera = camera_from_info(scan.info, str(config.camera_info_topic))
    except ValueError as e:
        raise RosbagImportError(bag, str(e)) from None
    return topics, scan, camera


def _warn_sync(scan: _Scan, sync: _Sync, poses: _Poses, bag: Path, what: str) -> None:
    """Warn about skipped messages and dropped images (at the caller of import_rosbag)."""
    if scan.broken:
        more = f" (and {len(scan.broken) - 1} more)" if len(scan.broken) > 1 else ""
        warnings.warn(
            f"{what}: skipped {len(scan.broken)} undecodable message"
            f"{'s' if len(scan.broken) > 1 else ''}: {scan.broken[0]}{more}",
            RosbagSyncWarning,
            stacklevel=4,
        )
    depth_t = np.array(scan.depth_times)
    sync.dropped.warn(
        what,
        len(sync.img_t),
        RosbagSyncWarning,
        "; "
        + time_spans(
            images=sync.img_t, poses=poses.t[[0, -1]], depth=depth_t[np.isfinite(depth_t)]
        ),
        stacklevel=4,
    )
    if not sync.keep:
        raise RosbagImportError(bag, f"no image could be synchronised ({sync.dropped.counts})")


def _import(
    reader: Any, config: RosbagImportConfig, src: PoseSource, bag: Path, out: Path, progress: bool
) -> Path:
    topics, scan, camera = _scan_camera(reader, config, src, bag)
    poses = _vehicle_poses(scan, src, config, bag)
    T_vehicle_camera, camera_frame = _camera_extrinsics(scan, poses.vehicle, config, bag)
    sync = _synchronise(scan, poses.t, config, bool(topics.depth))
    _warn_sync(scan, sync, poses, bag, bag.name)
    meta = _meta(config, bag, camera, T_vehicle_camera, poses, camera_frame, sync.dropped)
    with ImportWriter.of(
        config, out, meta, total=len(sync.keep), desc=f"rosbag {bag.name}", progress=progress
    ) as w:
        for t, rgb, depth in _decoded_frames(reader, topics, sync, camera, config, bag):
            w.add_frame(t, rgb, depth)
        w.set_poses(poses.t, poses.T)
    why = f"{sync.dropped.detail()}; " if sync.dropped.total else ""
    w.report(
        sync.dropped.total,
        f"{why}vehicle frame {poses.vehicle!r}, camera frame {camera_frame!r}",
    )
    return out


def _decode(
    reader: Any,
    conn: Any,
    raw: bytes,
    is_image: bool,
    where: str,
    camera: CameraIntrinsics,
    config: RosbagImportConfig,
    bag: Path,
) -> NDArray[Any]:
    """An image message as (H, W, 3) uint8 RGB or a depth message as (H, W) float32
    metres, checked against the camera's size."""
    msg = reader.deserialize(raw, conn.msgtype)
    size = (camera.height, camera.width)
    try:
        if is_image:
            rgb = decode_image(msg, conn.msgtype, where)
            if rgb.shape[:2] != size:
                raise ValueError(
                    f"{where}: image is {rgb.shape[1]}x{rgb.shape[0]} but camera_info "
                    f"says {camera.width}x{camera.height}"
                )
            return rgb
        d = decode_depth(msg, conn.msgtype, config.depth_scale_16u, where)
    except ValueError as e:
        raise RosbagImportError(bag, str(e)) from None
    if d.shape != size:
        raise RosbagImportError(
            bag,
            f"{where}: depth is {d.shape[1]}x{d.shape[0]}, the camera "
            f"{camera.width}x{camera.height}: depth must be registered to the "
            "colour image",
        )
    return d


def _decoded_frames(
    reader: Any,
    topics: _Topics,
    sync: _Sync,
    camera: CameraIntrinsics,
    config: RosbagImportConfig,
    bag: Path,
) -> Iterator[tuple[float, NDArray[np.uint8], NDArray[np.float32]]]:
    """Pass 2: (time, RGB, depth) of the kept images in time order, decoding only their
    pixels (and their depth) and holding each only until its frame is complete."""
    keep, depth_for = sync.keep, sync.depth_for
    wanted = {i: n for n, i in enumerate(keep)}
    wanted_depth = {depth_for[i] for i in keep if i in depth_for}
    last_use = {depth_for[i]: n for n, i in enumerate(keep) if i in depth_for}
    img_ids = {c.id for c in topics.images}
    images: dict[int, NDArray[np.uint8]] = {}
    depths: dict[int, NDArray[np.float32]] = {}
    n_img = n_depth = 0
    next_out = 0
    for conn, t_ns, raw in _messages(reader, [*topics.images, *topics.depth], bag):
        where = f"{conn.topic} message at {t_ns * 1e-9:.3f} s"
        if conn.id in img_ids:
            i, n_img = n_img, n_img + 1
            if i in wanted:
                images[wanted[i]] = _decode(reader, conn, raw, True, where, camera, config, bag)
        else:
            k, n_depth = n_depth, n_depth + 1
            if k in wanted_depth:
                depths[k] = _decode(reader, conn, raw, False, where, camera, config, bag)
        # Every frame whose pixels (and depth) have arrived, in time order.
        while next_out in images:
            i = keep[next_out]
            if i in depth_for and depth_for[i] not in depths:
                break
            depth = (
                depths[depth_for[i]]
                if i in depth_for
                else np.full((camera.height, camera.width), np.nan, np.float32)
            )
            yield float(sync.img_t[i]), images.pop(next_out), depth
            # Free the depth image once its last frame is written.
            if i in depth_for and last_use[depth_for[i]] == next_out:
                del depths[depth_for[i]]
            next_out += 1
        if next_out == len(keep):
            break
    if next_out != len(keep):
        raise RosbagImportError(
            bag, f"only {next_out} of {len(keep)} selected images could be read back"
        )


def topics(bag: Path) -> list[Mapping[str, Any]]:
    """The topics of a bag: ``[{topic, type, count}]`` (for a quick look before importing)."""
    require("rosbags", "ROS bag import")
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    with AnyReader(_bag_paths(bag), default_typestore=get_typestore(Stores.LATEST)) as r:
        return [
            {"topic": c.topic, "type": c.msgtype, "count": c.msgcount}
            for c in sorted(r.connections, key=lambda c: c.topic)
        ]


# -- several cameras (a rig log) ---------------------------------------------------------


def parse_camera_specs(specs: Sequence[str]) -> list[tuple[str, str, str, str | None]]:
    """``NAME=IMAGE_TOPIC,INFO_TOPIC[,DEPTH_TOPIC]`` -> (name, image, info, depth or None).

    Raises:
        ConfigError: a malformed entry, a bad or repeated name (names the flag).
    """
    out = []
    for spec in specs:
        name, eq, rest = spec.partition("=")
        topics = [t.strip() for t in rest.split(",")]
        if not eq or len(topics) not in (2, 3) or not all(topics):
            raise ConfigError(
                f"--cameras {spec!r}: expected NAME=IMAGE_TOPIC,INFO_TOPIC[,DEPTH_TOPIC]"
            )
        try:
            check_camera_name(name.strip())
        except ValueError as e:
            raise ConfigError(f"--cameras {spec!r}: {e}") from None
        out.append((name.strip(), topics[0], topics[1], topics[2] if len(topics) == 3 else None))
    names = [n for n, *_ in out]
    if len(set(names)) != len(names):
        raise ConfigError(f"--cameras names a camera twice: {', '.join(names)}")
    return out


def _check_topics(config: RosbagImportConfig, bag: Path) -> None:
    """One camera (image + camera_info topics) or ``cameras``, and a pose source."""
    if not config.pose_source:
        raise ConfigError("--pose-source is missing (odom:TOPIC or tf:PARENT:CHILD)")
    if config.cameras:
        if config.image_topic or config.camera_info_topic or config.depth_topic:
            raise ConfigError(
                "--cameras replaces --image-topic, --camera-info-topic and --depth-topic: "
                "give the topics in each NAME=IMAGE_TOPIC,INFO_TOPIC[,DEPTH_TOPIC]"
            )
        parse_camera_specs(config.cameras)
    elif not (config.image_topic and config.camera_info_topic):
        raise ConfigError(
            "give --image-topic and --camera-info-topic (one camera) or --cameras "
            "NAME=IMAGE_TOPIC,INFO_TOPIC ... (several)"
        )


@dataclass
class _RigCameraScan:
    name: str
    config: RosbagImportConfig
    topics: _Topics
    scan: _Scan
    camera: CameraIntrinsics


def _import_rig(
    reader: Any, config: RosbagImportConfig, src: PoseSource, bag: Path, out: Path, progress: bool
) -> Path:
    """:func:`import_rosbag` of several cameras: one rig log sharing the poses."""
    cams = []
    for name, image, info, depth in parse_camera_specs(config.cameras):
        cc = replace(config, image_topic=image, camera_info_topic=info, depth_topic=depth)
        cams.append(_RigCameraScan(name, cc, *_scan_camera(reader, cc, src, bag)))
    poses = _vehicle_poses(cams[0].scan, src, config, bag)
    rig, syncs, per_camera = [], [], {}
    for c in cams:
        T_vehicle_camera, frame = _camera_extrinsics(c.scan, poses.vehicle, c.config, bag)
        sync = _synchronise(c.scan, poses.t, c.config, bool(c.topics.depth))
        _warn_sync(c.scan, sync, poses, bag, f"{bag.name} camera {c.name}")
        rig.append(rig_camera(c.name, c.camera, T_vehicle_camera))
        syncs.append(sync)
        per_camera[c.name] = {
            "image_topic": c.config.image_topic,
            "camera_info_topic": c.config.camera_info_topic,
            "depth_topic": c.config.depth_topic,
            "camera_frame": frame,
            "dropped": sync.dropped.counts,
        }
    one = _meta(config, bag, rig[0].camera, rig[0].T_vehicle_camera, poses, "", syncs[0].dropped)
    drop = ("image_topic", "camera_info_topic", "depth_topic", "camera_frame", "dropped")
    source = {**{k: v for k, v in one.source.items() if k not in drop}, "cameras": per_camera}
    meta = replace(one, source=source, cameras=tuple(rig), camera_name=cams[0].name)
    with ImportWriter.of(
        config,
        out,
        meta,
        total=sum(len(s.keep) for s in syncs),
        desc=f"rosbag {bag.name}",
        progress=progress,
    ) as w:
        for c, sync in zip(cams, syncs, strict=True):
            for t, rgb, d in _decoded_frames(reader, c.topics, sync, c.camera, c.config, bag):
                w.add_frame(t, rgb, d, camera=c.name)
        w.set_poses(poses.t, poses.T)
    dropped = sum(s.dropped.total for s in syncs)
    w.report(dropped, f"{len(cams)} cameras, vehicle frame {poses.vehicle!r}")
    return out
