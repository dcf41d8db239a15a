"""The node's callbacks and worker step without a master (a stand-in rospy module and a
stand-in predictor): bad messages, frames before camera_info, a changed camera, NaN
costs, tf poses and tf extrinsics, and giving up when the extrinsics never come."""

from __future__ import annotations

import io
from types import SimpleNamespace

import numpy as np
import pytest

from tests.ros1.conftest import ros1_missing
from tests.ros1.helpers import tf_message
from vstrong.geometry import make_se3, rotation_about_z

pytestmark = pytest.mark.skipif(ros1_missing() is not None, reason=str(ros1_missing()))


class FakeRospy:
    """What Ros1Node uses of rospy, recording the log and the shutdown."""

    def __init__(self) -> None:
        import rospy

        self.Time = rospy.Time
        self.lines: list[tuple[str, str]] = []
        self.shutdown_reason: str | None = None

    def _log(self, level: str):
        return lambda msg, *a: self.lines.append((level, msg))

    def __getattr__(self, name: str):
        if name.startswith("log"):
            level = name[3:].split("_")[0]
            if name.endswith("_throttle"):
                return lambda period, msg: self.lines.append((level, msg))
            return self._log(level)
        raise AttributeError(name)

    def signal_shutdown(self, reason: str) -> None:
        self.shutdown_reason = reason

    def is_shutdown(self) -> bool:
        return self.shutdown_reason is not None


class Recorder:
    def __init__(self) -> None:
        self.msgs: list[object] = []

    def publish(self, msg: object) -> None:
        # Serialise as rospy would: a message that cannot be sent fails here.
        msg.serialize(io.BytesIO())  # type: ignore[attr-defined]
        self.msgs.append(msg)


class StripesPredictor:
    """Cost = column / width (a known answer); NaN in the first column when asked."""

    def __init__(self) -> None:
        self.nan = False

    def __call__(self, image: np.ndarray) -> SimpleNamespace:
        h, w = image.shape[:2]
        cost = np.tile(np.arange(w, dtype=np.float32) / w, (h, 1))
        if self.nan:
            cost[:, 0] = np.nan
        return SimpleNamespace(cost=cost)


# A forward camera (REP 103 optical frame) 0.5 m ahead of base_link, 1.5 m up.
T_BC = make_se3(np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]]), [0.5, 0.0, 1.5])


def _node(**params):
    from vstrong.ros1 import Ros1Node, build_config

    base = {"model": "/m", "runtime": {"costmap": {"extent_x": 10.0, "extent_y": 10.0}}}
    config = build_config([("test", {**base, **params})])
    rospy = FakeRospy()
    node = Ros1Node(config, StripesPredictor(), rospy)
    node.pub_grid, node.pub_image = Recorder(), Recorder()
    return node, rospy


def _msgs():
    import nav_msgs.msg
    import rospy
    import sensor_msgs.msg

    from vstrong.ros1.convert import camera_info_message, image_message, odometry_message
    from vstrong.runtime import CameraInfo, PoseSample

    def info(w=32, h=24, f=20.0):
        cam = CameraInfo(w, h, [[f, 0, w / 2], [0, f, h / 2], [0, 0, 1]], frame_id="cam")
        return camera_info_message(cam, 0.0, sensor_msgs.msg.CameraInfo, rospy.Time)

    def image(t, w=32, h=24):
        rgb = np.full((h, w, 3), 100, np.uint8)
        return image_message(rgb, "cam", t, sensor_msgs.msg.Image, rospy.Time)

    def odom(t):
        T = make_se3(rotation_about_z(0.1 * t), [t, 0.0, 0.0])
        return odometry_message(
            PoseSample(t, T), "odom", "base_link", nav_msgs.msg.Odometry, rospy.Time
        )

    return info, image, odom


def test_node_keeps_going_through_bad_input():
    node, rospy = _node(T_base_camera=T_BC.tolist())
    info, image, odom = _msgs()
    node.on_image(image(0.0))  # before camera_info: dropped, counted
    assert node.counters["frames_before_camera_info"] == 1
    node.on_camera_info(info())
    assert node._make_runtime()
    for t in np.arange(0.0, 1.01, 0.05):
        node.on_odometry(odom(float(t)))
    node.on_image(image(0.1))
    assert node.drain() == 1
    grid, cost_img = node.pub_grid.msgs[-1], node.pub_image.msgs[-1]
    assert (grid.info.width, grid.info.height, grid.header.frame_id) == (50, 50, "odom")
    assert abs(grid.header.stamp.to_sec() - 0.1) < 1e-9
    from vstrong.ros1.convert import float_image_from_msg

    np.testing.assert_allclose(float_image_from_msg(cost_img)[0], np.arange(32) / 32)

    bad = image(0.2)
    bad.encoding = "yuv422"
    node.on_image(bad)  # undecodable: counted, nothing queued
    node.on_image(image(0.3, w=16))  # size differs from camera_info: the runtime skips it
    assert node.drain() == 0
    assert node.counters["bad_messages"] == 1
    assert node.runtime.stats.skipped_bad_frame == 1

    node.on_image(image(0.05))  # older than the last processed one (0.1)
    node.on_image(image(0.4))
    node.predictor.nan = True
    node.on_image(image(0.45))  # replaces 0.4 before the worker runs (newest wins)
    assert node.drain() == 1
    assert node.runtime.stats.skipped_out_of_order == 1
    assert node.runtime.stats.replaced == 1
    assert node.runtime.stats.nonfinite_pixels == 24
    assert np.isnan(float_image_from_msg(node.pub_image.msgs[-1])[:, 0]).all()

    node.on_camera_info(info(w=40, h=30, f=25.0))  # a new camera: the projector is rebuilt
    node.on_image(image(0.6, w=40, h=30))
    assert node.drain() == 1
    assert node.runtime.stats.camera_changes == 1
    assert node.pub_image.msgs[-1].width == 40
    node.on_image(image(2.0, w=40, h=30))  # no odometry that late yet: waits
    assert node.drain() == 0 and node.runtime.pending is not None
    node.on_odometry(odom(2.05))  # 1.0 -> 2.05 is beyond the pose gap: skipped, not stuck
    assert node.drain() == 0 and node.runtime.pending is None
    assert node.runtime.stats.skipped_gap == 1
    node._log_stats(force=True)
    assert any("costmaps/s" in m and "skipped" in m for _, m in rospy.lines)
    assert rospy.shutdown_reason is None


def test_tf_pose_source_and_extrinsics_from_tf_static():
    from vstrong.geometry import se3_inverse

    node, _ = _node(pose_source="tf", runtime={"base_frame": "base_link"})
    info, image, _ = _msgs()
    node.on_camera_info(info())
    assert not node._make_runtime()  # no tf yet: keep waiting
    T_link = make_se3(rotation_about_z(0.2), [0.1, 0.0, 0.5])
    static = tf_message("base_link", "camera_link", T_link, 0.0)
    static.transforms += tf_message(
        "camera_link", "cam", se3_inverse(T_link) @ T_BC, 0.0
    ).transforms
    node.on_tf_static(static)
    assert node._make_runtime()
    np.testing.assert_allclose(node.runtime.T_base_camera, T_BC, atol=1e-12)
    # odom -> base_footprint moves; base_footprint -> base_link is static.
    node.on_tf_static(
        tf_message("base_footprint", "base_link", make_se3(np.eye(3), [0, 0, 0.3]), 0.0)
    )
    for t in (0.0, 0.1, 0.2):
        node.on_tf(tf_message("odom", "base_footprint", make_se3(np.eye(3), [t, 0, 0]), t))
    node.on_tf(tf_message("base_link", "imu", np.eye(4), 0.15))  # not on the chain: no pose
    node.on_image(image(0.05))
    assert node.drain() == 1
    np.testing.assert_allclose(node.pub_grid.msgs[-1].header.stamp.to_sec(), 0.05)
    assert node.runtime.stats.poses_in == 3
    np.testing.assert_allclose(node.runtime.poses.lookup(0.1, 1.0)[1][:3, 3], [0.1, 0, 0.3])


def test_gives_up_when_the_extrinsics_never_come():
    node, rospy = _node(tf_wait_s=0.01)
    info, _, _ = _msgs()
    node.on_camera_info(info())
    node._started -= 1.0
    assert not node._make_runtime()
    assert "no tf from base_link to the camera frame cam" in node.error
    assert rospy.shutdown_reason == node.error


def test_learning_with_an_unreadable_model_gives_up(tmp_path):
    """The learner is built with the runtime (it needs the extrinsics); a model it cannot
    read stops the node with the reason instead of killing the worker silently."""
    from vstrong.ros1 import Ros1Node, build_config

    config = build_config(
        [
            (
                "test",
                {"model": str(tmp_path / "missing"), "learn": True, "T_base_camera": T_BC.tolist()},
            )
        ]
    )
    rospy = FakeRospy()
    node = Ros1Node(config, None, rospy)
    info, _, _ = _msgs()
    node.on_camera_info(info())
    assert not node._make_runtime() and node.runtime is None and node.learner is None
    assert node.error.startswith("cannot start learning: ") and "missing" in node.error
    assert rospy.shutdown_reason == node.error
    with pytest.raises(ValueError, match="predictor"):
        Ros1Node(build_config([("test", {"model": "/m"})]), None, rospy)
