"""A tiny synthetic sequence in the RELLIS-3D layout with hand-computed answers: flat
ground 1.5 m below the LiDAR, a known object and the pixel it lands on."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from vstrong.geometry import (
    make_se3,
    rotation_about_z,
    rotation_to_quat,
    transform_points,
)

SKY, VOID = 7, 0


def _kitti_row(T: np.ndarray) -> str:
    return " ".join(f"{v:.9e}" for v in T[:3].ravel())


SW, SH, SF, SC = 64, 48, 50.0, (32.0, 24.0)
# LiDAR frame as on the Warthog: x backwards, y right, z up. Camera axes in it:
# x_cam = +y_lidar, y_cam = -z_lidar, z_cam (forward) = -x_lidar.
R_LC = np.array([[0.0, 0.0, -1.0], [1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
T_LC = make_se3(R_LC, [-0.2, 0.0, -0.3])
LIDAR_H = 1.5
TIMES = [1000.0, 1000.1, 1000.2, 1000.3]  # of the default 4 frames (10 Hz)
# The known object: camera point (1.0, 0.4, 10.0) -> u = 32 + 50 * 0.1 = 37,
# v = 24 + 50 * 0.04 = 26; in the LiDAR frame it is T_LC @ that point.
OBJECT_CAM = np.array([1.0, 0.4, 10.0])
OBJECT_PIXEL = (26, 37)  # (row, col)


def _labels() -> np.ndarray:
    lab = np.full((SH, SW), 3, np.uint8)  # grass
    lab[:16] = SKY
    lab[16:30, 50:] = 4  # tree
    lab[40:, :8] = 29  # grass (id 29)
    lab[40:, 56:] = 32  # water (id 32)
    return lab


def make_synthetic(
    root: Path, *, frames: int = 4, label_missing: tuple[int, ...] = (3,), pitch: float = 0.0
) -> Path:
    """<root>/00000 with ``frames`` images (10 Hz from 1000 s), labels for all but
    ``label_missing``, ``frames + 1`` scans and poses (1 m per scan). ``pitch`` tilts the
    camera down (radians) so the path ahead is in view, for label / training runs on the
    imported log; the object stays at OBJECT_CAM in the camera frame either way."""
    seq = root / "00000"
    c, s = np.cos(pitch), np.sin(pitch)
    T_lc = T_LC @ make_se3(np.array([[1.0, 0, 0], [0, c, s], [0, -s, c]]), [0.0, 0.0, 0.0])
    for d in ("pylon_camera_node", "pylon_camera_node_label_id", "os1_cloud_node_kitti_bin"):
        (seq / d).mkdir(parents=True)
    rng = np.random.default_rng(0)
    for i in range(frames):
        stem = f"frame{i:06d}-{1000 + i // 10}_{(i % 10) * 100:03d}"
        rgb = rng.integers(0, 256, (SH, SW, 3), dtype=np.uint8)
        cv2.imwrite(str(seq / "pylon_camera_node" / f"{stem}.jpg"), rgb)
        if i not in label_missing:
            cv2.imwrite(str(seq / "pylon_camera_node_label_id" / f"{stem}.png"), _labels())
    # Scans: flat ground 1.5 m below the LiDAR (a ring 3..10 m), the object, and a
    # farther point on the object's ray that the object hides.
    ang = np.linspace(0, 2 * np.pi, 720, endpoint=False)
    ground = np.concatenate(
        [
            np.stack([r * np.cos(ang), r * np.sin(ang), np.full_like(ang, -LIDAR_H)], axis=1)
            for r in np.arange(3.0, 10.0, 0.5)
        ]
    )
    obj = transform_points(T_lc, OBJECT_CAM)
    hidden = transform_points(T_lc, 2.0 * OBJECT_CAM)
    scan = np.concatenate([ground, [obj, hidden], np.zeros((5, 3))])  # zeros: no return
    xyzi = np.concatenate([scan, np.ones((len(scan), 1))], axis=1).astype(np.float32)
    for k in range(frames + 1):
        xyzi.tofile(seq / "os1_cloud_node_kitti_bin" / f"{k:06d}.bin")
    # Poses: 1 m per scan along the LiDAR's -x (forward), slowly turning.
    rows = [
        _kitti_row(make_se3(rotation_about_z(0.01 * k), [-1.0 * k, 0.0, 0.0]))
        for k in range(frames + 1)
    ]
    (seq / "poses.txt").write_text("\n".join(rows) + "\n")
    (seq / "camera_info.txt").write_text(f"{SF} {SF} {SC[0]} {SC[1]}\n")
    q = rotation_to_quat(T_lc[:3, :3])
    t = T_lc[:3, 3]
    (seq / "transforms.yaml").write_text(
        "os1_cloud_node-pylon_camera_node:\n"
        f"  q: {{w: {q[0]:.17g}, x: {q[1]:.17g}, y: {q[2]:.17g}, z: {q[3]:.17g}}}\n"
        f"  t: {{x: {t[0]:.17g}, y: {t[1]:.17g}, z: {t[2]:.17g}}}\n"
    )
    return root
