"""ROS 1 messages <-> runtime types.

The readers are duck-typed (any object with the message's fields: genpy messages, or a
``SimpleNamespace`` in tests) and need no rospy; the writers take the message class so the
caller decides where it comes from (``nav_msgs.msg.OccupancyGrid``, ...).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from vstrong.geometry import rotation_to_quat, se3_from_quat_trans
from vstrong.logs.rosbag import decode_image
from vstrong.runtime import CameraInfo, ImageFrame, PoseSample, RuntimeOutput

SUPPORTED_DISTORTION = ("plumb_bob", "rational_polynomial", "none", "")


def stamp_to_sec(stamp: Any) -> float:
    """Seconds of a ROS 1 time (``secs`` / ``nsecs``) as the runtime's float stamp."""
    return float(stamp.secs) + 1e-9 * float(stamp.nsecs)


def sec_to_stamp(t: float, time_cls: Any) -> Any:
    """A ROS 1 time (``time_cls(secs, nsecs)``) for float seconds, rounded to the ns."""
    ns = round(float(t) * 1e9)
    return time_cls(ns // 1_000_000_000, ns % 1_000_000_000)


def frame_name(frame_id: str) -> str:
    """tf2 frame ids carry no leading slash (tf1 ones did)."""
    return frame_id.lstrip("/")


def transform_matrix(translation: Any, rotation: Any) -> NDArray[np.float64]:
    """(4, 4) from a geometry_msgs Vector3 / Point and Quaternion (x, y, z, w fields)."""
    q = np.array([rotation.w, rotation.x, rotation.y, rotation.z], dtype=np.float64)
    n = float(np.linalg.norm(q))
    if not np.isfinite(n) or n < 1e-9:
        raise ValueError(f"quaternion {q.tolist()} (w, x, y, z) has no direction")
    t = np.array([translation.x, translation.y, translation.z], dtype=np.float64)
    return se3_from_quat_trans(q / n, t)


def pose_from_odometry(msg: Any) -> PoseSample:
    """nav_msgs/Odometry -> PoseSample (``pose.pose`` is T_header.frame_id_child_frame_id)."""
    p = msg.pose.pose
    return PoseSample(stamp_to_sec(msg.header.stamp), transform_matrix(p.position, p.orientation))


def camera_from_info(msg: Any) -> CameraInfo:
    """sensor_msgs/CameraInfo (ROS 1 ``K`` / ``D``) -> CameraInfo.

    Raises:
        ValueError: zero size, a K that is not 9 finite numbers, or a distortion model the
            projection does not implement (``equidistant`` fisheye, ...).
    """
    model = (msg.distortion_model or "plumb_bob").lower()
    if model not in SUPPORTED_DISTORTION:
        raise ValueError(
            f"camera_info distortion model {msg.distortion_model!r} is not supported "
            f"(supported: plumb_bob, rational_polynomial)"
        )
    K = np.asarray(msg.K, dtype=np.float64)
    if K.size != 9:
        raise ValueError(f"camera_info K has {K.size} values, expected 9")
    return CameraInfo(
        width=int(msg.width),
        height=int(msg.height),
        K=K.reshape(3, 3),
        distortion_model=model or "plumb_bob",
        D=tuple(float(v) for v in msg.D),
        frame_id=frame_name(msg.header.frame_id),
    )


def image_array(msg: Any, compressed: bool) -> NDArray[np.uint8]:
    """(H, W, 3) uint8 RGB of a sensor_msgs/Image (rgb8, bgr8, rgba8, bgra8, mono8, mono16,
    bayer) or sensor_msgs/CompressedImage (JPEG / PNG). Raises ValueError on bad data."""
    msgtype = "sensor_msgs/CompressedImage" if compressed else "sensor_msgs/Image"
    return decode_image(msg, msgtype, "image")


def frame_from_image(msg: Any, compressed: bool, camera: CameraInfo) -> ImageFrame:
    """Image message + the current camera info -> ImageFrame (depth: flat ground)."""
    return ImageFrame(
        stamp=stamp_to_sec(msg.header.stamp), image=image_array(msg, compressed), camera=camera
    )


def occupancy_grid(
    out: RuntimeOutput, grid_cls: Any, time_cls: Any, data: NDArray[np.int8] | None = None
) -> Any:
    """RuntimeOutput -> nav_msgs/OccupancyGrid (origin at cell (0, 0)'s outer corner, yaw 0,
    data row-major from that cell, 0..100 and -1 unknown).

    Args:
        out: the runtime's output (grid, frame, stamp).
        grid_cls, time_cls: ``nav_msgs.msg.OccupancyGrid``, ``rospy.Time``.
        data: (height * width,) int8 values on ``out``'s grid; default ``out.occupancy``
            (``out.uncertainty_occupancy`` gives the uncertainty's grid).
    """
    msg = grid_cls()
    msg.header.stamp = sec_to_stamp(out.stamp, time_cls)
    msg.header.frame_id = out.frame_id
    msg.info.map_load_time = msg.header.stamp
    msg.info.resolution = float(out.resolution)
    msg.info.width = int(out.width)
    msg.info.height = int(out.height)
    msg.info.origin.position.x = float(out.origin_xy[0])
    msg.info.origin.position.y = float(out.origin_xy[1])
    msg.info.origin.position.z = 0.0
    msg.info.origin.orientation.w = 1.0
    # genpy packs int8[] from a sequence of ints; bytes would be taken as uint8.
    values = out.occupancy if data is None else data
    msg.data = np.asarray(values, dtype=np.int8).tolist()
    return msg


def cost_image(out: RuntimeOutput, image_cls: Any, time_cls: Any) -> Any:
    """RuntimeOutput -> sensor_msgs/Image 32FC1 (cost in [0, 1], NaN unknown), in the
    camera's frame."""
    cost = np.ascontiguousarray(out.cost_image, dtype="<f4")
    msg = image_cls()
    msg.header.stamp = sec_to_stamp(out.stamp, time_cls)
    msg.header.frame_id = out.camera_frame_id
    msg.height, msg.width = int(cost.shape[0]), int(cost.shape[1])
    msg.encoding = "32FC1"
    msg.is_bigendian = 0
    msg.step = 4 * msg.width
    msg.data = cost.tobytes()
    return msg


def grid_from_msg(msg: Any) -> tuple[NDArray[np.int8], tuple[float, float], float]:
    """nav_msgs/OccupancyGrid -> ((height * width,) int8 data, origin (x, y), resolution)."""
    data = np.asarray(msg.data, dtype=np.int8)
    if data.size != int(msg.info.width) * int(msg.info.height):
        raise ValueError(f"grid data has {data.size} cells, not {msg.info.width}x{msg.info.height}")
    origin = (float(msg.info.origin.position.x), float(msg.info.origin.position.y))
    return data, origin, float(msg.info.resolution)


def float_image_from_msg(msg: Any) -> NDArray[np.float32]:
    """sensor_msgs/Image 32FC1 -> (H, W) float32."""
    if msg.encoding.upper() != "32FC1":
        raise ValueError(f"expected a 32FC1 image, got {msg.encoding!r}")
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    raw = np.frombuffer(bytes(msg.data), np.uint8)
    if step < 4 * w or raw.size < step * h:
        raise ValueError(f"image data too short: {raw.size} bytes for {w}x{h}, step {step}")
    rows = np.ascontiguousarray(raw[: step * h].reshape(h, step)[:, : 4 * w])
    return rows.view(">f4" if msg.is_bigendian else "<f4").reshape(h, w).astype(np.float32)


def image_message(
    rgb: NDArray[np.uint8], frame_id: str, stamp: float, image_cls: Any, time_cls: Any
) -> Any:
    """(H, W, 3) uint8 RGB -> sensor_msgs/Image rgb8 (what a camera driver publishes)."""
    rgb = np.ascontiguousarray(rgb, dtype=np.uint8)
    msg = image_cls()
    msg.header.stamp = sec_to_stamp(stamp, time_cls)
    msg.header.frame_id = frame_id
    msg.height, msg.width = int(rgb.shape[0]), int(rgb.shape[1])
    msg.encoding = "rgb8"
    msg.is_bigendian = 0
    msg.step = 3 * msg.width
    msg.data = rgb.tobytes()
    return msg


def camera_info_message(camera: CameraInfo, stamp: float, info_cls: Any, time_cls: Any) -> Any:
    """CameraInfo -> sensor_msgs/CameraInfo (plumb_bob, R identity, P from K)."""
    K = np.asarray(camera.K, dtype=np.float64)
    msg = info_cls()
    msg.header.stamp = sec_to_stamp(stamp, time_cls)
    msg.header.frame_id = camera.frame_id
    msg.width, msg.height = int(camera.width), int(camera.height)
    msg.distortion_model = "plumb_bob"
    msg.D = list(camera.D[:5]) + [0.0] * (5 - len(camera.D[:5]))
    msg.K = [float(v) for v in K.ravel()]
    msg.R = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
    msg.P = [float(v) for v in np.hstack([K, np.zeros((3, 1))]).ravel()]
    return msg


def odometry_message(
    pose: PoseSample, odom_frame: str, base_frame: str, odom_cls: Any, time_cls: Any
) -> Any:
    """PoseSample -> nav_msgs/Odometry (``pose.pose`` = T_odom_base, zero twist)."""
    T = np.asarray(pose.T_odom_base, dtype=np.float64)
    w, x, y, z = (float(v) for v in rotation_to_quat(T[:3, :3]))
    msg = odom_cls()
    msg.header.stamp = sec_to_stamp(pose.stamp, time_cls)
    msg.header.frame_id = odom_frame
    msg.child_frame_id = base_frame
    p = msg.pose.pose
    p.position.x, p.position.y, p.position.z = (float(v) for v in T[:3, 3])
    p.orientation.w, p.orientation.x, p.orientation.y, p.orientation.z = w, x, y, z
    return msg
