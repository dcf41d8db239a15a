"""Analytic test scenes: a flat ground plane, optional boxes, rendered by ray casting.

Depth comes from exact ray-plane / ray-box intersections, so footprint labels on these
logs can be predicted by hand.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from vstrong.geometry import (
    CameraIntrinsics,
    interpolate_poses,
    make_se3,
    pixel_grid,
    pixel_rays,
    rotation_about_z,
)
from vstrong.logs import (
    DepthSpec,
    LogMeta,
    LogWriter,
    Ontology,
    OntologyClass,
    VehicleGeometry,
)

PATH, GRASS, BOX, SKY = 1, 2, 3, 4
ONTOLOGY = Ontology(
    (
        OntologyClass(PATH, "dirt", "traversable"),
        OntologyClass(GRASS, "grass", "non_traversable"),
        OntologyClass(BOX, "rock", "non_traversable", lethal=True),
        OntologyClass(SKY, "sky", "ignored"),
    )
)


def level_camera_extrinsics(height: float, x: float = 0.0, pitch: float = 0.0) -> np.ndarray:
    """T_vehicle_camera of a forward-looking camera at (x, 0, height), pitched down."""
    # Columns: camera x (right) = -y_vehicle, camera y (down) = -z, camera z = +x.
    R = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    c, s = np.cos(pitch), np.sin(pitch)
    # Pitch down = rotate about the camera x axis so z tilts towards +y (down).
    R_pitch = np.array([[1.0, 0.0, 0.0], [0.0, c, s], [0.0, -s, c]])
    return make_se3(R @ R_pitch, [x, 0.0, height])


@dataclass
class Scene:
    width: int = 160
    height: int = 120
    fx: float = 100.3
    fy: float = 100.7
    cam_height: float = 1.5
    cam_x: float = 0.0
    pitch: float = 0.0
    distortion: tuple[float, ...] = ()
    track_width: float = 1.6
    path_half_width: float = 2.5
    boxes: list[tuple[float, float, float, float, float]] = field(default_factory=list)
    """(x0, x1, y0, y1, height) world boxes."""
    ego_rows: int = 0
    """Bottom rows marked as ego vehicle."""

    @property
    def camera(self) -> CameraIntrinsics:
        return CameraIntrinsics(
            self.width,
            self.height,
            self.fx,
            self.fy,
            (self.width - 1) / 2 + 0.13,
            (self.height - 1) / 2 + 0.07,
            self.distortion,
        )

    @property
    def T_vehicle_camera(self) -> np.ndarray:
        return level_camera_extrinsics(self.cam_height, self.cam_x, self.pitch)

    def render(
        self, T_world_vehicle: np.ndarray, seed: int = 0
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """RGB, depth (NaN sky) and class labels seen from a vehicle pose."""
        cam = self.camera
        T_wc = T_world_vehicle @ self.T_vehicle_camera
        rays_c = pixel_rays(
            pixel_grid(cam.width, cam.height), cam.K, cam.distortion if cam.has_distortion else None
        )
        d = rays_c @ T_wc[:3, :3].T  # world directions for camera depth s: p = o + s d
        o = T_wc[:3, 3]
        s = np.full(d.shape[:2], np.inf)
        cls = np.full(d.shape[:2], SKY, dtype=np.uint8)
        with np.errstate(divide="ignore", invalid="ignore"):
            s_ground = np.where(d[..., 2] < 0, -o[2] / d[..., 2], np.inf)
        hit = s_ground < s
        s[hit] = s_ground[hit]
        y_ground = o[1] + s_ground * d[..., 1]
        cls[hit] = np.where(np.abs(y_ground[hit]) <= self.path_half_width, PATH, GRASS)
        for x0, x1, y0, y1, hgt in self.boxes:
            lo, hi = np.array([x0, y0, 0.0]), np.array([x1, y1, hgt])
            with np.errstate(divide="ignore", invalid="ignore"):
                t0 = (lo - o) / d
                t1 = (hi - o) / d
            tmin = np.nanmax(np.minimum(t0, t1), axis=-1)
            tmax = np.nanmin(np.maximum(t0, t1), axis=-1)
            box_hit = (tmax >= tmin) & (tmin > 0) & (tmin < s)
            s[box_hit] = tmin[box_hit]
            cls[box_hit] = BOX
        depth = np.where(np.isfinite(s), s, np.nan).astype(np.float32)
        rng = np.random.default_rng(seed)
        colours = np.array(
            [[0, 0, 0], [150, 110, 70], [60, 140, 50], [120, 120, 125], [150, 190, 240]],
            dtype=np.float64,
        )
        img = colours[cls] + rng.normal(0, 6, (*cls.shape, 3))
        return np.clip(img, 0, 255).astype(np.uint8), depth, cls

    def ego_mask(self) -> np.ndarray:
        m = np.zeros((self.height, self.width), dtype=bool)
        if self.ego_rows:
            m[-self.ego_rows :] = True
        return m

    def meta(self) -> LogMeta:
        return LogMeta(
            camera=self.camera,
            T_vehicle_camera=self.T_vehicle_camera,
            ontology=ONTOLOGY,
            vehicle=VehicleGeometry(track_width=self.track_width),
            depth=DepthSpec("npy"),
        )


def straight_poses(
    n: int, speed: float = 2.0, rate: float = 10.0, x0: float = 0.0
) -> tuple[np.ndarray, np.ndarray]:
    """(n,) times and (n, 4, 4) poses of a straight drive along world +x."""
    t = np.arange(n) / rate
    T = make_se3(
        np.broadcast_to(np.eye(3), (n, 3, 3)),
        np.stack([x0 + speed * t, np.zeros(n), np.zeros(n)], axis=1),
    )
    return t, T


def path_poses(xy: np.ndarray, rate: float = 10.0) -> tuple[np.ndarray, np.ndarray]:
    """Poses along a polyline of (n, 2) points, heading along the tangent."""
    tangent = np.gradient(xy, axis=0)
    yaw = np.arctan2(tangent[:, 1], tangent[:, 0])
    T = make_se3(rotation_about_z(yaw), np.concatenate([xy, np.zeros((len(xy), 1))], axis=1))
    return np.arange(len(xy)) / rate, T


def write_log(
    path: Path,
    scene: Scene,
    times: np.ndarray,
    poses: np.ndarray,
    frame_times: list[float],
    labels: bool = True,
) -> Path:
    """Render frames at ``frame_times`` (poses interpolated from the table) into a log."""
    with LogWriter(path, scene.meta()) as w:
        for k, ft in enumerate(frame_times):
            T = interpolate_poses(times, poses, np.array(ft))
            rgb, depth, cls = scene.render(T, seed=k)
            w.add_frame(ft, rgb, depth, cls if labels else None)
        w.set_poses(times, poses)
        if scene.ego_rows:
            w.set_ego_mask(scene.ego_mask())
    return path


def project_by_hand(scene: Scene, x: float, y: float) -> tuple[float, float]:
    """Pixel of a ground point (vehicle frame, level camera at the origin pose)."""
    cam = scene.camera
    Z, X, Y = x - scene.cam_x, -y, scene.cam_height
    return cam.cx + cam.fx * X / Z, cam.cy + cam.fy * Y / Z
