"""ROS bag import of several image / camera_info topic pairs into one rig log."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("rosbags", reason="rosbags (the 'ros' extra) is not installed")

from tests.support.rosbag import (
    CX,
    FX,
    IMAGE,
    IMAGE_T,
    INFO,
    ODOM,
    REAR_IMAGE,
    REAR_INFO,
    REAR_K,
    REAR_T,
    T_BASE_CAMLINK,
    T_BASE_REAR,
    T_BODY_OPTICAL,
    H,
    W,
    image_at,
    rear_image_at,
    write_rig_bag,
)
from vstrong.cli.main import main
from vstrong.logs import Log, Rig, validate
from vstrong.logs.rosbag import (
    RosbagImportConfig,
    RosbagImportError,
    import_rosbag,
    parse_camera_specs,
)
from vstrong.utils.errors import ConfigError

CAMERAS = (f"front={IMAGE},{INFO}", f"rear={REAR_IMAGE},{REAR_INFO}")


@pytest.mark.parametrize("kind", ["ros1", "ros2-mcap"])
def test_two_cameras_at_their_own_rates(tmp_path: Path, kind: str) -> None:
    bag = write_rig_bag(tmp_path / ("b.bag" if kind == "ros1" else "b"), kind)
    out = import_rosbag(
        RosbagImportConfig(bag=bag, pose_source=f"odom:{ODOM}", cameras=CAMERAS),
        tmp_path / "log",
        progress=False,
    )
    assert validate(out, deep=True).ok
    rig = Rig.open(out)
    assert rig.names == ("front", "rear")
    front, rear = rig["front"], rig["rear"]
    # Every image kept at its own stamp: nothing resampled to the other camera's rate.
    np.testing.assert_allclose(front.timestamps, IMAGE_T, atol=1e-9)
    np.testing.assert_allclose(rear.timestamps, REAR_T, atol=1e-9)
    assert front.meta.camera.size == (W, H) and front.meta.camera.fx == FX
    assert front.meta.camera.cx == CX
    assert rear.meta.camera.size == (40, 30) and rear.meta.camera.fx == REAR_K[0]
    np.testing.assert_allclose(front.meta.T_vehicle_camera, T_BASE_CAMLINK @ T_BODY_OPTICAL)
    np.testing.assert_allclose(rear.meta.T_vehicle_camera, T_BASE_REAR, atol=1e-9)
    np.testing.assert_array_equal(front.load_image(2), image_at(2))
    np.testing.assert_array_equal(rear.load_image(4), rear_image_at(4))
    # Groups pair frames within 50 ms: rear 100.15 s is 0.05 s from front 100.2 s.
    groups = rig.groups()
    assert sum(1 for g in groups if set(g.members) == {"front", "rear"}) >= 1
    assert rig.meta.source["cameras"]["rear"]["camera_frame"] == "rear_optical"
    with pytest.raises(Exception, match="choose one"):
        Log.open(out)


def test_cli_cameras_flag(tmp_path: Path) -> None:
    bag = write_rig_bag(tmp_path / "b.bag", "ros1")
    out = tmp_path / "log"
    rc = main(
        ["import", "rosbag", str(bag), "--pose-source", f"odom:{ODOM}", "--out", str(out),
         "--cameras", *CAMERAS, "--quiet"]
    )  # fmt: skip
    assert rc == 0
    assert Rig.open(out).names == ("front", "rear")


def test_camera_specs_are_checked() -> None:
    assert parse_camera_specs(["a=/i,/c,/d"]) == [("a", "/i", "/c", "/d")]
    for bad in (["front=/i"], ["Front=/i,/c"], ["a=/i,/c", "a=/j,/k"], ["noequals"]):
        with pytest.raises(ConfigError):
            parse_camera_specs(bad)
    with pytest.raises(ConfigError, match="replaces --image-topic"):
        import_rosbag(
            RosbagImportConfig(
                bag=Path("x.bag"), image_topic=IMAGE, pose_source="odom:/o", cameras=CAMERAS
            ),
            Path("out"),
        )


def test_a_missing_rig_topic_names_the_cameras_flag(tmp_path: Path) -> None:
    bag = write_rig_bag(tmp_path / "rig.bag", "ros1")
    config = RosbagImportConfig(
        bag=bag, pose_source=f"odom:{ODOM}", cameras=(CAMERAS[0], "side=/side/image,/side/info")
    )
    with pytest.raises(RosbagImportError, match=r"'/side/image' \(--cameras\) is not in the bag"):
        import_rosbag(config, tmp_path / "log", progress=False)
