"""`vstrong experiment real` finds its frames in two layouts: the RELLIS-3D example folder
and the monoforce folder (several cameras, one cloud, a pose CSV), each camera its own
one-frame log. Tiny folders made here; no real data needed."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from tests.support.folder import (
    BASE_HEIGHT,
    OBJECT_CAM,
    OBJECT_PIXEL,
    T_BASE_CAMERA,
    T_BASE_LIDAR,
    _matrix_yaml,
)
from vstrong.experiments.real import (
    MONOFORCE_HOLD_FIRST_POSE_S,
    MONOFORCE_ROBOTS,
    MonoforceFrameFiles,
    RealConfig,
    RealDataError,
    discover_frame_folders,
    evaluate_frame,
    find_frames,
    fit_size,
    frame_layout,
    frame_log_stage,
    has_lidar,
    import_frame,
    robot_geometry,
    tables_markdown,
)
from vstrong.geometry import make_se3, rotation_about_z, se3_inverse, transform_points
from vstrong.logs import VehicleGeometry

STAMP = "1000_000000000"
# The rear camera: the front one turned half a turn about the base's z.
T_BASE_REAR = make_se3(rotation_about_z(np.pi), [0.0, 0.0, 0.0]) @ T_BASE_CAMERA


def _camera_info(path: Path) -> None:
    path.write_text(
        yaml.safe_dump(
            {
                "image_width": 64,
                "image_height": 48,
                "camera_matrix": {
                    "rows": 3,
                    "cols": 3,
                    "data": [50.0, 0, 32, 0, 50.0, 24, 0, 0, 1],
                },
                "distortion_model": "plumb_bob",
                "distortion_coefficients": {"rows": 1, "cols": 5, "data": [0.0] * 5},
            }
        )
    )


def _pose_csv(path: Path, times: np.ndarray) -> None:
    """``os_sensor`` poses of a base driving 1 m/s along x from x = 0 at t = 1000 s,
    ``BASE_HEIGHT`` above the ground."""
    rows = ["stamp, T00, T01, T02, T03, T10, T11, T12, T13, T20, T21, T22, T23"]
    for t in times:
        T = make_se3(np.eye(3), [t - 1000.0, 0.0, BASE_HEIGHT]) @ T_BASE_LIDAR
        rows.append(f"{t:.9f}, " + ", ".join(f"{v:.12f}" for v in T[:3].ravel()))
    path.write_text("\n".join(rows) + "\n")


def make_monoforce(
    root: Path,
    cameras: tuple[str, ...] = ("camera_front", "camera_rear"),
    pose_times: np.ndarray | None = None,
    clouds: bool = True,
) -> Path:
    """A monoforce-layout folder: one image per camera at t = 1000 s, their camera_info,
    ``T_base_link__<frame>`` extrinsics, one cloud (a ring of ground and the object 5 m in
    front of the front camera) and the poses (default: 999..1010 s at 10 Hz)."""
    rng = np.random.default_rng(0)
    for sub in ("images", "calibration/cameras", "clouds", "poses"):
        (root / sub).mkdir(parents=True, exist_ok=True)
    for cam in cameras:
        img = rng.integers(0, 256, (48, 64, 3), dtype=np.uint8)
        cv2.imwrite(str(root / "images" / f"{STAMP}_{cam}.png"), img)
        _camera_info(root / "calibration" / "cameras" / f"{cam}.yaml")
    ext = {
        "T_base_link__camera_front": _matrix_yaml(T_BASE_CAMERA),
        "T_base_link__camera_rear": _matrix_yaml(T_BASE_REAR),
        "T_base_link__os_sensor": _matrix_yaml(T_BASE_LIDAR),
        "T_base_link__base_footprint": _matrix_yaml(make_se3(np.eye(3), [0, 0, -BASE_HEIGHT])),
    }
    (root / "calibration" / "transformations.yaml").write_text(yaml.safe_dump(ext))
    if clouds:
        ang = np.linspace(0, 2 * np.pi, 360, endpoint=False)
        ring = np.concatenate(
            [
                np.stack([r * np.cos(ang), r * np.sin(ang), np.full_like(ang, -BASE_HEIGHT)], 1)
                for r in np.arange(2.5, 6.5, 0.5)
            ]
        )
        base = np.concatenate([ring, transform_points(T_BASE_CAMERA, OBJECT_CAM)[None]])
        np.savez(
            root / "clouds" / f"{STAMP}.npz",
            cloud=transform_points(se3_inverse(T_BASE_LIDAR), base).astype(np.float32),
        )
    times = np.round(np.arange(999.0, 1010.05, 0.1), 3) if pose_times is None else pose_times
    _pose_csv(root / "poses" / "lidar_poses.csv", times)
    return root


def make_rellis_like(root: Path) -> Path:
    """The file names of the RELLIS-3D example layout (contents are not read here)."""
    root.mkdir(parents=True)
    for name in (
        "frame000007-1581624663_149.jpg",
        "frame000007-1581624663_149.png",
        "000007.bin",
        "camera_info.txt",
        "transforms.yaml",
        "poses.txt",
    ):
        (root / name).write_bytes(b"x")
    return root


def test_layouts_are_told_apart_and_only_folders_with_lidar_are_discovered(tmp_path) -> None:
    data = tmp_path / "data"
    make_rellis_like(data / "rellis-like")
    make_monoforce(data / "mf-robot")
    make_monoforce(data / "mf-no-lidar", clouds=False)
    (data / "notes").mkdir()
    (data / "README.md").write_text("not a folder")
    assert frame_layout(data / "rellis-like") == "rellis3d-example"
    assert frame_layout(data / "mf-robot") == frame_layout(data / "mf-no-lidar") == "monoforce"
    assert frame_layout(data / "notes") is None and frame_layout(data / "missing") is None
    assert has_lidar(data / "rellis-like") and has_lidar(data / "mf-robot")
    assert not has_lidar(data / "mf-no-lidar") and not has_lidar(data / "notes")
    assert discover_frame_folders(data) == ("mf-robot", "rellis-like")
    (data / "rellis-like" / "000007.bin").unlink()
    assert discover_frame_folders(data) == ("mf-robot",)
    with pytest.raises(RealDataError, match="neither the RELLIS-3D example layout"):
        find_frames(data, "notes")
    with pytest.raises(RealDataError, match="does not exist"):
        find_frames(data, "missing")


def test_a_monoforce_folder_is_one_frame_per_camera(tmp_path) -> None:
    root = make_monoforce(tmp_path / "monoforce-tradr-x")
    frames = find_frames(tmp_path, "monoforce-tradr-x")
    assert [f.name for f in frames] == [
        "monoforce-tradr-x/camera_front",
        "monoforce-tradr-x/camera_rear",
    ]
    front = frames[0]
    assert isinstance(front, MonoforceFrameFiles) and front.label is None
    assert front.image.name == f"{STAMP}_camera_front.png"
    assert front.cloud.name == f"{STAMP}.npz" and front.poses.name == "lidar_poses.csv"
    # One camera by name, absolute paths too.
    (rear,) = find_frames(tmp_path, str(root / "camera_rear"))
    assert rear.camera == "camera_rear" and rear.camera_info.name == "camera_rear.yaml"
    with pytest.raises(RealDataError, match=r"no image of camera 'camera_up'.*camera_front"):
        find_frames(tmp_path, "monoforce-tradr-x/camera_up")
    (root / "calibration" / "cameras" / "camera_rear.yaml").unlink()
    with pytest.raises(RealDataError, match="camera_info of camera_rear is missing"):
        find_frames(tmp_path, "monoforce-tradr-x")
    (root / "clouds" / f"{STAMP}.npz").rename(root / "clouds" / "1000_500000000.npz")
    with pytest.raises(RealDataError, match="no LiDAR cloud within 50 ms"):
        find_frames(tmp_path, "monoforce-tradr-x/camera_front")


def test_each_camera_imports_as_a_one_frame_log_following_the_poses(tmp_path) -> None:
    root = make_monoforce(tmp_path / "monoforce-tradr-x")
    front, rear = find_frames(tmp_path, root.name)
    log, stage = import_frame(front, tmp_path / "out-front", (64, 48))
    assert len(log) == 1 and log.meta.camera.size == (64, 48)
    src = log.meta.source
    assert src["image_glob"] == front.image.name and src["trajectory"] == "poses"
    assert log.meta.name == "monoforce-tradr-x/camera_front"
    assert log.meta.vehicle == MONOFORCE_ROBOTS["tradr"]
    # The front camera sees the object 5 m ahead on its pixel; the vehicle frame is on
    # the ground (base_footprint).
    assert log.load_depth(0)[OBJECT_PIXEL] == pytest.approx(5.0, abs=0.01)
    assert log.meta.T_vehicle_camera[2, 3] == pytest.approx(1.0 + BASE_HEIGHT, abs=1e-6)
    # The rear camera is its own log, with its own extrinsics.
    rlog, rstage = import_frame(rear, tmp_path / "out-rear", (64, 48))
    np.testing.assert_allclose(rlog.meta.T_vehicle_camera[:3, :3], T_BASE_REAR[:3, :3], atol=1e-12)
    assert rstage.key != stage.key
    # The stage is keyed by the bytes of its inputs: reused, and rebuilt after an edit.
    assert frame_log_stage(front, tmp_path / "out-front", (64, 48)).key == stage.key
    assert frame_log_stage(front, tmp_path / "out-front", (32, 24)).key != stage.key
    _pose_csv(front.poses, np.round(np.arange(999.0, 1005.05, 0.1), 3))
    assert frame_log_stage(front, tmp_path / "out-front", (64, 48)).key != stage.key


def test_poses_that_start_late_or_miss_the_image(tmp_path) -> None:
    # Poses from 1002 s: 2 s after the image, within the hold: the first pose is held back.
    late = make_monoforce(tmp_path / "late", ("camera_front",), np.arange(1002.0, 1010.0, 0.1))
    (front,) = find_frames(tmp_path, "late")
    log, _ = import_frame(front, tmp_path / "out-late", (64, 48))
    held = log.meta.source["held_first_pose"]
    assert held["seconds"] == pytest.approx(2.0) and held["images"] == 1
    assert log.meta.source["trajectory"] == "poses"
    # Poses ending before the image: a log without a trajectory (stand-in poses).
    gone = np.arange(900.0, 990.0, 0.5)
    make_monoforce(tmp_path / "gone", ("camera_front",), gone)
    (front,) = find_frames(tmp_path, "gone")
    log, _ = import_frame(front, tmp_path / "out-gone", (64, 48))
    assert log.meta.source["trajectory"] == "none"
    assert "the poses end 10.500 s before the first image" in log.meta.source["trajectory_note"]
    # Poses starting later than the hold allows: no trajectory either.
    start = 1000.0 + MONOFORCE_HOLD_FIRST_POSE_S + 1.0
    make_monoforce(tmp_path / "far", ("camera_front",), np.arange(start, start + 5, 0.5))
    (front,) = find_frames(tmp_path, "far")
    log, _ = import_frame(front, tmp_path / "out-far", (64, 48))
    assert log.meta.source["trajectory"] == "none" and late.is_dir()


def test_frames_without_human_labels_flow_through_with_notes(tmp_path) -> None:
    make_monoforce(tmp_path / "gone", ("camera_front",), np.arange(900.0, 990.0, 0.5))
    (front,) = find_frames(tmp_path, "gone")
    # No training seeds: the frame's own-drive run has its own test below.
    cfg = RealConfig(resize=(64, 48), seeds=())
    r = evaluate_frame(front, tmp_path / "out" / front.name, cfg)
    assert r["frame"] == "gone/camera_front" and r["labels"] is None
    assert r["trajectory"] == "none" and r["footprint"] is None and r["models"] == {}
    assert r["label_quality"] is None and r["reference_rows"] is None
    assert 0.0 < r["depth_coverage"] < 1.0
    assert r["notes"][0].startswith("no trajectory:")
    assert r["notes"][-1] == "no human labels: scored against geometric truth only"
    g = r["geometric"]
    assert g["models"] == {} and g["ground_pixels"] > 0 and 0.0 <= g["ignored_share"] < 1.0
    assert set(g["reference_rows"]) == {"auroc", "ap"}
    md = tables_markdown([r])
    assert "## Frames without human labels (scored against geometric truth only)" in md
    assert "## Scored against geometric truth" in md
    assert f"| gone/camera_front | none | {r['depth_coverage']} | none |" in md
    # With a trajectory: the footprint labels are computed; the path ahead is in the front
    # camera's view and behind the rear camera.
    make_monoforce(tmp_path / "monoforce-tradr-x")
    front, rear = find_frames(tmp_path, "monoforce-tradr-x")
    r = evaluate_frame(front, tmp_path / "out" / front.name, cfg)
    fp = r["footprint"]
    assert r["trajectory"] == "poses" and r["labels"] is None
    assert fp["traj_mask_share"] > 0.01 and fp["trace_points_visible"] > 10
    r = evaluate_frame(rear, tmp_path / "out" / rear.name, cfg)
    assert r["footprint"]["skipped"].startswith("few_positives")
    assert "0 visible" in r["footprint"]["skipped"]


def test_import_size_and_robot(tmp_path) -> None:
    # The import box turned to the image's orientation, the aspect ratio kept.
    assert fit_size((1920, 1200), (640, 400)) == (640, 400)
    assert fit_size((1232, 1616), (640, 400)) == (400, 525)
    assert fit_size((64, 48), (640, 400)) == (533, 400)
    assert robot_geometry(Path("monoforce-husky-2022")).track_width == pytest.approx(0.571)
    assert robot_geometry(Path("data/monoforce-marv-2024")).length == pytest.approx(1.33)
    assert robot_geometry(Path("my-car")) == VehicleGeometry()


@pytest.mark.slow
def test_a_frame_without_labels_trains_on_its_own_drive_and_is_scored_geometrically(
    tmp_path,
) -> None:
    make_monoforce(tmp_path / "monoforce-tradr-x")
    front, _ = find_frames(tmp_path, "monoforce-tradr-x")
    cfg = RealConfig(resize=(64, 48), seeds=(0,), epochs=3)
    r = evaluate_frame(front, tmp_path / "out" / front.name, cfg)
    g = r["geometric"]
    assert "skipped" not in g, g
    if "note" in g:  # a made-up scene whose truth holds one class: nothing to rank
        pytest.skip(g["note"])
    (name,) = g["models"]
    assert name == "self-supervised w=0.05 (this drive)"
    m = g["models"][name]
    assert 0.0 <= m["auroc"] <= 1.0 and 0.0 <= m["ece"] <= 1.0
    assert set(m["class_cost_ge_0p5"]) <= {"ground", "obstacle"}
    assert f"| {r['frame']} | {name} | {m['auroc']} |" in tables_markdown([r])
