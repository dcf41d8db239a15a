"""A tiny hand-made log (32x24, 4 frames) written with ``LogWriter``: random images and
labels, depth with an unknown band, poses, an ego mask and a BEV map."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from vstrong.geometry import CameraIntrinsics, GridSpec, make_se3, rotation_about_z
from vstrong.logs import BevMap, LogMeta, LogWriter, Ontology, OntologyClass

W, H = 32, 24


def small_meta(**kw) -> LogMeta:
    cam = CameraIntrinsics(width=W, height=H, fx=20.0, fy=20.0, cx=15.5, cy=11.5)
    R = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    onto = Ontology(
        (
            OntologyClass(0, "sky", "ignored"),
            OntologyClass(1, "dirt", "traversable", color=(140, 110, 80)),
            OntologyClass(2, "tree", "non_traversable", lethal=True),
            OntologyClass(3, "tall grass", "non_traversable"),
        )
    )
    return LogMeta(
        camera=cam,
        T_vehicle_camera=make_se3(R, [0.0, 0.0, 1.5]),
        ontology=onto,
        name="tiny",
        source={"made_by": "test"},
        **kw,
    )


def write_small_log(
    path: Path,
    frames: int = 4,
    seed: int = 0,
    meta: LogMeta | None = None,
    image_format: str = "png",
) -> Path:
    rng = np.random.default_rng(seed)
    meta = meta or small_meta()
    with LogWriter(path, meta, image_format=image_format) as w:
        for i in range(frames):
            img = rng.integers(0, 256, size=(H, W, 3), dtype=np.uint8)
            depth = rng.uniform(1, 30, size=(H, W)).astype(np.float32)
            depth[:5] = np.nan
            label = rng.integers(0, 4, size=(H, W))
            w.add_frame(0.5 * i, img, depth, label)
        t = np.arange(0, 0.5 * frames, 0.1)
        T = make_se3(rotation_about_z(0.1 * t), np.stack([2.0 * t, 0 * t, 0 * t], axis=1))
        w.set_poses(t, T)
        mask = np.zeros((H, W), dtype=bool)
        mask[-3:] = True
        w.set_ego_mask(mask)
        grid = GridSpec((-5.0, -5.0), 0.5, (20, 20))
        classes = np.ones((20, 20), dtype=np.uint8)
        classes[5, 5] = 2
        w.set_bev_map(BevMap(grid, classes, classes == 2, np.zeros((20, 20), np.float32)))
    return path
