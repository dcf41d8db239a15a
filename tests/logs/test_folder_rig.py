"""``import folder --cameras``: several cameras of a folder recording into one rig log."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import yaml

from tests.support.folder import (
    DATA,
    OBJECT_PIXEL,
    R_BASE_OPTICAL,
    REAR_F,
    REAR_H,
    REAR_W,
    T_BASE_REAR,
    F,
    H,
    W,
    make_rig_folder,
)
from vstrong.cli.main import main
from vstrong.geometry import make_se3
from vstrong.logs import Log, Rig, VehicleGeometry, validate
from vstrong.logs.egomask import rasterize_polygons
from vstrong.logs.folder import (
    FolderImportConfig,
    FolderImportError,
    camera_config,
    import_folder,
    read_extrinsics,
    rig_camera_names,
)
from vstrong.utils.errors import ConfigError

TRADR_2022 = DATA / "monoforce-tradr-2022"
EGO_MASKS = Path(__file__).resolve().parents[2] / "data" / "ego_masks"
# monoforce's TRADR model, as docs/import-folder.md imports it.
TRADR_VEHICLE = VehicleGeometry(
    track_width=0.5, wheelbase=0.6, length=1.0, width=0.6, rear_overhang=0.5
)
T_VEHICLE_BASE = make_se3(np.eye(3), [0.0, 0.0, 0.2])  # base_link 0.2 m above the ground


def rig_config(paths: dict[str, Path], **kw) -> FolderImportConfig:
    args = dict(
        images=paths["images"],
        camera_info=paths["camera_info"],
        extrinsics=paths["extrinsics"],
        poses=paths["poses"],
        clouds=paths["clouds"],
        poses_frame="T_base_link__lidar",
        vehicle_key="T_base_link__base_footprint",
        fill_radius_px=0.0,
        cameras=("front,rear",),
    )
    args.update(kw)
    return FolderImportConfig(**args)


def test_two_cameras_each_with_its_own_calibration(tmp_path: Path) -> None:
    paths = make_rig_folder(tmp_path / "src")
    out = import_folder(rig_config(paths), tmp_path / "log", progress=False)
    assert validate(out, deep=True).ok
    rig = Rig.open(out)
    assert rig.names == ("front", "rear") and rig.meta.format_version == 2
    front, rear = rig["front"], rig["rear"]
    assert (front.meta.camera.size, front.meta.camera.fx) == ((W, H), F)
    assert (rear.meta.camera.size, rear.meta.camera.fx) == ((REAR_W, REAR_H), REAR_F)
    assert (rear.meta.camera.cx, rear.meta.camera.cy) == (REAR_W / 2, REAR_H / 2)
    np.testing.assert_allclose(
        front.meta.T_vehicle_camera, make_se3(R_BASE_OPTICAL, [0.5, 0.0, 1.2]), atol=1e-9
    )
    np.testing.assert_allclose(rear.meta.T_vehicle_camera, T_VEHICLE_BASE @ T_BASE_REAR, atol=1e-9)
    assert len(front) == len(rear) == 3 and len(rig.groups()) == 3
    # The cloud is projected into each camera: the object on its front pixel at 5 m; the
    # ground ring behind the robot in the rear camera, below its horizon only.
    assert front.load_depth(0)[OBJECT_PIXEL] == pytest.approx(5.0, abs=0.002)
    d = rear.load_depth(0)
    rows = np.nonzero(np.isfinite(d).any(axis=1))[0]
    assert rows.size and rows.min() > REAR_H / 2
    # Straight back, the rings of ground every 0.5 m: the camera is 0.3 m behind base_link
    # and 1.1 m above the ground, so the 2.5 m ring (2.2 m along the optical axis) lands on
    # row 15 + 30 * 1.1 / 2.2 = 30, just below the image; the 3 m ring is the nearest seen.
    col = d[:, REAR_W // 2]
    seen = col[np.isfinite(col)].astype(np.float64)
    assert seen.min() == pytest.approx(2.7, abs=1e-3)
    rings = np.arange(3.0, 6.5, 0.5) - 0.3
    assert np.abs(seen[:, None] - rings[None]).min(axis=1).max() < 2e-3
    lines = (out / "folder_frames.csv").read_text().splitlines()
    assert lines[0] == "camera,log_frame,stamp,image,cloud"
    assert lines[4].startswith("rear,0,1000,1000_000000000_camera_rear.png")
    assert rig.meta.source["cameras"]["rear"]["extrinsics_key"] == "T_base_link__camera_rear"


def test_rig_front_camera_equals_the_one_camera_import(tmp_path: Path) -> None:
    """The rig path is the one-camera path per camera: the same pixels, depth and poses."""
    paths = make_rig_folder(tmp_path / "src")
    rig = Rig.open(import_folder(rig_config(paths), tmp_path / "rig", progress=False))
    one = Log.open(
        import_folder(
            rig_config(
                paths,
                cameras=None,
                camera_info=paths["camera_info"] / "camera_front.yaml",
                extrinsics_key="T_base_link__camera_front",
                image_glob="*_camera_front.png",
            ),
            tmp_path / "one",
            progress=False,
        )
    )
    front = rig["front"]
    np.testing.assert_array_equal(front.timestamps, one.timestamps)
    np.testing.assert_array_equal(front.poses, one.poses)
    np.testing.assert_array_equal(front.meta.T_vehicle_camera, one.meta.T_vehicle_camera)
    for i in range(len(one)):
        np.testing.assert_array_equal(front.load_image(i), one.load_image(i))
        np.testing.assert_array_equal(front.load_depth(i), one.load_depth(i))


def test_polygon_ego_masks_at_import(tmp_path: Path) -> None:
    paths = make_rig_folder(tmp_path / "src")
    poly = {
        "front": [[[0, 40], [64, 40], [64, 48], [0, 48]]],
        "rear": [[[0.5, 0.5], [10.5, 0.5], [0.5, 10.5]]],
    }
    doc = {
        "coordinates": "source",
        "cameras": {
            "front": {"size": [W, H], "polygons": poly["front"]},
            "rear": {"size": [REAR_W, REAR_H], "polygons": poly["rear"]},
        },
    }
    (tmp_path / "ego.yaml").write_text(yaml.safe_dump(doc))
    out = import_folder(
        rig_config(paths, ego_mask=tmp_path / "ego.yaml"), tmp_path / "log", progress=False
    )
    rig = Rig.open(out)
    front = rig["front"].ego_mask
    assert front[40:].all() and not front[:40].any()
    rear = rig["rear"].ego_mask
    np.testing.assert_array_equal(
        rear, rasterize_polygons([np.array(poly["rear"][0])], (REAR_W, REAR_H))
    )
    assert rear.sum() == 45  # the centres (c, r) with c, r >= 1 and c + r < 11: 9+8+...+1


def test_camera_names_and_templates(tmp_path: Path) -> None:
    paths = make_rig_folder(tmp_path / "src")
    assert rig_camera_names(rig_config(paths, cameras=("all",))) == ["front", "rear"]
    assert rig_camera_names(rig_config(paths, cameras=("rear", "front"))) == ["rear", "front"]
    cc = camera_config(rig_config(paths), "rear")
    assert cc.camera_info == paths["camera_info"] / "camera_rear.yaml"
    assert (cc.image_glob, cc.extrinsics_key) == ("*_camera_rear.*", "T_base_link__camera_rear")
    generic = camera_config(
        rig_config(paths, images=Path("/d/{name}"), camera_info=Path("/c/{name}.yaml")), "rear"
    )
    assert (generic.images, generic.camera_info) == (Path("/d/rear"), Path("/c/rear.yaml"))
    assert generic.image_glob is None
    for bad in (("front,front",), ("Front",), (",",)):
        with pytest.raises(ConfigError):
            rig_camera_names(rig_config(paths, cameras=bad))
    with pytest.raises(ConfigError, match="names one camera"):
        camera_config(rig_config(paths, extrinsics_key="T_base_link__camera_front"), "rear")
    with pytest.raises(FolderImportError, match=r"camera_side\.yaml: .* \(it has front, rear\)"):
        import_folder(rig_config(paths, cameras=("front,side",)), tmp_path / "x", progress=False)


def test_cli_imports_a_rig(tmp_path: Path) -> None:
    paths = make_rig_folder(tmp_path / "src")
    out = tmp_path / "log"
    args = ["import", "folder", "--images", str(paths["images"]), "--camera-info",
            str(paths["camera_info"]), "--extrinsics", str(paths["extrinsics"]), "--poses",
            str(paths["poses"]), "--poses-frame", "T_base_link__lidar", "--clouds",
            str(paths["clouds"]), "--cameras", "all", "--out", str(out), "--quiet"]  # fmt: skip
    assert main(args) == 0
    assert Rig.open(out).names == ("front", "rear")


@pytest.fixture(scope="module")
def tradr_2022(tmp_path_factory) -> Rig:
    if not TRADR_2022.is_dir():
        pytest.skip(f"the real TRADR 2022 sample is not available at {TRADR_2022}")
    S = TRADR_2022
    config = FolderImportConfig(
        images=S / "images",
        camera_info=S / "calibration" / "cameras",
        extrinsics=S / "calibration" / "transformations.yaml",
        cameras=("all",),
        undistort=True,
        poses=S / "poses" / "lidar_poses.csv",
        poses_frame="T_base_link__os_sensor",
        clouds=S / "clouds",
        max_pose_gap=6.0,
        resample_hz=2.0,
        ego_mask=EGO_MASKS / "tradr-2022.yaml",
        vehicle=TRADR_VEHICLE,
    )
    out = tmp_path_factory.mktemp("tradr2022") / "log"
    return Rig.open(import_folder(config, out, progress=False))


def test_real_tradr_2022_six_cameras_with_ego_masks(tradr_2022: Rig) -> None:
    rig = tradr_2022
    assert rig.names == ("front", "left", "rear_left", "rear_right", "right", "up")
    shares = {lg.camera_name: float(lg.ego_mask.mean()) for lg in rig}
    # Half the side and rear views are the robot; the front sees its nose and a mount.
    assert 0.02 < shares["front"] < 0.06 and 0.03 < shares["up"] < 0.12
    for name in ("left", "right", "rear_left", "rear_right"):
        assert 0.15 < shares[name] < 0.6, name
    for lg in rig:
        assert lg.meta.camera.size == (1232, 1616) and not lg.meta.camera.distortion
        # Each camera's own calibration, through the same vehicle frame.
        key = f"T_base_link__camera_{lg.camera_name}"
        T_base_cam = read_extrinsics(TRADR_2022 / "calibration" / "transformations.yaml", key)
        T_vehicle_base = np.asarray(rig.meta.source["T_vehicle_base"])
        np.testing.assert_allclose(lg.meta.T_vehicle_camera, T_vehicle_base @ T_base_cam)
    fronts = [lg.meta.T_vehicle_camera[:3, 2] for lg in rig]
    assert fronts[0] @ [1, 0, 0] > 0.99  # the front camera looks along x
    assert rig["rear_left"].meta.T_vehicle_camera[:3, 2] @ [1, 0, 0] < -0.5
    assert rig["up"].meta.T_vehicle_camera[:3, 2] @ [0, 0, 1] > 0.5


def test_real_tradr_2022_footprint_off_the_body(tradr_2022: Rig) -> None:
    from vstrong.labels.rig import ego_footprint_check

    front = ego_footprint_check(tradr_2022["front"])
    # The future track runs ahead over the grass; under 1 % of it (its nearest end, under
    # the nose) lies on the ego mask, which the labels then remove.
    assert front.future_pixels > 200_000
    assert front.future_on_ego / front.future_pixels < 0.01
    for name in ("left", "right", "rear_left", "rear_right", "up"):
        check = ego_footprint_check(tradr_2022[name])
        assert check.future_on_ego == 0, name


def test_one_camera_import_takes_a_polygon_file_of_one_camera(tmp_path: Path) -> None:
    paths = make_rig_folder(tmp_path / "src")
    one = dict(
        cameras=None,
        camera_info=paths["camera_info"] / "camera_front.yaml",
        extrinsics_key="T_base_link__camera_front",
        image_glob="*_camera_front.png",
    )
    doc = {
        "cameras": {"front": {"size": [W, H], "polygons": [[[0, 40], [64, 40], [64, 48], [0, 48]]]}}
    }
    (tmp_path / "ego.yaml").write_text(yaml.safe_dump(doc))
    cfg = rig_config(paths, ego_mask=tmp_path / "ego.yaml", **one)
    m = Log.open(import_folder(cfg, tmp_path / "log", progress=False)).ego_mask
    assert m[40:].all() and not m[:40].any()
    doc["cameras"]["rear"] = {"size": [REAR_W, REAR_H], "polygons": []}
    (tmp_path / "ego.yaml").write_text(yaml.safe_dump(doc))
    with pytest.raises(FolderImportError, match="choose them with --cameras"):
        import_folder(cfg, tmp_path / "log2", progress=False)
