"""RELLIS-3D import: the real example frame (from shared/, arranged in a temp folder) and a
tiny synthetic sequence in the RELLIS-3D layout with hand-computed answers."""

from __future__ import annotations

import os
import warnings
from pathlib import Path

import cv2
import numpy as np
import pytest

from tests.support.rellis3d import (
    LIDAR_H,
    OBJECT_CAM,
    OBJECT_PIXEL,
    SKY,
    T_LC,
    VOID,
    _kitti_row,
    make_synthetic,
)
from vstrong.cli.main import main
from vstrong.geometry import (
    make_se3,
    project,
    rotation_about_z,
    se3_from_kitti,
    se3_inverse,
    transform_points,
)
from vstrong.logs import Log, validate
from vstrong.logs.rellis3d import (
    Rellis3DConfig,
    Rellis3DError,
    Rellis3DSyncWarning,
    import_rellis3d,
    load_ontology_override,
    read_extrinsic,
)

# The real frame lives outside the project (licence: CC BY-NC-SA 3.0): ../shared beside the
# repository, or wherever $VSTRONG_RELLIS3D_EXAMPLE points.
EXAMPLE = Path(
    os.environ.get(
        "VSTRONG_RELLIS3D_EXAMPLE",
        Path(__file__).resolve().parents[3] / "shared" / "data" / "rellis3d-example",
    )
)
STEM = "frame000104-1581624663_149"


# -- the real frame ----------------------------------------------------------------------


def arrange_example(tmp: Path) -> Path:
    """The example files in the RELLIS-3D layout (symlinks: the data stays in shared/), with
    a poses.txt for scans 0..104 of a drive along the LiDAR's -x (the Warthog's forward)."""
    if not EXAMPLE.is_dir():
        pytest.skip(f"the real RELLIS-3D example frame is not available at {EXAMPLE}")
    seq = tmp / "Rellis-3D" / "00000"
    links = {
        f"pylon_camera_node/{STEM}.jpg": f"{STEM}.jpg",
        f"pylon_camera_node_label_id/{STEM}.png": f"{STEM}.png",
        "os1_cloud_node_kitti_bin/000104.bin": "000104.bin",
        "camera_info.txt": "camera_info.txt",
        "transforms.yaml": "transforms.yaml",
    }
    for dst, src in links.items():
        (seq / dst).parent.mkdir(parents=True, exist_ok=True)
        os.symlink(EXAMPLE / src, seq / dst)
    rows = [
        _kitti_row(make_se3(rotation_about_z(0.001 * k), [-0.3 * k, 0.01 * k, 0.0]))
        for k in range(105)
    ]
    (seq / "poses.txt").write_text("\n".join(rows) + "\n")
    return seq.parent


@pytest.fixture(scope="module")
def real(tmp_path_factory) -> tuple[Path, Log]:
    tmp = tmp_path_factory.mktemp("rellis-real")
    root = arrange_example(tmp)
    out = import_rellis3d(Rellis3DConfig(root=root), tmp / "log", progress=False)
    return root, Log.open(out)


def label_agreement(log: Log, T_camera_lidar: np.ndarray) -> tuple[int, float]:
    """Points in the image and the share of them (both labels non-void) whose point label
    equals the imported label image's id at their pixel."""
    pts = np.fromfile(EXAMPLE / "000104.bin", np.float32).reshape(-1, 4)[:, :3]
    point_label = np.fromfile(EXAMPLE / "000104.label", np.uint32) & 0xFFFF
    cam = log.meta.camera
    uv, valid = project(transform_points(T_camera_lidar, pts), cam.K, cam.size, cam.distortion)
    rc = np.floor(uv[valid] + 0.5).astype(int)
    image_label = log.load_label(0)[rc[:, 1], rc[:, 0]]
    pl = point_label[valid]
    both = (image_label != VOID) & (pl != VOID)
    return int(valid.sum()), float(np.mean(image_label[both] == pl[both]))


def test_real_frame_labels_agree_through_imported_calibration(real) -> None:
    _, log = real
    assert validate(log.root, deep=True).ok
    meta = log.meta
    assert meta.camera.size == (1920, 1200)
    np.testing.assert_allclose(meta.camera.distortion, [-0.134313, -0.025905, 0.002181, 0.00084, 0])
    # The imported calibration: camera <- vehicle <- LiDAR.
    T_vehicle_lidar = np.array(meta.source["T_vehicle_lidar"])
    T_camera_lidar = se3_inverse(meta.T_vehicle_camera) @ T_vehicle_lidar
    n_right, right = label_agreement(log, T_camera_lidar)
    assert n_right > 5000 and right >= 0.60, (n_right, right)
    # The extrinsic used the wrong way round (transforms.yaml not inverted) gives far less.
    T_lidar_camera = read_extrinsic(EXAMPLE / "transforms.yaml")
    n_wrong, wrong = label_agreement(log, T_lidar_camera)
    assert wrong < 0.1 and wrong < right / 5, (n_wrong, wrong)


@pytest.mark.slow
def test_real_frame_depth_is_plausible(real, tmp_path) -> None:
    root, log = real
    depth, label = log.load_depth(0), log.load_label(0)
    sky = label == SKY
    assert sky.mean() > 0.05  # the frame does show sky
    # With the default fill (13 px) only a thin band at the tree line gets depth.
    assert np.isfinite(depth[sky]).mean() < 0.03
    ground = np.isin(label, (3, 31, 33)) & (np.arange(1200)[:, None] > 800)
    assert np.isfinite(depth[ground]).mean() > 0.8
    d = depth[np.isfinite(depth)]
    assert d.min() > 1.0 and d.max() < 120.0
    # The LiDAR sits ~1.4 m above the grass on the Warthog.
    assert 1.2 < log.meta.source["lidar_height"] < 1.7
    # Sparse returns only: virtually no sky pixel has a return.
    sparse = import_rellis3d(
        Rellis3DConfig(root=root, fill_radius_px=0, image_mode="png"),
        tmp_path / "sparse",
        progress=False,
    )
    d0 = Log.open(sparse).load_depth(0)
    assert np.isfinite(d0[sky]).mean() < 1e-3
    assert 0.001 < np.isfinite(d0).mean() < 0.01


def test_real_frame_files_poses_and_vehicle_frame(real) -> None:
    root, log = real
    seq = root / "00000"
    # image bytes copied unchanged, labels identical
    assert (log.root / log.records[0].image).read_bytes() == (EXAMPLE / f"{STEM}.jpg").read_bytes()
    src_label = cv2.imread(str(EXAMPLE / f"{STEM}.png"), cv2.IMREAD_UNCHANGED)
    np.testing.assert_array_equal(log.load_label(0), src_label)
    assert log.timestamps[0] == pytest.approx(1581624663.149)
    # One pose per scan; scan 104 is the image's.
    assert log.poses.shape == (105, 4, 4)
    assert log.pose_times[104] == pytest.approx(1581624663.149)
    T_vehicle_lidar = np.array(log.meta.source["T_vehicle_lidar"])
    rows = np.loadtxt(seq / "poses.txt")
    np.testing.assert_allclose(
        log[0].T_world_vehicle, se3_from_kitti(rows[104]) @ se3_inverse(T_vehicle_lidar), atol=1e-6
    )
    # Vehicle frame: x is where the camera looks, z up, and the drive goes forward.
    R_vc = log.meta.T_vehicle_camera[:3, :3]
    assert R_vc[0, 2] > 0.99 and R_vc[2, 1] < -0.99
    step = se3_inverse(log.poses[0]) @ log.poses[1]
    assert step[0, 3] > 0.29
    assert 1.0 < log.meta.T_vehicle_camera[2, 3] < 1.5  # camera height above the ground


# -- a synthetic sequence with hand-computed answers ---------------------------------------


def synth_config(root: Path, **kw) -> Rellis3DConfig:
    kw.setdefault("distortion", ())
    kw.setdefault("fill_radius_px", 0.0)
    return Rellis3DConfig(root=root, **kw)


def test_synthetic_point_lands_on_hand_computed_pixel(tmp_path) -> None:
    root = make_synthetic(tmp_path / "r3d")
    with pytest.warns(Rellis3DSyncWarning, match=r"dropped 1 of 4 images \(1 no label\)"):
        out = import_rellis3d(synth_config(root), tmp_path / "log", progress=False)
    log = Log.open(out)
    assert validate(out, deep=True).ok and len(log) == 3 and log.has_labels
    depth = log.load_depth(0)
    r, c = OBJECT_PIXEL
    assert depth[r, c] == pytest.approx(10.0, abs=0.002)  # the object, not the hidden point
    assert np.isfinite(depth).sum() > 50 and np.isnan(depth[:16]).all()  # no sky returns
    # Only the object and the ground were hit: every known pixel is the object or ground.
    known = np.argwhere(np.isfinite(depth))
    assert all((rr, cc) == OBJECT_PIXEL or rr >= 30 for rr, cc in known)
    # Vehicle frame: yaw by pi from the LiDAR and 1.5 m down (estimated from the ground).
    assert log.meta.source["lidar_height"] == pytest.approx(LIDAR_H, abs=1e-6)
    T_lv = make_se3(rotation_about_z(np.pi), [0.0, 0.0, -LIDAR_H])
    np.testing.assert_allclose(log.meta.T_vehicle_camera, se3_inverse(T_lv) @ T_LC, atol=1e-9)
    # camera 0.2 m ahead of the LiDAR and 1.2 m above the ground, looking along +x
    np.testing.assert_allclose(log.meta.T_vehicle_camera[:3, 3], [0.2, 0.0, 1.2], atol=1e-9)
    # Poses: one per scan at 10 Hz (scan 4 extrapolated), T_world_lidar @ T_lidar_vehicle.
    np.testing.assert_allclose(log.pose_times, [1000.0, 1000.1, 1000.2, 1000.3, 1000.4])
    for k in range(5):
        P = make_se3(rotation_about_z(0.01 * k), [-1.0 * k, 0.0, 0.0])
        np.testing.assert_allclose(log.poses[k], P @ T_lv, atol=1e-6)
    assert se3_inverse(log.poses[0])[0] @ np.append(log.poses[1][:3, 3], 1) > 0.99
    # Projecting the object through the imported calibration hits the same pixel.
    T_vehicle_lidar = np.array(log.meta.source["T_vehicle_lidar"])
    p_cam = transform_points(
        se3_inverse(log.meta.T_vehicle_camera) @ T_vehicle_lidar, transform_points(T_LC, OBJECT_CAM)
    )
    uv, ok = project(p_cam, log.meta.camera.K, log.meta.camera.size)
    assert ok and tuple(np.floor(uv[::-1] + 0.5).astype(int)) == OBJECT_PIXEL


def test_synthetic_ontology_default_and_override(tmp_path) -> None:
    root = make_synthetic(tmp_path / "r3d", label_missing=())
    log = Log.open(import_rellis3d(synth_config(root), tmp_path / "log", progress=False))
    onto = log.meta.ontology
    ids = np.array([0, 1, 3, 4, 7, 10, 19, 23, 29, 30, 31, 32, 33, 34, 99])
    np.testing.assert_array_equal(
        onto.traversability(ids), [-1, 1, 1, 0, -1, 1, 0, 1, 1, 1, 1, 0, 1, 0, -1]
    )
    np.testing.assert_array_equal(onto.lethal(np.array([4, 19, 32, 3])), [True, False, True, False])
    t = onto.traversability(log.load_label(0))
    assert (t[:16] == -1).all() and (t[20, 55] == 0) and (t[45, 2] == 1) and (t[45, 60] == 0)
    # Override: grass is non-traversable, id 29 ignored, bush lethal.
    over = tmp_path / "onto.yaml"
    over.write_text("non_traversable: [grass]\nignored: [29]\nlethal: [bush]\n")
    log2 = Log.open(
        import_rellis3d(synth_config(root, ontology_yaml=over), tmp_path / "log2", progress=False)
    )
    np.testing.assert_array_equal(
        log2.meta.ontology.traversability(np.array([3, 29, 1])), [0, -1, 1]
    )
    assert log2.meta.ontology.lethal(np.array([19]))[0]
    # The list form replaces the table.
    full = tmp_path / "full.yaml"
    full.write_text(
        "- {id: 3, name: grass, traversability: traversable}\n"
        "- {id: 4, name: tree, traversability: non_traversable, lethal: true}\n"
    )
    assert [c.id for c in load_ontology_override(full).classes] == [3, 4]
    bad = tmp_path / "bad.yaml"
    bad.write_text("traversable: [lava]\n")
    with pytest.raises(Rellis3DError, match=r"bad\.yaml.*'lava'"):
        load_ontology_override(bad)
    # The list form is parsed like log.yaml's ontology: a quoted 'false' is not True.
    quoted = tmp_path / "quoted.yaml"
    quoted.write_text("- {id: 4, name: tree, traversability: non_traversable, lethal: 'false'}\n")
    with pytest.raises(
        Rellis3DError,
        match=r"quoted\.yaml: \[0\]\.lethal: expected true or false, got 'false' \(class 'tree'\)",
    ):
        load_ontology_override(quoted)


def test_synthetic_split_list_and_max_frames(tmp_path) -> None:
    root = make_synthetic(tmp_path / "r3d", label_missing=())
    names = sorted(p.name for p in (root / "00000" / "pylon_camera_node").iterdir())
    lines = [
        f"00000/pylon_camera_node/{n} 00000/pylon_camera_node_label_id/{n[:-4]}.png"
        for n in (names[2], names[0])
    ]
    lines.append("00001/pylon_camera_node/frame000000-1_000.jpg 00001/x.png")  # other sequence
    (root / "val.lst").write_text("\n".join(lines) + "\n")
    log = Log.open(
        import_rellis3d(synth_config(root, split="val"), tmp_path / "log", progress=False)
    )
    np.testing.assert_allclose(log.timestamps, [1000.0, 1000.2])
    table = (log.root / "rellis3d_frames.csv").read_text().splitlines()
    assert [r.split(",")[1] for r in table[1:]] == ["0", "2"]
    log2 = Log.open(
        import_rellis3d(
            synth_config(root, max_frames=2, image_mode="link"), tmp_path / "log2", progress=False
        )
    )
    assert len(log2) == 2
    src = root / "00000" / "pylon_camera_node" / names[1]
    assert (log2.root / log2.records[1].image).read_bytes() == src.read_bytes()


def test_synthetic_resize_scales_camera_and_labels(tmp_path) -> None:
    root = make_synthetic(tmp_path / "r3d", label_missing=())
    log = Log.open(
        import_rellis3d(synth_config(root, resize=(32, 24)), tmp_path / "log", progress=False)
    )
    cam = log.meta.camera
    assert cam.size == (32, 24) and cam.fx == pytest.approx(25.0)
    assert log.load_label(0).shape == (24, 32) and log.load_image(0).shape == (24, 32, 3)
    # The object's pixel at half resolution: u = (37 + 0.5) / 2 - 0.5 = 18.25, v = 12.75.
    assert log.load_depth(0)[13, 18] == pytest.approx(10.0, abs=0.002)


def test_bad_input_names_the_file(tmp_path) -> None:
    with pytest.raises(Rellis3DError, match=r"nowhere.*root does not exist"):
        import_rellis3d(synth_config(tmp_path / "nowhere"), tmp_path / "log")
    root = make_synthetic(tmp_path / "r3d", label_missing=())
    with pytest.raises(Rellis3DError, match=r"00009.*found: \['00000'\]"):
        import_rellis3d(synth_config(root, sequence="00009"), tmp_path / "log")
    (root / "00000" / "transforms.yaml").unlink()
    with pytest.raises(Rellis3DError, match=r"missing calibration: transforms\.yaml not found"):
        import_rellis3d(synth_config(root), tmp_path / "log")
    root2 = make_synthetic(tmp_path / "r3d2", label_missing=())
    poses = root2 / "00000" / "poses.txt"
    poses.write_text(poses.read_text() + "1 0 0\n")
    with pytest.raises(Rellis3DError, match=r"poses\.txt, line 6: a KITTI pose row has 12"):
        import_rellis3d(synth_config(root2), tmp_path / "log")
    assert not (tmp_path / "log").exists()


def test_unsynchronised_scans_warn_and_fail(tmp_path) -> None:
    root = make_synthetic(tmp_path / "r3d", label_missing=())
    ply = root / "00000" / "os1_cloud_node_color_ply"
    ply.mkdir()
    # Scan times from the ply names, 0.2 s earlier than the images' numbering suggests:
    # images 0..2 take scans 2..4, image 3 (1000.3 s) is 0.1 s from the last scan.
    for k, name in enumerate(("999_800", "999_900", "1000_000", "1000_100", "1000_200")):
        (ply / f"frame{k:06d}-{name}.ply").write_bytes(b"")
    with pytest.warns(
        Rellis3DSyncWarning, match=r"dropped 1 of 4 images \(1 no scan within tolerance\)"
    ):
        log = Log.open(import_rellis3d(synth_config(root), tmp_path / "log", progress=False))
    assert log.meta.source["scan_time_source"] == "ply names"
    table = (log.root / "rellis3d_frames.csv").read_text().splitlines()
    assert [r.split(",")[2] for r in table[1:]] == ["2", "3", "4"]
    np.testing.assert_allclose(log.pose_times, [999.8, 999.9, 1000.0, 1000.1, 1000.2])
    # Scans that never come near the images: an error naming the sequence, after a warning.
    for f in ply.iterdir():
        f.unlink()
    for k in range(5):
        (ply / f"frame{k:06d}-2000_{100 * k:03d}.ply").write_bytes(b"")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        with pytest.raises(Rellis3DError, match=r"00000.*no frame could be imported"):
            import_rellis3d(synth_config(root), tmp_path / "log2", progress=False)
    assert any(
        "dropped 4 of 4 images (4 no scan within tolerance)" in str(w.message) for w in caught
    )


def test_cli_import_rellis3d(tmp_path, capsys) -> None:
    root = make_synthetic(tmp_path / "r3d", label_missing=())
    out = tmp_path / "log"
    assert (
        main(
            [
                "import",
                "rellis3d",
                "--root",
                str(root),
                "--sequence",
                "00000",
                "--out",
                str(out),
                "--fill-radius-px",
                "0",
                "--quiet",
            ]
        )
        == 0
    )
    assert "OK" in capsys.readouterr().out and len(Log.open(out)) == 4
    assert (
        main(["import", "rellis3d", "--root", str(tmp_path / "nope"), "--out", str(tmp_path / "x")])
        == 1
    )
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "nope" in err[0] and "root does not exist" in err[0]
