"""ROS bags written with ``rosbags`` (ROS 1, ROS 2 sqlite3 and mcap): known images,
camera info, odometry, TF and depth, with the topic names and times they use."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest

pytest.importorskip("rosbags", reason="rosbags (the 'ros' extra) is not installed")

from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from vstrong.geometry import (
    make_se3,
    rotation_about_z,
    rotation_to_quat,
)

W, H = 32, 24
FX, FY, CX, CY = 20.0, 21.0, 15.5, 11.5
DIST = [-0.1, 0.01, 0.001, -0.002, 0.0]
IMAGE_T = 100.0 + 0.2 * np.arange(1, 10)  # 9 images, inside the poses' 100..102 s
POSE_T = 100.0 + 0.05 * np.arange(41)
# base_link -> camera_link (x forward body frame), then the REP-103 optical rotation.
T_BASE_CAMLINK = make_se3(rotation_about_z(0.1), [0.5, 0.1, 1.2])
T_BODY_OPTICAL = np.array(
    [[0.0, 0.0, 1.0, 0.0], [-1.0, 0.0, 0.0, 0.0], [0.0, -1.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]]
)
T_BASE_FOOTPRINT = make_se3(np.eye(3), [0.0, 0.0, -0.3])
# ROS 1 (RELLIS-3D) topic names.
IMAGE = "/pylon_camera_node/image_raw"
INFO = "/pylon_camera_node/camera_info"
ODOM = "/odometry/filtered"
DEPTH = "/depth/image_raw"


def world_vehicle(t: np.ndarray) -> np.ndarray:
    """(N, 4, 4) T_odom_base_link: 2 m/s forward while turning at 0.2 rad/s."""
    s = t - 100.0
    return make_se3(rotation_about_z(0.2 * s), np.stack([2.0 * s, 0.1 * s, 0 * s], axis=1))


def image_at(i: int) -> np.ndarray:
    rng = np.random.default_rng(i)
    return rng.integers(0, 256, (H, W, 3), dtype=np.uint8)


def depth_at(i: int) -> np.ndarray:
    d = np.full((H, W), 3.0 + 0.5 * i, np.float32)
    d[:4] = np.nan  # unknown (0 in 16UC1)
    return d


def typestore(ros1: bool):
    ts = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    if "tf2_msgs/msg/TFMessage" not in ts.types:
        ts.register(
            get_types_from_msg(
                "geometry_msgs/TransformStamped[] transforms", "tf2_msgs/msg/TFMessage"
            )
        )
    return ts


Message = tuple[float, str, str, object]
"""(bag time in seconds, topic, message type, message)."""


class Messages:
    """Builds the ROS messages the test bags hold, for ROS 1 or ROS 2 type names and
    fields (``D``/``K`` vs ``d``/``k``, ``seq`` in ROS 1 headers)."""

    def __init__(self, ros1: bool) -> None:
        self.ros1 = ros1
        self.ts = typestore(ros1)
        self.T = self.ts.types

    def header(self, t: float, frame: str):
        sec = int(np.floor(t))
        stamp = self.T["builtin_interfaces/msg/Time"](sec=sec, nanosec=round((t - sec) * 1e9))
        kw = {"seq": 0} if self.ros1 else {}
        return self.T["std_msgs/msg/Header"](**kw, stamp=stamp, frame_id=frame)

    def quaternion(self, M: np.ndarray, q: np.ndarray | None = None):
        """The rotation of ``M`` (or the (w, x, y, z) quaternion ``q`` as given)."""
        q = rotation_to_quat(M[:3, :3]) if q is None else q
        return self.T["geometry_msgs/msg/Quaternion"](x=q[1], y=q[2], z=q[3], w=q[0])

    def point(self, M: np.ndarray, kind: str = "Point"):
        return self.T[f"geometry_msgs/msg/{kind}"](x=M[0, 3], y=M[1, 3], z=M[2, 3])

    def transform(self, t: float, parent: str, child: str, M: np.ndarray):
        return self.T["geometry_msgs/msg/TransformStamped"](
            header=self.header(t, parent),
            child_frame_id=child,
            transform=self.T["geometry_msgs/msg/Transform"](
                translation=self.point(M, "Vector3"), rotation=self.quaternion(M)
            ),
        )

    def tf(self, t: float, topic: str, transforms: list) -> Message:
        mt = "tf2_msgs/msg/TFMessage"
        return (t, topic, mt, self.T[mt](transforms=transforms))

    def image(self, t: float, topic: str, frame: str, data: np.ndarray, encoding: str) -> Message:
        """A raw image message of ``data`` ((H, W, 3) uint8 or (H, W) of any dtype)."""
        h, w = data.shape[:2]
        mt = "sensor_msgs/msg/Image"
        m = self.T[mt](
            header=self.header(t, frame),
            height=h,
            width=w,
            encoding=encoding,
            is_bigendian=0,
            step=data.nbytes // h,
            data=np.ascontiguousarray(data).view(np.uint8).ravel(),
        )
        return (t, topic, mt, m)

    def camera_info(
        self, t: float, topic: str, frame: str, size: tuple[int, int], fx_fy_cx_cy, dist
    ) -> Message:
        w, h = size
        fx, fy, cx, cy = fx_fy_cx_cy
        K = np.array([fx, 0, cx, 0, fy, cy, 0, 0, 1], dtype=np.float64)
        P = np.array([fx, 0, cx, 0, 0, fy, cy, 0, 0, 0, 1, 0], dtype=np.float64)
        D, R = np.asarray(dist, dtype=np.float64), np.eye(3).ravel()
        kw = {"D": D, "K": K, "R": R, "P": P} if self.ros1 else {"d": D, "k": K, "r": R, "p": P}
        mt = "sensor_msgs/msg/CameraInfo"
        m = self.T[mt](
            header=self.header(t, frame),
            height=h,
            width=w,
            distortion_model="plumb_bob",
            **kw,
            binning_x=0,
            binning_y=0,
            roi=self.T["sensor_msgs/msg/RegionOfInterest"](
                x_offset=0, y_offset=0, height=0, width=0, do_rectify=False
            ),
        )
        return (t, topic, mt, m)

    def odometry(self, t: float, topic: str, M: np.ndarray, q: np.ndarray | None = None) -> Message:
        """odom -> base_link at pose ``M`` (``q`` overrides its quaternion), zero twist."""
        T, cov = self.T, np.zeros(36)
        zero = T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0)
        pose = T["geometry_msgs/msg/Pose"](
            position=self.point(M), orientation=self.quaternion(M, q)
        )
        mt = "nav_msgs/msg/Odometry"
        m = T[mt](
            header=self.header(t, "odom"),
            child_frame_id="base_link",
            pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=cov),
            twist=T["geometry_msgs/msg/TwistWithCovariance"](
                twist=T["geometry_msgs/msg/Twist"](linear=zero, angular=zero), covariance=cov
            ),
        )
        return (t, topic, mt, m)

    def write(self, path: Path, kind: str, msgs: list[Message]) -> Path:
        """Write ``msgs`` in time order into a bag of ``kind`` (ros1, ros2-sqlite3,
        ros2-mcap)."""
        if self.ros1:
            from rosbags.rosbag1 import Writer

            writer = Writer(path)
        else:
            from rosbags.rosbag2 import StoragePlugin, Writer

            plugin = StoragePlugin.MCAP if kind == "ros2-mcap" else StoragePlugin.SQLITE3
            writer = Writer(path, version=9, storage_plugin=plugin)
        ser = self.ts.serialize_ros1 if self.ros1 else self.ts.serialize_cdr
        with writer:
            conns = {}
            for _, topic, mt, _ in msgs:
                if topic not in conns:
                    conns[topic] = writer.add_connection(topic, mt, typestore=self.ts)
            for t, topic, mt, m in sorted(msgs, key=lambda x: x[0]):
                writer.write(conns[topic], round(t * 1e9), ser(m, mt))
        return path


def write_bag(
    path: Path,
    kind: str,
    *,
    compressed: bool = False,
    depth: bool = False,
    image_times: np.ndarray = IMAGE_T,
    pose_times: np.ndarray = POSE_T,
    tf_dynamic: bool = True,
    depth_dt: float = 0.01,
    zero_quat_at: int | None = None,
    more: Callable[[Messages], tuple[list[Message], list[Any]]] | None = None,
) -> Path:
    """A bag with images, camera_info, odometry, /tf (odom -> base_link) and /tf_static
    (base_link -> camera_link -> camera_optical, base_link -> base_footprint).
    ``zero_quat_at``: that odometry message gets the invalid quaternion (0, 0, 0, 0).
    ``more(builder)``: further (messages, static transforms) to add (another camera)."""
    b = Messages(kind == "ros1")
    msgs: list[Message] = []
    for i, t in enumerate(image_times):
        rgb = image_at(i)
        if compressed:
            _, buf = cv2.imencode(".png", rgb[..., ::-1])
            mt = "sensor_msgs/msg/CompressedImage"
            m = b.T[mt](
                header=b.header(t, "camera_optical"),
                format="png",
                data=np.frombuffer(buf.tobytes(), np.uint8),
            )
            msgs.append((t, IMAGE, mt, m))
        else:
            msgs.append(b.image(t, IMAGE, "camera_optical", rgb, "rgb8"))
        if depth:
            mm = np.nan_to_num(depth_at(i) * 1000.0, nan=0.0).astype("<u2")
            msgs.append(b.image(t + depth_dt, DEPTH, "camera_optical", mm, "16UC1"))
        msgs.append(b.camera_info(t, INFO, "camera_optical", (W, H), (FX, FY, CX, CY), DIST))
    for k, (t, M) in enumerate(zip(pose_times, world_vehicle(pose_times), strict=True)):
        msgs.append(b.odometry(t, ODOM, M, np.zeros(4) if k == zero_quat_at else None))
        if tf_dynamic:
            msgs.append(b.tf(t, "/tf", [b.transform(t, "odom", "base_link", M)]))
    static = [
        b.transform(0.0, "/base_link", "camera_link", T_BASE_CAMLINK),
        b.transform(0.0, "camera_link", "camera_optical", T_BODY_OPTICAL),
        b.transform(0.0, "base_link", "base_footprint", T_BASE_FOOTPRINT),
    ]
    if more is not None:
        extra, extra_static = more(b)
        msgs += extra
        static += extra_static
    msgs.append(b.tf(pose_times[0] - 0.01, "/tf_static", static))
    return b.write(path, kind, msgs)


# A second camera for rig bags: another size, rate and mount (looking back).
REAR_IMAGE = "/rear/image_raw"
REAR_INFO = "/rear/camera_info"
REAR_W, REAR_H = 40, 30
REAR_K = (25.0, 26.0, 19.5, 14.5)
REAR_T = 100.15 + 0.35 * np.arange(5)  # 5 images at ~2.9 Hz, the front camera's at 5 Hz
T_BASE_REAR = make_se3(rotation_about_z(np.pi), [-0.4, 0.0, 1.0]) @ T_BODY_OPTICAL


def rear_image_at(i: int) -> np.ndarray:
    rng = np.random.default_rng(1000 + i)
    return rng.integers(0, 256, (REAR_H, REAR_W, 3), dtype=np.uint8)


def _rear_camera(b: Messages) -> tuple[list[Message], list[Any]]:
    msgs = []
    for i, t in enumerate(REAR_T):
        msgs.append(b.image(t, REAR_IMAGE, "rear_optical", rear_image_at(i), "rgb8"))
        msgs.append(b.camera_info(t, REAR_INFO, "rear_optical", (REAR_W, REAR_H), REAR_K, [0] * 5))
    return msgs, [b.transform(0.0, "base_link", "rear_optical", T_BASE_REAR)]


def write_rig_bag(path: Path, kind: str) -> Path:
    """The bag of :func:`write_bag` (front camera, odometry, tf_static) plus a rear camera
    (``REAR_IMAGE`` / ``REAR_INFO``, frame ``rear_optical`` at ``T_BASE_REAR``) at its own
    rate, with its own size and intrinsics."""
    return write_bag(path, kind, tf_dynamic=False, more=_rear_camera)
