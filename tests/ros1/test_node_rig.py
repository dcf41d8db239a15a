"""The node with two camera topics against a real roscore: one camera's extrinsics from its
parameter, the other's from /tf_static; each camera's cost image and the one fused costmap
equal an in-process RigRuntime fed the same messages."""

from __future__ import annotations

import numpy as np
import pytest

from tests.ros1.conftest import ros1_missing, stop_group
from tests.ros1.helpers import Inbox, start_node, tf_message, wait_until, write_params
from tests.runtime._rig_logs import write_rig_log
from tests.support.models import save_tiny_checkpoint

pytestmark = pytest.mark.skipif(ros1_missing() is not None, reason=str(ros1_missing()))

GRID = {"extent_x": 16.0, "extent_y": 16.0, "resolution": 0.25, "lethal_probability": 1.0}
CAMS = ("front", "rear")


def _reference(checkpoint, specs, runtime_config, infos, groups, odoms):
    """An in-process RigRuntime fed the converted messages: all poses, then each group."""
    from vstrong.inference import Predictor
    from vstrong.ros1.convert import camera_from_info, frame_from_image, pose_from_odometry
    from vstrong.runtime.rig import RigRuntime

    rt = RigRuntime(Predictor.from_checkpoint(checkpoint), specs, runtime_config)
    for o in odoms:
        rt.add_pose(pose_from_odometry(o))
    outs = []
    for group in groups:
        for name, msg in group:
            rt.add_frame(frame_from_image(msg, False, camera_from_info(infos[name])), name)
        out = rt.step()
        assert out is not None and list(out.cameras) == [n for n, _ in group]
        outs.append(out)
    return outs


@pytest.mark.slow
def test_node_with_two_cameras_fuses_them_into_one_costmap(ros_master, rospy_here, tmp_path):
    import nav_msgs.msg
    import sensor_msgs.msg
    import tf2_msgs.msg

    from vstrong.logs import Rig
    from vstrong.ros1.convert import (
        camera_info_message,
        float_image_from_msg,
        grid_from_msg,
        image_message,
        odometry_message,
        sec_to_stamp,
    )
    from vstrong.ros1.tf import TfTree
    from vstrong.runtime import PoseSample, RuntimeConfig
    from vstrong.runtime.replay import camera_info_of
    from vstrong.runtime.rig import CameraSpec
    from vstrong.utils.config import from_plain

    rospy = rospy_here
    checkpoint = save_tiny_checkpoint(tmp_path / "run", 64, 48)
    rig = Rig.open(write_rig_log(tmp_path / "rig"))
    T = {n: np.asarray(rig[n].meta.T_vehicle_camera, dtype=np.float64) for n in CAMS}
    mask_png = tmp_path / "rig" / "cameras" / "front" / "ego_mask.png"
    assert mask_png.is_file()
    params = {
        "model": str(checkpoint),
        "odom_topic": "/rig_odom",
        "log_every_s": 1.0,
        "cameras": [
            {
                "name": "front",
                "image_topic": "/rig_front/image_raw",
                "T_base_camera": T["front"].tolist(),
                "ego_mask": str(mask_png),
            },
            {"name": "rear", "image_topic": "/rig_rear/image_raw"},  # extrinsics from tf
        ],
        "runtime": {"costmap": GRID},
    }
    runtime_config = from_plain(RuntimeConfig, params["runtime"])
    node_log = tmp_path / "node.out"
    node = start_node(
        write_params(tmp_path / "params.yaml", params), ros_master.env, node_log, "vstrong_rig"
    )
    try:
        grids = Inbox()
        costs = {n: Inbox() for n in CAMS}
        subs = [rospy.Subscriber("/vstrong/costmap", nav_msgs.msg.OccupancyGrid, grids)]
        subs += [
            rospy.Subscriber(f"/vstrong/{n}/cost_image", sensor_msgs.msg.Image, costs[n])
            for n in CAMS
        ]
        pub_img = {
            n: rospy.Publisher(f"/rig_{n}/image_raw", sensor_msgs.msg.Image, queue_size=8)
            for n in CAMS
        }
        pub_info = {
            n: rospy.Publisher(
                f"/rig_{n}/camera_info", sensor_msgs.msg.CameraInfo, queue_size=1, latch=True
            )
            for n in CAMS
        }
        pub_odom = rospy.Publisher("/rig_odom", nav_msgs.msg.Odometry, queue_size=500)
        pub_static = rospy.Publisher("/tf_static", tf2_msgs.msg.TFMessage, queue_size=1, latch=True)
        parties = [*subs, *pub_img.values(), *pub_info.values(), pub_odom, pub_static]
        wait_until(
            lambda: all(p.get_num_connections() > 0 for p in parties),
            180,
            "waiting for the node's topics",
            node,
            node_log,
        )
        static = tf_message("base_link", "rear", T["rear"], 0.0)
        pub_static.publish(static)
        infos = {}
        for n in CAMS:
            info = camera_info_of(rig[n].meta.camera, n)
            infos[n] = camera_info_message(info, 0.0, sensor_msgs.msg.CameraInfo, rospy.Time)
            pub_info[n].publish(infos[n])
        odoms = [
            odometry_message(
                PoseSample(float(t), M), "odom", "base_link", nav_msgs.msg.Odometry, rospy.Time
            )
            for t, M in zip(rig["front"].pose_times, rig["front"].poses, strict=True)
        ]
        for o in odoms:
            pub_odom.publish(o)
        groups = []
        for g in rig.groups():
            group = []
            for n, i in g.members.items():
                t = float(rig[n].records[i].timestamp)
                msg = image_message(rig[n].load_image(i), n, t, sensor_msgs.msg.Image, rospy.Time)
                pub_img[n].publish(msg)
                group.append((n, msg))
            groups.append(group)
            for n, msg in group:
                if costs[n].wait(msg.header.stamp.to_nsec(), 60) is None:
                    raise AssertionError(
                        f"no {n} cost image at {msg.header.stamp}:\n{node_log.read_text()}"
                    )

        tree = TfTree()
        tree.add_message(static, static=True)
        T_rear_tf = tree.lookup("base_link", "rear")
        np.testing.assert_allclose(T_rear_tf, T["rear"], atol=1e-9)
        from vstrong.logs.imageio import read_mask

        specs = [
            CameraSpec("front", T["front"], read_mask(mask_png)),
            CameraSpec("rear", T_rear_tf),
        ]
        ref = _reference(checkpoint, specs, runtime_config, infos, groups, odoms)
        for group, r in zip(groups, ref, strict=True):
            for n, msg in group:
                got = costs[n].by_stamp[msg.header.stamp.to_nsec()]
                assert got.header.frame_id == n
                np.testing.assert_array_equal(float_image_from_msg(got), r.cameras[n].cost_image)
        # the last fused map (the newest stamp) equals the reference's after every group
        last = sec_to_stamp(ref[-1].stamp, rospy.Time).to_nsec()
        wait_until(
            lambda: last in grids.by_stamp, 30, "waiting for the last costmap", node, node_log
        )
        data, origin, _ = grid_from_msg(grids.by_stamp[last])
        assert origin == pytest.approx(ref[-1].origin_xy)
        np.testing.assert_array_equal(data, ref[-1].occupancy)
        assert (data >= 0).sum() > 50
    finally:
        stop_group(node)
    assert node.returncode == 0, node_log.read_text()
    text = node_log.read_text()
    assert "cameras: front 4 processed" in text and "rear 4 processed" in text, text
