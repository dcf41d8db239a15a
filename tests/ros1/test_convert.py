"""Message conversions and the tf tree, without a ROS master (genpy messages where rospy
is importable, plain namespaces otherwise)."""

from __future__ import annotations

from types import SimpleNamespace as Msg

import numpy as np
import pytest

from tests.ros1.conftest import ros1_missing
from vstrong.geometry import make_se3, rotation_from_rpy
from vstrong.ros1.convert import (
    camera_from_info,
    frame_from_image,
    pose_from_odometry,
    sec_to_stamp,
    stamp_to_sec,
    transform_matrix,
)
from vstrong.ros1.tf import TfTree
from vstrong.runtime import CameraInfo, PoseSample, RuntimeOutput

needs_msgs = pytest.mark.skipif(ros1_missing() is not None, reason=str(ros1_missing()))


class Time:
    """Stand-in for rospy.Time (secs, nsecs)."""

    def __init__(self, secs: int, nsecs: int) -> None:
        self.secs, self.nsecs = secs, nsecs


def _header(t: float, frame: str = "") -> Msg:
    return Msg(stamp=sec_to_stamp(t, Time), frame_id=frame)


def _tf(parent: str, child: str, T: np.ndarray, t: float) -> Msg:
    from vstrong.geometry import rotation_to_quat

    w, x, y, z = rotation_to_quat(T[:3, :3])
    return Msg(
        header=_header(t, parent),
        child_frame_id=child,
        transform=Msg(
            translation=Msg(x=T[0, 3], y=T[1, 3], z=T[2, 3]), rotation=Msg(x=x, y=y, z=z, w=w)
        ),
    )


def _random_T(rng: np.random.Generator) -> np.ndarray:
    return make_se3(rotation_from_rpy(*rng.uniform(-3, 3, 3)), rng.uniform(-5, 5, 3))


def test_stamps_round_trip_to_the_nanosecond():
    for t in (0.0, 0.1, 1.5e9 + 0.123456789, 12.000000001):
        s = sec_to_stamp(t, Time)
        assert 0 <= s.nsecs < 1_000_000_000
        assert stamp_to_sec(s) == pytest.approx(t, abs=1e-9)
    assert (sec_to_stamp(2.5, Time).secs, sec_to_stamp(2.5, Time).nsecs) == (2, 500_000_000)


def test_transform_matrix_known_answer_and_bad_quaternion():
    # 90 degrees about z: x -> y; quaternion (w, x, y, z) = (cos 45, 0, 0, sin 45).
    s = np.sqrt(0.5)
    T = transform_matrix(Msg(x=1.0, y=2.0, z=3.0), Msg(x=0.0, y=0.0, z=s, w=s))
    np.testing.assert_allclose(T[:3, :3] @ [1, 0, 0], [0, 1, 0], atol=1e-12)
    np.testing.assert_allclose(T[:3, 3], [1, 2, 3])
    # An unnormalised quaternion is normalised; an all-zero one is refused.
    T2 = transform_matrix(Msg(x=1.0, y=2.0, z=3.0), Msg(x=0.0, y=0.0, z=2 * s, w=2 * s))
    np.testing.assert_allclose(T2, T, atol=1e-12)
    with pytest.raises(ValueError, match="no direction"):
        transform_matrix(Msg(x=0, y=0, z=0), Msg(x=0, y=0, z=0, w=0))


def test_odometry_pose_round_trip():
    T = _random_T(np.random.default_rng(1))
    tr = _tf("odom", "base_link", T, 3.25)
    msg = Msg(
        header=tr.header,
        pose=Msg(
            pose=Msg(
                position=Msg(x=T[0, 3], y=T[1, 3], z=T[2, 3]), orientation=tr.transform.rotation
            )
        ),
    )
    pose = pose_from_odometry(msg)
    assert pose.stamp == pytest.approx(3.25)
    np.testing.assert_allclose(pose.T_odom_base, T, atol=1e-12)


def _info(**kw) -> Msg:
    base = dict(
        header=_header(1.0, "/cam_optical"),
        width=4,
        height=3,
        distortion_model="plumb_bob",
        D=[0.1, 0.0, 0.0, 0.0, 0.0],
        K=[2.0, 0, 1.5, 0, 2.0, 1.0, 0, 0, 1],
    )
    return Msg(**{**base, **kw})


def test_camera_info_and_image_frame():
    cam = camera_from_info(_info())
    assert (cam.width, cam.height, cam.frame_id) == (4, 3, "cam_optical")  # no tf1 slash
    np.testing.assert_array_equal(cam.K, [[2, 0, 1.5], [0, 2, 1], [0, 0, 1]])
    assert cam.D == (0.1, 0.0, 0.0, 0.0, 0.0)
    with pytest.raises(ValueError, match="equidistant"):
        camera_from_info(_info(distortion_model="equidistant"))
    with pytest.raises(ValueError, match="K has 4"):
        camera_from_info(_info(K=[1, 2, 3, 4]))
    rgb = np.arange(36, dtype=np.uint8).reshape(3, 4, 3)
    # bgr8 with rows padded to 16 bytes: decoded back to the RGB pixels.
    rows = np.zeros((3, 16), np.uint8)
    rows[:, :12] = rgb[..., ::-1].reshape(3, 12)
    msg = Msg(
        header=_header(2.0),
        height=3,
        width=4,
        encoding="bgr8",
        is_bigendian=0,
        step=16,
        data=rows.tobytes(),
    )
    frame = frame_from_image(msg, False, cam)
    assert frame.stamp == 2.0 and frame.depth is None and frame.camera is cam
    np.testing.assert_array_equal(frame.image, rgb)
    with pytest.raises(ValueError, match="too short"):
        frame_from_image(Msg(**{**msg.__dict__, "data": b"\0" * 10}), False, cam)
    with pytest.raises(ValueError, match="not supported"):
        frame_from_image(Msg(**{**msg.__dict__, "encoding": "yuv422"}), False, cam)


def test_compressed_image_decodes_to_rgb():
    import cv2

    rgb = np.zeros((8, 10, 3), np.uint8)
    rgb[..., 0] = 200  # red
    ok, png = cv2.imencode(".png", rgb[..., ::-1])
    assert ok
    cam = CameraInfo(10, 8, np.eye(3))
    frame = frame_from_image(Msg(header=_header(0.5), format="png", data=png.tobytes()), True, cam)
    np.testing.assert_array_equal(frame.image, rgb)


def test_tf_tree_lookup_through_chains():
    rng = np.random.default_rng(2)
    T_ob, T_bc, T_cx, T_by = (_random_T(rng) for _ in range(4))
    tree = TfTree()
    msg = Msg(
        transforms=[
            _tf("odom", "base_link", T_ob, 1.0),
            _tf("/base_link", "camera_link", T_bc, 0.0),
            _tf("camera_link", "camera_optical", T_cx, 0.0),
            _tf("base_link", "imu", T_by, 0.0),
        ]
    )
    changed = tree.add_message(msg)
    assert [c for c, _ in changed] == ["base_link", "camera_link", "camera_optical", "imu"]
    np.testing.assert_allclose(tree.lookup("base_link", "camera_optical"), T_bc @ T_cx, atol=1e-9)
    np.testing.assert_allclose(tree.lookup("odom", "camera_optical"), T_ob @ T_bc @ T_cx, atol=1e-9)
    # Sideways (through the common parent) and inverse directions.
    np.testing.assert_allclose(
        tree.lookup("imu", "camera_link"), np.linalg.inv(T_by) @ T_bc, atol=1e-9
    )
    np.testing.assert_allclose(
        tree.lookup("camera_optical", "odom"), np.linalg.inv(T_ob @ T_bc @ T_cx), atol=1e-9
    )
    np.testing.assert_allclose(tree.lookup("odom", "odom"), np.eye(4))
    assert tree.lookup("odom", "map") is None
    assert tree.path("odom", "base_link") == ["base_link"]
    assert set(tree.path("imu", "camera_optical")) == {"imu", "camera_link", "camera_optical"}


@needs_msgs
def test_outputs_to_messages_and_back_through_serialisation():
    """OccupancyGrid / 32FC1 Image made from a RuntimeOutput survive genpy serialisation
    with the Nav2 layout (origin corner, row-major from cell (0, 0), -1 unknown)."""
    import io

    import nav_msgs.msg
    import rospy
    import sensor_msgs.msg

    from vstrong.ros1.convert import cost_image, float_image_from_msg, grid_from_msg, occupancy_grid
    from vstrong.runtime import occupancy_from_cost

    cost = np.array([[0.0, 0.5, np.nan], [1.0, 0.25, 0.75]], np.float32)
    img = np.array([[0.1, np.nan], [1.0, 0.0]], np.float32)
    out = RuntimeOutput(
        stamp=12.5,
        frame_id="odom",
        resolution=0.2,
        width=3,
        height=2,
        origin_xy=(-0.3, -0.2),
        cost=cost,
        occupancy=occupancy_from_cost(cost).ravel(),
        cost_image=img,
        camera_frame_id="cam",
        T_odom_base=np.eye(4),
        latency_s={},
    )
    grid = occupancy_grid(out, nav_msgs.msg.OccupancyGrid, rospy.Time)
    image = cost_image(out, sensor_msgs.msg.Image, rospy.Time)
    for msg_cls, msg in ((nav_msgs.msg.OccupancyGrid, grid), (sensor_msgs.msg.Image, image)):
        buf = io.BytesIO()
        msg.serialize(buf)
        back = msg_cls().deserialize(buf.getvalue())
        assert back.header.stamp == rospy.Time(12, 500_000_000)
        if msg_cls is nav_msgs.msg.OccupancyGrid:
            data, origin, res = grid_from_msg(back)
            assert data.tolist() == [0, 100, -1, 100, 25, 100]  # >= 0.5 is lethal
            assert origin == pytest.approx((-0.3, -0.2)) and res == pytest.approx(0.2)
            assert back.info.origin.orientation.w == 1.0 and back.header.frame_id == "odom"
        else:
            assert (back.encoding, back.header.frame_id, back.step) == ("32FC1", "cam", 8)
            np.testing.assert_array_equal(float_image_from_msg(back), img)


@needs_msgs
def test_input_message_writers_round_trip():
    import nav_msgs.msg
    import rospy
    import sensor_msgs.msg

    from vstrong.ros1.convert import camera_info_message, image_message, odometry_message

    cam = CameraInfo(5, 4, [[3.0, 0, 2], [0, 3.0, 1.5], [0, 0, 1]], D=(0.1, -0.01), frame_id="c")
    back = camera_from_info(camera_info_message(cam, 1.0, sensor_msgs.msg.CameraInfo, rospy.Time))
    assert back == CameraInfo(5, 4, cam.K, D=(0.1, -0.01, 0.0, 0.0, 0.0), frame_id="c")
    rgb = np.random.default_rng(0).integers(0, 256, (4, 5, 3), dtype=np.uint8)
    frame = frame_from_image(
        image_message(rgb, "c", 7.25, sensor_msgs.msg.Image, rospy.Time), False, cam
    )
    assert frame.stamp == 7.25
    np.testing.assert_array_equal(frame.image, rgb)
    T = _random_T(np.random.default_rng(3))
    odom = odometry_message(PoseSample(4.5, T), "odom", "base", nav_msgs.msg.Odometry, rospy.Time)
    assert (odom.header.frame_id, odom.child_frame_id) == ("odom", "base")
    np.testing.assert_allclose(pose_from_odometry(odom).T_odom_base, T, atol=1e-12)
