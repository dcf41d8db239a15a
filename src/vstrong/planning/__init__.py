"""MPPI over a costmap (pytorch-mppi), the bicycle model, closed-loop rollouts and the
collision protocol. Imports no perception code (models, labels, training, inference)."""

from vstrong.planning.collision import (
    collision_rate,
    densify_path,
    first_collision,
    footprint_collides,
    path_length,
    path_length_ratio,
    success_rate,
)
from vstrong.planning.config import MPPIConfig
from vstrong.planning.cost import CostmapCost, bilinear_lookup, inflate_lethal, make_running_cost
from vstrong.planning.dynamics import BicycleModel
from vstrong.planning.planner import (
    ArcSampler,
    MPPIPlanner,
    NoPathError,
    Rollout,
    rollout_closed_loop,
)

__all__ = [
    "ArcSampler",
    "BicycleModel",
    "CostmapCost",
    "MPPIConfig",
    "MPPIPlanner",
    "NoPathError",
    "Rollout",
    "bilinear_lookup",
    "collision_rate",
    "densify_path",
    "first_collision",
    "footprint_collides",
    "inflate_lethal",
    "make_running_cost",
    "path_length",
    "path_length_ratio",
    "rollout_closed_loop",
    "success_rate",
]
