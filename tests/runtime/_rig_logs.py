"""A small two-camera rig log for the runtime, replay and node tests."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from vstrong.geometry import CameraIntrinsics, make_se3
from vstrong.logs import LogMeta, LogWriter
from vstrong.logs.format import rig_camera

W, H = 64, 48
CAM = CameraIntrinsics(width=W, height=H, fx=40.0, fy=40.0, cx=31.5, cy=23.5)


def tilted_camera(yaw: float, height: float = 1.2, pitch: float = 0.5) -> np.ndarray:
    """T_vehicle_camera of an optical camera ``height`` m up, yawed by ``yaw`` (0 = ahead)
    and pitched down by ``pitch`` rad, so it sees the ground a few metres away."""
    # optical z forward, x right, y down -> vehicle x forward, y left, z up
    body = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    cp, sp = np.cos(pitch), np.sin(pitch)
    r_pitch = np.array([[cp, 0.0, sp], [0.0, 1.0, 0.0], [-sp, 0.0, cp]])
    cy, sy = np.cos(yaw), np.sin(yaw)
    r_yaw = np.array([[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]])
    return make_se3(r_yaw @ r_pitch @ body, [0.0, 0.0, height])


def write_rig_log(
    out: Path, n_frames: int = 4, mask_front: bool = True, tail_s: float = 0.1
) -> Path:
    """A log of cameras ``front`` (ahead, with an ego mask on its bottom rows) and ``rear``
    (behind), ``n_frames`` frames each 0.1 s apart (rear 0.02 s later), no depth (flat
    ground), driving forward at 1 m/s; poses every 0.05 s from 0.1 s before the first frame
    to about ``tail_s`` after the last front frame."""
    cams = (
        rig_camera("front", CAM, tilted_camera(0.0)),
        rig_camera("rear", CAM, tilted_camera(np.pi)),
    )
    meta = LogMeta(
        camera=CAM,
        T_vehicle_camera=cams[0].T_vehicle_camera,
        name="rig",
        cameras=cams,
        camera_name="front",
    )
    rng = np.random.default_rng(0)
    nan = np.full((H, W), np.nan, np.float32)
    with LogWriter(out, meta) as w:
        for i in range(n_frames):
            for name, dt in (("front", 0.0), ("rear", 0.02)):
                img = rng.integers(0, 255, (H, W, 3), dtype=np.uint8)
                w.add_frame(1.0 + 0.1 * i + dt, img, nan, camera=name)
        times = np.arange(0.9, 1.0 + 0.1 * n_frames + tail_s, 0.05)
        poses = np.stack([make_se3(np.eye(3), [t - 0.9, 0.0, 0.0]) for t in times])
        w.set_poses(times, poses)
        if mask_front:
            mask = np.zeros((H, W), bool)
            mask[-6:] = True
            w.set_ego_mask(mask, camera="front")
    return out
