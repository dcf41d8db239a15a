"""The node against a real roscore: a synthetic log's frames, camera_info and odometry go
in through rospy, the costmaps that come out equal the in-process Runtime's and replay's
loop's for the same model and inputs, and everything shuts down by PID. With ``learn`` the
node learns from the same drive and leaves an adapted checkpoint at shutdown."""

from __future__ import annotations

import re
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from tests.ros1.conftest import processes_with_env, ros1_missing, stop_group
from tests.ros1.helpers import Inbox, start_node, wait_until, write_params
from tests.support.models import save_tiny_checkpoint

pytestmark = pytest.mark.skipif(ros1_missing() is not None, reason=str(ros1_missing()))

GRID = {"extent_x": 16.0, "extent_y": 16.0, "resolution": 0.25}


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    return save_tiny_checkpoint(tmp_path_factory.mktemp("ros1_model") / "run")


@dataclass
class Wired:
    """The test's side of a running node: its publishers and the outputs' inboxes."""

    grids: Inbox
    images: Inbox
    pub_img: Any
    pub_info: Any
    pub_odom: Any


def _wire(rospy, node, node_log: Path, cam: str, odom: str) -> Wired:
    """Publishers of ``cam``/image_raw, ``cam``/camera_info and ``odom``, subscriptions to
    the outputs, once the node is connected to all of them."""
    import nav_msgs.msg
    import sensor_msgs.msg

    grids, images = Inbox(), Inbox()
    sub_grid = rospy.Subscriber("/vstrong/costmap", nav_msgs.msg.OccupancyGrid, grids)
    sub_img = rospy.Subscriber("/vstrong/cost_image", sensor_msgs.msg.Image, images)
    pub_img = rospy.Publisher(f"{cam}/image_raw", sensor_msgs.msg.Image, queue_size=4)
    pub_info = rospy.Publisher(
        f"{cam}/camera_info", sensor_msgs.msg.CameraInfo, queue_size=1, latch=True
    )
    pub_odom = rospy.Publisher(odom, nav_msgs.msg.Odometry, queue_size=500)
    parties = (sub_grid, sub_img, pub_img, pub_info, pub_odom)
    wait_until(
        lambda: all(p.get_num_connections() > 0 for p in parties),
        180,
        "waiting for the node's topics",
        node,
        node_log,
    )
    return Wired(grids, images, pub_img, pub_info, pub_odom)


def _reference(checkpoint, log_path, T_base_camera, runtime_config, info_msg, image_msgs, odoms):
    """The in-process Runtime fed the same (converted) messages in the same order."""
    from vstrong.inference import Predictor
    from vstrong.ros1.convert import camera_from_info, frame_from_image, pose_from_odometry
    from vstrong.runtime import Runtime

    rt = Runtime(Predictor.from_checkpoint(checkpoint), T_base_camera, runtime_config)
    camera = camera_from_info(info_msg)
    outs = []
    for odom_batch, img in zip(odoms, image_msgs, strict=True):
        for o in odom_batch:
            rt.add_pose(pose_from_odometry(o))
        rt.add_frame(frame_from_image(img, False, camera))
        out = rt.step()
        assert out is not None
        outs.append(out)
    return outs


def _replay_outputs(checkpoint, log_path, runtime_config):
    """``vstrong replay``'s loop over the log (flat-ground depth, as the node uses)."""
    from vstrong.inference import Predictor
    from vstrong.runtime import Runtime
    from vstrong.runtime.replay import log_source, merged_events, run_loop

    source = log_source(log_path, use_depth=False)
    rt = Runtime(Predictor.from_checkpoint(checkpoint), source.T_base_camera, runtime_config)
    outs = []
    run_loop(rt, merged_events(source, runtime_config.max_pose_gap_s), on_output=outs.append)
    return outs


@pytest.mark.slow
def test_node_costmaps_equal_runtime_and_replay(
    ros_master, rospy_here, tiny_forest_log, checkpoint, tmp_path
):
    import nav_msgs.msg
    import sensor_msgs.msg

    from vstrong.logs import Log
    from vstrong.ros1.convert import (
        camera_info_message,
        float_image_from_msg,
        grid_from_msg,
        image_message,
        odometry_message,
        sec_to_stamp,
    )
    from vstrong.runtime import CameraInfo, PoseSample, RuntimeConfig
    from vstrong.utils.config import from_plain

    rospy = rospy_here
    log = Log.open(tiny_forest_log)
    cam = log.meta.camera
    T_base_camera = np.asarray(log.meta.T_vehicle_camera, dtype=np.float64)
    params = {
        "model": str(checkpoint),
        "image_topic": "/test_cam/image_raw",
        "odom_topic": "/test_odom",
        "T_base_camera": T_base_camera.tolist(),
        "log_every_s": 1.0,
        # The tiny random model's costs sit around 0.5, where the default lethal level
        # would turn half the cells into 100: a lethal level of 1 keeps the grid graded, so
        # that equal grids below are a comparison of many values, not of two.
        "runtime": {"costmap": {**GRID, "lethal_probability": 1.0}},
    }
    runtime_config = from_plain(RuntimeConfig, params["runtime"])
    node_log = tmp_path / "node.out"
    node = start_node(
        write_params(tmp_path / "params.yaml", params), ros_master.env, node_log, "vstrong_ut"
    )
    try:
        wired = _wire(rospy, node, node_log, "/test_cam", "/test_odom")
        grids, images = wired.grids, wired.images
        pub_img, pub_info, pub_odom = wired.pub_img, wired.pub_info, wired.pub_odom
        camera = CameraInfo(cam.width, cam.height, cam.K, D=tuple(cam.distortion), frame_id="cam")
        info = camera_info_message(camera, 0.0, sensor_msgs.msg.CameraInfo, rospy.Time)
        pub_info.publish(info)

        # Poses are published up to max_pose_gap_s ahead of each frame (what replay's
        # loop does); each frame waits for its costmap before the next goes out.
        lookahead = runtime_config.max_pose_gap_s
        odom_msgs = [
            odometry_message(
                PoseSample(float(t), T), "odom", "base_link", nav_msgs.msg.Odometry, rospy.Time
            )
            for t, T in zip(log.pose_times, log.poses, strict=True)
        ]
        stamps = [float(t) for t in log.timestamps]
        sent, batches, image_msgs = 0, [], []
        for i, t in enumerate(stamps):
            batch = []
            while sent < len(odom_msgs) and log.pose_times[sent] - lookahead <= t:
                pub_odom.publish(odom_msgs[sent])
                batch.append(odom_msgs[sent])
                sent += 1
            batches.append(batch)
            img = image_message(log.load_image(i), "cam", t, sensor_msgs.msg.Image, rospy.Time)
            image_msgs.append(img)
            pub_img.publish(img)
            key = sec_to_stamp(t, rospy.Time).to_nsec()
            for inbox in (grids, images):
                if inbox.wait(key, 60) is None:
                    raise AssertionError(f"no output for frame {i} at {t}:\n{node_log.read_text()}")
        ref = _reference(
            checkpoint, tiny_forest_log, T_base_camera, runtime_config, info, image_msgs, batches
        )
        replayed = _replay_outputs(checkpoint, tiny_forest_log, runtime_config)
        # ROS stamps are integer nanoseconds: 0.30000000000000004 comes back as 0.3.
        assert [o.stamp for o in ref] == pytest.approx(stamps, abs=1e-9)
        assert [o.stamp for o in replayed] == pytest.approx(stamps, abs=1e-9)
        n_known = 0
        for i, (r, rp) in enumerate(zip(ref, replayed, strict=True)):
            key = sec_to_stamp(stamps[i], rospy.Time).to_nsec()
            g = grids.by_stamp[key]
            data, origin, res = grid_from_msg(g)
            assert g.header.frame_id == "odom"
            assert (g.info.width, g.info.height) == (r.width, r.height) == (64, 64)
            assert res == pytest.approx(r.resolution) and origin == pytest.approx(r.origin_xy)
            np.testing.assert_array_equal(data, r.occupancy, err_msg=f"frame {i}")
            cost_img = float_image_from_msg(images.by_stamp[key])
            assert images.by_stamp[key].header.frame_id == "cam"
            np.testing.assert_array_equal(cost_img, r.cost_image, err_msg=f"frame {i}")
            # replay feeds the log's matrices, the node their quaternion round trip.
            assert rp.origin_xy == pytest.approx(r.origin_xy, abs=1e-9)
            np.testing.assert_array_equal(rp.cost_image, r.cost_image)
            np.testing.assert_allclose(rp.cost, r.cost, atol=1e-6, equal_nan=True)
            np.testing.assert_array_equal(rp.occupancy, r.occupancy)
            n_known = int((data >= 0).sum())
        # The map really filled in (the fused map after 12 frames), with real costs.
        assert n_known > 200
        assert len({int(v) for v in data[data >= 0]}) > 5
    finally:
        stop_group(node)
    assert node.returncode == 0, node_log.read_text()
    text = node_log.read_text()
    assert "costmaps/s" in text and "processed 12" in text, text
    assert "vstrong: /test_cam/image_raw (sensor_msgs/Image) + " in text, text
    # Only rosmaster and rosout are left against this master (the node is gone).
    assert node.pid not in processes_with_env(ros_master.marker)


@pytest.mark.slow
def test_node_learns_online_and_saves_an_adapted_checkpoint(
    ros_master, rospy_here, tiny_forest_log, checkpoint, tmp_path
):
    """``learn`` with the synchronous learner: the node labels the drive from the poses it
    receives, trains, and at shutdown leaves a checkpoint that loads and is not the start."""
    import json

    import nav_msgs.msg
    import sensor_msgs.msg
    import torch

    from vstrong.inference import Predictor
    from vstrong.logs import Log
    from vstrong.models.checkpoint import read_checkpoint
    from vstrong.ros1.convert import (
        camera_info_message,
        image_message,
        odometry_message,
        sec_to_stamp,
    )
    from vstrong.runtime import CameraInfo, PoseSample

    rospy = rospy_here
    log = Log.open(tiny_forest_log)
    cam = log.meta.camera
    adapted = tmp_path / "adapted"
    params = {
        "model": str(checkpoint),
        "image_topic": "/learn_cam/image_raw",
        "odom_topic": "/learn_odom",
        "T_base_camera": np.asarray(log.meta.T_vehicle_camera).tolist(),
        "log_every_s": 0.2,
        "runtime": {"costmap": GRID},
        "learn": True,
        "learn_out": str(adapted),
        "checkpoint_every_s": 1000.0,  # only the one at shutdown
        # Every frame labelled and every candidate published once there is a held-back
        # frame: a short drive certainly changes the served model.
        "online": {
            "mode": "sync",
            "label_stride": 1,
            "holdout_every": 2,
            "publish_every": 1,
            "degrade_tolerance": 1e6,
        },
    }
    node_log = tmp_path / "node.out"
    node = start_node(
        write_params(tmp_path / "params.yaml", params), ros_master.env, node_log, "vstrong_learn"
    )
    try:
        wired = _wire(rospy, node, node_log, "/learn_cam", "/learn_odom")
        camera = CameraInfo(cam.width, cam.height, cam.K, D=tuple(cam.distortion), frame_id="cam")
        wired.pub_info.publish(
            camera_info_message(camera, 0.0, sensor_msgs.msg.CameraInfo, rospy.Time)
        )
        odoms = [
            odometry_message(
                PoseSample(float(t), T), "odom", "base_link", nav_msgs.msg.Odometry, rospy.Time
            )
            for t, T in zip(log.pose_times, log.poses, strict=True)
        ]
        sent = 0
        for i, t in enumerate(float(t) for t in log.timestamps):
            while sent < len(odoms) and log.pose_times[sent] - 0.25 <= t:
                wired.pub_odom.publish(odoms[sent])
                sent += 1
            img = image_message(log.load_image(i), "cam", t, sensor_msgs.msg.Image, rospy.Time)
            wired.pub_img.publish(img)
            if wired.grids.wait(sec_to_stamp(t, rospy.Time).to_nsec(), 60) is None:
                raise AssertionError(f"no costmap for frame {i}:\n{node_log.read_text()}")
        # The poses after the last frame complete the frames' footprint horizons; paced
        # so that the node's odometry queue never overflows.
        for msg in odoms[sent:]:
            wired.pub_odom.publish(msg)
            time.sleep(0.002)

        def labelled() -> int:
            found = re.findall(r"learning: \d+ frames in, (\d+) labelled", node_log.read_text())
            return int(found[-1]) if found else 0

        # Every frame's horizon is driven by the log's last pose: all get labelled.
        wait_until(lambda: labelled() == len(log), 120, "waiting for the labels", node, node_log)
    finally:
        stop_group(node)
    text = node_log.read_text()
    assert node.returncode == 0, text
    assert f"adapted model saved to {adapted}" in text, text

    stats = json.loads((adapted / "online_stats.json").read_text())
    assert stats["frames_in"] == stats["labelled"] == len(log)
    assert stats["training"] == stats["holdout"] == len(log) // 2
    assert stats["steps"] == 2 * stats["training"] and stats["publishes"] >= 1
    start, new = read_checkpoint(checkpoint)[1], read_checkpoint(adapted)[1]
    assert start.keys() == new.keys()
    changed = {k for k in start if not torch.equal(start[k], new[k])}
    assert "z" in changed and any(k.startswith("decoder.") for k in changed), sorted(changed)
    image = log.load_image(0)
    cost = Predictor.from_checkpoint(adapted)(image).cost
    assert cost.shape == image.shape[:2] and np.isfinite(cost).all()
    assert not np.allclose(cost, Predictor.from_checkpoint(checkpoint)(image).cost)


@pytest.mark.slow
def test_learning_node_refuses_a_learn_out_another_writer_holds(
    ros_master, rospy_here, tiny_forest_log, checkpoint, tmp_path
):
    """Two writers of one adapted model would silently overwrite each other: while another
    process holds ``learn_out``'s lock, the node stops with the holder's PID and writes
    nothing there."""
    import os

    import sensor_msgs.msg

    from vstrong.logs import Log
    from vstrong.ros1.convert import camera_info_message, image_message
    from vstrong.runtime import CameraInfo
    from vstrong.utils.atomic import output_lock

    log = Log.open(tiny_forest_log)
    cam = log.meta.camera
    adapted = tmp_path / "adapted"
    params = {
        "model": str(checkpoint),
        "image_topic": "/busy_cam/image_raw",
        "odom_topic": "/busy_odom",
        "T_base_camera": np.asarray(log.meta.T_vehicle_camera).tolist(),
        "runtime": {"costmap": GRID},
        "learn": True,
        "learn_out": str(adapted),
        "online": {"mode": "sync"},
    }
    node_log = tmp_path / "node.out"
    with output_lock(adapted):  # another writer: this test's process
        node = start_node(
            write_params(tmp_path / "params.yaml", params), ros_master.env, node_log, "busy"
        )
        try:
            # Not _wire: with T_base_camera given the node may refuse (and exit) before it
            # has connected to every topic, which is the outcome this test waits for.
            pub_img = rospy_here.Publisher(
                "/busy_cam/image_raw", sensor_msgs.msg.Image, queue_size=4
            )
            pub_info = rospy_here.Publisher(
                "/busy_cam/camera_info", sensor_msgs.msg.CameraInfo, queue_size=1, latch=True
            )
            camera = CameraInfo(cam.width, cam.height, cam.K, D=tuple(cam.distortion))
            info = camera_info_message(camera, 0.0, sensor_msgs.msg.CameraInfo, rospy_here.Time)
            pub_info.publish(info)
            t = float(log.timestamps[0])
            img = image_message(log.load_image(0), "cam", t, sensor_msgs.msg.Image, rospy_here.Time)
            deadline = time.monotonic() + 180
            while node.poll() is None and time.monotonic() < deadline:
                pub_img.publish(img)  # the first frame makes the runtime (and learner)
                time.sleep(0.2)
        finally:
            stop_group(node)
    text = node_log.read_text()
    assert node.returncode != 0, text
    assert "cannot start learning" in text and f"PID {os.getpid()}" in text, text
    assert not adapted.exists()
