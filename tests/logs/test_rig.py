"""Rig logs: several cameras in one log, their frame groups, and one-camera logs unchanged."""

from __future__ import annotations

import filecmp
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from vstrong.geometry import CameraIntrinsics
from vstrong.logs import (
    Log,
    LogFormatError,
    LogMeta,
    LogWriter,
    Rig,
    RigLogError,
    group_frames,
    open_cameras,
    validate,
)
from vstrong.logs.format import rig_camera

GOLDEN = Path(__file__).parent / "golden" / "one-camera-v1"

CAM = CameraIntrinsics(width=8, height=6, fx=5.0, fy=5.0, cx=3.5, cy=2.5)
T_FRONT = np.array(
    [[0.0, 0.0, 1.0, 0.5], [-1.0, 0.0, 0.0, 0.0], [0.0, -1.0, 0.0, 1.2], [0.0, 0.0, 0.0, 1.0]]
)
YAW_LEFT = np.array([[0.0, -1.0, 0, 0], [1.0, 0.0, 0, 0], [0, 0, 1.0, 0], [0, 0, 0, 1.0]])


def write_golden_input(out: Path) -> None:
    """The inputs the golden one-camera log was written from (by the writer before rigs)."""
    meta = LogMeta(camera=CAM, T_vehicle_camera=T_FRONT, name="golden")
    with LogWriter(out, meta) as w:
        rng = np.random.default_rng(0)
        for i in range(2):
            image = rng.integers(0, 255, (6, 8, 3), dtype=np.uint8)
            w.add_frame(
                1.0 + 0.1 * i, image, np.full((6, 8), 2.0 + i, np.float32), np.full((6, 8), i)
            )
        w.set_poses([0.9, 1.0, 1.2], np.stack([np.eye(4)] * 3))
        mask = np.zeros((6, 8), bool)
        mask[5:] = True
        w.set_ego_mask(mask)


def _same_tree(a: Path, b: Path) -> None:
    """The same files; the text files (log.yaml and the tables) byte for byte, the PNGs
    pixel for pixel (their bytes are the PNG encoder's, which another OpenCV may pack
    differently without changing a pixel)."""
    files_a = sorted(p.relative_to(a) for p in a.rglob("*") if p.is_file())
    files_b = sorted(p.relative_to(b) for p in b.rglob("*") if p.is_file())
    assert files_a == files_b
    text = [str(p) for p in files_a if p.suffix != ".png"]
    assert sorted(text) == ["frames.csv", "log.yaml", "poses.csv"]
    _, mismatch, errors = filecmp.cmpfiles(a, b, text, shallow=False)
    assert mismatch == [] and errors == []
    for rel in (p for p in files_a if p.suffix == ".png"):
        pa, pb = (cv2.imread(str(root / rel), cv2.IMREAD_UNCHANGED) for root in (a, b))
        assert pa is not None and pa.dtype == pb.dtype and np.array_equal(pa, pb), rel


def test_one_camera_log_is_written_as_before(tmp_path: Path) -> None:
    write_golden_input(tmp_path / "log")
    _same_tree(tmp_path / "log", GOLDEN)


def test_golden_one_camera_log_opens_as_before(tmp_path: Path) -> None:
    log = Log.open(GOLDEN)
    assert log.camera_name == "camera" and not log.meta.is_rig
    assert log.meta.format_version == 1 and log.meta.frames == "frames.csv"
    assert len(log) == 2 and log.timestamps.tolist() == [1.0, 1.1]
    assert np.allclose(log[1].depth, 3.0) and log.ego_mask[5:].all() and not log.ego_mask[:5].any()
    rig = Rig.open(GOLDEN)
    assert rig.names == ("camera",) and rig.summary() == log.summary()
    assert [dict(g.members) for g in rig.groups()] == [{"camera": 0}, {"camera": 1}]
    assert Log.open(GOLDEN, camera="camera").records == log.records
    with pytest.raises(RigLogError, match="no camera 'front'"):
        Log.open(GOLDEN, camera="front")


def write_two_camera_log(out: Path, front_t=(1.0, 1.1, 1.2), left_t=(1.01, 1.16)) -> Path:
    cams = (rig_camera("front", CAM, T_FRONT), rig_camera("left", CAM, YAW_LEFT @ T_FRONT))
    meta = LogMeta(
        camera=CAM, T_vehicle_camera=T_FRONT, name="rig", cameras=cams, camera_name="front"
    )
    with LogWriter(out, meta) as w:
        for i, t in enumerate(front_t):
            w.add_frame(
                t, np.full((6, 8, 3), i, np.uint8), np.ones((6, 8), np.float32), camera="front"
            )
        for i, t in enumerate(left_t):
            image = np.full((6, 8, 3), 100 + i, np.uint8)
            w.add_frame(t, image, np.full((6, 8), 5.0, np.float32), np.ones((6, 8), int), "left")
        w.set_poses([0.9, 1.0, 1.4], np.stack([np.eye(4)] * 3))
        mask = np.zeros((6, 8), bool)
        mask[:, 0] = True
        w.set_ego_mask(mask, camera="left")
    return out


def test_two_camera_log_round_trip(tmp_path: Path) -> None:
    out = write_two_camera_log(tmp_path / "rig")
    rig = Rig.open(out)
    assert rig.names == ("front", "left") and rig.meta.format_version == 2
    front, left = rig["front"], rig["left"]
    assert len(front) == 3 and len(left) == 2
    assert front.meta.frames == "cameras/front/frames.csv"
    assert left.records[0].image == "cameras/left/images/000000.png"
    assert (left.load_image(1) == 101).all() and np.allclose(left.load_depth(0), 5.0)
    assert left.has_labels and not front.has_labels
    assert left.ego_mask[:, 0].all() and not front.ego_mask.any()
    assert np.allclose(left.meta.T_vehicle_camera, YAW_LEFT @ T_FRONT)
    assert np.allclose(left[0].T_world_camera, YAW_LEFT @ T_FRONT)
    # The per-camera views and the metadata read back are the ones written.
    again = LogMeta.from_yaml((out / "log.yaml").read_text(), out / "log.yaml")
    assert again.camera_names == ("front", "left") and again.to_yaml() == rig.meta.to_yaml()
    assert [lg.camera_name for lg in open_cameras([out], ["left"])] == ["left"]
    report = validate(out, deep=True)
    assert report.ok and report.summary["cameras"] == 2 and report.summary["frame_groups"] == 3


def test_a_rig_is_not_opened_as_one_of_its_cameras_by_accident(tmp_path: Path) -> None:
    out = write_two_camera_log(tmp_path / "rig")
    with pytest.raises(RigLogError, match=r"2 cameras \(front, left\); choose one"):
        Log.open(out)
    with pytest.raises(RigLogError, match="no camera 'rear'; the log has front, left"):
        Rig.open(out, ["rear"])
    with pytest.raises(RigLogError, match="not one of front"):
        open_cameras([Log.open(GOLDEN)], ["front"])


def test_rig_yaml_is_parsed_strictly(tmp_path: Path) -> None:
    out = write_two_camera_log(tmp_path / "rig")
    text = (out / "log.yaml").read_text()
    bad = {
        "name: left": "name: Left",
        "format_version: 2": "format_version: 1",
        "  frames: cameras/left/frames.csv": "  frames: cameras/front/frames.csv",
        "name: left\n": "name: front\n",
        "  frames: cameras/front/frames.csv": "  frame: cameras/front/frames.csv",
    }
    for old, new in bad.items():
        (out / "log.yaml").write_text(text.replace(old, new, 1))
        with pytest.raises(LogFormatError, match="cameras"):
            Log.open(out, camera="front")
    shutil.copy(GOLDEN / "log.yaml", out / "one.yaml")
    one = (out / "one.yaml").read_text().replace("format_version: 1", "format_version: 2")
    (out / "log.yaml").write_text(one)
    with pytest.raises(LogFormatError, match="needs a cameras list"):
        Rig.open(out)


def test_a_camera_missing_a_file_is_named(tmp_path: Path) -> None:
    out = write_two_camera_log(tmp_path / "rig")
    (out / "cameras/left/images/000001.png").unlink()
    report = validate(out)
    assert not report.ok and "cameras/left/images/000001.png" in str(report.error)
    assert "cameras/left/frames.csv" in str(report.error)


def _naive_groups(stamps: dict[str, list[float]], tol: float) -> list[dict[str, int]]:
    """Reference: walk frames in time order (ties in camera order), one open group."""
    frames = [(t, ci, c, i) for ci, (c, ts) in enumerate(stamps.items()) for i, t in enumerate(ts)]
    frames.sort()
    groups: list[dict[str, int]] = []
    start = None
    for t, _, c, i in frames:
        if start is None or t - start > tol or c in groups[-1]:
            groups.append({})
            start = t
        groups[-1][c] = i
    return groups


def test_frame_groups_against_a_naive_walk() -> None:
    rng = np.random.default_rng(3)
    for _ in range(50):
        stamps = {
            c: np.cumsum(rng.uniform(0.02, 0.3, rng.integers(1, 12))).tolist()
            for c in ("front", "left", "rear")[: rng.integers(1, 4)]
        }
        tol = float(rng.uniform(0.0, 0.1))
        got = [dict(g.members) for g in group_frames(stamps, tol)]
        assert got == _naive_groups(stamps, tol)
        assert sum(len(g) for g in got) == sum(len(v) for v in stamps.values())


def test_frame_groups_with_a_missing_camera_and_another_rate() -> None:
    groups = group_frames({"front": [0.0, 0.1, 0.2, 0.3], "rear": [0.01, 0.21]}, 0.02)
    assert [dict(g.members) for g in groups] == [
        {"front": 0, "rear": 0},
        {"front": 1},
        {"front": 2, "rear": 1},
        {"front": 3},
    ]
    assert [g.timestamp for g in groups] == [0.0, 0.1, 0.2, 0.3]


def test_camera_lists_from_the_command_line() -> None:
    from vstrong.logs.rig import parse_camera_list

    assert parse_camera_list("front, rear") == ("front", "rear")
    assert parse_camera_list("all") is None and parse_camera_list(None) is None
    with pytest.raises(RigLogError, match=r"^--cameras: expected names"):
        parse_camera_list("front,,rear")
    with pytest.raises(RigLogError, match=r"^--cameras: front named twice"):
        parse_camera_list("front,rear,front")
