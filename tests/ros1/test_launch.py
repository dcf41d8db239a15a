"""docs/ros1/vstrong.launch started by roslaunch against the real master, with the pose
from /tf and the camera extrinsics looked up from /tf_static (through an intermediate
link): the costmaps equal the in-process Runtime's for the same messages."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from tests.ros1.conftest import processes_with_env, ros1_missing, stop_group
from tests.ros1.helpers import (
    Inbox,
    tf_message,
    wait_until,
    write_params,
)
from tests.support.models import save_tiny_checkpoint

pytestmark = pytest.mark.skipif(ros1_missing() is not None, reason=str(ros1_missing()))

ROOT = Path(__file__).resolve().parents[2]
FRAMES = 5


@pytest.mark.slow
def test_launch_file_with_tf_poses_and_tf_extrinsics(
    ros_master, rospy_here, tiny_forest_log, tmp_path
):
    import nav_msgs.msg
    import sensor_msgs.msg
    import tf2_msgs.msg

    from vstrong.geometry import make_se3, rotation_about_z, se3_inverse
    from vstrong.inference import Predictor
    from vstrong.logs import Log
    from vstrong.ros1.convert import (
        camera_from_info,
        camera_info_message,
        frame_from_image,
        grid_from_msg,
        image_message,
        sec_to_stamp,
    )
    from vstrong.ros1.tf import TfTree
    from vstrong.runtime import CameraInfo, PoseSample, Runtime, RuntimeConfig
    from vstrong.utils.config import from_plain

    rospy = rospy_here
    checkpoint = save_tiny_checkpoint(tmp_path / "run")
    log = Log.open(tiny_forest_log)
    cam = log.meta.camera
    T_vc = np.asarray(log.meta.T_vehicle_camera, dtype=np.float64)
    T_b_link = make_se3(rotation_about_z(0.3), [0.4, -0.1, 1.0])
    static = tf2_msgs.msg.TFMessage(
        transforms=[
            tf_message("base_link", "camera_link", T_b_link, 0.0).transforms[0],
            tf_message("camera_link", "cam_optical", se3_inverse(T_b_link) @ T_vc, 0.0).transforms[
                0
            ],
        ]
    )
    runtime = {"costmap": {"extent_x": 12.0, "extent_y": 12.0, "resolution": 0.3}}
    params = write_params(
        tmp_path / "params.yaml",
        {
            "model": "/not/this/one",  # the launch file's model:= argument wins
            "image_topic": "/launch_cam/image_raw",
            "pose_source": "tf",
            "costmap_topic": "/launch/costmap",
            "cost_image_topic": "/launch/cost_image",
            "runtime": runtime,
        },
    )
    env = {
        **ros_master.env,
        "ROS_PACKAGE_PATH": f"{ROOT / 'docs' / 'ros1'}:{os.environ.get('ROS_PACKAGE_PATH', '')}",
        "VSTRONG_PYTHON": sys.executable,
        "OMP_WAIT_POLICY": "PASSIVE",
    }
    out_log = tmp_path / "roslaunch.out"
    launch = subprocess.Popen(
        [
            "roslaunch",
            str(ROOT / "docs" / "ros1" / "vstrong.launch"),
            f"params:={params}",
            f"model:={checkpoint}",
        ],
        env=env,
        stdout=open(out_log, "wb"),  # noqa: SIM115 - the child's
        stderr=subprocess.STDOUT,
        start_new_session=True,
    )
    try:
        grids = Inbox()
        sub = rospy.Subscriber("/launch/costmap", nav_msgs.msg.OccupancyGrid, grids)
        pub_img = rospy.Publisher("/launch_cam/image_raw", sensor_msgs.msg.Image, queue_size=4)
        pub_info = rospy.Publisher(
            "/launch_cam/camera_info", sensor_msgs.msg.CameraInfo, queue_size=1, latch=True
        )
        pub_tf = rospy.Publisher("/tf", tf2_msgs.msg.TFMessage, queue_size=500)
        pub_static = rospy.Publisher("/tf_static", tf2_msgs.msg.TFMessage, queue_size=1, latch=True)
        parties = (sub, pub_img, pub_info, pub_tf, pub_static)
        wait_until(
            lambda: all(p.get_num_connections() > 0 for p in parties),
            180,
            "waiting for the launched node",
            launch,
            out_log,
        )
        camera = CameraInfo(cam.width, cam.height, cam.K, frame_id="cam_optical")
        info = camera_info_message(camera, 0.0, sensor_msgs.msg.CameraInfo, rospy.Time)
        pub_static.publish(static)
        pub_info.publish(info)

        # The reference: the same tf messages through the same tree, the same frames.
        tree = TfTree()
        tree.add_message(static)
        ref = Runtime(
            Predictor.from_checkpoint(checkpoint),
            tree.lookup("base_link", "cam_optical"),
            from_plain(RuntimeConfig, runtime),
        )
        np.testing.assert_allclose(ref.T_base_camera, T_vc, atol=1e-12)
        ref_camera = camera_from_info(info)
        sent = 0
        for i in range(FRAMES):
            t = float(log.timestamps[i])
            while sent < len(log.pose_times) and log.pose_times[sent] - 0.25 <= t:
                tf = tf_message("odom", "base_link", log.poses[sent], float(log.pose_times[sent]))
                pub_tf.publish(tf)
                tree.add_message(tf)
                ref.add_pose(
                    PoseSample(float(log.pose_times[sent]), tree.lookup("odom", "base_link"))
                )
                sent += 1
            img = image_message(
                log.load_image(i), "cam_optical", t, sensor_msgs.msg.Image, rospy.Time
            )
            pub_img.publish(img)
            got = grids.wait(sec_to_stamp(t, rospy.Time).to_nsec(), 60)
            assert got is not None, f"no costmap for frame {i}:\n{out_log.read_text()}"
            ref.add_frame(frame_from_image(img, False, ref_camera))
            want = ref.step()
            assert want is not None
            data, origin, res = grid_from_msg(got)
            assert (got.info.width, got.info.height) == (40, 40)
            assert origin == pytest.approx(want.origin_xy) and res == pytest.approx(0.3)
            np.testing.assert_array_equal(data, want.occupancy, err_msg=f"frame {i}")
        assert (data >= 0).sum() > 50
    finally:
        stop_group(launch)
    assert launch.returncode == 0, out_log.read_text()
    left = [
        pid
        for pid in processes_with_env(ros_master.marker)
        if b"vstrong" in Path(f"/proc/{pid}/cmdline").read_bytes()
    ]
    assert not left, f"roslaunch left the node running: {left}"
