"""The node with two camera topics against a real roscore: one camera's extrinsics from its
parameter, the other's from /tf_static; each camera's cost image and the one fused costmap
equal an in-process RigRuntime fed the same messages."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from tests.ros1.conftest import ros1_missing, stop_group
from tests.ros1.helpers import (
    Inbox,
    start_node,
    tf_message,
    wait_connected,
    wait_until,
    write_params,
)
from tests.runtime._rig_logs import write_rig_log
from tests.support.models import save_tiny_checkpoint

pytestmark = pytest.mark.skipif(ros1_missing() is not None, reason=str(ros1_missing()))

GRID = {"extent_x": 16.0, "extent_y": 16.0, "resolution": 0.25, "lethal_probability": 1.0}
CAMS = ("front", "rear")


class ReceivedCosts:
    """Predicts, for each image, the cost image the node published for it: the reference
    then checks the node's fusion exactly, whatever batches the node's predictor ran
    (a batch of another size rounds the model's floats differently, by about 1e-7)."""

    def __init__(self, by_image: dict[bytes, np.ndarray]) -> None:
        self.by_image = by_image

    def __call__(self, images: list[np.ndarray]) -> list[Any]:
        from tests.runtime._helpers import Pred

        return [Pred(self.by_image[np.ascontiguousarray(img).tobytes()]) for img in images]


def _reference(predictor, specs, runtime_config, infos, groups, odoms):
    """An in-process RigRuntime fed the converted messages: all poses, then each group."""
    from vstrong.ros1.convert import camera_from_info, frame_from_image, pose_from_odometry
    from vstrong.runtime.rig import RigRuntime

    rt = RigRuntime(predictor, specs, runtime_config)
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


@dataclass
class RigRun:
    """What a node run over the rig log sent and received."""

    rig: Any
    T: dict[str, np.ndarray]
    mask_png: Path
    infos: dict[str, Any]
    odoms: list[Any]
    groups: list[list[tuple[str, Any]]]
    grids: Inbox
    costs: dict[str, Inbox]
    static: Any
    log: str
    published: set[str]
    """The topics the node advertised."""


def _run_rig_node(rospy, ros_master, tmp_path: Path, extra: dict, tail_s: float = 0.1) -> RigRun:
    """The node with the two cameras of a rig log (front: extrinsics and ego mask as
    parameters; rear: extrinsics from /tf_static), every odometry message first, then each
    frame group, waiting for each camera's cost image; the node stopped, its log read."""
    import nav_msgs.msg
    import rosgraph
    import sensor_msgs.msg
    import tf2_msgs.msg

    from vstrong.logs import Rig
    from vstrong.ros1.convert import camera_info_message, image_message, odometry_message
    from vstrong.runtime import PoseSample
    from vstrong.runtime.replay import camera_info_of

    checkpoint = save_tiny_checkpoint(tmp_path / "run", 64, 48)
    rig = Rig.open(write_rig_log(tmp_path / "rig", tail_s=tail_s))
    T = {n: np.asarray(rig[n].meta.T_vehicle_camera, dtype=np.float64) for n in CAMS}
    mask_png = tmp_path / "rig" / "cameras" / "front" / "ego_mask.png"
    assert mask_png.is_file()
    ns = f"/{tmp_path.name[-20:].replace('-', '_')}"  # topics of their own per test
    params = {
        "model": str(checkpoint),
        "odom_topic": f"{ns}/odom",
        "log_every_s": 1.0,
        "cameras": [
            {
                "name": "front",
                "image_topic": f"{ns}/front/image_raw",
                "T_base_camera": T["front"].tolist(),
                "ego_mask": str(mask_png),
            },
            {"name": "rear", "image_topic": f"{ns}/rear/image_raw"},  # extrinsics from tf
        ],
        "runtime": {"costmap": GRID},
        **extra,
    }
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
        Image, Info = sensor_msgs.msg.Image, sensor_msgs.msg.CameraInfo
        pub_img = {n: rospy.Publisher(f"{ns}/{n}/image_raw", Image, queue_size=8) for n in CAMS}
        pub_info = {
            n: rospy.Publisher(f"{ns}/{n}/camera_info", Info, queue_size=1, latch=True)
            for n in CAMS
        }
        pub_odom = rospy.Publisher(f"{ns}/odom", nav_msgs.msg.Odometry, queue_size=500)
        pub_static = rospy.Publisher("/tf_static", tf2_msgs.msg.TFMessage, queue_size=1, latch=True)
        parties = [*subs, *pub_img.values(), *pub_info.values(), pub_odom, pub_static]
        wait_connected(parties, node, node_log)
        static = tf_message("base_link", "rear", T["rear"], 0.0)
        pub_static.publish(static)
        infos = {}
        for n in CAMS:
            info = camera_info_of(rig[n].meta.camera, n)
            infos[n] = camera_info_message(info, 0.0, Info, rospy.Time)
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
                msg = image_message(rig[n].load_image(i), n, t, Image, rospy.Time)
                pub_img[n].publish(msg)
                group.append((n, msg))
            groups.append(group)
            for n, msg in group:
                if costs[n].wait(msg.header.stamp.to_nsec(), 60) is None:
                    raise AssertionError(f"no {n} cost image:\n{node_log.read_text()}")
        last = groups[-1][-1][1].header.stamp.to_nsec()
        wait_until(lambda: last in grids.by_stamp, 30, "waiting for the last map", node, node_log)
        published = {
            topic
            for topic, nodes in rosgraph.Master("/vstrong_test").getSystemState()[0]
            if any(n.endswith("/vstrong_rig") for n in nodes)
        }
    finally:
        stop_group(node)
        for sub in subs:
            sub.unregister()
    assert node.returncode == 0, node_log.read_text()
    return RigRun(
        rig, T, mask_png, infos, odoms, groups, grids, costs, static, node_log.read_text(),
        published,
    )  # fmt: skip


@pytest.mark.slow
def test_node_with_two_cameras_fuses_them_into_one_costmap(ros_master, rospy_here, tmp_path):
    from vstrong.inference import Predictor
    from vstrong.logs.imageio import read_mask
    from vstrong.ros1.convert import (
        camera_from_info,
        float_image_from_msg,
        frame_from_image,
        grid_from_msg,
        sec_to_stamp,
    )
    from vstrong.ros1.tf import TfTree
    from vstrong.runtime import RuntimeConfig
    from vstrong.runtime.rig import CameraSpec
    from vstrong.utils.config import from_plain

    rospy = rospy_here
    run = _run_rig_node(rospy, ros_master, tmp_path, {})
    tree = TfTree()
    tree.add_message(run.static, static=True)
    T_rear_tf = tree.lookup("base_link", "rear")
    np.testing.assert_allclose(T_rear_tf, run.T["rear"], atol=1e-9)
    specs = [
        CameraSpec("front", run.T["front"], read_mask(run.mask_png)),
        CameraSpec("rear", T_rear_tf),
    ]
    config = from_plain(RuntimeConfig, {"costmap": GRID})
    model = Predictor.from_checkpoint(tmp_path / "run")
    ref = _reference(model, specs, config, run.infos, run.groups, run.odoms)
    received: dict[bytes, np.ndarray] = {}
    for group, r in zip(run.groups, ref, strict=True):
        for n, msg in group:
            got = run.costs[n].by_stamp[msg.header.stamp.to_nsec()]
            assert got.header.frame_id == n
            cost = float_image_from_msg(got)
            np.testing.assert_allclose(cost, r.cameras[n].cost_image, atol=1e-5)
            received[
                frame_from_image(msg, False, camera_from_info(run.infos[n])).image.tobytes()
            ] = cost
    # the fusion of the node's own cost images, exactly: the last fused map (the newest
    # stamp) equals the reference's after every group
    fused = _reference(ReceivedCosts(received), specs, config, run.infos, run.groups, run.odoms)
    last = sec_to_stamp(fused[-1].stamp, rospy.Time).to_nsec()
    data, origin, _ = grid_from_msg(run.grids.by_stamp[last])
    assert origin == pytest.approx(fused[-1].origin_xy)
    np.testing.assert_array_equal(data, fused[-1].occupancy)
    assert (data >= 0).sum() > 50
    assert "cameras: front 4 processed" in run.log and "rear 4 processed" in run.log, run.log
    assert "front/image_raw (sensor_msgs/Image), " in run.log, run.log
    # each camera's cost image topic; the one-camera one is not advertised
    assert {"/vstrong/front/cost_image", "/vstrong/rear/cost_image"} <= run.published
    assert "/vstrong/cost_image" not in run.published


@pytest.mark.slow
def test_node_with_two_cameras_learns_from_both(ros_master, rospy_here, tmp_path):
    """``learn`` with ``cameras``: the synchronous learner gets every camera's frames, the
    front ones labelled (the footprint ahead), and the adapted checkpoint is saved."""
    import json

    adapted = tmp_path / "adapted"
    online = {"mode": "sync", "label_stride": 1, "holdout_every": 0}
    online["labels"] = {"footprint": {"horizon": 40}}
    extra = {"learn": True, "learn_out": str(adapted), "online": online}
    run = _run_rig_node(rospy_here, ros_master, tmp_path, extra, tail_s=2.5)
    stats = json.loads((adapted / "online_stats.json").read_text())
    flat = json.dumps(stats)
    assert '"frames_in": 8' in flat, flat
    assert '"labelled": 0' not in flat, flat
    assert "learning online (sync mode)" in run.log
