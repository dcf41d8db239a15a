"""``vstrong replay`` of a two-camera rig log: every camera's cost image and input topics,
the one fused costmap equal to the library's, each camera's tf and ego mask; one camera
chosen of a rig replays with a one-camera log's topics."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("rosbags", reason="rosbags (the 'ros' extra) is not installed")
pytest.importorskip("mcap.reader", reason="mcap is not installed")
pytest.importorskip("mcap_ros2.decoder", reason="mcap-ros2-support is not installed")

from tests.cli.bad_input import assert_one_line_error, run_vstrong
from tests.runtime._rig_logs import write_rig_log
from tests.runtime.test_replay import read_bag
from tests.support.models import save_tiny_checkpoint
from vstrong.cli.main import main
from vstrong.inference import Predictor
from vstrong.logs import Rig
from vstrong.runtime import PoseSample, RuntimeConfig
from vstrong.runtime.rig import CameraSpec, RigRuntime, rig_specs

ONE_CAMERA_TOPICS = {
    "/vstrong/costmap",
    "/vstrong/cost_image",
    "/camera/image_raw",
    "/camera/camera_info",
    "/tf",
    "/tf_static",
}


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return save_tiny_checkpoint(tmp_path_factory.mktemp("model") / "run", 64, 48)


@pytest.fixture(scope="module")
def rig_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_rig_log(tmp_path_factory.mktemp("rig") / "log")


def library_grids(log: Path, run_dir: Path, use_masks: bool = True) -> list[np.ndarray]:
    """The fused OccupancyGrid data per frame group, computed without replay or a bag."""
    rig = Rig.open(log)
    specs, logs = rig_specs(rig)
    if not use_masks:
        specs = [CameraSpec(s.name, s.T_base_camera) for s in specs]
    rt = RigRuntime(Predictor.from_checkpoint(run_dir), specs, RuntimeConfig())
    first = logs["front"]
    for t, T in zip(first.pose_times, first.poses, strict=True):
        rt.add_pose(PoseSample(float(t), T))
    from vstrong.runtime.rig_replay import rig_log_source

    frames = {(f.camera.frame_id, f.stamp): f for f in rig_log_source(log).frames()}
    grids = []
    for g in rig.groups():
        for cam, i in g.members.items():
            rt.add_frame(frames[(cam, float(logs[cam].records[i].timestamp))])
        out = rt.step()
        assert out is not None and len(out.cameras) == len(g.members)
        grids.append(out.occupancy)
    return grids


def test_replay_of_a_rig_log_writes_every_camera_and_one_fused_map(
    rig_log: Path, run_dir: Path, tmp_path: Path
) -> None:
    out = tmp_path / "bag"
    rc = main(
        ["replay", "--source", str(rig_log), "--run", str(run_dir), "--out", str(out), "--quiet"]
    )
    assert rc == 0
    bag = read_bag(out)
    per_camera = {f"/vstrong/{c}/cost_image" for c in ("front", "rear")} | {
        f"/{c}/{t}" for c in ("front", "rear") for t in ("image_raw", "camera_info")
    }
    assert (
        set(bag) - {"/vstrong/uncertainty"}
        == {"/vstrong/costmap", "/tf", "/tf_static"} | per_camera
    )
    rig = Rig.open(rig_log)
    stamps = {c: [float(r.timestamp) for r in rig[c].records] for c in rig.names}
    for cam in rig.names:
        images = bag[f"/vstrong/{cam}/cost_image"]
        assert [t for t, _ in images] == [round(t * 1e9) for t in stamps[cam]]
        assert {m.header.frame_id for _, m in images} == {cam}
        assert len(bag[f"/{cam}/image_raw"]) == len(stamps[cam])
    # one fused map per frame group, stamped with its newest frame (the rear camera's)
    grids = bag["/vstrong/costmap"]
    assert [t for t, _ in grids] == [round(t * 1e9) for t in stamps["rear"]]
    expect = library_grids(rig_log, run_dir)
    for (_, msg), data in zip(grids, expect, strict=True):
        np.testing.assert_array_equal(np.asarray(msg.data, np.int8), data)
    # the front camera's ego mask was used: without it the map differs
    unmasked = library_grids(rig_log, run_dir, use_masks=False)
    assert any((a != b).any() for a, b in zip(expect, unmasked, strict=True))
    # tf: every camera once on /tf_static, odom -> base_link at every processed stamp
    ((_, static),) = bag["/tf_static"]
    by_child = {tf.child_frame_id: tf for tf in static.transforms}
    assert set(by_child) == {"front", "rear"}
    tr = by_child["rear"].transform.translation
    T_rear = rig["rear"].meta.T_vehicle_camera
    assert (tr.x, tr.y, tr.z) == pytest.approx(tuple(T_rear[:3, 3]))
    assert len(bag["/tf"]) == len(stamps["front"]) + len(stamps["rear"])


def test_one_camera_of_a_rig_replays_with_the_one_camera_topics(
    rig_log: Path, run_dir: Path, tmp_path: Path
) -> None:
    out = tmp_path / "bag"
    args = ["replay", "--source", str(rig_log), "--run", str(run_dir), "--out", str(out)]
    assert main([*args, "--cameras", "rear", "--quiet"]) == 0
    bag = read_bag(out)
    assert set(bag) - {"/vstrong/uncertainty"} == ONE_CAMERA_TOPICS
    assert len(bag["/vstrong/costmap"]) == len(Rig.open(rig_log)["rear"])


def test_one_camera_of_a_rig_learns_with_that_cameras_ego_mask(
    rig_log: Path, run_dir: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import vstrong.runtime.online as online

    masks = []
    real = online.build_learner

    def recording(*args: object, **kwargs: object) -> object:
        masks.append(kwargs["ego_mask"])
        return real(*args, **kwargs)  # type: ignore[arg-type]

    monkeypatch.setattr(online, "build_learner", recording)
    out = tmp_path / "bag"
    args = ["replay", "--source", str(rig_log), "--run", str(run_dir), "--out", str(out)]
    assert main([*args, "--cameras", "front", "--learn", "--learn-sync", "--quiet"]) == 0
    assert (tmp_path / "bag-model").is_dir()
    (mask,) = masks
    np.testing.assert_array_equal(mask, Rig.open(rig_log)["front"].ego_mask)


def test_rig_replay_refuses_unknown_cameras_and_one_camera_flags(
    rig_log: Path, run_dir: Path, tmp_path: Path
) -> None:
    base = ["replay", "--source", rig_log, "--run", run_dir, "--out", tmp_path / "bag"]
    assert_one_line_error(run_vstrong([*base, "--cameras", "front,side"]), "'side'", "front")
    mask = tmp_path / "mask.png"
    mask.write_bytes(b"")
    assert_one_line_error(run_vstrong([*base, "--ego-mask", mask]), "--ego-mask", "--cameras")
    assert not (tmp_path / "bag").exists()
