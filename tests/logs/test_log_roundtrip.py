from pathlib import Path

import numpy as np
import pytest

from tests.support.logs import H, W, small_meta, write_small_log
from vstrong.geometry import se3_inverse
from vstrong.logs import BevMap, Log, LogWriter, validate
from vstrong.logs.format import LogMeta


def test_write_then_read_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    images = [rng.integers(0, 256, size=(H, W, 3), dtype=np.uint8) for _ in range(3)]
    depths = [rng.uniform(1, 30, size=(H, W)).astype(np.float32) for _ in range(3)]
    depths[1][2, 3] = np.nan
    labels = [rng.integers(0, 4, size=(H, W)) for _ in range(3)]
    meta = small_meta()
    t_pose = np.linspace(0.0, 2.0, 21)
    T = np.tile(np.eye(4), (21, 1, 1))
    T[:, 0, 3] = 3.0 * t_pose
    with LogWriter(tmp_path / "log", meta) as w:
        for i in range(3):
            w.add_frame(0.5 * i + 0.25, images[i], depths[i], labels[i])
        w.set_poses(t_pose, T)
    log = Log.open(tmp_path / "log")
    assert len(log) == 3
    for i, frame in enumerate(log):
        np.testing.assert_array_equal(frame.image, images[i])
        np.testing.assert_array_equal(frame.label, labels[i])
        # png16 in millimetres: exact to half a millimetre, NaN stays unknown.
        np.testing.assert_allclose(frame.depth, depths[i], atol=5e-4, equal_nan=True)
        assert frame.timestamp == 0.5 * i + 0.25
        np.testing.assert_allclose(frame.T_world_vehicle[0, 3], 3.0 * frame.timestamp, atol=1e-12)
        np.testing.assert_allclose(
            frame.T_world_camera, frame.T_world_vehicle @ meta.T_vehicle_camera
        )
    assert np.isnan(log[1].depth[2, 3])
    assert log[-1].index == 2
    with pytest.raises(IndexError):
        log[3]
    np.testing.assert_array_equal(log.pose_times, t_pose)
    np.testing.assert_array_equal(log.poses, T)
    assert log.meta.ontology == meta.ontology
    assert log.meta.camera == meta.camera
    assert not log.ego_mask.any() and log.bev_map is None


def test_npy_depth_and_jpeg_images(tmp_path):
    from vstrong.logs import DepthSpec

    meta = small_meta(depth=DepthSpec(encoding="npy"))
    depth = np.linspace(0.1, 200.0, H * W, dtype=np.float32).reshape(H, W)
    depth[0, 0] = np.nan
    img = np.full((H, W, 3), 128, np.uint8)
    with LogWriter(tmp_path / "log", meta, image_format="jpg") as w:
        w.add_frame(0.0, img, depth)
        w.set_poses([0.0, 1.0], np.tile(np.eye(4), (2, 1, 1)))
    log = Log.open(tmp_path / "log")
    np.testing.assert_array_equal(log.load_depth(0), depth)  # exact, beyond png16's range
    assert log.records[0].image.endswith(".jpg")
    assert np.abs(log.load_image(0).astype(int) - 128).max() <= 2
    assert log.load_label(0) is None and not log.has_labels


def test_ego_mask_bev_map_and_summary(small_log):
    log = Log.open(small_log)
    assert log.ego_mask.shape == (H, W) and log.ego_mask[-1].all() and not log.ego_mask[0].any()
    bev = log.bev_map
    assert isinstance(bev, BevMap)
    assert bev.lethal[5, 5] and bev.lethal.sum() == 1 and bev.grid.resolution == 0.5
    s = log.summary()
    assert s["frames"] == 4 and s["labels"] is True and s["bev_map"] is True
    report = validate(small_log, deep=True)
    assert report.ok, report.error


def test_pose_interpolation_between_samples(small_log):
    log = Log.open(small_log)
    T = log.pose_at(0.25)
    np.testing.assert_allclose(T[0, 3], 0.5, atol=1e-9)  # x = 2 t
    np.testing.assert_allclose(np.arctan2(T[1, 0], T[0, 0]), 0.025, atol=1e-9)
    Ts = log.pose_at(np.array([0.0, 0.3]))
    assert Ts.shape == (2, 4, 4)
    with pytest.raises(ValueError, match="outside the pose range"):
        log.pose_at(100.0)
    Tc = log.camera_pose_at(0.3)
    np.testing.assert_allclose(se3_inverse(Tc) @ Tc, np.eye(4), atol=1e-12)


def test_deterministic_bytes(tmp_path):
    a = write_small_log(tmp_path / "a", seed=3)
    b = write_small_log(tmp_path / "b", seed=3)
    files_a = sorted(p.relative_to(a) for p in a.rglob("*") if p.is_file())
    files_b = sorted(p.relative_to(b) for p in b.rglob("*") if p.is_file())
    assert files_a == files_b
    for rel in files_a:
        assert (a / rel).read_bytes() == (b / rel).read_bytes(), rel


def test_writer_is_atomic_and_refuses_overwrite(tmp_path):
    out = tmp_path / "log"
    with pytest.raises(RuntimeError, match="boom"), LogWriter(out, small_meta()) as w:
        w.add_frame(0.0, np.zeros((H, W, 3), np.uint8), np.ones((H, W), np.float32))
        raise RuntimeError("boom")
    assert not out.exists()
    assert not list(tmp_path.glob(".log.tmp-*"))
    write_small_log(out)
    with pytest.raises(FileExistsError):
        write_small_log(out)
    with LogWriter(out, small_meta(), overwrite=True) as w:
        w.add_frame(0.0, np.zeros((H, W, 3), np.uint8), np.ones((H, W), np.float32))
        w.set_poses([0.0, 1.0], np.tile(np.eye(4), (2, 1, 1)))
    assert len(Log.open(out)) == 1


def test_writer_rejects_bad_frames(tmp_path):
    with LogWriter(tmp_path / "x", small_meta()) as w:
        with pytest.raises(ValueError, match="uint8"):
            w.add_frame(0.0, np.zeros((H, W + 1, 3), np.uint8), np.ones((H, W)))
        with pytest.raises(ValueError, match="depth"):
            w.add_frame(0.0, np.zeros((H, W, 3), np.uint8), np.ones((H + 1, W)))
        w.add_frame(1.0, np.zeros((H, W, 3), np.uint8), np.ones((H, W)))
        with pytest.raises(ValueError, match="increase"):
            w.add_frame(1.0, np.zeros((H, W, 3), np.uint8), np.ones((H, W)))
        w.set_poses([0.0, 2.0], np.tile(np.eye(4), (2, 1, 1)))
        bad = np.tile(np.eye(4), (2, 1, 1))
        bad[1, 0, 0] = 2.0
        with pytest.raises(ValueError, match="rigid"):
            w.set_poses([0.0, 2.0], bad)


def test_meta_yaml_round_trip():
    meta = small_meta(ego_mask="ego.png", bev_map="bev.npz")
    again = LogMeta.from_yaml(meta.to_yaml(), Path("log.yaml"))
    assert again.camera == meta.camera and again.ontology == meta.ontology
    assert again.vehicle == meta.vehicle and again.depth == meta.depth
    np.testing.assert_array_equal(again.T_vehicle_camera, meta.T_vehicle_camera)
    assert again.ego_mask == "ego.png" and again.bev_map == "bev.npz"


def test_ontology_maps_labels():
    onto = small_meta().ontology
    label = np.array([[0, 1, 2, 3, 9]])
    assert onto.traversability(label).tolist() == [[-1, 1, 0, 0, -1]]  # 9 unknown -> ignored
    assert onto.lethal(label).tolist() == [[False, False, True, False, False]]
    assert onto.id_of("tree") == 2
    assert onto.palette()[1].tolist() == [140, 110, 80]
