"""ROS bags written with ``rosbags`` (ROS 1, ROS 2 sqlite3 and mcap): known images,
camera info, odometry, TF and depth, with the topic names and times they use."""

from __future__ import annotations

from pathlib import Path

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
) -> Path:
    """A bag with images, camera_info, odometry, /tf (odom -> base_link) and /tf_static
    (base_link -> camera_link -> camera_optical, base_link -> base_footprint).
    ``zero_quat_at``: that odometry message gets the invalid quaternion (0, 0, 0, 0)."""
    ros1 = kind == "ros1"
    ts = typestore(ros1)
    T = ts.types
    ser = ts.serialize_ros1 if ros1 else ts.serialize_cdr

    def stamp(t: float):
        sec = int(np.floor(t))
        return T["builtin_interfaces/msg/Time"](sec=sec, nanosec=round((t - sec) * 1e9))

    def header(t: float, frame: str):
        kw = {"seq": 0} if ros1 else {}
        return T["std_msgs/msg/Header"](**kw, stamp=stamp(t), frame_id=frame)

    def tfs(t: float, parent: str, child: str, M: np.ndarray):
        q = rotation_to_quat(M[:3, :3])
        return T["geometry_msgs/msg/TransformStamped"](
            header=header(t, parent),
            child_frame_id=child,
            transform=T["geometry_msgs/msg/Transform"](
                translation=T["geometry_msgs/msg/Vector3"](x=M[0, 3], y=M[1, 3], z=M[2, 3]),
                rotation=T["geometry_msgs/msg/Quaternion"](x=q[1], y=q[2], z=q[3], w=q[0]),
            ),
        )

    if ros1:
        from rosbags.rosbag1 import Writer

        writer = Writer(path)
    else:
        from rosbags.rosbag2 import StoragePlugin, Writer

        plugin = StoragePlugin.MCAP if kind == "ros2-mcap" else StoragePlugin.SQLITE3
        writer = Writer(path, version=9, storage_plugin=plugin)
    msgs: list[tuple[float, str, str, object]] = []
    img_type = "sensor_msgs/msg/CompressedImage" if compressed else "sensor_msgs/msg/Image"
    for i, t in enumerate(image_times):
        rgb = image_at(i)
        if compressed:
            _, buf = cv2.imencode(".png", rgb[..., ::-1])
            m = T[img_type](
                header=header(t, "camera_optical"),
                format="png",
                data=np.frombuffer(buf.tobytes(), np.uint8),
            )
        else:
            m = T[img_type](
                header=header(t, "camera_optical"),
                height=H,
                width=W,
                encoding="rgb8",
                is_bigendian=0,
                step=W * 3,
                data=rgb.ravel(),
            )
        msgs.append((t, IMAGE, img_type, m))
        if depth:
            mm = np.nan_to_num(depth_at(i) * 1000.0, nan=0.0).astype("<u2")
            msgs.append(
                (
                    t + depth_dt,
                    DEPTH,
                    "sensor_msgs/msg/Image",
                    T["sensor_msgs/msg/Image"](
                        header=header(t + depth_dt, "camera_optical"),
                        height=H,
                        width=W,
                        encoding="16UC1",
                        is_bigendian=0,
                        step=W * 2,
                        data=mm.view(np.uint8).ravel(),
                    ),
                )
            )
        K = np.array([FX, 0, CX, 0, FY, CY, 0, 0, 1], dtype=np.float64)
        P = np.array([FX, 0, CX, 0, 0, FY, CY, 0, 0, 0, 1, 0], dtype=np.float64)
        kw = (
            {"D": np.array(DIST), "K": K, "R": np.eye(3).ravel(), "P": P}
            if ros1
            else {"d": np.array(DIST), "k": K, "r": np.eye(3).ravel(), "p": P}
        )
        msgs.append(
            (
                t,
                INFO,
                "sensor_msgs/msg/CameraInfo",
                T["sensor_msgs/msg/CameraInfo"](
                    header=header(t, "camera_optical"),
                    height=H,
                    width=W,
                    distortion_model="plumb_bob",
                    **kw,
                    binning_x=0,
                    binning_y=0,
                    roi=T["sensor_msgs/msg/RegionOfInterest"](
                        x_offset=0, y_offset=0, height=0, width=0, do_rectify=False
                    ),
                ),
            )
        )
    cov = np.zeros(36)
    for k, (t, M) in enumerate(zip(pose_times, world_vehicle(pose_times), strict=True)):
        q = np.zeros(4) if k == zero_quat_at else rotation_to_quat(M[:3, :3])
        pose = T["geometry_msgs/msg/Pose"](
            position=T["geometry_msgs/msg/Point"](x=M[0, 3], y=M[1, 3], z=M[2, 3]),
            orientation=T["geometry_msgs/msg/Quaternion"](x=q[1], y=q[2], z=q[3], w=q[0]),
        )
        zero = T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0)
        msgs.append(
            (
                t,
                ODOM,
                "nav_msgs/msg/Odometry",
                T["nav_msgs/msg/Odometry"](
                    header=header(t, "odom"),
                    child_frame_id="base_link",
                    pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=cov),
                    twist=T["geometry_msgs/msg/TwistWithCovariance"](
                        twist=T["geometry_msgs/msg/Twist"](linear=zero, angular=zero),
                        covariance=cov,
                    ),
                ),
            )
        )
        if tf_dynamic:
            msgs.append(
                (
                    t,
                    "/tf",
                    "tf2_msgs/msg/TFMessage",
                    T["tf2_msgs/msg/TFMessage"](transforms=[tfs(t, "odom", "base_link", M)]),
                )
            )
    msgs.append(
        (
            pose_times[0] - 0.01,
            "/tf_static",
            "tf2_msgs/msg/TFMessage",
            T["tf2_msgs/msg/TFMessage"](
                transforms=[
                    tfs(0.0, "/base_link", "camera_link", T_BASE_CAMLINK),
                    tfs(0.0, "camera_link", "camera_optical", T_BODY_OPTICAL),
                    tfs(0.0, "base_link", "base_footprint", T_BASE_FOOTPRINT),
                ]
            ),
        )
    )
    msgs.sort(key=lambda m: m[0])
    with writer:
        conns = {}
        for _, topic, msgtype, _ in msgs:
            if topic not in conns:
                conns[topic] = writer.add_connection(topic, msgtype, typestore=ts)
        for t, topic, msgtype, m in msgs:
            writer.write(conns[topic], round(t * 1e9), ser(m, msgtype))
    return path
