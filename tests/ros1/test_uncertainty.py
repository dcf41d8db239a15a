"""The node's uncertainty: the ``uncertainty_topic`` and costmap policy keys, the second
OccupancyGrid published beside the costmap (a stand-in rospy, then the real node against
roscore), and nothing on it for a model without uncertainty."""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from tests.ros1.conftest import ros1_missing, stop_group
from tests.ros1.helpers import Inbox, start_node, wait_until, write_params
from tests.ros1.test_node_logic import T_BC, FakeRospy, Recorder, StripesPredictor, _msgs
from tests.runtime._memory import save_checkpoint_with_memory
from vstrong.ros1.config import Ros1Config, build_config, read_params_file
from vstrong.utils.config import ConfigFieldError

ROOT = Path(__file__).resolve().parents[2]


def test_uncertainty_keys_default_parse_and_refuse(tmp_path) -> None:
    assert Ros1Config().uncertainty_topic == "/vstrong/uncertainty"
    assert Ros1Config().runtime.costmap.uncertainty_policy == "cost"
    p = tmp_path / "p.yaml"
    p.write_text(
        "model: /m\nuncertainty_topic: /robot/unfamiliar\n"
        "runtime:\n  costmap: {uncertainty_policy: lethal, uncertainty_threshold: 0.7}\n"
    )
    cfg = build_config([(str(p), read_params_file(p))])
    assert cfg.uncertainty_topic == "/robot/unfamiliar"
    cm = cfg.runtime.costmap
    assert (cm.uncertainty_policy, cm.uncertainty_threshold) == ("lethal", 0.7)
    for layer, match in [
        ({"uncertainty_topic": ""}, "uncertainty_topic.*topic name"),
        ({"runtime": {"costmap": {"uncertainty_policy": "worry"}}}, r"costmap\.uncertainty_policy"),
        ({"runtime": {"costmap": {"uncertainty_threshold": 0.0}}}, r"uncertainty_threshold"),
    ]:
        with pytest.raises(ConfigFieldError, match=match) as e:
            build_config([("ROS parameters /vstrong/", {"model": "/m", **layer})])
        assert str(e.value).startswith("ROS parameters /vstrong/: ")


def test_the_example_params_file_sets_the_uncertainty_keys() -> None:
    doc = read_params_file(ROOT / "docs" / "ros1" / "vstrong_params.yaml")
    cfg = build_config([("example", doc)])
    assert doc["uncertainty_topic"] == cfg.uncertainty_topic == "/vstrong/uncertainty"
    assert doc["runtime"]["costmap"]["uncertainty_policy"] == "cost"
    assert cfg.runtime.costmap.uncertainty_threshold == 0.5


class UncertainStripes(StripesPredictor):
    """StripesPredictor's cost and an uncertainty of row / height (rising down the image)."""

    def __call__(self, image: np.ndarray) -> SimpleNamespace:
        pred = super().__call__(image)
        h, w = image.shape[:2]
        pred.uncertainty = np.tile((np.arange(h, dtype=np.float32) / h)[:, None], (1, w))
        return pred


pytestmark_ros = pytest.mark.skipif(ros1_missing() is not None, reason=str(ros1_missing()))


def _drained_node(predictor: object, **params: object):
    """A node (stand-in rospy, recording publishers) that processed one frame at 0.1 s."""
    from vstrong.ros1 import Ros1Node

    base = {"model": "/m", "T_base_camera": T_BC.tolist()}
    costmap = {"extent_x": 10.0, "extent_y": 10.0, **params}
    node = Ros1Node(
        build_config([("test", {**base, "runtime": {"costmap": costmap}})]), predictor, FakeRospy()
    )
    node.pub_grid, node.pub_image, node.pub_uncertainty = Recorder(), Recorder(), Recorder()
    info, image, odom = _msgs()
    node.on_camera_info(info())
    assert node._make_runtime()
    for t in np.arange(0.0, 0.5, 0.05):
        node.on_odometry(odom(float(t)))
    node.on_image(image(0.1))
    assert node.drain() == 1
    return node


@pytestmark_ros
def test_node_publishes_the_uncertainty_grid_of_a_model_with_one() -> None:
    from vstrong.ros1.convert import (
        camera_from_info,
        frame_from_image,
        grid_from_msg,
        pose_from_odometry,
    )
    from vstrong.runtime import Runtime

    node = _drained_node(UncertainStripes(), uncertainty_policy="unknown")
    (grid,) = node.pub_grid.msgs
    (unc,) = node.pub_uncertainty.msgs
    assert unc.header.frame_id == grid.header.frame_id == "odom"
    assert unc.header.stamp == grid.header.stamp and unc.info == grid.info
    data, _, _ = grid_from_msg(unc)
    # The in-process runtime's answer for the same frame.
    info, image, odom = _msgs()
    rt = Runtime(UncertainStripes(), T_BC, node.config.runtime)
    for t in np.arange(0.0, 0.5, 0.05):
        rt.add_pose(pose_from_odometry(odom(float(t))))
    out = rt.process(frame_from_image(image(0.1), False, camera_from_info(info())))
    assert out is not None and out.uncertainty_occupancy is not None
    np.testing.assert_array_equal(data, out.uncertainty_occupancy)
    np.testing.assert_array_equal(grid_from_msg(grid)[0], out.occupancy)
    assert (data >= 0).any() and len(set(data[data >= 0].tolist())) > 3
    # "unknown": every cell whose uncertainty reached 0.5 is -1 in the costmap.
    assert (grid_from_msg(grid)[0][out.uncertainty.reshape(-1) >= 0.5] == -1).all()


@pytestmark_ros
def test_node_publishes_no_uncertainty_for_a_model_without() -> None:
    node = _drained_node(StripesPredictor(), uncertainty_policy="lethal")
    assert len(node.pub_grid.msgs) == 1 and node.pub_uncertainty.msgs == []
    # Without an uncertainty the policy changes nothing: the grid is the "ignore" one.
    ignore = _drained_node(StripesPredictor())
    assert node.pub_grid.msgs[0].data == ignore.pub_grid.msgs[0].data


@pytestmark_ros
@pytest.mark.slow
def test_real_node_publishes_the_uncertainty_topic(
    ros_master, rospy_here, tiny_forest_log, tmp_path
) -> None:
    import nav_msgs.msg
    import sensor_msgs.msg

    from vstrong.inference import Predictor
    from vstrong.logs import Log
    from vstrong.ros1.convert import (
        camera_from_info,
        camera_info_message,
        frame_from_image,
        grid_from_msg,
        image_message,
        odometry_message,
        pose_from_odometry,
        sec_to_stamp,
    )
    from vstrong.runtime import CameraInfo, PoseSample, Runtime, RuntimeConfig
    from vstrong.utils.config import from_plain

    rospy = rospy_here
    run = save_checkpoint_with_memory(tmp_path / "run", 96, 64)
    log = Log.open(tiny_forest_log)
    cam = log.meta.camera
    T_bc = np.asarray(log.meta.T_vehicle_camera, dtype=np.float64)
    runtime = {"costmap": {"extent_x": 16.0, "extent_y": 16.0, "resolution": 0.25}}
    params = {
        "model": str(run),
        "image_topic": "/unc_cam/image_raw",
        "odom_topic": "/unc_odom",
        "uncertainty_topic": "/unc/uncertainty",
        "T_base_camera": T_bc.tolist(),
        "runtime": runtime,
    }
    node_log = tmp_path / "node.out"
    node = start_node(
        write_params(tmp_path / "params.yaml", params), ros_master.env, node_log, "vstrong_unc"
    )
    try:
        grids, uncs = Inbox(), Inbox()
        subs = [
            rospy.Subscriber("/vstrong/costmap", nav_msgs.msg.OccupancyGrid, grids),
            rospy.Subscriber("/unc/uncertainty", nav_msgs.msg.OccupancyGrid, uncs),
        ]
        pub_img = rospy.Publisher("/unc_cam/image_raw", sensor_msgs.msg.Image, queue_size=4)
        pub_info = rospy.Publisher(
            "/unc_cam/camera_info", sensor_msgs.msg.CameraInfo, queue_size=1, latch=True
        )
        pub_odom = rospy.Publisher("/unc_odom", nav_msgs.msg.Odometry, queue_size=500)
        parties = (*subs, pub_img, pub_info, pub_odom)
        wait_until(
            lambda: all(p.get_num_connections() > 0 for p in parties),
            180,
            "waiting for the node's topics",
            node,
            node_log,
        )
        camera = CameraInfo(cam.width, cam.height, cam.K, D=tuple(cam.distortion), frame_id="cam")
        info = camera_info_message(camera, 0.0, sensor_msgs.msg.CameraInfo, rospy.Time)
        pub_info.publish(info)
        odoms = [
            odometry_message(
                PoseSample(float(t), T), "odom", "base_link", nav_msgs.msg.Odometry, rospy.Time
            )
            for t, T in zip(log.pose_times, log.poses, strict=True)
        ]
        rt = Runtime(Predictor.from_checkpoint(run), T_bc, from_plain(RuntimeConfig, runtime))
        sent, refs = 0, []
        for i, t in enumerate(float(t) for t in log.timestamps[:3]):
            while sent < len(odoms) and log.pose_times[sent] - 0.25 <= t:
                pub_odom.publish(odoms[sent])
                rt.add_pose(pose_from_odometry(odoms[sent]))
                sent += 1
            img = image_message(log.load_image(i), "cam", t, sensor_msgs.msg.Image, rospy.Time)
            pub_img.publish(img)
            refs.append(rt.process(frame_from_image(img, False, camera_from_info(info))))
            key = sec_to_stamp(t, rospy.Time).to_nsec()
            for inbox in (grids, uncs):
                if inbox.wait(key, 60) is None:
                    raise AssertionError(f"no output for frame {i}:\n{node_log.read_text()}")
            g, u = grids.by_stamp[key], uncs.by_stamp[key]
            assert u.header.frame_id == g.header.frame_id == "odom" and u.info == g.info
            ref = refs[-1]
            assert ref is not None and ref.uncertainty_occupancy is not None
            np.testing.assert_array_equal(grid_from_msg(u)[0], ref.uncertainty_occupancy)
            np.testing.assert_array_equal(grid_from_msg(g)[0], ref.occupancy)
        assert (grid_from_msg(u)[0] >= 0).any()
    finally:
        stop_group(node)
    assert node.returncode == 0, node_log.read_text()
