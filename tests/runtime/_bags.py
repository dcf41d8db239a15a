"""Small ROS 1 / ROS 2 bags written with ``rosbags`` for the replay tests."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from tests.support.rosbag import Message, Messages
from vstrong.geometry import make_se3, rotation_about_z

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
    b = Messages(kind == "ros1")
    static = [b.transform(POSE_T[0], "base_link", CAMERA_FRAME, T_BASE_CAMERA)]
    msgs: list[Message] = [b.tf(POSE_T[0], "/tf_static", static)]
    for i, t in enumerate(IMAGE_T):
        w, h = image_size(i, change_at)
        f = 0.8 * w
        # camera_info just before its image, so the image finds it in bag order.
        intrinsics = (f, f, (w - 1) / 2, (h - 1) / 2)
        msgs.append(b.camera_info(t - 0.001, INFO, CAMERA_FRAME, (w, h), intrinsics, np.zeros(5)))
        msgs.append(b.image(t, IMAGE, CAMERA_FRAME, image_at(i, w, h), "rgb8"))
        if depth_skip is not None and i != depth_skip:
            d = np.full((h, w), DEPTH_M, "<f4")
            msgs.append(b.image(t + 0.01, DEPTH, CAMERA_FRAME, d, "32FC1"))
    msgs += [b.odometry(t, ODOM, odom_pose(float(t))) for t in POSE_T]
    return b.write(path, kind, msgs)
