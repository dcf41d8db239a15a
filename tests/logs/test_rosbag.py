"""ROS bag import: bags written here with ``rosbags`` (ROS 1, ROS 2 sqlite3 and mcap)."""

from __future__ import annotations

import warnings
from pathlib import Path

import cv2
import numpy as np
import pytest

pytest.importorskip("rosbags", reason="rosbags (the 'ros' extra) is not installed")

from tests.support.rosbag import (
    CX,
    CY,
    DEPTH,
    DIST,
    FX,
    FY,
    IMAGE,
    IMAGE_T,
    INFO,
    ODOM,
    POSE_T,
    T_BASE_CAMLINK,
    T_BASE_FOOTPRINT,
    T_BODY_OPTICAL,
    H,
    W,
    depth_at,
    image_at,
    world_vehicle,
    write_bag,
)
from vstrong.cli.main import main
from vstrong.geometry import (
    rotation_to_quat,
    se3_from_quat_trans,
)
from vstrong.logs import Log, validate
from vstrong.logs.rosbag import (
    RosbagImportConfig,
    RosbagImportError,
    RosbagSyncWarning,
    decode_image,
    import_rosbag,
)


def config(bag: Path, **kw) -> RosbagImportConfig:
    kw.setdefault("pose_source", f"odom:{ODOM}")
    return RosbagImportConfig(bag=bag, image_topic=IMAGE, camera_info_topic=INFO, **kw)


def check_log(out: Path, n: int = len(IMAGE_T)) -> Log:
    report = validate(out, deep=True)
    assert report.ok, report.error
    log = Log.open(out)
    assert len(log) == n
    cam = log.meta.camera
    assert (cam.width, cam.height, cam.fx, cam.fy, cam.cx, cam.cy) == (W, H, FX, FY, CX, CY)
    np.testing.assert_allclose(cam.distortion, DIST)
    np.testing.assert_allclose(log.timestamps, IMAGE_T[:n], atol=1e-6)
    np.testing.assert_allclose(
        log.meta.T_vehicle_camera, T_BASE_CAMLINK @ T_BODY_OPTICAL, atol=1e-9
    )
    # Poses at the frame times match the generating trajectory (interpolated between samples:
    # rotation slerp is exact for constant yaw rate, translation linear is exact here).
    for i, f in enumerate(log):
        np.testing.assert_allclose(
            f.T_world_vehicle, world_vehicle(np.array([IMAGE_T[i]]))[0], atol=1e-6
        )
        np.testing.assert_array_equal(f.image, image_at(i))
    return log


@pytest.mark.parametrize("kind", ["ros1", "ros2-sqlite3", "ros2-mcap"])
def test_bag_imports_to_expected_log(tmp_path, kind) -> None:
    bag = write_bag(
        tmp_path / ("drive.bag" if kind == "ros1" else "drive"),
        kind,
        compressed=kind == "ros2-mcap",
    )
    out = import_rosbag(config(bag), tmp_path / "log", progress=False)
    log = check_log(out)
    assert np.all(np.isnan(log[0].depth)), "without a depth topic depth is unknown"
    assert log.meta.source["vehicle_frame"] == "base_link"
    assert log.meta.source["camera_frame"] == "camera_optical"


def test_tf_pose_source_depth_and_vehicle_frame(tmp_path) -> None:
    bag = write_bag(tmp_path / "drive.bag", "ros1", depth=True)
    out = import_rosbag(
        config(bag, pose_source="tf:odom:base_link", depth_topic=DEPTH),
        tmp_path / "log",
        progress=False,
    )
    log = check_log(out)
    for i in (0, 5):
        d = log[i].depth
        np.testing.assert_allclose(d[4:], depth_at(i)[4:], atol=1e-3)
        assert np.all(np.isnan(d[:4]))
    # The vehicle frame moved to base_footprint through /tf_static.
    out2 = import_rosbag(
        config(bag, vehicle_frame="base_footprint"), tmp_path / "log2", progress=False
    )
    log2 = Log.open(out2)
    # Depth that arrives before its image (buffered the other way round).
    early = write_bag(tmp_path / "early.bag", "ros1", depth=True, depth_dt=-0.02)
    log3 = Log.open(
        import_rosbag(config(early, depth_topic=DEPTH), tmp_path / "log3", progress=False)
    )
    np.testing.assert_allclose(log3[8].depth[4:], depth_at(8)[4:], atol=1e-3)
    np.testing.assert_allclose(
        log2.meta.T_vehicle_camera,
        np.linalg.inv(T_BASE_FOOTPRINT) @ T_BASE_CAMLINK @ T_BODY_OPTICAL,
        atol=1e-9,
    )
    np.testing.assert_allclose(
        log2[2].T_world_vehicle, world_vehicle(IMAGE_T[2:3])[0] @ T_BASE_FOOTPRINT, atol=1e-6
    )


def test_unknown_topic_lists_existing_topics(tmp_path) -> None:
    bag = write_bag(tmp_path / "drive.bag", "ros1")
    with pytest.raises(RosbagImportError) as e:
        import_rosbag(
            RosbagImportConfig(bag, "/camera/image", INFO, f"odom:{ODOM}"),
            tmp_path / "log",
            progress=False,
        )
    msg = str(e.value)
    assert "'/camera/image' (--image-topic) is not in the bag" in msg and str(bag) in msg
    for topic, msgtype in (
        (IMAGE, "sensor_msgs/msg/Image"),
        (ODOM, "nav_msgs/msg/Odometry"),
        ("/tf_static", "tf2_msgs/msg/TFMessage"),
    ):
        assert f"{topic} ({msgtype}" in msg
    with pytest.raises(
        RosbagImportError, match=r"odometry topic '/odom' \(--pose-source\) is not in the bag"
    ):
        import_rosbag(config(bag, pose_source="odom:/odom"), tmp_path / "log", progress=False)
    with pytest.raises(
        RosbagImportError, match=r"no tf chain from 'base_link' to 'cam'.*camera_link"
    ):
        import_rosbag(config(bag, camera_frame="cam"), tmp_path / "log", progress=False)
    with pytest.raises(RosbagImportError, match="odom:TOPIC or tf:PARENT:CHILD"):
        import_rosbag(config(bag, pose_source="gps"), tmp_path / "log", progress=False)
    with pytest.raises(RosbagImportError, match="bag does not exist"):
        import_rosbag(config(tmp_path / "nope.bag"), tmp_path / "log", progress=False)
    assert not (tmp_path / "log").exists()


def test_unsynchronised_streams_warn_with_counts(tmp_path) -> None:
    # Odometry covers only the first half of the images.
    bag = write_bag(tmp_path / "drive.bag", "ros1", pose_times=100.0 + 0.05 * np.arange(21))
    with pytest.warns(
        RosbagSyncWarning, match=r"dropped 4 of 9 images \(4 outside the pose times\)"
    ):
        out = import_rosbag(config(bag), tmp_path / "log", progress=False)
    assert len(Log.open(out)) == 5
    # No overlap at all: an error, not an empty log.
    bag2 = write_bag(tmp_path / "late.bag", "ros1", pose_times=200.0 + 0.05 * np.arange(21))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RosbagSyncWarning)
        with pytest.raises(RosbagImportError, match="no image could be synchronised"):
            import_rosbag(config(bag2), tmp_path / "log2", progress=False)


def test_tf_chain_poses_match_odometry(tmp_path) -> None:
    bag = write_bag(tmp_path / "drive", "ros2-sqlite3")
    a = Log.open(import_rosbag(config(bag), tmp_path / "a", progress=False))
    b = Log.open(
        import_rosbag(
            config(bag, pose_source="tf:odom:base_link", max_frames=4),
            tmp_path / "b",
            progress=False,
        )
    )
    assert len(b) == 4
    np.testing.assert_allclose(a.poses, b.poses, atol=1e-9)
    # A sanity check of the quaternion convention used to write the bag.
    q = rotation_to_quat(a.poses[10, :3, :3])
    np.testing.assert_allclose(se3_from_quat_trans(q, a.poses[10, :3, 3]), a.poses[10], atol=1e-9)


def test_bayer_and_padded_rows_decode() -> None:
    class Msg:  # the fields of a sensor_msgs/Image
        def __init__(self, data: np.ndarray, encoding: str, step: int) -> None:
            self.height, self.width = 8, 10
            self.data, self.encoding, self.step, self.is_bigendian = data, encoding, step, 0

    colour = np.array([200, 100, 50], np.uint8)
    mosaic = np.empty((8, 10), np.uint8)  # RGGB: R at (even, even), B at (odd, odd)
    mosaic[0::2, 0::2], mosaic[1::2, 1::2] = colour[0], colour[2]
    mosaic[0::2, 1::2] = mosaic[1::2, 0::2] = colour[1]
    rgb = decode_image(Msg(mosaic.ravel(), "bayer_rggb8", 10), "sensor_msgs/msg/Image", "t")
    np.testing.assert_array_equal(rgb[2:-2, 2:-2], np.broadcast_to(colour, (4, 6, 3)))
    # bgr8 with 4 bytes of row padding
    img = np.random.default_rng(1).integers(0, 256, (8, 10, 3), dtype=np.uint8)
    padded = np.zeros((8, 34), np.uint8)
    padded[:, :30] = img[..., ::-1].reshape(8, 30)
    out = decode_image(Msg(padded.ravel(), "bgr8", 34), "sensor_msgs/msg/Image", "t")
    np.testing.assert_array_equal(out, img)


def test_cli_import_rosbag(tmp_path, capsys) -> None:
    bag = write_bag(tmp_path / "drive.bag", "ros1")
    out = tmp_path / "log"
    args = [
        "import",
        "rosbag",
        str(bag),
        "--image-topic",
        IMAGE,
        "--camera-info-topic",
        INFO,
        "--pose-source",
        f"odom:{ODOM}",
        "--out",
        str(out),
        "--quiet",
    ]
    assert main(args) == 0
    assert "OK" in capsys.readouterr().out and len(Log.open(out)) == len(IMAGE_T)
    bad = [a if a != IMAGE else "/camera/image" for a in args]
    bad[bad.index(str(out))] = str(tmp_path / "log2")
    assert main(bad) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert (
        len(err) == 1
        and "'/camera/image' (--image-topic) is not in the bag" in err[0]
        and IMAGE in err[0]
    )


def test_zero_quaternion_names_bag_topic_and_message(tmp_path) -> None:
    bag = write_bag(tmp_path / "drive.bag", "ros1", zero_quat_at=3)
    with pytest.raises(RosbagImportError) as e:
        import_rosbag(config(bag), tmp_path / "log", progress=False)
    msg = str(e.value)
    assert e.value.path == bag and ODOM in msg and "message 3" in msg
    assert f"{POSE_T[3]:.3f} s" in msg and "quaternion" in msg and "\n" not in msg
    assert not (tmp_path / "log").exists()


def test_corrupt_compressed_image_names_the_message(tmp_path, monkeypatch) -> None:
    real = cv2.imencode

    def truncating(ext, img, *a):
        ok, buf = real(ext, img, *a)
        return ok, buf[: len(buf) // 2]

    monkeypatch.setattr(cv2, "imencode", truncating)
    bag = write_bag(tmp_path / "drive", "ros2-mcap", compressed=True)
    monkeypatch.undo()
    with pytest.raises(RosbagImportError) as e:
        import_rosbag(config(bag), tmp_path / "log", progress=False)
    assert IMAGE in str(e.value) and "truncated PNG" in str(e.value)
