"""The real TRADR sample's location and a small synthetic folder recording (images,
camera_info, extrinsics, TUM poses, clouds) with hand-computed answers."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import yaml

from vstrong.geometry import (
    make_se3,
    rotation_about_z,
    rotation_to_quat,
    se3_inverse,
    transform_points,
)

DATA = Path(__file__).resolve().parents[2].parent / "shared" / "data"
TRADR = DATA / "monoforce-tradr-sample"
W, H, F = 64, 48, 50.0
R_BASE_OPTICAL = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
T_BASE_CAMERA = make_se3(R_BASE_OPTICAL, [0.5, 0.0, 1.0])
T_BASE_LIDAR = make_se3(rotation_about_z(0.3), [0.0, 0.0, 1.5])
BASE_HEIGHT = 0.2
# A camera point (0.5, 0.2, 5.0) lands on u = 32 + 50 * 0.1 = 37, v = 24 + 50 * 0.04 = 26.
OBJECT_CAM = np.array([0.5, 0.2, 5.0])
OBJECT_PIXEL = (26, 37)
IMAGE_TIMES = (1000.0, 1000.1, 1000.2)


def _matrix_yaml(T: np.ndarray) -> dict:
    return {"rows": 4, "cols": 4, "data": [f"{v:.17g}" for v in T.ravel()]}


def _write_pcd_binary(path: Path, xyz: np.ndarray) -> None:
    arr = np.zeros(len(xyz), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "<f4")])
    arr["x"], arr["y"], arr["z"] = xyz.T
    head = (
        "# .PCD v0.7\nVERSION 0.7\nFIELDS x y z intensity\nSIZE 4 4 4 4\nTYPE F F F F\n"
        f"COUNT 1 1 1 1\nWIDTH {len(xyz)}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\n"
        f"POINTS {len(xyz)}\nDATA binary\n"
    )
    path.write_bytes(head.encode() + arr.tobytes())


def make_folder(root: Path, *, extra_image_at: float | None = None) -> dict[str, Path]:
    """A folder recording: 3 images (10 Hz from 1000 s), camera_info, extrinsics (base_link
    to camera, LiDAR and base_footprint), TUM poses of the LiDAR (the base drives 1 m/s
    along x, 0.2 m above the ground) and one cloud per image (.bin, .pcd, .npz): a ring of
    ground 2.5-6.5 m around the base and the object."""
    root.mkdir(parents=True, exist_ok=True)
    img_dir, cloud_dir = root / "images", root / "clouds"
    img_dir.mkdir()
    cloud_dir.mkdir()
    rng = np.random.default_rng(0)
    times = list(IMAGE_TIMES) + ([extra_image_at] if extra_image_at is not None else [])
    for t in times:
        sec, nsec = int(t), round((t - int(t)) * 1e9)
        cv2.imwrite(
            str(img_dir / f"{sec}_{nsec:09d}_camera.png"),
            rng.integers(0, 256, (H, W, 3), dtype=np.uint8),
        )
    (root / "camera.yaml").write_text(
        yaml.safe_dump(
            {
                "image_width": W,
                "image_height": H,
                "camera_name": "cam",
                "camera_matrix": {"rows": 3, "cols": 3, "data": [F, 0, 32.0, 0, F, 24.0, 0, 0, 1]},
                "distortion_model": "plumb_bob",
                "distortion_coefficients": {"rows": 1, "cols": 5, "data": [0.0] * 5},
            }
        )
    )
    (root / "extrinsics.yaml").write_text(
        yaml.safe_dump(
            {
                "T_base_link__camera": _matrix_yaml(T_BASE_CAMERA),
                "T_base_link__lidar": _matrix_yaml(T_BASE_LIDAR),
                "T_base_link__base_footprint": _matrix_yaml(
                    make_se3(np.eye(3), [0, 0, -BASE_HEIGHT])
                ),
            }
        )
    )
    lines = ["# timestamp tx ty tz qx qy qz qw (T_world_lidar)"]
    for k in range(-1, 6):
        t = 1000.0 + 0.1 * k
        T = make_se3(np.eye(3), [t - 1000.0, 0.0, BASE_HEIGHT]) @ T_BASE_LIDAR
        w, x, y, z = rotation_to_quat(T[:3, :3])
        lines.append(
            f"{t:.3f} {T[0, 3]:.9f} {T[1, 3]:.9f} {T[2, 3]:.9f} {x:.12f} {y:.12f} {z:.12f} {w:.12f}"
        )
    (root / "poses.txt").write_text("\n".join(lines) + "\n")
    ang = np.linspace(0, 2 * np.pi, 360, endpoint=False)
    ring = np.concatenate(
        [
            np.stack([r * np.cos(ang), r * np.sin(ang), np.full_like(ang, -BASE_HEIGHT)], axis=1)
            for r in np.arange(2.5, 6.5, 0.5)
        ]
    )
    base_pts = np.concatenate([ring, transform_points(T_BASE_CAMERA, OBJECT_CAM)[None]])
    lidar_pts = transform_points(se3_inverse(T_BASE_LIDAR), base_pts)
    xyzi = np.concatenate([lidar_pts, np.ones((len(lidar_pts), 1))], axis=1).astype(np.float32)
    xyzi.tofile(cloud_dir / "1000_000000000.bin")
    _write_pcd_binary(cloud_dir / "1000_100000000.pcd", lidar_pts)
    structured = np.zeros(
        len(lidar_pts), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("t", "<u4")]
    )
    structured["x"], structured["y"], structured["z"] = lidar_pts.T
    np.savez(cloud_dir / "1000_200000000.npz", cloud=structured)
    return {
        "images": img_dir,
        "camera_info": root / "camera.yaml",
        "extrinsics": root / "extrinsics.yaml",
        "poses": root / "poses.txt",
        "clouds": cloud_dir,
    }


# A second camera for rig folders (monoforce layout): another size, focal length and mount
# (looking back along -x).
REAR_W, REAR_H, REAR_F = 40, 30, 30.0
T_BASE_REAR = make_se3(rotation_about_z(np.pi) @ R_BASE_OPTICAL, [-0.3, 0.0, 0.9])


def _camera_yaml(w: int, h: int, f: float) -> str:
    return yaml.safe_dump(
        {
            "image_width": w,
            "image_height": h,
            "camera_matrix": {"rows": 3, "cols": 3, "data": [f, 0, w / 2, 0, f, h / 2, 0, 0, 1]},
            "distortion_model": "plumb_bob",
            "distortion_coefficients": {"rows": 1, "cols": 5, "data": [0.0] * 5},
        }
    )


def make_rig_folder(root: Path) -> dict[str, Path]:
    """:func:`make_folder`'s recording (poses, clouds, extrinsics) in the monoforce layout
    with two cameras: ``rig_images/<sec>_<nsec>_camera_{front,rear}.png`` (front: the
    one-camera folder's camera and images; rear: REAR_W x REAR_H, focal REAR_F, at
    ``T_BASE_REAR``), ``cameras/camera_{front,rear}.yaml`` and the extrinsics with
    ``T_base_link__camera_{front,rear}``."""
    paths = make_folder(root)
    rig, cams = root / "rig_images", root / "cameras"
    rig.mkdir()
    cams.mkdir()
    rng = np.random.default_rng(1)
    for src in sorted(paths["images"].iterdir()):
        stem = src.name.removesuffix("_camera.png")
        (rig / f"{stem}_camera_front.png").write_bytes(src.read_bytes())
        cv2.imwrite(
            str(rig / f"{stem}_camera_rear.png"),
            rng.integers(0, 256, (REAR_H, REAR_W, 3), dtype=np.uint8),
        )
    (cams / "camera_front.yaml").write_text(paths["camera_info"].read_text())
    (cams / "camera_rear.yaml").write_text(_camera_yaml(REAR_W, REAR_H, REAR_F))
    ext = yaml.safe_load(paths["extrinsics"].read_text())
    ext["T_base_link__camera_front"] = _matrix_yaml(T_BASE_CAMERA)
    ext["T_base_link__camera_rear"] = _matrix_yaml(T_BASE_REAR)
    (root / "transformations.yaml").write_text(yaml.safe_dump(ext))
    return {
        **paths,
        "images": rig,
        "camera_info": cams,
        "extrinsics": root / "transformations.yaml",
        "front_images": paths["images"],
    }
