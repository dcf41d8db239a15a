"""Live runtime: camera frames and odometry in, fused costmaps (Nav2 conventions) out.

Transport-free (no ROS import): the ROS node, ``vstrong replay`` and the benchmark all
drive :class:`Runtime` (one camera) or :class:`RigRuntime` (several cameras fused into
one costmap). See ``docs/deploy.md``.
"""

from vstrong.runtime.core import (
    CostPredictor,
    PoseBuffer,
    RateLimitedLog,
    Runtime,
    flat_ground_depth,
    occupancy_from_cost,
)
from vstrong.runtime.rig import CameraOutput, CameraSpec, RigOutput, RigRuntime
from vstrong.runtime.types import (
    SKIP_REASONS,
    CameraInfo,
    ImageFrame,
    PoseSample,
    RuntimeConfig,
    RuntimeOutput,
    RuntimeStats,
)

__all__ = [
    "SKIP_REASONS",
    "CameraInfo",
    "CameraOutput",
    "CameraSpec",
    "CostPredictor",
    "ImageFrame",
    "PoseBuffer",
    "PoseSample",
    "RateLimitedLog",
    "RigOutput",
    "RigRuntime",
    "Runtime",
    "RuntimeConfig",
    "RuntimeOutput",
    "RuntimeStats",
    "flat_ground_depth",
    "occupancy_from_cost",
]
