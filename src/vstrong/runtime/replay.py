"""Replay a recorded drive through the :class:`~vstrong.runtime.Runtime` into a ROS 2 bag.

Sources: a vstrong log folder, a ROS 1 ``.bag``, or a ROS 2 bag (sqlite3 or MCAP), read
with their own timestamps. Output: a ROS 2 bag in **MCAP** storage (``rosbags``, no ROS
install) with

- ``/vstrong/costmap``: ``nav_msgs/msg/OccupancyGrid`` in the odom frame, one per
  processed frame, stamped with the image stamp (data 100 where the cost is at or above
  the costmap's ``lethal_probability``, 0..99 graded below it, -1 unknown, row-major from
  the origin = bottom-left corner of cell (0, 0));
- ``/vstrong/uncertainty``: ``nav_msgs/msg/OccupancyGrid`` of the fused uncertainty, same
  grid, frame and stamp as the costmap (``round(100 u)`` in 0..100, 1 = unfamiliar, -1
  unknown), one per processed frame whose model predicts an uncertainty (a model with a
  feature memory; the topic is absent for the others);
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

import contextlib
import heapq
import json
import logging
import os
import re
import shutil
import statistics
import time
from collections import deque
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import cv2
import numpy as np
from numpy.typing import NDArray

from vstrong.geometry import rotation_to_quat
from vstrong.runtime.core import RateLimitedLog, Runtime, extrinsics_problem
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
UNCERTAINTY_TOPIC = "/vstrong/uncertainty"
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
        broken: the bag messages that could not be decoded and were skipped (filled as
            the frames are read).
        ego_mask: (H, W) bool own-vehicle pixels, left out of the costmap (a log's ego
            mask); None: none known.
    """

    name: str
    T_base_camera: NDArray[np.float64] | None
    image_topic: str
    n_frames: int | None
    pose_times: NDArray[np.float64]
    poses: NDArray[np.float64]
    frames: Callable[[], Iterator[ImageFrame]]
    close: Callable[[], None] = lambda: None
    broken: BrokenMessages = field(default_factory=lambda: BrokenMessages())
    ego_mask: NDArray[np.bool_] | None = None


@dataclass
class BrokenMessages:
    """Bag messages skipped because they could not be decoded, by topic.

    One corrupt message (a truncated write, a length field pointing past the message)
    loses that message, not the drive: it is skipped, counted here and reported in the
    summary. A topic none of whose messages decodes is refused instead (see
    :func:`bag_source`).

    Attributes:
        counts: skipped messages per topic.
        first: the first one's reason per topic (names the message's time).
    """

    counts: dict[str, int] = field(default_factory=dict)
    first: dict[str, str] = field(default_factory=dict)

    def add(self, topic: str, reason: str) -> None:
        self.counts[topic] = self.counts.get(topic, 0) + 1
        self.first.setdefault(topic, " ".join(reason.split()))

    def reset(self, topics: set[str]) -> None:
        """Forget ``topics`` (a fresh pass over them counts them again)."""
        for t in topics:
            self.counts.pop(t, None)
            self.first.pop(t, None)

    @property
    def total(self) -> int:
        return sum(self.counts.values())

    def lines(self) -> list[str]:
        """One summary line per topic with skipped messages."""
        return [
            f"broken messages skipped: {n} on {t} (first: {self.first[t]})"
            for t, n in sorted(self.counts.items())
        ]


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


def camera_info_of(cam: Any, frame_id: str) -> CameraInfo:
    """The runtime's :class:`CameraInfo` of a log's ``CameraIntrinsics``."""
    return CameraInfo(
        cam.width,
        cam.height,
        cam.K,
        "plumb_bob" if cam.distortion else "none",
        tuple(cam.distortion),
        frame_id,
    )


def log_source(path: Path, use_depth: bool = True, camera: str | None = None) -> ReplaySource:
    """A vstrong log folder: its camera, T_vehicle_camera, pose table and frames (depth
    from the log unless ``use_depth`` is off or a frame's depth is all unknown). ``camera``
    chooses one camera of a rig log; it replays with a one-camera log's topics and frame."""
    from vstrong.logs import Log

    log = Log.open(path, camera=camera)
    info = camera_info_of(log.meta.camera, "camera")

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
        ego_mask=log.ego_mask if log.ego_mask.any() else None,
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
    """Largest image-to-depth stamp difference (s) with a depth topic."""

    def __post_init__(self) -> None:
        import math

        # Negative or NaN would silently pair no depth image with any frame (0 pairs equal
        # stamps only, as a driver publishing registered depth stamps them).
        tol = self.sync_tolerance
        if isinstance(tol, bool) or not (isinstance(tol, int | float) and math.isfinite(tol)):
            raise ReplayError("--sync-tolerance", f"must be a number of seconds, got {tol!r}")
        if tol < 0:
            raise ReplayError("--sync-tolerance", f"must be >= 0 seconds, got {tol}")
        scale = self.depth_scale_16u
        if not (isinstance(scale, int | float) and math.isfinite(scale) and scale > 0):
            raise ReplayError("depth_scale_16u", f"must be a positive number, got {scale!r}")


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

    A named topic of the wrong message type is refused (naming its flag and its type). A
    message that cannot be decoded is skipped and counted in the source's ``broken``
    (one corrupt message loses that message, not the drive); a camera, camera_info or
    odometry topic none of whose messages decodes is refused.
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
    broken = BrokenMessages()
    try:
        pose_t, pose_T, T_base_camera, first_info = _bag_poses(
            reader, conns, bag, topics, src, need_extrinsics, broken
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
        frames=_bag_frames(reader, conns, bag, topics, first_info, broken),
        close=reader.close,
        broken=broken,
    )


_IMAGE_TYPES = ("sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage")
_TOPIC_TYPES: dict[str, tuple[str, tuple[str, ...]]] = {
    "image": ("--image-topic", _IMAGE_TYPES),
    "camera_info": ("--camera-info-topic", ("sensor_msgs/msg/CameraInfo",)),
    "depth": ("--depth-topic", _IMAGE_TYPES),
    "odometry": ("--pose-source", ("nav_msgs/msg/Odometry",)),
}
"""Per topic role: its flag and the message types it may carry."""


def _bag_connections(reader: Any, bag: Path, topics: BagTopics, src: Any) -> _BagConnections:
    """The connections of each topic; a named topic that is not in the bag is an error
    naming the topics it has, one of another message type an error naming its flag and
    its type (the reader is closed then)."""

    def conns_of(topic: str | None, what: str) -> list[Any]:
        if topic is None:
            return []
        found = [c for c in reader.connections if c.topic == topic]
        if not found:
            have = ", ".join(sorted({c.topic for c in reader.connections})) or "none"
            reader.close()
            raise ReplayError(bag, f"{what} topic {topic!r} is not in the bag; topics: {have}")
        flag, allowed = _TOPIC_TYPES[what]
        wrong = sorted({c.msgtype for c in found if c.msgtype not in allowed})
        if wrong:
            reader.close()
            raise ReplayError(
                bag,
                f"{flag} {topic!r} carries {', '.join(wrong)}, not {' or '.join(allowed)}",
            )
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
    broken: BrokenMessages,
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64] | None, Any]:
    """Pass 1: (N,) pose stamps, (N, 4, 4) T_odom_base, the (4, 4) T_base_camera (None
    when the tf tree lacks it and it is not needed) and the first camera_info message.
    Undecodable odometry and tf messages are skipped into ``broken`` (camera_info ones
    are counted by pass 2, which reads them again)."""
    from vstrong.geometry import se3_from_quat_trans
    from vstrong.logs.rosbag import TfTree

    static_ids = {c.id for c in conns.static}
    odom_ids = {c.id for c in conns.odom}
    info_ids = {c.id for c in conns.infos}
    tree = TfTree()
    odom: list[tuple[float, NDArray[np.float64]]] = []
    odom_child = ""
    first_info: Any = None
    info_broken = ""
    for conn, t_ns, raw in reader.messages(
        connections=[*conns.infos, *conns.odom, *conns.tf, *conns.static]
    ):
        msg, problem = _deserialize(reader, conn, t_ns, raw)
        if msg is None:
            if conn.id in info_ids:
                info_broken = info_broken or problem
            else:
                broken.add(conn.topic, problem)
            continue
        if conn.id in odom_ids:
            p, q = msg.pose.pose.position, msg.pose.pose.orientation
            quat = np.array([q.w, q.x, q.y, q.z], dtype=np.float64)
            if not (np.isfinite(quat).all() and np.linalg.norm(quat) > 1e-9):
                continue  # the runtime would drop it too; a bad sample is no pose
            odom.append((_bag_stamp(msg, t_ns), se3_from_quat_trans(quat, [p.x, p.y, p.z])))
            odom_child = odom_child or str(msg.child_frame_id).lstrip("/")
        elif conn.id in info_ids:
            if first_info is None:
                try:
                    _camera_info(msg, f"{conn.topic} message at {t_ns * 1e-9:.3f} s")
                    first_info = msg
                except ValueError as e:
                    info_broken = info_broken or str(e)
        else:
            tree.add(msg, t_ns, conn.id in static_ids, bag, f"{conn.topic} at {t_ns}")
    if first_info is None:
        what = f"has no usable message ({info_broken})" if info_broken else "is empty"
        raise ReplayError(bag, f"camera_info topic {topics.camera_info_topic!r} {what}")
    if src.kind == "odom":
        if not odom:
            first = broken.first.get(str(src.topic))
            raise ReplayError(
                bag,
                f"odometry topic {src.topic!r} has no usable messages"
                + (f" (first: {first})" if first else ""),
            )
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
    camera_frame = (topics.camera_frame or str(first_info.header.frame_id)).lstrip("/")
    T_base_camera = _tf_extrinsics(tree, base, camera_frame, topics, bag, need_extrinsics)
    return pose_t, pose_T, T_base_camera, first_info


def _tf_extrinsics(
    tree: Any, base: str, camera_frame: str, topics: BagTopics, bag: Path, needed: bool
) -> NDArray[np.float64] | None:
    """The (4, 4) optical T_base_camera of the bag's static tf (None when it lacks the
    chain and it is not ``needed``)."""
    try:
        T_base_camera, _ = tree.static_chain(base, camera_frame, bag)
    except UserError:
        if needed:
            raise
        return None
    if topics.camera_frame_convention == "body":
        T_base_camera = T_base_camera @ T_BODY_OPTICAL
    return np.asarray(T_base_camera, dtype=np.float64)


def _deserialize(reader: Any, conn: Any, t_ns: int, raw: bytes) -> tuple[Any, str]:
    """The message of ``raw``, or (None, why) when its bytes do not decode as its type."""
    try:
        return reader.deserialize(raw, conn.msgtype), ""
    # rosbags raises its own errors, struct / index / unicode errors and more for corrupt
    # bytes; any of them means this one message is unreadable.
    except Exception as e:
        detail = " ".join(str(e).split()) or type(e).__name__
        return None, (
            f"{conn.topic} message at {t_ns * 1e-9:.3f} s does not decode as "
            f"{conn.msgtype}: {detail}"
        )


def _bag_frames(
    reader: Any,
    conns: _BagConnections,
    bag: Path,
    topics: BagTopics,
    first_info: Any,
    broken: BrokenMessages,
) -> Callable[[], Iterator[ImageFrame]]:
    """Pass 2: a fresh iterator of decoded frames (see :func:`bag_source`); messages that
    do not decode (or whose image / camera_info / depth is unusable) are skipped into
    ``broken``, and a camera topic none of whose messages decodes is a ReplayError."""
    from vstrong.logs.rosbag import decode_depth, decode_image

    img_ids = {c.id for c in conns.images}
    info_ids = {c.id for c in conns.infos}
    read = {c.topic for c in (*conns.images, *conns.infos, *conns.depths)}

    def frames() -> Iterator[ImageFrame]:
        broken.reset(read)
        info: CameraInfo | None = None
        waiting: deque[tuple[float, NDArray[np.uint8], CameraInfo]] = deque()
        depths: deque[tuple[float, NDArray[np.float32]]] = deque(maxlen=16)
        tol = topics.sync_tolerance
        n_images = 0
        for conn, t_ns, raw in reader.messages(
            connections=[*conns.images, *conns.infos, *conns.depths]
        ):
            msg, problem = _deserialize(reader, conn, t_ns, raw)
            if msg is None:
                broken.add(conn.topic, problem)
                continue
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
                else:
                    depth = decode_depth(msg, conn.msgtype, topics.depth_scale_16u, where)
            except ValueError as e:
                broken.add(conn.topic, str(e))
                continue
            if conn.id in img_ids:
                n_images += 1
                if not conns.depths:
                    yield ImageFrame(stamp, rgb, info)
                    continue
                waiting.append((stamp, rgb, info))
            else:
                depths.append((stamp, depth))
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
        n_broken = broken.counts.get(topics.image_topic, 0)
        if n_images == 0 and n_broken:
            raise ReplayError(
                bag,
                f"none of the {n_broken} messages on image topic {topics.image_topic!r} "
                f"could be decoded (first: {broken.first[topics.image_topic]})",
            )

    return frames


def load_extrinsics(path: Path) -> NDArray[np.float64]:
    """A 4x4 ``T_base_camera`` from YAML: a 4x4 list, or a mapping with key
    ``T_base_camera`` (or ``T_vehicle_camera``) holding one."""
    import yaml

    path = Path(path)
    try:
        doc = yaml.safe_load(path.read_text(encoding="utf-8"))
    except UnicodeDecodeError as e:
        raise ReplayError(
            path,
            f"cannot read extrinsics YAML: not UTF-8 text (byte 0x{e.object[e.start]:02x} "
            f"at offset {e.start})",
        ) from None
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
    problem = extrinsics_problem(T)
    if problem is not None:
        raise ReplayError(path, f"T_base_camera {problem}")
    return T


def open_source(
    path: Path,
    topics: BagTopics | None,
    need_extrinsics: bool,
    use_depth: bool = True,
    camera: str | None = None,
) -> ReplaySource:
    """A log folder (has ``log.yaml``; ``camera``: one camera of a rig log), else a ROS
    bag (``topics`` required)."""
    path = Path(path)
    if path.is_dir() and (path / "log.yaml").is_file():
        return log_source(path, use_depth=use_depth, camera=camera)
    if not path.exists():
        raise ReplayError(path, "does not exist (expected a vstrong log folder or a ROS bag)")
    if topics is None:
        raise ReplayError(
            path, "a ROS bag needs --image-topic, --camera-info-topic and --pose-source"
        )
    return bag_source(path, topics, need_extrinsics=need_extrinsics)


# ---- output bag ----------------------------------------------------------------------------


REPLAY_MARKER = "vstrong_replay.json"
"""The file that marks a bag folder as one ``vstrong replay`` wrote (ROS tools ignore it)."""
REPLAY_FORMAT = "vstrong-replay-bag"
_REPLAY_TMP_INFIX = ".replay-"
"""``.<name>.replay-<hex>``: the temporary folder a bag is written into, beside it."""


def is_replay_bag(path: Path) -> bool:
    """Whether ``path`` is a ROS 2 bag ``vstrong replay`` wrote: a real folder holding only
    ``metadata.yaml``, ``.mcap`` storage, ``preview.png`` and the :data:`REPLAY_MARKER`
    with ``format: vstrong-replay-bag`` (a recording, or a bag someone added files to, is
    not)."""
    path = Path(path)
    if path.is_symlink() or not path.is_dir():
        return False
    names = [p.name for p in path.iterdir()]
    ours = {"metadata.yaml", "preview.png", REPLAY_MARKER}
    if "metadata.yaml" not in names or not any(n.endswith(".mcap") for n in names):
        return False
    if any(n not in ours and not n.endswith(".mcap") for n in names):
        return False
    try:
        doc = json.loads((path / REPLAY_MARKER).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return False
    return isinstance(doc, dict) and doc.get("format") == REPLAY_FORMAT


def check_bag_output(path: Path, overwrite: bool, flag: str = "--out") -> None:
    """Raise unless a bag may be written at ``path``: nothing there, or ``overwrite`` and
    an empty folder or a bag replay wrote (:func:`is_replay_bag`; never a recorded bag,
    any other folder or a file). The message names ``flag``."""
    from vstrong.logs.errors import OutputExistsError

    path = Path(path)
    if not os.path.lexists(path):
        return
    if path.is_symlink() or not path.is_dir():
        raise OutputExistsError(
            path, f"{flag} exists and is not a folder; a bag is never written over it"
        )
    if not overwrite:
        raise OutputExistsError(
            path, f"{flag} already exists (--overwrite replaces a bag vstrong replay wrote)"
        )
    if any(path.iterdir()) and not is_replay_bag(path):
        raise OutputExistsError(
            path,
            f"{flag} is not a ROS 2 bag written by vstrong replay (no {REPLAY_MARKER}, or "
            "other files) and not empty; --overwrite replaces only such a bag or an empty "
            "folder, never a recording or another folder",
        )


def _input_root(path: Path) -> Path:
    """What an input occupies: a ROS 2 bag or checkpoint named by one of its files is its
    folder."""
    path = Path(path)
    if path.is_file() and (
        path.name in ("model.yaml", "model.safetensors")
        or (path.parent / "metadata.yaml").is_file()
    ):
        return path.parent
    return path


def _relation(a: Path, b: Path) -> str | None:
    """How real path ``a`` lies to real path ``b``: is, is inside, contains, or None."""
    if a == b:
        return "is"
    if b in a.parents:
        return "is inside"
    if a in b.parents:
        return "contains"
    return None


def check_replay_outputs(
    out: Path,
    overwrite: bool,
    learn_out: Path | None = None,
    inputs: Sequence[tuple[str, Path]] = (),
) -> None:
    """Raise unless replay may write its bag ``out`` and (learning) its adapted model
    ``learn_out``: neither is the file-system root, or is, lies inside or contains an
    input (``inputs``: (flag, path) pairs such as ``--source`` and ``--run``, compared by
    real path) or the other output; ``out`` passes :func:`check_bag_output` and
    ``learn_out`` :func:`~vstrong.runtime.online.check_adapted_output`.

    Raises:
        ReplayError: an output overlaps an input or the other output (names both flags).
        OutputExistsError: an output exists and may not be replaced.
    """
    from vstrong.runtime.online import check_adapted_output

    seen = [(flag, Path(p), Path(os.path.realpath(_input_root(p)))) for flag, p in inputs]
    outputs = [("--out", Path(out))]
    if learn_out is not None:
        outputs.append(("--learn-out", Path(learn_out)))
    for flag, path in outputs:
        real = Path(os.path.realpath(path))
        if real.parent == real:
            raise ReplayError(path, f"{flag} is the file-system root; name a new folder")
        for other_flag, other, other_real in seen:
            rel = _relation(real, other_real)
            if rel is not None:
                raise ReplayError(
                    path,
                    f"{flag} {rel} the {other_flag} {other}; replay never writes into, over or "
                    f"around its inputs or its other output: choose another {flag}",
                )
        seen.append((flag, path, real))
    check_bag_output(Path(out), overwrite)
    if learn_out is not None:
        check_adapted_output(Path(learn_out), overwrite)


def _remove_stale_temps(target: Path, infix: str) -> None:
    """Remove the temporary folders ``.<name><infix><12 hex>`` beside ``target`` that a
    killed writer left. Only with ``target``'s lock held: then no live writer owns one."""
    pattern = re.compile(re.escape(f".{target.name}{infix}") + "[0-9a-f]{12}")
    try:
        entries = list(target.parent.iterdir())
    except OSError:
        return
    for p in entries:
        if pattern.fullmatch(p.name) and p.is_dir() and not p.is_symlink():
            shutil.rmtree(p, ignore_errors=True)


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
        self._open(path, config)
        info_topic = image_topic.rsplit("/", 1)[0] + "/camera_info"
        add = self._add
        self.conn = {
            "costmap": add(COSTMAP_TOPIC, "nav_msgs/msg/OccupancyGrid"),
            "cost_image": add(COST_IMAGE_TOPIC, "sensor_msgs/msg/Image"),
            "image": add(image_topic, "sensor_msgs/msg/Image"),
            "camera_info": add(info_topic, "sensor_msgs/msg/CameraInfo"),
            "tf": add("/tf", "tf2_msgs/msg/TFMessage"),
            "tf_static": add("/tf_static", "tf2_msgs/msg/TFMessage"),
        }
        self.counts = dict.fromkeys(self.conn, 0)

    def _open(self, path: Path, config: RuntimeConfig) -> None:
        """Open the MCAP writer (no connection yet)."""
        from rosbags.rosbag2 import StoragePlugin, Writer
        from rosbags.typesys import Stores, get_typestore

        self.ts = get_typestore(Stores.ROS2_HUMBLE)
        self.T = self.ts.types
        self.config = config
        self.writer = Writer(Path(path), version=9, storage_plugin=StoragePlugin.MCAP)
        self.writer.open()
        self._static_done = False
        self.path = Path(path)
        # A picture of the drive (preview.png in the bag folder): the input images of the
        # last few frames are kept so the output of the processed one can be drawn over it.
        self.preview = PreviewSheet()
        self._recent: dict[Any, NDArray[np.uint8]] = {}
        self._keep = 4  # input images kept for the preview

    def _add(self, topic: str, msgtype: str) -> Any:
        return self.writer.add_connection(topic, msgtype, typestore=self.ts)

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
        if not self._static_done:
            self._static_tf(frame.stamp, [(frame.camera.frame_id, T_base_camera)])
        self._input(frame, frame.stamp, "image", "camera_info")

    def _static_tf(self, t: float, cameras: Sequence[tuple[str, NDArray[np.float64]]]) -> None:
        """/tf_static: base_link -> each (camera frame, T_base_camera), one message."""
        T = self.T
        tfs = [self._tf(t, self.config.base_frame, frame_id, M) for frame_id, M in cameras]
        self._write(
            "tf_static", t, T["tf2_msgs/msg/TFMessage"](transforms=tfs), "tf2_msgs/msg/TFMessage"
        )
        self._static_done = True

    def _input(self, frame: ImageFrame, recent_key: Any, image_key: str, info_key: str) -> None:
        """One input frame as an rgb8 Image and its CameraInfo, kept for the preview."""
        T = self.T
        cam = frame.camera
        img = np.ascontiguousarray(frame.image, dtype=np.uint8)
        self._recent[recent_key] = img
        while len(self._recent) > self._keep:
            self._recent.pop(next(iter(self._recent)))
        h, w = img.shape[:2]
        self._write(
            image_key,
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
            info_key,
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

    def _grid(self, out: RuntimeOutput, data: NDArray[np.int8]) -> Any:
        """An OccupancyGrid of ``out``'s grid (frame, stamp, size, origin) holding
        ``data`` ((height * width,) int8)."""
        T = self.T
        t = out.stamp
        return T["nav_msgs/msg/OccupancyGrid"](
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
            data=np.ascontiguousarray(data, dtype=np.int8),
        )

    def output(self, out: RuntimeOutput) -> None:
        """One processed frame: OccupancyGrid, the uncertainty's OccupancyGrid (a model
        with one), 32FC1 cost image, odom -> base_link tf."""
        self._grids(out)
        self._cost_image("cost_image", out.stamp, out.cost_image, out.camera_frame_id)
        self._base_tf(out.stamp, out.T_odom_base)
        image = self._recent.get(out.stamp)
        if image is not None:
            self.preview.add(image, out)

    def _grids(self, out: RuntimeOutput) -> None:
        """The fused costmap and, with one, the uncertainty grid."""
        t = out.stamp
        self._write("costmap", t, self._grid(out, out.occupancy), "nav_msgs/msg/OccupancyGrid")
        if out.uncertainty_occupancy is not None:
            if "uncertainty" not in self.conn:
                # Added at the first frame that has one: a model without an uncertainty
                # writes no empty topic (MCAP takes a channel before its first message).
                self.conn["uncertainty"] = self._add(
                    UNCERTAINTY_TOPIC, "nav_msgs/msg/OccupancyGrid"
                )
                self.counts["uncertainty"] = 0
            grid = self._grid(out, out.uncertainty_occupancy)
            self._write("uncertainty", t, grid, "nav_msgs/msg/OccupancyGrid")

    def _cost_image(self, key: str, t: float, cost: NDArray[np.float32], frame_id: str) -> None:
        """A (H, W) per-pixel cost as a 32FC1 Image in ``frame_id``."""
        c = np.ascontiguousarray(cost, dtype="<f4")
        h, w = c.shape
        self._write(
            key,
            t,
            self.T["sensor_msgs/msg/Image"](
                header=self._header(t, frame_id),
                height=h,
                width=w,
                encoding="32FC1",
                is_bigendian=0,
                step=w * 4,
                data=c.view(np.uint8).reshape(-1),
            ),
            "sensor_msgs/msg/Image",
        )

    def _base_tf(self, t: float, T_odom_base: NDArray[np.float64]) -> None:
        """/tf odom -> base_link at stamp ``t``."""
        tf = self._tf(t, self.config.odom_frame, self.config.base_frame, T_odom_base)
        msg = self.T["tf2_msgs/msg/TFMessage"](transforms=[tf])
        self._write("tf", t, msg, "tf2_msgs/msg/TFMessage")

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
        broken: the source's bag messages that could not be decoded (skipped).
        cameras: a rig replay's counters per camera (empty for one camera).
        fused: a rig replay's fused maps written (None for one camera).
    """

    stats: RuntimeStats
    latency_s: dict[str, list[float]] = field(default_factory=dict)
    wall_s: float = 0.0
    counts: dict[str, int] = field(default_factory=dict)
    out: Path | None = None
    broken: BrokenMessages = field(default_factory=lambda: BrokenMessages())
    cameras: dict[str, RuntimeStats] = field(default_factory=dict)
    fused: int | None = None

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
        if s.unknown_frames:
            out.insert(
                1,
                f"frames before the first learned model: {s.unknown_frames} (published as "
                "unknown: no model to predict with yet)",
            )
        if self.fused is not None:
            rate = self.fused / self.wall_s if self.wall_s > 0 else float("nan")
            out.append(f"fused maps: {self.fused} ({rate:.1f}/s)")
        for name, cs in self.cameras.items():
            out.append(
                f"camera {name}: {cs.frames_in} in, {cs.processed} processed, "
                f"{cs.replaced} replaced, {cs.skipped} skipped"
            )
        out += self.broken.lines()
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

    A jump of more than ``max_gap_s`` between two consecutive stamps (a paused
    recording, or a camera stamped by another clock than the odometry: 2e9 s apart) is
    not slept through: the clock is re-anchored at the new stamp, ``warn`` is told once
    per jump, and the jump is counted in ``jumps`` / ``skipped_s``. So no single sleep
    is longer than ``max_gap_s``.
    """

    def __init__(
        self,
        late_s: float = 0.05,
        clock: Callable[[], float] = time.perf_counter,
        sleep: Callable[[float], None] = time.sleep,
        max_gap_s: float = 5.0,
        warn: Callable[[str], None] | None = None,
    ) -> None:
        self.late_s, self._clock, self._sleep = float(late_s), clock, sleep
        self.max_gap_s = float(max_gap_s)
        self._warn = warn or logging.getLogger("vstrong.runtime").warning
        self._t0: tuple[float, float] | None = None
        self._first: float | None = None
        self._last: float | None = None
        self.jumps = 0
        """Stamp jumps over ``max_gap_s`` that were not waited for."""
        self.skipped_s = 0.0
        """Stream seconds of those jumps."""

    def elapsed(self, stamp: float) -> float:
        """Stream seconds from the first event to ``stamp``."""
        return 0.0 if self._first is None else stamp - self._first

    def __call__(self, stamp: float) -> bool:
        now = self._clock()
        if self._t0 is None:
            self._t0 = (now, stamp)
            self._first = stamp
        elif self._last is not None and stamp - self._last > self.max_gap_s:
            gap = stamp - self._last
            self.jumps += 1
            self.skipped_s += gap
            self._warn(
                f"--realtime: the stamps jump {gap:.6g} s (from {self._last:.3f} to "
                f"{stamp:.3f} s); not waiting for it (jumps over {self.max_gap_s:g} s are "
                "skipped)"
            )
            self._t0 = (now, stamp)
        self._last = stamp if self._last is None else max(self._last, stamp)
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
    step_after: Callable[[Event], bool] | None = None,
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
        step_after: whether to step after this event (default: after every one); a rig
            replay steps once per frame group, so its cameras' frames are predicted in
            one batch.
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
        hold = step_after is not None and not step_after(ev)
        out = None if late or hold else runtime.step()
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
    inputs: Sequence[tuple[str, Path]] | None = None,
) -> ReplaySummary:
    """Run the runtime over ``source`` and write the output bag ``out`` atomically
    (:func:`_write_bag`), ``out`` and ``learn_out`` locked and checked
    (:func:`_claimed_outputs`, :func:`check_replay_outputs`).

    Args:
        source: the recorded drive (:func:`open_source`).
        predictor: a :class:`vstrong.inference.Predictor`.
        out: the output bag folder.
        config: runtime settings.
        T_base_camera: (4, 4) overrides the source's extrinsics.
        overwrite: replace an existing bag replay wrote (never a recording or another
            folder), or adapted model.
        show_progress: a progress bar on stderr.
        log: rate-limited log of refusals; default one at 5 s per reason.
        pose_lookahead_s: how early each pose is fed; default ``config.max_pose_gap_s``.
        pace: called with each event's stamp before it is fed (None: as fast as possible).
        learner: an :class:`~vstrong.runtime.online.OnlineLearner` fed every event (then
            ``predictor`` is its own); checkpoints to ``learn_out`` every
            ``checkpoint_every_s`` s of stream time and at the end.
        inputs: (flag, path) pairs no output may overlap; default the source's path.
    """
    from vstrong.utils.optional import require
    from vstrong.utils.progress import progress

    require("rosbags", "vstrong replay (writing the output bag)")
    cfg = config or RuntimeConfig()
    T_bc = T_base_camera if T_base_camera is not None else source.T_base_camera
    if T_bc is None:
        raise ReplayError(source.name, "no camera extrinsics in the source; pass --extrinsics")
    # Absolute, so that "." names a folder (and its temporary sibling is beside it).
    out = Path(os.path.abspath(out))
    learn_out = None if learner is None or learn_out is None else Path(os.path.abspath(learn_out))
    inputs = [("--source", Path(source.name))] if inputs is None else list(inputs)
    runtime = Runtime(predictor, T_bc, cfg, log=log or RateLimitedLog(), ego_mask=source.ego_mask)
    lookahead = cfg.max_pose_gap_s if pose_lookahead_s is None else pose_lookahead_s

    def drive(sink: BagSink) -> ReplaySummary:
        name = Path(source.name).name
        bar = progress(
            desc=f"replay {name}", unit="frame", total=source.n_frames, enabled=show_progress
        )
        try:
            return _drive(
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

    with _claimed_outputs(out, overwrite, learn_out, inputs):
        summary, sink = _write_bag(out, source, cfg, drive)
    summary.counts = dict(sink.counts)
    summary.out = out
    summary.broken = source.broken
    return summary


@contextlib.contextmanager
def _claimed_outputs(
    out: Path, overwrite: bool, learn_out: Path | None, inputs: Sequence[tuple[str, Path]]
) -> Iterator[None]:
    """Hold the output locks of ``out`` (and ``learn_out``) while the block runs, after
    checking them again under the locks and removing what killed writers of them left."""
    from vstrong.runtime.online import ADAPTED_TMP_INFIX
    from vstrong.utils.atomic import output_lock

    with contextlib.ExitStack() as locks:
        locks.enter_context(output_lock(out))
        if learn_out is not None:
            locks.enter_context(output_lock(learn_out))
        # Another run may have finished writing them between the first check and the lock.
        check_replay_outputs(out, overwrite, learn_out, inputs)
        _remove_stale_temps(out, _REPLAY_TMP_INFIX)
        if learn_out is not None:
            _remove_stale_temps(learn_out, ADAPTED_TMP_INFIX)
        yield


def _write_bag(
    out: Path,
    source: ReplaySource,
    cfg: RuntimeConfig,
    drive: Callable[[BagSink], ReplaySummary],
    make_sink: Callable[[Path], BagSink] | None = None,
) -> tuple[ReplaySummary, BagSink]:
    """``drive`` into a bag in a temporary folder beside ``out``, marked as replay's own
    and renamed into place when complete (nothing of it is left when ``drive`` fails).
    ``make_sink`` opens the sink of a bag folder (default: one camera's :class:`BagSink`)."""
    import vstrong
    from vstrong.utils.atomic import atomic_write_text, make_temp_dir, replace_dir

    tmp = make_temp_dir(out.parent, f".{out.name}{_REPLAY_TMP_INFIX}")
    try:
        bag_dir = tmp / out.name
        if make_sink is None:
            sink = BagSink(bag_dir, source.image_topic, cfg)
        else:
            sink = make_sink(bag_dir)
        summary = drive(sink)
        sink.close()
        marker = {
            "format": REPLAY_FORMAT,
            "version": 1,
            "vstrong_version": vstrong.__version__,
            "source": source.name,
            # What the costmap's 100 means: cost at or above this.
            "lethal_probability": cfg.costmap.lethal_probability,
            # What an uncertain cell became in it (a model with an uncertainty).
            "uncertainty_policy": cfg.costmap.uncertainty_policy,
            "uncertainty_threshold": cfg.costmap.uncertainty_threshold,
        }
        atomic_write_text(bag_dir / REPLAY_MARKER, json.dumps(marker, indent=1) + "\n")
        replace_dir(bag_dir, out)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return summary, sink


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
    step_after: Callable[[Event], bool] | None = None,
    camera_of: Callable[[ImageFrame], str | None] | None = None,
) -> ReplaySummary:
    """The replay loop into ``sink``, feeding a learner (if any) and saving its model.
    ``step_after`` as :func:`run_loop`'s; ``camera_of``: a frame's rig camera, given to
    the learner (a rig replay's)."""

    def on_frame(f: ImageFrame) -> None:
        sink.frame(f, T_bc)
        if learner is not None:
            if camera_of is None:
                learner.add_frame(f)
            else:
                learner.add_frame(f, camera=camera_of(f))

    if learner is None:
        return run_loop(
            runtime, events, on_frame, sink.output, pace, on_event, step_after=step_after
        )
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
            step_after=step_after,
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
