"""Pixel costs to bird's-eye costmaps: projection, nearest filling, fusion, export."""

from vstrong.costmap.config import CostmapConfig, vehicle_grid
from vstrong.costmap.export import (
    costmap_to_pgm_values,
    load_map_server,
    load_npz,
    save_map_server,
    save_npz,
    to_occupancy_grid,
)
from vstrong.costmap.fill import fill_nearest
from vstrong.costmap.fusion import RollingCostmap, resample_to_vehicle
from vstrong.costmap.levels import (
    DEFAULT_LETHAL_PROBABILITY,
    OCC_LETHAL,
    OCC_MAX_GRADED,
    OCC_UNKNOWN,
    UNKNOWN_PGM,
    lethal_mask,
    map_server_thresholds,
    occupancy_values,
    pgm_values,
)
from vstrong.costmap.projection import BevProjector, project_to_bev

__all__ = [
    "DEFAULT_LETHAL_PROBABILITY",
    "OCC_LETHAL",
    "OCC_MAX_GRADED",
    "OCC_UNKNOWN",
    "UNKNOWN_PGM",
    "BevProjector",
    "CostmapConfig",
    "RollingCostmap",
    "costmap_to_pgm_values",
    "fill_nearest",
    "lethal_mask",
    "load_map_server",
    "load_npz",
    "map_server_thresholds",
    "occupancy_values",
    "pgm_values",
    "project_to_bev",
    "resample_to_vehicle",
    "save_map_server",
    "save_npz",
    "to_occupancy_grid",
    "vehicle_grid",
]
