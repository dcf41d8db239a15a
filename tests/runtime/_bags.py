"""Small ROS 1 / ROS 2 bags written with ``rosbags`` for the replay tests."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from tests.support.rosbag import typestore
from vstrong.geometry import make_se3, rotation_about_z, rotation_to_quat

IMAGE = "/cam/image_raw"
INFO = "/cam/camera_info"
ODOM = "/odom"
DEPTH = "/cam/depth"
DEPTH_M = 4.0
IMAGE_T = 50.0 + 0.1 * np.arange(1, 7)  # 6 images inside the poses' 50.0 .. 51.0 s
POSE_T = 50.0 + 0.05 * np.arange(21)
CAMERA_FRAME = "cam_optical"
# base_link -> cam_optical: 1.4 m up, 0.3 m ahead, pitched down 30 degrees (optical axes).
_c, _s = np.cos(np.radians(30)), np.sin(np.radians(30))
_R_FWD = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
_R_PITCH = np.array([[_c, 0.0, _s], [0.0, 1.0, 0.0], [-_s, 0.0, _c]])
T_BASE_CAMERA = make_se3(_R_PITCH @ _R_FWD, [0.3, 0.0, 1.4])


def odom_pose(t: float) -> np.ndarray:
    s = t - 50.0
    return make_se3(rotation_about_z(0.3 * s), [1.5 * s, 0.2 * s, 0.0])


def image_size(i: int, change_at: int | None) -> tuple[int, int]:
    """(W, H) of image i: 32x24, or 48x36 from ``change_at`` on."""
    return (48, 36) if change_at is not None and i >= change_at else (32, 24)


def image_at(i: int, w: int, h: int) -> np.ndarray:
    return np.random.default_rng(i).integers(0, 256, (h, w, 3), dtype=np.uint8)


def write_bag(
    path: Path, kind: str, change_at: int | None = None, depth_skip: int | None = None
) -> Path:
    """``kind``: ros1, ros2-sqlite3 or ros2-mcap. Images (rgb8), camera_info (size change at
    image ``change_at``), nav_msgs/Odometry odom -> base_link, /tf_static base_link ->
    cam_optical. With ``depth_skip``: 32FC1 depth (DEPTH_M metres, 10 ms after each image)
    on DEPTH for every image but that one."""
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

    def quat(M: np.ndarray):
        q = rotation_to_quat(M[:3, :3])
        return T["geometry_msgs/msg/Quaternion"](x=q[1], y=q[2], z=q[3], w=q[0])

    msgs: list[tuple[float, str, str, object]] = []
    tf = T["geometry_msgs/msg/TransformStamped"](
        header=header(POSE_T[0], "base_link"),
        child_frame_id=CAMERA_FRAME,
        transform=T["geometry_msgs/msg/Transform"](
            translation=T["geometry_msgs/msg/Vector3"](
                x=T_BASE_CAMERA[0, 3], y=T_BASE_CAMERA[1, 3], z=T_BASE_CAMERA[2, 3]
            ),
            rotation=quat(T_BASE_CAMERA),
        ),
    )
    msgs.append(
        (
            POSE_T[0],
            "/tf_static",
            "tf2_msgs/msg/TFMessage",
            T["tf2_msgs/msg/TFMessage"](transforms=[tf]),
        )
    )
    for i, t in enumerate(IMAGE_T):
        w, h = image_size(i, change_at)
        f = 0.8 * w
        K = np.array([f, 0, (w - 1) / 2, 0, f, (h - 1) / 2, 0, 0, 1], dtype=np.float64)
        P = np.array([f, 0, (w - 1) / 2, 0, 0, f, (h - 1) / 2, 0, 0, 0, 1, 0], np.float64)
        kw = (
            {"D": np.zeros(5), "K": K, "R": np.eye(3).ravel(), "P": P}
            if ros1
            else {"d": np.zeros(5), "k": K, "r": np.eye(3).ravel(), "p": P}
        )
        info = T["sensor_msgs/msg/CameraInfo"](
            header=header(t, CAMERA_FRAME),
            height=h,
            width=w,
            distortion_model="plumb_bob",
            **kw,
            binning_x=0,
            binning_y=0,
            roi=T["sensor_msgs/msg/RegionOfInterest"](
                x_offset=0, y_offset=0, height=0, width=0, do_rectify=False
            ),
        )
        # camera_info just before its image, so the image finds it in bag order.
        msgs.append((t - 0.001, INFO, "sensor_msgs/msg/CameraInfo", info))
        img = T["sensor_msgs/msg/Image"](
            header=header(t, CAMERA_FRAME),
            height=h,
            width=w,
            encoding="rgb8",
            is_bigendian=0,
            step=w * 3,
            data=image_at(i, w, h).ravel(),
        )
        msgs.append((t, IMAGE, "sensor_msgs/msg/Image", img))
        if depth_skip is not None and i != depth_skip:
            d = np.full((h, w), DEPTH_M, "<f4")
            depth = T["sensor_msgs/msg/Image"](
                header=header(t + 0.01, CAMERA_FRAME),
                height=h,
                width=w,
                encoding="32FC1",
                is_bigendian=0,
                step=w * 4,
                data=d.view(np.uint8).ravel(),
            )
            msgs.append((t + 0.01, DEPTH, "sensor_msgs/msg/Image", depth))
    cov = np.zeros(36)
    zero = T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0)
    for t in POSE_T:
        M = odom_pose(float(t))
        odom = T["nav_msgs/msg/Odometry"](
            header=header(t, "odom"),
            child_frame_id="base_link",
            pose=T["geometry_msgs/msg/PoseWithCovariance"](
                pose=T["geometry_msgs/msg/Pose"](
                    position=T["geometry_msgs/msg/Point"](x=M[0, 3], y=M[1, 3], z=M[2, 3]),
                    orientation=quat(M),
                ),
                covariance=cov,
            ),
            twist=T["geometry_msgs/msg/TwistWithCovariance"](
                twist=T["geometry_msgs/msg/Twist"](linear=zero, angular=zero), covariance=cov
            ),
        )
        msgs.append((t, ODOM, "nav_msgs/msg/Odometry", odom))
    if ros1:
        from rosbags.rosbag1 import Writer

        writer = Writer(path)
        writer.open()
        conns = {}
        for _, topic, mt, _ in msgs:
            if topic not in conns:
                conns[topic] = writer.add_connection(topic, mt, typestore=ts)
    else:
        from rosbags.rosbag2 import StoragePlugin, Writer

        plugin = StoragePlugin.MCAP if kind == "ros2-mcap" else StoragePlugin.SQLITE3
        writer = Writer(path, version=9, storage_plugin=plugin)
        writer.open()
        conns = {}
        for _, topic, mt, _ in msgs:
            if topic not in conns:
                conns[topic] = writer.add_connection(topic, mt, typestore=ts)
    for t, topic, mt, m in sorted(msgs, key=lambda x: x[0]):
        writer.write(conns[topic], round(t * 1e9), ser(m, mt))
    writer.close()
    return path
