"""Small fixtures of the runtime tests: a scripted predictor and a downward camera whose
ground footprint is known by hand."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from vstrong.costmap import CostmapConfig
from vstrong.geometry import make_se3
from vstrong.runtime import CameraInfo, ImageFrame, RuntimeConfig

W, H = 64, 48
F = 50.0
HEIGHT = 1.5
"""The downward camera's height above the ground: every flat-ground depth is this."""

# Optical axes in the base frame: x_cam -> -y_base, y_cam -> -x_base, z_cam -> -z_base
# (looking straight down, image "up" towards +x).
R_DOWN = np.array([[0.0, -1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])


def camera(w: int = W, h: int = H, f: float = F, frame_id: str = "cam") -> CameraInfo:
    K = np.array([[f, 0.0, (w - 1) / 2], [0.0, f, (h - 1) / 2], [0.0, 0.0, 1.0]])
    return CameraInfo(w, h, K, frame_id=frame_id)


def down_camera(x: float = 0.0, y: float = 0.0) -> np.ndarray:
    """T_base_camera of a camera HEIGHT m above (x, y) of the base frame, looking down."""
    return make_se3(R_DOWN, [x, y, HEIGHT])


def small_config(**kw: object) -> RuntimeConfig:
    """An 8 m x 8 m rolling map of 0.5 m cells (16 x 16)."""
    return RuntimeConfig(costmap=CostmapConfig(extent_x=8.0, extent_y=8.0, resolution=0.5), **kw)


@dataclass
class Pred:
    cost: np.ndarray


class ScriptedPredictor:
    """Returns ``cost_fn(image)`` as the cost and records every call."""

    def __init__(self, cost_fn: Callable[[np.ndarray], np.ndarray] | None = None) -> None:
        self.cost_fn = cost_fn or (lambda img: np.full(img.shape[:2], 0.3, np.float32))
        self.calls: list[np.ndarray] = []

    def __call__(self, image: np.ndarray) -> Pred:
        self.calls.append(image)
        return Pred(np.asarray(self.cost_fn(image), dtype=np.float32))


def frame(stamp: float, cam: CameraInfo | None = None, value: int = 0) -> ImageFrame:
    cam = cam or camera()
    return ImageFrame(stamp, np.full((cam.height, cam.width, 3), value, np.uint8), cam)
