"""Replay a recorded drive through the :class:`~vstrong.runtime.Runtime` into a ROS 2 bag.

Sources: a vstrong log folder, a ROS 1 ``.bag``, or a ROS 2 bag (sqlite3 or MCAP), read
with their own timestamps. Output: a ROS 2 bag in **MCAP** storage (``rosbags``, no ROS
install) with

- ``/vstrong/costmap``: ``nav_msgs/msg/OccupancyGrid`` in the odom frame, one per
  processed frame, stamped with the image stamp (data 0..100, -1 unknown, row-major from
  the origin = bottom-left corner of cell (0, 0));
- ``/vstrong/cost_image``: ``sensor_msgs/msg/Image`` 32FC1 per-pixel cost (NaN unknown) in
  the camera frame;
- the input camera topic as ``sensor_msgs/msg/Image`` rgb8 (every input frame, processed or
  not; compressed inputs are written decoded) and its ``camera_info``;
- ``/tf`` (odom -> base_link at every processed frame, the interpolated pose) and
  ``/tf_static`` (base_link -> camera frame), so Foxglove / RViz can place everything.

The loop feeds events in stamp order, each pose ``pose_lookahead_s`` ahead of its stamp
(as if odometry arrived promptly), and steps the runtime after every event, so every
frame with a covering pose is processed. With ``realtime`` (:class:`RealTimePacer`) each
event is fed when the wall clock reaches its stamp, and while the loop is behind the clock
the runtime is not stepped, so newer frames replace the pending one as on a robot whose
inference is slower than its camera; without it, replay runs as fast as it can.

With a learner (:class:`vstrong.runtime.online.OnlineLearner`) every pose and frame is
also fed to it; the runtime predicts with the learner's :class:`OnlinePredictor`.
"""

from __future__ import annotations

import heapq
import os
import shutil
import statistics
import time
from collections import deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import cv2
import numpy as np
from numpy.typing import NDArray

from vstrong.geometry import rotation_to_quat
from vstrong.runtime.core import RateLimitedLog, Runtime
from vstrong.runtime.preview import PreviewSheet
from vstrong.runtime.types import (
    SKIP_REASONS,
    CameraInfo,
    ImageFrame,
    PoseSample,
    RuntimeConfig,
    RuntimeOutput,
    RuntimeStats,
)
from vstrong.utils.errors import UserError

COSTMAP_TOPIC = "/vstrong/costmap"
COST_IMAGE_TOPIC = "/vstrong/cost_image"
LOG_IMAGE_TOPIC = "/camera/image_raw"
"""Camera topic written for a vstrong log source (a bag source keeps its own name)."""


class ReplayError(UserError):
    """The replay input or output is unusable (names the file or flag)."""

    def __init__(self, path: Path | str, detail: str) -> None:
        self.path = Path(path)
        self.detail = detail
        super().__init__(f"{path}: {detail}")


Event = PoseSample | ImageFrame

# REP 103: the optical frame (z forward, x right, y down) in an x-forward camera link.
T_BODY_OPTICAL = np.array(
    [[0.0, 0.0, 1.0, 0.0], [-1.0, 0.0, 0.0, 0.0], [0.0, -1.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]]
)


@dataclass
class ReplaySource:
    """A recorded drive: its extrinsics and a stamp-ordered event stream.

    Attributes:
        name: for messages.
        T_base_camera: (4, 4) camera pose in the base frame, None when the source has
            none (then ``--extrinsics`` is required).
        image_topic: camera topic name written to the output bag.
        n_frames: frames the stream will yield (for progress), if known.
        poses: (N,) stamps and (N, 4, 4) T_odom_base.
        frames: a callable returning a fresh iterator of frames in recorded order.
    """

    name: str
    T_base_camera: NDArray[np.float64] | None
    image_topic: str
    n_frames: int | None
    pose_times: NDArray[np.float64]
    poses: NDArray[np.float64]
    frames: Callable[[], Iterator[ImageFrame]]
    close: Callable[[], None] = lambda: None


def merged_events(source: ReplaySource, pose_lookahead_s: float) -> Iterator[Event]:
    """Poses and frames in stamp order, each pose ``pose_lookahead_s`` early (equal keys:
    poses first)."""
    poses = (
        (float(t) - pose_lookahead_s, 0, i, PoseSample(float(t), source.poses[i]))
        for i, t in enumerate(source.pose_times)
    )
    frames = ((float(f.stamp), 1, i, f) for i, f in enumerate(source.frames()))
    for _, _, _, ev in heapq.merge(poses, frames, key=lambda e: (e[0], e[1], e[2])):
        yield ev


# ---- sources -------------------------------------------------------------------------------


def log_source(path: Path, use_depth: bool = True) -> ReplaySource:
    """A vstrong log folder: its camera, T_vehicle_camera, pose table and frames (depth
    from the log unless ``use_depth`` is off or a frame's depth is all unknown)."""
    from vstrong.logs import Log

    log = Log.open(path)
    cam = log.meta.camera
    info = CameraInfo(
        cam.width,
        cam.height,
        cam.K,
        "plumb_bob" if cam.distortion else "none",
        tuple(cam.distortion),
        "camera",
    )

    def frames() -> Iterator[ImageFrame]:
        for i, rec in enumerate(log.records):
            depth = log.load_depth(i) if use_depth else None
            if depth is not None and not np.isfinite(depth).any():
                depth = None
            yield ImageFrame(float(rec.timestamp), log.load_image(i), info, depth)

    return ReplaySource(
        name=str(path),
        T_base_camera=np.asarray(log.meta.T_vehicle_camera, dtype=np.float64),
        image_topic=LOG_IMAGE_TOPIC,
        n_frames=len(log),
        pose_times=np.asarray(log.pose_times, dtype=np.float64),
        poses=np.asarray(log.poses, dtype=np.float64),
        frames=frames,
    )


@dataclass(frozen=True)
class BagTopics:
    """What to read from a ROS bag."""

    image_topic: str
    camera_info_topic: str
    pose_source: str
    """``odom:TOPIC`` (nav_msgs/Odometry) or ``tf:PARENT:CHILD``."""
    depth_topic: str | None = None
    base_frame: str | None = None
    """Robot frame the poses and extrinsics refer to; default: the pose's child frame."""
    camera_frame: str | None = None
    """tf frame of the camera; default: camera_info's header.frame_id."""
    camera_frame_convention: Literal["optical", "body"] = "optical"
    depth_scale_16u: float = 0.001
    sync_tolerance: float = 0.05


def _bag_stamp(msg: Any, fallback_ns: int) -> float:
    st = msg.header.stamp
    t = float(st.sec) + float(st.nanosec) * 1e-9
    return t if t > 0 else fallback_ns * 1e-9


def _camera_info(msg: Any, where: str) -> CameraInfo:
    from vstrong.logs.rosbag import camera_from_info

    cam = camera_from_info(msg, where)
    return CameraInfo(
        cam.width,
        cam.height,
        cam.K,
        "plumb_bob" if cam.distortion else "none",
        tuple(cam.distortion),
        str(msg.header.frame_id).lstrip("/") or "camera",
    )


@dataclass
class _BagConnections:
    """The bag's connections by role."""

    images: list[Any]
    infos: list[Any]
    depths: list[Any]
    odom: list[Any]
    tf: list[Any]
    static: list[Any]


def bag_source(bag: Path, topics: BagTopics, need_extrinsics: bool = True) -> ReplaySource:
    """A ROS 1 bag file or ROS 2 bag folder (sqlite3 / MCAP).

    Pass 1 reads the small messages (camera_info, odometry or /tf, /tf_static); frames are
    decoded lazily in pass 2, each with the newest camera_info received before it (so a
    camera change mid-stream reaches the runtime) and, with a depth topic, the depth image
    within ``sync_tolerance`` (frames without one are dropped: replay never silently
    swaps a sensor's depth for flat ground).
    """
    from vstrong.utils.optional import require

    require("rosbags", "vstrong replay of a ROS bag")
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    from vstrong.logs.rosbag import PoseSource

    bag = Path(bag)
    if not bag.exists():
        raise ReplayError(bag, "bag does not exist")
    paths = [bag.parent] if bag.is_file() and (bag.parent / "metadata.yaml").is_file() else [bag]
    try:
        src = PoseSource.parse(topics.pose_source)
    except ValueError as e:
        raise ReplayError(bag, f"--pose-source: {e}") from None
    try:
        reader = AnyReader(paths, default_typestore=get_typestore(Stores.LATEST))
        reader.open()
    except Exception as e:  # rosbags raises several unrelated types for unreadable bags
        raise ReplayError(bag, f"cannot open bag: {e}") from e
    conns = _bag_connections(reader, bag, topics, src)
    try:
        pose_t, pose_T, T_base_camera, first_info = _bag_poses(
            reader, conns, bag, topics, src, need_extrinsics
        )
    except UserError:
        reader.close()
        raise
    except Exception as e:
        reader.close()
        raise ReplayError(bag, f"cannot read bag: {e}") from e
    return ReplaySource(
        name=str(bag),
        T_base_camera=T_base_camera,
        image_topic=topics.image_topic,
        n_frames=sum(c.msgcount for c in conns.images),
        pose_times=pose_t,
        poses=pose_T,
        frames=_bag_frames(reader, conns, bag, topics, first_info),
        close=reader.close,
    )


def _bag_connections(reader: Any, bag: Path, topics: BagTopics, src: Any) -> _BagConnections:
    """The connections of each topic; a named topic that is not in the bag is an error
    naming the topics it has (the reader is closed then)."""

    def conns_of(topic: str | None, what: str) -> list[Any]:
        if topic is None:
            return []
        found = [c for c in reader.connections if c.topic == topic]
        if not found:
            have = ", ".join(sorted({c.topic for c in reader.connections})) or "none"
            reader.close()
            raise ReplayError(bag, f"{what} topic {topic!r} is not in the bag; topics: {have}")
        return found

    return _BagConnections(
        images=conns_of(topics.image_topic, "image"),
        infos=conns_of(topics.camera_info_topic, "camera_info"),
        depths=conns_of(topics.depth_topic, "depth"),
        odom=conns_of(src.topic, "odometry") if src.kind == "odom" else [],
        tf=[c for c in reader.connections if c.topic in ("/tf", "tf")],
        static=[c for c in reader.connections if c.topic in ("/tf_static", "tf_static")],
    )


def _bag_poses(
    reader: Any,
    conns: _BagConnections,
    bag: Path,
    topics: BagTopics,
    src: Any,
    need_extrinsics: bool,
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64] | None, Any]:
    """Pass 1: (N,) pose stamps, (N, 4, 4) T_odom_base, the (4, 4) T_base_camera (None
    when the tf tree lacks it and it is not needed) and the first camera_info message."""
    from vstrong.geometry import se3_from_quat_trans
    from vstrong.logs.rosbag import TfTree

    static_ids = {c.id for c in conns.static}
    odom_ids = {c.id for c in conns.odom}
    info_ids = {c.id for c in conns.infos}
    tree = TfTree()
    odom: list[tuple[float, NDArray[np.float64]]] = []
    odom_child = ""
    first_info: Any = None
    for conn, t_ns, raw in reader.messages(
        connections=[*conns.infos, *conns.odom, *conns.tf, *conns.static]
    ):
        msg = reader.deserialize(raw, conn.msgtype)
        if conn.id in odom_ids:
            p, q = msg.pose.pose.position, msg.pose.pose.orientation
            quat = np.array([q.w, q.x, q.y, q.z], dtype=np.float64)
            if not (np.isfinite(quat).all() and np.linalg.norm(quat) > 1e-9):
                continue  # the runtime would drop it too; a bad sample is no pose
            odom.append((_bag_stamp(msg, t_ns), se3_from_quat_trans(quat, [p.x, p.y, p.z])))
            odom_child = odom_child or str(msg.child_frame_id).lstrip("/")
        elif conn.id in info_ids:
            first_info = first_info or msg
        else:
            tree.add(msg, t_ns, conn.id in static_ids, bag, f"{conn.topic} at {t_ns}")
    if first_info is None:
        raise ReplayError(bag, f"camera_info topic {topics.camera_info_topic!r} is empty")
    if src.kind == "odom":
        if not odom:
            raise ReplayError(bag, f"odometry topic {src.topic!r} has no usable messages")
        odom.sort(key=lambda s: s[0])
        pose_t = np.array([s[0] for s in odom])
        pose_T = np.stack([s[1] for s in odom])
        child = odom_child or "base_link"
    else:
        pose_t, pose_T = tree.dynamic_chain(src.parent, src.child, bag)
        child = src.child
    base = (topics.base_frame or child).lstrip("/")
    if base != child:
        T_child_base, _ = tree.static_chain(child, base, bag)
        pose_T = pose_T @ T_child_base
    T_base_camera: NDArray[np.float64] | None = None
    camera_frame = (topics.camera_frame or str(first_info.header.frame_id)).lstrip("/")
    try:
        T_base_camera, _ = tree.static_chain(base, camera_frame, bag)
    except UserError:
        if need_extrinsics:
            raise
    if T_base_camera is not None and topics.camera_frame_convention == "body":
        T_base_camera = T_base_camera @ T_BODY_OPTICAL
    return pose_t, pose_T, T_base_camera, first_info


def _bag_frames(
    reader: Any, conns: _BagConnections, bag: Path, topics: BagTopics, first_info: Any
) -> Callable[[], Iterator[ImageFrame]]:
    """Pass 2: a fresh iterator of decoded frames (see :func:`bag_source`)."""
    from vstrong.logs.rosbag import decode_depth, decode_image

    img_ids = {c.id for c in conns.images}
    info_ids = {c.id for c in conns.infos}

    def frames() -> Iterator[ImageFrame]:
        info: CameraInfo | None = None
        waiting: deque[tuple[float, NDArray[np.uint8], CameraInfo]] = deque()
        depths: deque[tuple[float, NDArray[np.float32]]] = deque(maxlen=16)
        tol = topics.sync_tolerance
        for conn, t_ns, raw in reader.messages(
            connections=[*conns.images, *conns.infos, *conns.depths]
        ):
            msg = reader.deserialize(raw, conn.msgtype)
            where = f"{conn.topic} message at {t_ns * 1e-9:.3f} s"
            try:
                if conn.id in info_ids:
                    info = _camera_info(msg, where)
                    continue
                stamp = _bag_stamp(msg, t_ns)
                if conn.id in img_ids:
                    if info is None:
                        info = _camera_info(first_info, topics.camera_info_topic)
                    rgb = decode_image(msg, conn.msgtype, where)
                    if not conns.depths:
                        yield ImageFrame(stamp, rgb, info)
                        continue
                    waiting.append((stamp, rgb, info))
                else:
                    depths.append(
                        (stamp, decode_depth(msg, conn.msgtype, topics.depth_scale_16u, where))
                    )
            except ValueError as e:
                raise ReplayError(bag, str(e)) from None
            # Pair waiting images with a depth within tolerance; give up on an image once
            # the bag has moved past its stamp + tolerance.
            now = t_ns * 1e-9
            while waiting:
                st, rgb, cam = waiting[0]
                match = [d for td, d in depths if abs(td - st) <= tol]
                if match:
                    waiting.popleft()
                    yield ImageFrame(st, rgb, cam, match[0])
                elif now > st + tol:
                    waiting.popleft()
                else:
                    break

    return frames


def load_extrinsics(path: Path) -> NDArray[np.float64]:
    """A 4x4 ``T_base_camera`` from YAML: a 4x4 list, or a mapping with key
    ``T_base_camera`` (or ``T_vehicle_camera``) holding one."""
    import yaml

    path = Path(path)
    try:
        doc = yaml.safe_load(path.read_text(encoding="utf-8"))
    except (OSError, yaml.YAMLError) as e:
        raise ReplayError(path, f"cannot read extrinsics YAML: {e}") from None
    if isinstance(doc, dict):
        keys = [k for k in ("T_base_camera", "T_vehicle_camera") if k in doc]
        if not keys:
            raise ReplayError(path, "expected a key T_base_camera holding a 4x4 matrix")
        doc = doc[keys[0]]
    try:
        T = np.array(doc, dtype=np.float64)
    except (TypeError, ValueError):
        raise ReplayError(path, "T_base_camera is not a 4x4 matrix of numbers") from None
    if T.shape != (4, 4) or not np.isfinite(T).all():
        raise ReplayError(path, f"T_base_camera must be a finite 4x4 matrix, got {T.shape}")
    R = T[:3, :3]
    if not (np.allclose(R @ R.T, np.eye(3), atol=1e-6) and np.allclose(T[3], [0, 0, 0, 1])):
        raise ReplayError(path, "T_base_camera is not a rigid transform (rotation + translation)")
    return T


def open_source(
    path: Path, topics: BagTopics | None, need_extrinsics: bool, use_depth: bool = True
) -> ReplaySource:
    """A log folder (has ``log.yaml``), else a ROS bag (``topics`` required)."""
    path = Path(path)
    if path.is_dir() and (path / "log.yaml").is_file():
        return log_source(path, use_depth=use_depth)
    if not path.exists():
        raise ReplayError(path, "does not exist (expected a vstrong log folder or a ROS bag)")
    if topics is None:
        raise ReplayError(
            path, "a ROS bag needs --image-topic, --camera-info-topic and --pose-source"
        )
    return bag_source(path, topics, need_extrinsics=need_extrinsics)


# ---- output bag ----------------------------------------------------------------------------


def _is_ros2_bag(path: Path) -> bool:
    has_storage = any(path.glob("*.mcap")) or any(path.glob("*.db3"))
    return (path / "metadata.yaml").is_file() and has_storage


def check_bag_output(path: Path, overwrite: bool) -> None:
    """Raise unless a bag may be written at ``path``: nothing there, or ``overwrite`` and
    an empty folder or a ROS 2 bag (never any other folder or file)."""
    from vstrong.logs.errors import OutputExistsError

    path = Path(path)
    if not os.path.lexists(path):
        return
    if path.is_symlink() or not path.is_dir():
        raise OutputExistsError(path, "exists and is not a folder; a bag is never written over it")
    if not overwrite:
        raise OutputExistsError(path, "already exists (--overwrite replaces a ROS 2 bag)")
    if any(path.iterdir()) and not _is_ros2_bag(path):
        raise OutputExistsError(
            path,
            "is not a ROS 2 bag (no metadata.yaml with .mcap / .db3) and not empty; "
            "--overwrite replaces only a bag or an empty folder",
        )


def _stamp_msg(types: Any, t: float) -> Any:
    ns = round(t * 1e9)
    return types["builtin_interfaces/msg/Time"](sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


class BagSink:
    """Writes runtime outputs and input frames as ROS 2 messages into an MCAP bag.

    Args:
        path: the bag folder to create (must not exist; the caller handles atomicity).
        image_topic: the camera topic name.
        config: for the frame ids.
    """

    def __init__(self, path: Path, image_topic: str, config: RuntimeConfig) -> None:
        from rosbags.rosbag2 import StoragePlugin, Writer
        from rosbags.typesys import Stores, get_typestore

        self.ts = get_typestore(Stores.ROS2_HUMBLE)
        self.T = self.ts.types
        self.config = config
        self.writer = Writer(Path(path), version=9, storage_plugin=StoragePlugin.MCAP)
        self.writer.open()
        info_topic = image_topic.rsplit("/", 1)[0] + "/camera_info"
        add = self.writer.add_connection
        self.conn = {
            "costmap": add(COSTMAP_TOPIC, "nav_msgs/msg/OccupancyGrid", typestore=self.ts),
            "cost_image": add(COST_IMAGE_TOPIC, "sensor_msgs/msg/Image", typestore=self.ts),
            "image": add(image_topic, "sensor_msgs/msg/Image", typestore=self.ts),
            "camera_info": add(info_topic, "sensor_msgs/msg/CameraInfo", typestore=self.ts),
            "tf": add("/tf", "tf2_msgs/msg/TFMessage", typestore=self.ts),
            "tf_static": add("/tf_static", "tf2_msgs/msg/TFMessage", typestore=self.ts),
        }
        self.counts = dict.fromkeys(self.conn, 0)
        self._static_done = False
        self.path = Path(path)
        # A picture of the drive (preview.png in the bag folder): the input images of the
        # last few frames are kept so the output of the processed one can be drawn over it.
        self.preview = PreviewSheet()
        self._recent: dict[float, NDArray[np.uint8]] = {}

    def _write(self, key: str, t: float, msg: Any, msgtype: str) -> None:
        self.writer.write(self.conn[key], round(t * 1e9), self.ts.serialize_cdr(msg, msgtype))
        self.counts[key] += 1

    def _header(self, t: float, frame: str) -> Any:
        return self.T["std_msgs/msg/Header"](stamp=_stamp_msg(self.T, t), frame_id=frame)

    def _tf(self, t: float, parent: str, child: str, M: NDArray[np.float64]) -> Any:
        T = self.T
        q = rotation_to_quat(M[:3, :3])
        return T["geometry_msgs/msg/TransformStamped"](
            header=self._header(t, parent),
            child_frame_id=child,
            transform=T["geometry_msgs/msg/Transform"](
                translation=T["geometry_msgs/msg/Vector3"](x=M[0, 3], y=M[1, 3], z=M[2, 3]),
                rotation=T["geometry_msgs/msg/Quaternion"](x=q[1], y=q[2], z=q[3], w=q[0]),
            ),
        )

    def frame(self, frame: ImageFrame, T_base_camera: NDArray[np.float64]) -> None:
        """The input image (rgb8) and its camera_info; /tf_static before the first."""
        T = self.T
        cam = frame.camera
        if not self._static_done:
            tf = self._tf(frame.stamp, self.config.base_frame, cam.frame_id, T_base_camera)
            self._write(
                "tf_static",
                frame.stamp,
                T["tf2_msgs/msg/TFMessage"](transforms=[tf]),
                "tf2_msgs/msg/TFMessage",
            )
            self._static_done = True
        img = np.ascontiguousarray(frame.image, dtype=np.uint8)
        self._recent[frame.stamp] = img
        while len(self._recent) > 4:
            self._recent.pop(next(iter(self._recent)))
        h, w = img.shape[:2]
        self._write(
            "image",
            frame.stamp,
            T["sensor_msgs/msg/Image"](
                header=self._header(frame.stamp, cam.frame_id),
                height=h,
                width=w,
                encoding="rgb8",
                is_bigendian=0,
                step=w * 3,
                data=img.reshape(-1),
            ),
            "sensor_msgs/msg/Image",
        )
        K = cam.K.reshape(-1)
        P = np.concatenate([cam.K, np.zeros((3, 1))], axis=1).reshape(-1)
        self._write(
            "camera_info",
            frame.stamp,
            T["sensor_msgs/msg/CameraInfo"](
                header=self._header(frame.stamp, cam.frame_id),
                height=cam.height,
                width=cam.width,
                distortion_model=cam.distortion_model if cam.D else "plumb_bob",
                d=np.array(cam.D, dtype=np.float64),
                k=K,
                r=np.eye(3).reshape(-1),
                p=P,
                binning_x=0,
                binning_y=0,
                roi=T["sensor_msgs/msg/RegionOfInterest"](
                    x_offset=0, y_offset=0, height=0, width=0, do_rectify=False
                ),
            ),
            "sensor_msgs/msg/CameraInfo",
        )

    def output(self, out: RuntimeOutput) -> None:
        """One processed frame: OccupancyGrid, 32FC1 cost image, odom -> base_link tf."""
        T = self.T
        t = out.stamp
        grid = T["nav_msgs/msg/OccupancyGrid"](
            header=self._header(t, out.frame_id),
            info=T["nav_msgs/msg/MapMetaData"](
                map_load_time=_stamp_msg(T, t),
                resolution=float(out.resolution),
                width=out.width,
                height=out.height,
                origin=T["geometry_msgs/msg/Pose"](
                    position=T["geometry_msgs/msg/Point"](
                        x=out.origin_xy[0], y=out.origin_xy[1], z=0.0
                    ),
                    orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0),
                ),
            ),
            data=np.ascontiguousarray(out.occupancy, dtype=np.int8),
        )
        self._write("costmap", t, grid, "nav_msgs/msg/OccupancyGrid")
        c = np.ascontiguousarray(out.cost_image, dtype="<f4")
        h, w = c.shape
        self._write(
            "cost_image",
            t,
            T["sensor_msgs/msg/Image"](
                header=self._header(t, out.camera_frame_id),
                height=h,
                width=w,
                encoding="32FC1",
                is_bigendian=0,
                step=w * 4,
                data=c.view(np.uint8).reshape(-1),
            ),
            "sensor_msgs/msg/Image",
        )
        tf = self._tf(t, self.config.odom_frame, self.config.base_frame, out.T_odom_base)
        self._write("tf", t, T["tf2_msgs/msg/TFMessage"](transforms=[tf]), "tf2_msgs/msg/TFMessage")
        image = self._recent.get(out.stamp)
        if image is not None:
            self.preview.add(image, out)

    def close(self) -> None:
        """Finish the bag and draw ``preview.png`` beside its storage file."""
        self.writer.close()
        sheet = self.preview.render()
        if sheet is not None:
            cv2.imwrite(str(self.path / "preview.png"), np.ascontiguousarray(sheet[..., ::-1]))


# ---- the loop ------------------------------------------------------------------------------


@dataclass
class ReplaySummary:
    """What a replay did.

    Attributes:
        stats: the runtime's counters.
        latency_s: per stage (``predict``, ``project``, ``fuse``, ``total``, ``write``), the
            seconds of every processed frame.
        wall_s: seconds the whole loop took.
        counts: messages written per output key (empty without an output bag).
        out: the output bag folder, if any.
    """

    stats: RuntimeStats
    latency_s: dict[str, list[float]] = field(default_factory=dict)
    wall_s: float = 0.0
    counts: dict[str, int] = field(default_factory=dict)
    out: Path | None = None

    def percentile(self, stage: str, q: float) -> float:
        """The q-th percentile (0..100) of a stage's latency, NaN without samples."""
        v = self.latency_s.get(stage, [])
        return float(np.percentile(v, q)) if v else float("nan")

    def lines(self) -> list[str]:
        """A human summary: frames by outcome and latency median / p90 per stage."""
        s = self.stats
        skipped = ", ".join(
            f"{getattr(s, f'skipped_{r}')} {r}" for r in SKIP_REASONS if getattr(s, f"skipped_{r}")
        )
        fps = s.processed / self.wall_s if self.wall_s > 0 else float("nan")
        out = [
            f"frames: {s.frames_in} in, {s.processed} processed, {s.replaced} replaced, "
            f"{s.skipped} skipped" + (f" ({skipped})" if skipped else ""),
            f"poses: {s.poses_in} in, {s.poses_dropped} dropped; camera changes: "
            f"{s.camera_changes}; non-finite cost pixels: {s.nonfinite_pixels}",
            f"throughput: {fps:.1f} processed frames/s over {self.wall_s:.1f} s",
        ]
        for stage in ("predict", "project", "fuse", "total", "write"):
            if self.latency_s.get(stage):
                med = 1000 * statistics.median(self.latency_s[stage])
                p90 = 1000 * self.percentile(stage, 90)
                out.append(f"latency {stage:<8} median {med:7.1f} ms   p90 {p90:7.1f} ms")
        return out


class RealTimePacer:
    """Feeds a recording at its own rate: :meth:`__call__` sleeps until the wall clock
    (``clock``, seconds) reaches the event's stamp, counted from the first event.

    Returns True while the loop is more than ``late_s`` behind the clock, so the caller
    can skip work (the runtime is then not stepped and newer frames replace the pending
    one, as on a robot).
    """

    def __init__(
        self,
        late_s: float = 0.05,
        clock: Callable[[], float] = time.perf_counter,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        self.late_s, self._clock, self._sleep = float(late_s), clock, sleep
        self._t0: tuple[float, float] | None = None

    def elapsed(self, stamp: float) -> float:
        """Stream seconds from the first event to ``stamp``."""
        return 0.0 if self._t0 is None else stamp - self._t0[1]

    def __call__(self, stamp: float) -> bool:
        now = self._clock()
        if self._t0 is None:
            self._t0 = (now, stamp)
        due = self._t0[0] + (stamp - self._t0[1])
        if due > now:
            self._sleep(due - now)
            return False
        return now - due > self.late_s


def run_loop(
    runtime: Runtime,
    events: Iterator[Event],
    on_frame: Callable[[ImageFrame], None] | None = None,
    on_output: Callable[[RuntimeOutput], None] | None = None,
    pace: Callable[[float], bool | None] | None = None,
    on_event: Callable[[], None] | None = None,
    on_pose: Callable[[PoseSample], None] | None = None,
    after_frame: Callable[[ImageFrame], None] | None = None,
) -> ReplaySummary:
    """Feed events to the runtime in order, stepping after each; the replay loop.

    Args:
        runtime: the runtime.
        events: poses and frames in the order to feed them.
        on_frame: called with every input frame before it is fed.
        on_output: called with every output (its time is the ``write`` latency).
        pace: called with each event's stamp before it is fed (real-time pacing hook);
            when it returns True (behind the clock) the runtime is not stepped.
        on_event: called after each frame event (progress).
        on_pose: called with every pose sample after it is fed.
        after_frame: called with every frame event after the runtime was stepped (a
            synchronous learner works there).
    """
    summary = ReplaySummary(stats=runtime.stats)
    lat: dict[str, list[float]] = {k: [] for k in ("predict", "project", "fuse", "total", "write")}
    t_start = time.perf_counter()
    for ev in events:
        late = bool(pace(ev.stamp)) if pace is not None else False
        if isinstance(ev, PoseSample):
            runtime.add_pose(ev)
            if on_pose is not None:
                on_pose(ev)
        else:
            if on_frame is not None:
                on_frame(ev)
            runtime.add_frame(ev)
            if on_event is not None:
                on_event()
        out = None if late else runtime.step()
        if after_frame is not None and isinstance(ev, ImageFrame):
            after_frame(ev)
        if out is None:
            continue
        t0 = time.perf_counter()
        if on_output is not None:
            on_output(out)
        for k, v in out.latency_s.items():
            lat.setdefault(k, []).append(v)
        lat["write"].append(time.perf_counter() - t0)
    runtime.flush()
    summary.wall_s = time.perf_counter() - t_start
    summary.latency_s = {k: v for k, v in lat.items() if v}
    return summary


def replay(
    source: ReplaySource,
    predictor: Any,
    out: Path,
    config: RuntimeConfig | None = None,
    T_base_camera: NDArray[np.float64] | None = None,
    overwrite: bool = False,
    show_progress: bool = True,
    log: RateLimitedLog | None = None,
    pose_lookahead_s: float | None = None,
    pace: Callable[[float], bool | None] | None = None,
    learner: Any = None,
    learn_out: Path | None = None,
    checkpoint_every_s: float | None = None,
) -> ReplaySummary:
    """Run the runtime over ``source`` and write the output bag ``out`` atomically.

    The bag is written into a hidden temporary folder beside ``out`` and renamed into place
    only when complete (an existing bag is replaced only with ``overwrite``).

    Args:
        source: the recorded drive (:func:`open_source`).
        predictor: a :class:`vstrong.inference.Predictor`.
        out: the output bag folder.
        config: runtime settings.
        T_base_camera: (4, 4) overrides the source's extrinsics.
        overwrite: replace an existing bag (never another kind of folder).
        show_progress: a progress bar on stderr.
        log: rate-limited log of refusals; default one at 5 s per reason.
        pose_lookahead_s: how early each pose is fed; default ``config.max_pose_gap_s``.
        pace: called with each event's stamp before it is fed (None: as fast as possible).
        learner: an :class:`~vstrong.runtime.online.OnlineLearner` fed every event (then
            ``predictor`` is its own); checkpoints to ``learn_out`` every
            ``checkpoint_every_s`` s of stream time and at the end.
    """
    from vstrong.utils.atomic import make_temp_dir, output_lock, replace_dir
    from vstrong.utils.optional import require
    from vstrong.utils.progress import progress

    require("rosbags", "vstrong replay (writing the output bag)")
    cfg = config or RuntimeConfig()
    T_bc = T_base_camera if T_base_camera is not None else source.T_base_camera
    if T_bc is None:
        raise ReplayError(source.name, "no camera extrinsics in the source; pass --extrinsics")
    out = Path(out)
    check_bag_output(out, overwrite)
    out.parent.mkdir(parents=True, exist_ok=True)
    runtime = Runtime(predictor, T_bc, cfg, log=log or RateLimitedLog())
    lookahead = cfg.max_pose_gap_s if pose_lookahead_s is None else pose_lookahead_s
    with output_lock(out):
        tmp = make_temp_dir(out.parent, f".{out.name}.replay-")
        try:
            bag_dir = tmp / out.name
            sink = BagSink(bag_dir, source.image_topic, cfg)
            name = Path(source.name).name
            bar = progress(
                desc=f"replay {name}", unit="frame", total=source.n_frames, enabled=show_progress
            )
            try:
                summary = _drive(
                    runtime,
                    merged_events(source, lookahead),
                    sink,
                    T_bc,
                    pace,
                    lambda: bar.update(1),
                    learner,
                    learn_out,
                    checkpoint_every_s,
                )
            finally:
                bar.close()
                source.close()
            sink.close()
            replace_dir(bag_dir, out)
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
    summary.counts = dict(sink.counts)
    summary.out = out
    return summary


def _drive(
    runtime: Runtime,
    events: Iterator[Event],
    sink: BagSink,
    T_bc: NDArray[np.float64],
    pace: Callable[[float], bool | None] | None,
    on_event: Callable[[], None],
    learner: Any,
    learn_out: Path | None,
    checkpoint_every_s: float | None,
) -> ReplaySummary:
    """The replay loop into ``sink``, feeding a learner (if any) and saving its model."""

    def on_frame(f: ImageFrame) -> None:
        sink.frame(f, T_bc)
        if learner is not None:
            learner.add_frame(f)

    if learner is None:
        return run_loop(runtime, events, on_frame, sink.output, pace, on_event)
    learner.start()
    try:
        summary = run_loop(
            runtime,
            events,
            on_frame=on_frame,
            on_output=sink.output,
            pace=pace,
            on_event=on_event,
            on_pose=learner.add_pose,
            after_frame=_learner_hooks(learner, learn_out, checkpoint_every_s),
        )
        if learner.config.mode == "sync":
            learner.work()  # the frames whose horizon the last poses completed
    finally:
        learner.close()
    if learn_out is not None:
        learner.save(learn_out)
    return summary


def _learner_hooks(
    learner: Any, learn_out: Path | None, every_s: float | None
) -> Callable[[ImageFrame], None] | None:
    """After each frame: a synchronous learner works; a checkpoint is written every
    ``every_s`` seconds of stream time."""
    if learner is None:
        return None
    last: list[float] = []

    def hook(frame: ImageFrame) -> None:
        if learner.config.mode == "sync":
            learner.work()
        if learn_out is None or every_s is None:
            return
        if not last:
            last.append(frame.stamp)
        elif frame.stamp - last[0] >= every_s:
            last[0] = frame.stamp
            learner.save(learn_out)

    return hook
