"""``vstrong import folder``: the real TRADR sample (footprint on the ground, occlusion by
the leaves at the right; skipped when ../shared/data is absent), a small synthetic folder
with hand-computed answers, and every bad input as a one-line error naming the file."""

from __future__ import annotations

import warnings
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from tests.support.folder import (
    BASE_HEIGHT,
    IMAGE_TIMES,
    OBJECT_CAM,
    OBJECT_PIXEL,
    R_BASE_OPTICAL,
    T_BASE_CAMERA,
    T_BASE_LIDAR,
    TRADR,
    F,
    _matrix_yaml,
    make_folder,
)
from vstrong.geometry import (
    make_se3,
    pixel_rays,
    rotation_to_quat,
    se3_inverse,
    transform_points,
)
from vstrong.labels import FootprintConfig
from vstrong.labels.footprint import (
    OCCLUDED,
    VISIBLE,
    footprint_labels,
    horizon_poses,
    surface_depth,
)
from vstrong.logs import Log, VehicleGeometry, validate
from vstrong.logs.folder import (
    FolderImportConfig,
    FolderImportError,
    FolderSyncWarning,
    import_folder,
    keep_mask,
    parse_stamp,
    read_camera_info_yaml,
    read_cloud,
    read_extrinsics,
    read_kitti,
    read_pose_csv,
    read_tum,
    resample_poses,
)
from vstrong.logs.ground import GroundFitConfig, fit_ground_plane

TRADR_STAMP = 1725981157.851716757
# TRADR (tracked): monoforce's robot model is 1.0 x 0.5 m with the tracks at +-0.25 m.
TRADR_VEHICLE = VehicleGeometry(
    track_width=0.5, wheelbase=0.6, length=1.0, width=0.6, rear_overhang=0.5
)


def tradr_config(**kw) -> FolderImportConfig:
    if not TRADR.is_dir():
        pytest.skip(f"the real TRADR sample is not available at {TRADR}")
    calib = TRADR / "calibration"
    args = dict(
        images=TRADR / "images",
        camera_info=calib / "cameras" / "camera_front.yaml",
        extrinsics=calib / "transformations.yaml",
        extrinsics_key="T_base_link__camera_front",
        poses=TRADR / "poses" / "lidar_poses.csv",
        poses_frame="T_base_link__os_sensor",
        clouds=TRADR / "clouds",
        vehicle_key="T_base_link__base_footprint",
        vehicle=TRADR_VEHICLE,
        max_pose_gap=5.0,
        resample_hz=2.0,
    )
    args.update(kw)
    return FolderImportConfig(**args)


@pytest.fixture(scope="module")
def tradr(tmp_path_factory) -> Log:
    out = tmp_path_factory.mktemp("tradr") / "log"
    return Log.open(import_folder(tradr_config(), out, progress=False))


@pytest.fixture(scope="module")
def tradr_footprint(tradr):
    log = tradr
    cfg = FootprintConfig()  # the paper's horizon: 300 samples (150 s at 2 Hz: all 65 s)
    times, T = horizon_poses(log.pose_times, log.poses, log.timestamps[0], cfg)
    depth = log.load_depth(0)
    fp = footprint_labels(
        T,
        log.meta.T_vehicle_camera,
        log.meta.camera,
        log.meta.vehicle.track_width,
        depth,
        None,
        cfg,
        horizon_times=times,
    )
    return fp, depth, times


def _ground_plane_in_vehicle(log: Log):
    """RANSAC ground of the sample's cloud, in the log's vehicle frame."""
    T_vl = np.array(log.meta.source["T_vehicle_lidar"])
    cloud = read_cloud(TRADR / "clouds" / "1725981157_851716757.npz")
    g = fit_ground_plane(
        transform_points(T_vl, cloud),
        GroundFitConfig(min_range=0.8, max_range=5.8, max_z=T_vl[2, 3]),
    )
    assert g is not None
    return g


# -- the real TRADR sample ------------------------------------------------------------------


@pytest.mark.slow
def test_tradr_import_calibration_and_poses(tradr) -> None:
    log = tradr
    assert validate(log.root, deep=True).ok
    assert len(log) == 1 and log.timestamps[0] == pytest.approx(TRADR_STAMP, abs=1e-6)
    cam = log.meta.camera
    assert (cam.width, cam.height) == (1920, 1200)
    assert cam.fx == pytest.approx(1174.110669674904) and cam.cy == pytest.approx(622.357788565041)
    assert cam.distortion == pytest.approx(
        (-0.221835120142, 0.065531348773, 0.000240674003, -0.000103475044, 0.0)
    )
    # Camera: 0.282 m ahead of base_link, 0.205 m above it, base_link 0.068 m above
    # base_footprint; looking along the vehicle's x (optical z = vehicle x).
    T_vc = log.meta.T_vehicle_camera
    np.testing.assert_allclose(T_vc[:3, 3], [0.282, 0.0, 0.273], atol=1e-9)
    assert T_vc[0, 2] > 0.999 and T_vc[2, 1] < -0.999
    # The vehicle pose at the image is T_map_lidar @ inv(T_base_lidar) @ T_base_footprint.
    ext = TRADR / "calibration" / "transformations.yaml"
    rows = np.loadtxt(TRADR / "poses" / "lidar_poses.csv", delimiter=",", skiprows=1)
    T_map_lidar = np.eye(4)
    T_map_lidar[:3, :4] = rows[14, 1:].reshape(3, 4)
    assert rows[14, 0] == pytest.approx(TRADR_STAMP, abs=1e-6)
    want = (
        T_map_lidar
        @ se3_inverse(read_extrinsics(ext, "T_base_link__os_sensor"))
        @ read_extrinsics(ext, "T_base_link__base_footprint")
    )
    np.testing.assert_allclose(log[0].T_world_vehicle, want, atol=2e-3)
    # Resampled at 2 Hz between the 57 samples (gaps up to 4.1 s < max_pose_gap 5 s).
    assert log.meta.source["pose_samples"] == 57 and len(log.pose_times) > 200
    assert np.diff(log.pose_times).max() <= 0.5 + 1e-6
    # The robot drives forward (+x of the vehicle frame) and up the slope afterwards.
    rel = se3_inverse(log[0].T_world_vehicle) @ log.poses[-1]
    assert rel[0, 3] > 2.0 and rel[2, 3] > 0.4


@pytest.mark.slow
def test_tradr_depth_and_ground_fit(tradr) -> None:
    log = tradr
    depth = log.load_depth(0)
    # The LiDAR sees the forest floor in the lower half, at 0.3-4 m.
    lower = depth[700:]
    assert np.isfinite(lower).mean() > 0.9
    assert 0.3 < np.nanmedian(lower) < 4.0
    # The ground fit is reported: base_link a few cm above the ground, which rises ahead.
    fit = log.meta.source["ground_fit"]
    assert fit["frames_fitted"] == 1 and fit["inliers"] > 3000
    assert -0.05 < fit["height"] < 0.1
    assert 2.0 < fit["pitch_deg"] < 9.0 and abs(fit["roll_deg"]) < 3.0
    assert fit["chosen_base_height"] == pytest.approx(0.068)
    assert log.meta.source["base_height_source"] == "extrinsics T_base_link__base_footprint"


@pytest.mark.slow
def test_tradr_footprint_lies_on_the_ground_in_front(tradr, tradr_footprint) -> None:
    log = tradr
    fp, depth, times = tradr_footprint
    cam = log.meta.camera
    mask = fp.traj_mask
    assert times[-1] - times[0] > 60.0  # the whole 65 s drive is projected
    assert mask.sum() > 0.05 * mask.size
    rows, cols = np.nonzero(mask)
    # In the lower part of the image, and below the horizon of the level camera (its
    # optical axis is the vehicle's x, so the level horizon is the row cy).
    assert rows.mean() > 0.7 * cam.height
    assert (rows > cam.cy).mean() > 0.95
    # Centred: the robot drives straight ahead.
    assert abs(cols.mean() - cam.cx) < 0.1 * cam.width
    # On the ground: where the LiDAR sees the footprint's pixels, the surface lies on the
    # RANSAC ground plane of the cloud (not on the bush at the right, 0.2-0.4 m above it).
    g = _ground_plane_in_vehicle(log)
    rays = pixel_rays(np.stack([cols, rows], axis=1).astype(float), cam.K, cam.distortion)
    surface = transform_points(log.meta.T_vehicle_camera, rays * depth[rows, cols, None])
    h = g.height_of(surface)
    h = h[np.isfinite(h)]
    assert h.size > 0.9 * rows.size
    assert (np.abs(h) < 0.1).mean() > 0.95
    # The trace starts right in front of the robot: the first visible contact points are
    # at the bottom of the image, less than a metre ahead.
    first = np.argmax(fp.traces.state[0] == VISIBLE)
    assert fp.traces.uv[0, first, 1] > 0.85 * cam.height and fp.traces.depth[0, first] < 1.0


@pytest.mark.slow
def test_tradr_track_behind_the_leaves_is_occluded(tradr, tradr_footprint) -> None:
    log = tradr
    fp, depth, _ = tradr_footprint
    cam = log.meta.camera
    st = fp.traces.state
    occ = st == OCCLUDED
    in_view = occ | (st == VISIBLE)
    assert occ.sum() > 0.1 * in_view.sum()
    # The leaves hang over the right track: it is occluded far more than the left one,
    # and the occluded points lie mostly in the right part of the image.
    assert occ[1].sum() > 2 * occ[0].sum()
    uv = fp.traces.uv[occ].astype(float)
    assert np.median(uv[:, 0]) > 0.55 * cam.width
    assert (uv[:, 0] > cam.cx).mean() > 0.6
    # There the LiDAR saw something nearer than the track...
    seen = surface_depth(uv, depth)
    z = fp.traces.depth[occ]
    assert np.all(seen < z - 0.2)
    assert np.median(z - seen) > 0.5
    # ... standing above the ground: leaves, not the ground itself.
    g = _ground_plane_in_vehicle(log)
    rays = pixel_rays(uv, cam.K, cam.distortion)
    occluder = transform_points(log.meta.T_vehicle_camera, rays * seen[:, None])
    assert np.median(g.height_of(occluder)) > 0.1
    # The occlusion breaks the filled footprint: no segment is filled across it.
    assert not fp.seg_valid[np.nonzero(occ[1])[0][0] - 1 : np.nonzero(occ[1])[0][0] + 1].any()


@pytest.mark.slow
def test_tradr_ground_fit_sets_the_height_without_calibration(tmp_path) -> None:
    # Without a ground frame in the calibration the base height comes from the LiDAR fit.
    log = Log.open(import_folder(tradr_config(vehicle_key=None), tmp_path / "log", progress=False))
    src = log.meta.source
    assert src["base_height_source"] == "ground fit"
    assert log.meta.T_vehicle_camera[2, 3] == pytest.approx(
        0.205 + src["ground_fit"]["height"], abs=1e-3
    )
    # Or from an explicit camera height.
    log2 = Log.open(
        import_folder(
            tradr_config(
                vehicle_key=None, camera_height=0.3, resize=(480, 300), fill_radius_px=0.0
            ),
            tmp_path / "log2",
            progress=False,
        )
    )
    assert log2.meta.T_vehicle_camera[2, 3] == pytest.approx(0.3)
    assert log2.meta.camera.size == (480, 300) and log2.load_image(0).shape == (300, 480, 3)
    assert 0.0 < np.isfinite(log2.load_depth(0)).mean() < 0.9  # sparse returns only


# -- a small synthetic folder with hand-computed answers --------------------------------------


def folder_config(paths: dict[str, Path], **kw) -> FolderImportConfig:
    args = dict(
        extrinsics_key="T_base_link__camera",
        poses_frame="T_base_link__lidar",
        fill_radius_px=0.0,
        **paths,
    )
    args.update(kw)
    return FolderImportConfig(**args)


def test_synthetic_folder_hand_computed(tmp_path) -> None:
    paths = make_folder(tmp_path / "src")
    out = import_folder(
        folder_config(paths, vehicle_key="T_base_link__base_footprint"),
        tmp_path / "log",
        progress=False,
    )
    log = Log.open(out)
    assert validate(out, deep=True).ok and len(log) == 3
    np.testing.assert_allclose(log.timestamps, IMAGE_TIMES)
    # Vehicle frame on the ground below base_link: camera 1.2 m up, 0.5 m ahead.
    np.testing.assert_allclose(
        log.meta.T_vehicle_camera, make_se3(R_BASE_OPTICAL, [0.5, 0.0, 1.2]), atol=1e-9
    )
    # Poses of the LiDAR turned into the vehicle's: 1 m/s along x on the ground.
    for t in (999.95, 1000.1, 1000.37):
        np.testing.assert_allclose(
            log.pose_at(t), make_se3(np.eye(3), [t - 1000.0, 0, 0]), atol=1e-6
        )
    # The object is on its pixel at 5 m in every frame (.bin, .pcd and .npz clouds).
    for i in range(3):
        d = log.load_depth(i)
        assert d[OBJECT_PIXEL] == pytest.approx(5.0, abs=0.002)
        assert np.isfinite(d[: OBJECT_PIXEL[0] - 1]).sum() == 0  # nothing above it
    # The ground fit finds base_link 0.2 m above the ring of ground, level.
    fit = log.meta.source["ground_fit"]
    assert fit["height"] == pytest.approx(BASE_HEIGHT, abs=1e-4)
    assert abs(fit["pitch_deg"]) < 0.01 and abs(fit["roll_deg"]) < 0.01
    assert fit["camera_height"] == pytest.approx(1.2, abs=1e-4)
    assert (log.root / "folder_frames.csv").read_text().splitlines()[1].startswith("0,1000,")


def test_synthetic_height_sources_and_dropped_images(tmp_path) -> None:
    paths = make_folder(tmp_path / "src", extra_image_at=1002.0)
    # No calibration of the ground: the ground fit sets it (exactly 0.2 m here).
    with pytest.warns(
        FolderSyncWarning, match=r"dropped 1 of 4 images \(1 outside the pose times\)"
    ):
        log = Log.open(import_folder(folder_config(paths), tmp_path / "a", progress=False))
    assert log.meta.source["base_height_source"] == "ground fit"
    assert log.meta.T_vehicle_camera[2, 3] == pytest.approx(1.2, abs=1e-4)
    assert log.meta.source["dropped"]["outside the pose times"] == 1
    # An explicit base height wins, and a far-off one is warned about.
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        log = Log.open(
            import_folder(folder_config(paths, base_height=0.5), tmp_path / "b", progress=False)
        )
    assert log.meta.T_vehicle_camera[2, 3] == pytest.approx(1.5)
    said = [str(w.message) for w in caught if issubclass(w.category, FolderSyncWarning)]
    assert any(
        "0.500 m above the ground (base_height) but the LiDAR ground fit says 0.200 m" in s
        for s in said
    ), said
    # Without clouds: no depth, base frame on the ground unless told otherwise.
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FolderSyncWarning)
        log = Log.open(
            import_folder(folder_config(paths, clouds=None), tmp_path / "c", progress=False)
        )
    assert np.isnan(log.load_depth(0)).all() and log.meta.T_vehicle_camera[2, 3] == 1.0
    # Only images without a cloud in time: dropped and counted.
    with pytest.warns(
        FolderSyncWarning,
        match=r"dropped 2 of 4 images \(1 outside the pose "
        r"times, 1 no cloud within tolerance\)",
    ):
        (paths["clouds"] / "1000_100000000.pcd").unlink()
        import_folder(folder_config(paths), tmp_path / "d", progress=False)


def test_synthetic_pose_formats_agree(tmp_path) -> None:
    paths = make_folder(tmp_path / "src")
    t_tum, T_tum = read_tum(paths["poses"])
    # The same poses as CSV (stamp, T00..T23, with a header) and as KITTI with stamps.
    csv_path = tmp_path / "poses.csv"
    csv_path.write_text(
        "stamp, T00, T01, T02, T03, T10, T11, T12, T13, T20, T21, T22, T23\n"
        + "".join(
            f"{t:.3f}, " + ", ".join(f"{v:.12f}" for v in T[:3].ravel()) + "\n"
            for t, T in zip(t_tum, T_tum, strict=True)
        )
    )
    t_csv, T_csv = read_pose_csv(csv_path)
    kitti = tmp_path / "poses_kitti.txt"
    kitti.write_text("".join(" ".join(f"{v:.12e}" for v in T[:3].ravel()) + "\n" for T in T_tum))
    stamps = tmp_path / "times.txt"
    stamps.write_text("".join(f"{t:.3f}\n" for t in t_tum))
    t_k, T_k = read_kitti(kitti, stamps, None, 0.0)
    t_r, _ = read_kitti(kitti, None, 10.0, 999.9)
    for t, T in ((t_csv, T_csv), (t_k, T_k)):
        np.testing.assert_allclose(t, t_tum)
        np.testing.assert_allclose(T, T_tum, atol=1e-9)
    np.testing.assert_allclose(t_r, t_tum, atol=1e-9)
    # The importer takes each format and gives the same log poses.
    a = Log.open(import_folder(folder_config(paths), tmp_path / "tum", progress=False))
    b = Log.open(
        import_folder(folder_config(paths, poses=csv_path), tmp_path / "csv", progress=False)
    )
    c = Log.open(
        import_folder(
            folder_config(
                paths, poses=kitti, pose_format="kitti", pose_rate_hz=10.0, pose_start=999.9
            ),
            tmp_path / "kitti",
            progress=False,
        )
    )
    np.testing.assert_allclose(b.poses, a.poses, atol=1e-9)
    np.testing.assert_allclose(c.poses, a.poses, atol=1e-9)
    # A frames CSV instead of stamped names.
    frames = tmp_path / "frames.csv"
    names = sorted(p.name for p in paths["images"].iterdir())
    frames.write_text(
        "stamp,filename\n" + "".join(f"{1000.0 + 0.1 * i:.1f},{n}\n" for i, n in enumerate(names))
    )
    d = Log.open(
        import_folder(folder_config(paths, frames_csv=frames), tmp_path / "frames", progress=False)
    )
    np.testing.assert_allclose(d.timestamps, IMAGE_TIMES)


def test_readers_and_helpers(tmp_path) -> None:
    assert parse_stamp("1725981157_851716757_camera_front.png") == pytest.approx(TRADR_STAMP)
    assert parse_stamp("1725981157.851716757.jpg") == pytest.approx(TRADR_STAMP)
    assert parse_stamp("1581624663.149_left.jpg") == pytest.approx(1581624663.149)
    assert parse_stamp("frame0001.png") is None and parse_stamp("1000_123.png") is None
    # Clouds: Nx3 .npy, an npz with another key, ASCII PCD.
    pts = np.array([[1.0, 2.0, 3.0], [4.0, 5.0, 6.0], [np.nan, 0.0, 0.0]])
    np.save(tmp_path / "c.npy", pts)
    np.testing.assert_allclose(read_cloud(tmp_path / "c.npy"), pts[:2])
    np.savez(tmp_path / "c.npz", points=np.c_[pts, np.ones(3)])
    np.testing.assert_allclose(read_cloud(tmp_path / "c.npz"), pts[:2])
    (tmp_path / "c.pcd").write_text(
        "VERSION .7\nFIELDS x y z rgb\nSIZE 4 4 4 4\nTYPE F F F F\n"
        "COUNT 1 1 1 1\nWIDTH 2\nHEIGHT 1\nPOINTS 2\nDATA ascii\n"
        "1 2 3 0\n4 5 6 0\n"
    )
    np.testing.assert_allclose(read_cloud(tmp_path / "c.pcd"), pts[:2])
    # Resampling keeps the samples, fills short gaps at the rate, leaves long gaps alone.
    t = np.array([0.0, 1.0, 4.0])
    T = make_se3(np.eye(3), np.stack([t, 0 * t, 0 * t], axis=1))
    rt, rT = resample_poses(t, T, 2.0, max_gap=1.5)
    np.testing.assert_allclose(rt, [0.0, 0.5, 1.0, 4.0])
    np.testing.assert_allclose(rT[1, :3, 3], [0.5, 0, 0])
    # Within the tolerance of a sample across a long gap: kept; past the last sample,
    # however near: dropped (a log's frames lie inside its pose table).
    np.testing.assert_array_equal(
        keep_mask(np.array([-0.1, 0.5, 1.01, 2.0, 3.99, 4.0, 4.01, 5.0]), t, 0.02, 1.5),
        [False, True, True, False, True, True, False, False],
    )
    # A 4-coefficient plumb_bob is padded; a rational_polynomial with zero k4..k6 is fine.
    cam = tmp_path / "cam.yaml"
    cam.write_text(
        "width: 10\nheight: 8\nK: [5, 0, 4.5, 0, 5, 3.5, 0, 0, 1]\n"
        "distortion_model: rational_polynomial\nD: [0.1, 0.01, 0, 0, 0, 0, 0, 0]\n"
    )
    assert read_camera_info_yaml(cam).distortion == (0.1, 0.01, 0.0, 0.0, 0.0)
    # A plain 4x4 extrinsics file, nested rows.
    ext = tmp_path / "ext.yaml"
    ext.write_text(yaml.safe_dump(T_BASE_CAMERA.tolist()))
    np.testing.assert_allclose(read_extrinsics(ext), T_BASE_CAMERA)


# -- bad inputs: one-line errors naming the file (and line) -----------------------------------


def _error(func, *args) -> str:
    with pytest.raises(FolderImportError) as e:
        func(*args)
    msg = str(e.value)
    assert "\n" not in msg, msg
    return msg


def test_bad_camera_info(tmp_path) -> None:
    no_k = tmp_path / "no_k.yaml"
    no_k.write_text(
        "image_width: 64\nimage_height: 48\ndistortion_model: plumb_bob\n"
        "distortion_coefficients: {rows: 1, cols: 5, data: [0, 0, 0, 0, 0]}\n"
    )
    msg = _error(read_camera_info_yaml, no_k)
    assert "no_k.yaml" in msg and "no camera_matrix (or K)" in msg
    not_info = tmp_path / "list.yaml"
    not_info.write_text("- 1\n- 2\n")
    assert "not a camera_info" in _error(read_camera_info_yaml, not_info)
    assert "does not exist" in _error(read_camera_info_yaml, tmp_path / "missing.yaml")
    fisheye = tmp_path / "fisheye.yaml"
    fisheye.write_text(
        "width: 10\nheight: 8\nK: [5, 0, 4.5, 0, 5, 3.5, 0, 0, 1]\n"
        "distortion_model: equidistant\nD: [0.1, 0.01, 0, 0]\n"
    )
    assert "fisheye.yaml" in (m := _error(read_camera_info_yaml, fisheye)) and "undistort" in m
    rational = tmp_path / "rational.yaml"
    rational.write_text(
        "width: 10\nheight: 8\nK: [5, 0, 4.5, 0, 5, 3.5, 0, 0, 1]\n"
        "distortion_model: rational_polynomial\nD: [0.1, 0, 0, 0, 0, 0.2, 0, 0]\n"
    )
    assert "k4..k6" in _error(read_camera_info_yaml, rational)
    bad_yaml = tmp_path / "bad.yaml"
    bad_yaml.write_text("camera_matrix: [1, 2\n")
    assert "not valid YAML" in _error(read_camera_info_yaml, bad_yaml)


def test_bad_poses(tmp_path) -> None:
    csv11 = tmp_path / "poses.csv"
    csv11.write_text(
        "stamp,T00,T01,T02,T03,T10,T11,T12,T13,T20,T21,T22,T23\n"
        "1.0,1,0,0,0,0,1,0,0,0,0,1,0\n"
        "2.0,1,0,0,0,0,1,0,0,0,0\n"
    )
    msg = _error(read_pose_csv, csv11)
    assert "poses.csv, line 3" in msg and "13 columns" in msg and "got 11" in msg
    tum = tmp_path / "traj.tum"
    tum.write_text("# t x y z qx qy qz qw\n1.0 0 0 0 0 0 0 1\n2.0 1 0 0 0 0 0.5 0.5\n")
    msg = _error(read_tum, tum)
    assert "traj.tum, line 3" in msg and "norm 0.7071" in msg
    dec = tmp_path / "dec.tum"
    dec.write_text("2.0 0 0 0 0 0 0 1\n1.0 0 0 0 0 0 0 1\n")
    assert "dec.tum, line 2: decreasing stamp" in _error(read_tum, dec)
    nan = tmp_path / "nan.csv"
    nan.write_text("1.0,1,0,0,0,0,1,0,0,0,0,1,zero\n")
    assert "nan.csv, line 1: 'zero' is not a number" in _error(read_pose_csv, nan)
    sheared = tmp_path / "sheared.csv"
    sheared.write_text("1.0,1,0.5,0,0,0,1,0,0,0,0,1,0\n")
    assert "line 1: the pose is not a rigid transform" in _error(read_pose_csv, sheared)
    kitti = tmp_path / "kitti.txt"
    kitti.write_text("1 0 0 0 0 1 0 0 0 0 1 0\n")
    assert "--pose-stamps" in _error(read_kitti, kitti, None, None, 0.0)
    assert "does not exist" in _error(read_pose_csv, tmp_path / "none.csv")


def test_bad_extrinsics(tmp_path) -> None:
    ext = tmp_path / "transformations.yaml"
    ext.write_text(yaml.safe_dump({"T_base_link__camera_front": _matrix_yaml(T_BASE_CAMERA)}))
    msg = _error(read_extrinsics, ext, "T_base_link__camera_left")
    assert (
        "transformations.yaml" in msg
        and "'T_base_link__camera_left'" in msg
        and "T_base_link__camera_front" in msg
    )
    assert "--extrinsics-key" in _error(read_extrinsics, ext, None)
    scaled = tmp_path / "scaled.yaml"
    scaled.write_text(yaml.safe_dump({"T": (2.0 * np.eye(4)).tolist()}))
    assert "T is not a rigid transform" in _error(read_extrinsics, scaled, "T")
    short = tmp_path / "short.yaml"
    short.write_text(yaml.safe_dump({"T": [1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0]}))
    assert "got 12 numbers" in _error(read_extrinsics, short, "T")


def test_bad_folder_inputs_through_the_importer(tmp_path) -> None:
    paths = make_folder(tmp_path / "src")
    (paths["images"] / "frame_0001.png").write_bytes(
        (paths["images"] / "1000_000000000_camera.png").read_bytes()
    )
    msg = _error(import_folder, folder_config(paths), tmp_path / "log")
    assert "images" in msg and "1 of 4 image names carry no timestamp" in msg
    assert "frame_0001.png" in msg
    (paths["images"] / "frame_0001.png").unlink()
    msg = _error(
        import_folder, folder_config(paths, lidar_key="T_base_link__os_sensor"), tmp_path / "log"
    )
    assert "extrinsics.yaml" in msg and "'T_base_link__os_sensor'" in msg
    # Poses far from every image: nothing to import, the times are named.
    far = tmp_path / "far.tum"
    far.write_text("5000.0 0 0 0 0 0 0 1\n5001.0 0 0 0 0 0 0 1\n")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FolderSyncWarning)
        msg = _error(import_folder, folder_config(paths, poses=far), tmp_path / "log")
    assert "no image could be synchronised" in msg and "poses 5000.000..5001.000" in msg
    # A wrong-size image against camera_info.
    cv2.imwrite(str(paths["images"] / "1000_000000000_camera.png"), np.zeros((10, 10, 3), np.uint8))
    msg = _error(import_folder, folder_config(paths), tmp_path / "log")
    assert "1000_000000000_camera.png" in msg and "camera_info says 64x48" in msg
    assert not (tmp_path / "log").exists()


# -- several cameras, poses that start late or miss the images, undistortion -------------------


def _lidar_tum(path: Path, times, xs) -> Path:
    """TUM poses of the LiDAR for a base at (x, 0, BASE_HEIGHT), level, at each time."""
    lines = []
    for t, x in zip(times, xs, strict=True):
        T = make_se3(np.eye(3), [x, 0.0, BASE_HEIGHT]) @ T_BASE_LIDAR
        w, qx, qy, qz = rotation_to_quat(T[:3, :3])
        lines.append(
            f"{t:.3f} {T[0, 3]:.9f} {T[1, 3]:.9f} {T[2, 3]:.9f} {qx:.12f} {qy:.12f} {qz:.12f} "
            f"{w:.12f}"
        )
    path.write_text("\n".join(lines) + "\n")
    return path


def test_one_camera_of_a_folder_with_several(tmp_path) -> None:
    paths = make_folder(tmp_path / "src")
    # A second camera with the same stamps, as monoforce folders hold them.
    for p in sorted(paths["images"].iterdir()):
        (paths["images"] / p.name.replace("_camera.png", "_camera_rear.png")).write_bytes(
            p.read_bytes()
        )
    msg = _error(import_folder, folder_config(paths), tmp_path / "log")
    assert "have the same stamp" in msg and "--image-glob '*_camera.png'" in msg
    log = Log.open(
        import_folder(folder_config(paths, image_glob="*_camera.png"), tmp_path / "a", False)
    )
    assert len(log) == 3 and log.meta.source["image_glob"] == "*_camera.png"
    names = [r.split(",")[2] for r in (log.root / "folder_frames.csv").read_text().split()[1:]]
    assert names == [f"1000_{n:09d}_camera.png" for n in (0, 100000000, 200000000)]
    msg = _error(import_folder, folder_config(paths, image_glob="*_up.png"), tmp_path / "b")
    assert "no image name matches --image-glob '*_up.png' (of 6:" in msg
    assert not (tmp_path / "b").exists()


def test_hold_first_pose_gives_the_earlier_images_the_first_pose(tmp_path) -> None:
    paths = make_folder(tmp_path / "src", extra_image_at=999.5)
    # The robot stands at x = 0 until 1000.3 s, then drives 1 m/s; the poses start at
    # 1000.0, half a second after the first image.
    times = np.round(np.arange(1000.0, 1000.65, 0.1), 3)
    poses = _lidar_tum(tmp_path / "late.tum", times, np.maximum(times - 1000.3, 0.0))
    ground = "T_base_link__base_footprint"
    cfg = folder_config(paths, poses=poses, clouds=None, vehicle_key=ground)
    with pytest.warns(FolderSyncWarning, match=r"dropped 1 of 4 images \(1 outside the pose"):
        assert len(Log.open(import_folder(cfg, tmp_path / "plain", progress=False))) == 3
    with pytest.warns(FolderSyncWarning) as caught:
        log = Log.open(
            import_folder(
                folder_config(
                    paths, poses=poses, clouds=None, vehicle_key=ground, hold_first_pose=0.6
                ),
                tmp_path / "held",
                progress=False,
            )
        )
    said = " ".join(str(w.message) for w in caught)
    assert "the first pose comes 0.500 s after the first image; 1 image(s) before it" in said
    assert "--hold-first-pose 0.6" in said and "within 2 cm of that pose for 0.3 s" in said
    assert len(log) == 4 and log.timestamps[0] == pytest.approx(999.5)
    held = log.meta.source["held_first_pose"]
    assert held["seconds"] == pytest.approx(0.5) and held["images"] == 1
    assert held["still_after_s"] == pytest.approx(0.3)
    # Copies of the first pose every 0.1 s (the table's interval) from the image on, so the
    # footprint horizon runs from the held frame into the drive without a gap.
    np.testing.assert_allclose(log.pose_times[:6], [999.5, 999.6, 999.7, 999.8, 999.9, 1000.0])
    np.testing.assert_allclose(log.poses[:6], np.broadcast_to(np.eye(4), (6, 4, 4)), atol=1e-9)
    t, T = horizon_poses(log.pose_times, log.poses, 999.5, FootprintConfig())
    assert t[-1] == pytest.approx(1000.6) and T[-1, 0, 3] == pytest.approx(0.3)
    # A hold shorter than the gap keeps nothing more.
    with pytest.warns(FolderSyncWarning, match="dropped 1 of 4"):
        cfg = folder_config(paths, poses=poses, clouds=None, hold_first_pose=0.4)
        log = Log.open(import_folder(cfg, tmp_path / "short", progress=False))
    assert len(log) == 3 and "held_first_pose" not in log.meta.source


def test_images_before_the_first_pose_name_the_flag(tmp_path, capsys) -> None:
    from vstrong.cli.importers import folder

    paths = make_folder(tmp_path / "src")
    times = np.round(np.arange(1007.2, 1008.0, 0.1), 3)
    poses = _lidar_tum(tmp_path / "late.tum", times, 0.0 * times)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FolderSyncWarning)
        msg = _error(import_folder, folder_config(paths, poses=poses), tmp_path / "log")
    assert "the first pose comes 7.000 s after the last image" in msg
    assert "--hold-first-pose 7.2 gives them that pose" in msg and "--no-trajectory" in msg
    # Through the command line: the assumption is a warning line of its own.
    rc = folder(
        images=paths["images"],
        camera_info=paths["camera_info"],
        extrinsics=paths["extrinsics"],
        out=tmp_path / "cli",
        poses=poses,
        extrinsics_key="T_base_link__camera",
        poses_frame="T_base_link__lidar",
        clouds=None,
        hold_first_pose=7.5,
        quiet=True,
    )
    err = capsys.readouterr().err
    assert rc == 0, err
    line = next(x for x in err.splitlines() if "first pose" in x)
    assert line.startswith("warning: poses: the first pose comes 7.200 s after the first image")
    assert "assuming the robot stood there" in line
    assert Log.open(tmp_path / "cli").meta.source["held_first_pose"]["images"] == 3


def test_no_trajectory_log_has_real_depth_and_no_future_path(tmp_path) -> None:
    from vstrong.utils.errors import ConfigError

    paths = make_folder(tmp_path / "src")
    times = np.round(np.arange(900.0, 901.0, 0.1), 3)
    old = _lidar_tum(tmp_path / "old.tum", times, times - 900.0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FolderSyncWarning)
        msg = _error(import_folder, folder_config(paths, poses=old), tmp_path / "log")
    assert "the poses end 99.100 s before the first image" in msg
    assert "no future path can be projected" in msg and "--no-trajectory" in msg
    with pytest.warns(FolderSyncWarning, match="no trajectory: imported with --no-trajectory"):
        log = Log.open(
            import_folder(
                folder_config(paths, poses=old, no_trajectory=True), tmp_path / "a", False
            )
        )
    src = log.meta.source
    assert src["trajectory"] == "none" and "poses end 99.100 s" in src["trajectory_note"]
    assert src["pose_samples"] == 10
    # Stand-ins: one pose per frame, the identity; the calibration and the depth are real.
    np.testing.assert_allclose(log.pose_times, IMAGE_TIMES)
    np.testing.assert_allclose(log.poses, np.broadcast_to(np.eye(4), (3, 4, 4)))
    np.testing.assert_allclose(log.meta.T_vehicle_camera[2, 3], 1.2, atol=1e-4)
    assert log.load_depth(1)[OBJECT_PIXEL] == pytest.approx(5.0, abs=0.002)
    # No future path: the footprint of a standing robot is under it, out of view.
    cfg = FootprintConfig()
    _, T = horizon_poses(log.pose_times, log.poses, log.timestamps[0], cfg)
    fp = footprint_labels(
        T, log.meta.T_vehicle_camera, log.meta.camera, 0.5, log.load_depth(0), None, cfg
    )
    assert not fp.traj_mask.any() and not (fp.traces.state == VISIBLE).any()
    # Without a pose file at all; and a missing pose file without the flag is refused.
    with pytest.warns(FolderSyncWarning, match="no pose file was given"):
        log = Log.open(
            import_folder(folder_config(paths, poses=None, no_trajectory=True), tmp_path / "b")
        )
    assert log.meta.source["poses"] is None and len(log) == 3
    with pytest.raises(ConfigError, match="--poses is missing"):
        import_folder(folder_config(paths, poses=None), tmp_path / "c")


def test_folder_flags_are_checked_first(tmp_path) -> None:
    from vstrong.utils.errors import ConfigError

    paths = {"images": tmp_path / "none", "camera_info": tmp_path / "c.yaml"}
    paths |= {"extrinsics": tmp_path / "e.yaml", "poses": tmp_path / "p.txt"}
    for kw, flag in (
        ({"hold_first_pose": -1.0}, "--hold-first-pose"),
        ({"hold_first_pose": float("nan")}, "--hold-first-pose"),
        ({"image_glob": " "}, "--image-glob"),
    ):
        with pytest.raises(ConfigError, match=flag):
            import_folder(folder_config(paths, **kw), tmp_path / "log")


# OpenCV's 8-coefficient rational model, labelled plumb_bob (as the TRADR 2022 cameras are):
# k1 k2 p1 p2 k3 k4 k5 k6.
RATIONAL = (0.2, -0.02, 0.001, -0.002, 0.001, 0.4, -0.02, 0.002)


def _rational_pixel(xy: np.ndarray, D=RATIONAL, f=F, c=(32.0, 24.0)) -> np.ndarray:
    """Naive reference: source pixels (N, 2) of normalised rays (N, 2) under the rational
    model, written out term by term."""
    k1, k2, p1, p2, k3, k4, k5, k6 = D
    x, y = xy[:, 0], xy[:, 1]
    r2 = x * x + y * y
    radial = (1 + k1 * r2 + k2 * r2**2 + k3 * r2**3) / (1 + k4 * r2 + k5 * r2**2 + k6 * r2**3)
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    return np.stack([f * xd + c[0], f * yd + c[1]], axis=1)


def _fisheye_pixel(xy: np.ndarray, D, f=F, c=(32.0, 24.0)) -> np.ndarray:
    """Naive reference of the equidistant (Kannala-Brandt) model."""
    r = np.linalg.norm(xy, axis=1)
    th = np.arctan(r)
    thd = th * (1 + D[0] * th**2 + D[1] * th**4 + D[2] * th**6 + D[3] * th**8)
    scale = np.where(r > 0, thd / np.maximum(r, 1e-12), 1.0)
    return np.stack([f * xy[:, 0] * scale + c[0], f * xy[:, 1] * scale + c[1]], axis=1)


def _camera_yaml(path: Path, model: str, D) -> Path:
    path.write_text(
        yaml.safe_dump(
            {
                "image_width": 64,
                "image_height": 48,
                "camera_matrix": {"rows": 3, "cols": 3, "data": [F, 0, 32.0, 0, F, 24.0, 0, 0, 1]},
                "distortion_model": model,
                "distortion_coefficients": {"rows": 1, "cols": len(D), "data": list(D)},
            }
        )
    )
    return path


def test_undistortion_maps_follow_the_model_and_keep_the_widest_full_view(tmp_path) -> None:
    from vstrong.logs.folder import read_source_camera, undistortion

    # No distortion: the calibrated camera itself, identity maps.
    plain = read_source_camera(_camera_yaml(tmp_path / "plain.yaml", "plumb_bob", [0.0] * 5))
    cam, mx, my = undistortion(plain)
    assert (cam.fx, cam.fy, cam.cx, cam.cy) == pytest.approx((F, F, 32.0, 24.0), abs=1e-4)
    u, v = np.meshgrid(np.arange(64.0), np.arange(48.0))
    np.testing.assert_allclose(mx, u, atol=1e-3)
    np.testing.assert_allclose(my, v, atol=1e-3)
    for name, D, ref in (
        ("rational", RATIONAL, _rational_pixel),
        ("fisheye", (0.05, 0.01, 0.0, 0.0), lambda xy: _fisheye_pixel(xy, (0.05, 0.01, 0, 0))),
    ):
        model = "plumb_bob" if name == "rational" else "equidistant"
        src = read_source_camera(_camera_yaml(tmp_path / f"{name}.yaml", model, D))
        cam, mx, my = undistortion(src)
        assert cam.distortion == () and cam.fx == cam.fy and (cam.cx, cam.cy) == (32.0, 24.0)
        # Every undistorted pixel's ray lands where the model puts it (every 5th pixel).
        uu, vv = u[::5, ::5].ravel(), v[::5, ::5].ravel()
        xy = np.stack([(uu - cam.cx) / cam.fx, (vv - cam.cy) / cam.fy], axis=1)
        want = ref(xy)
        np.testing.assert_allclose(mx[::5, ::5].ravel(), want[:, 0], atol=2e-3, err_msg=name)
        np.testing.assert_allclose(my[::5, ::5].ravel(), want[:, 1], atol=2e-3, err_msg=name)
        # The widest view with no empty margin: the border sees the source image, and at a
        # focal length 1 % shorter some border pixel would not.
        border = np.concatenate([mx[[0, -1]].ravel(), mx[:, [0, -1]].ravel()])
        assert border.min() >= -1e-3 and border.max() <= 63 + 1e-3, name
        bu = np.concatenate([u[[0, -1]].ravel(), u[:, [0, -1]].ravel()])
        bv = np.concatenate([v[[0, -1]].ravel(), v[:, [0, -1]].ravel()])
        wider = ref(np.stack([(bu - 32.0) / (0.99 * cam.fx), (bv - 24.0) / (0.99 * cam.fx)], 1))
        assert (wider[:, 0].min() < 0 or wider[:, 0].max() > 63 or wider[:, 1].min() < 0) or wider[
            :, 1
        ].max() > 47, name


def test_undistort_import_puts_the_object_on_its_pinhole_pixel(tmp_path) -> None:
    paths = make_folder(tmp_path / "src")
    paths["camera_info"] = _camera_yaml(tmp_path / "src" / "rational.yaml", "plumb_bob", RATIONAL)
    msg = _error(import_folder, folder_config(paths), tmp_path / "log")
    assert "plumb_bob with 8 coefficients (OpenCV's rational model)" in msg
    assert "--undistort" in msg
    # Black images with the object drawn where the distorted camera sees it.
    (ud, vd) = _rational_pixel(OBJECT_CAM[None, :2] / OBJECT_CAM[2])[0]
    for p in paths["images"].iterdir():
        img = np.zeros((48, 64, 3), np.uint8)
        img[round(vd) - 1 : round(vd) + 2, round(ud) - 1 : round(ud) + 2] = 255
        cv2.imwrite(str(p), img)
    log = Log.open(
        import_folder(folder_config(paths, undistort=True), tmp_path / "log", progress=False)
    )
    cam = log.meta.camera
    assert cam.distortion == () and log.meta.source["undistorted"]["model"] == "plumb_bob"
    u = cam.cx + cam.fx * OBJECT_CAM[0] / OBJECT_CAM[2]
    v = cam.cy + cam.fy * OBJECT_CAM[1] / OBJECT_CAM[2]
    img = log.load_image(0).sum(axis=2).astype(float)
    rows, cols = np.nonzero(img > 0.5 * img.max())
    assert abs(rows.mean() - v) < 0.7 and abs(cols.mean() - u) < 0.7
    # The depth is projected with the undistorted camera: the object's pixel has 5 m.
    assert log.load_depth(0)[round(v), round(u)] == pytest.approx(5.0, abs=0.002)


def test_camera_info_coefficient_counts(tmp_path) -> None:
    from vstrong.logs.folder import read_source_camera

    # Zero padding changes nothing and is accepted; a 6-coefficient radial-tangential list
    # is padded to OpenCV's 8 for undistortion.
    six = _camera_yaml(tmp_path / "six.yaml", "plumb_bob", [0.1, 0.01, 0, 0, 0, 0])
    assert read_camera_info_yaml(six).distortion == (0.1, 0.01, 0.0, 0.0, 0.0)
    assert len(read_source_camera(six).D) == 8
    zero_fisheye = _camera_yaml(tmp_path / "fe.yaml", "equidistant", [0.0] * 5)
    assert read_camera_info_yaml(zero_fisheye).distortion == ()
    assert "needs 4 coefficients" in _error(
        read_source_camera, _camera_yaml(tmp_path / "fe5.yaml", "equidistant", [0.1] * 5)
    )
    assert "has 3 coefficients" in _error(
        read_source_camera, _camera_yaml(tmp_path / "three.yaml", "plumb_bob", [0.1] * 3)
    )
