"""Live runtime: camera frames and odometry in, fused costmaps (Nav2 conventions) out.

Transport-free (no ROS import): the ROS node, ``vstrong replay`` and the benchmark all
drive :class:`Runtime`. See ``docs/deploy.md``.
"""

from vstrong.runtime.core import (
    CostPredictor,
    PoseBuffer,
    RateLimitedLog,
    Runtime,
    flat_ground_depth,
    occupancy_from_cost,
)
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
    "CostPredictor",
    "ImageFrame",
    "PoseBuffer",
    "PoseSample",
    "RateLimitedLog",
    "Runtime",
    "RuntimeConfig",
    "RuntimeOutput",
    "RuntimeStats",
    "flat_ground_depth",
    "occupancy_from_cost",
]
