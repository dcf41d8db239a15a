"""Costmap configuration and the vehicle-centred grid."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

from vstrong.costmap.levels import (
    DEFAULT_LETHAL_PROBABILITY,
    UNCERTAINTY_POLICIES,
    lethal_probability_problem,
)
from vstrong.geometry import GridSpec
from vstrong.utils.config import ConfigFieldError

MAX_GRID_CELLS = 4096 * 4096
"""Most cells a costmap grid may have (16.8 M: e.g. 800 m x 800 m at 0.2 m, or 200 m x
200 m at 5 cm). Every frame fuses into float64 arrays of this size and a ROS
OccupancyGrid carries one byte per cell, so a larger grid is a mistake in the extent or
the resolution, refused here before anything is allocated."""


@dataclass(frozen=True)
class CostmapConfig:
    """How pixel costs become a bird's-eye costmap (vehicle frame: x forward, y left, z up)."""

    extent_x: float = 40.0
    """Grid length along the vehicle x axis (forward), metres."""
    extent_y: float = 40.0
    """Grid width along the vehicle y axis (left), metres."""
    resolution: float = 0.2
    """Cell side, metres."""
    forward_offset: float = 0.0
    """x of the grid centre in the vehicle frame. 0 (default) puts the vehicle at the
    centre, which a rolling (fused) map needs when the vehicle turns; e.g. 15 with
    extent_x 40 keeps 35 m ahead and 5 m behind for a single forward camera."""
    aggregation: Literal["mean", "max"] = "mean"
    """How the pixels falling into one cell combine: their mean cost, or the maximum
    (pessimistic: one costly pixel makes the cell costly)."""
    max_range: float = 30.0
    """Pixels whose point is further than this horizontally from the vehicle origin are
    dropped (stereo / learned costs degrade with range)."""
    min_height: float = -1.5
    """Lower edge of the height band (vehicle-frame z, metres) of points that are
    projected; below it are depth outliers."""
    max_height: float = 2.0
    """Upper edge of the height band: points above it (canopy, overhangs the vehicle
    passes under) say nothing about the ground cell."""
    lethal_probability: float = DEFAULT_LETHAL_PROBABILITY
    """Cost at or above which a cell is lethal, in (0, 1]: published as 100 in the
    OccupancyGrid (below it the cost stays graded, at most 99), black in the map_server
    PGM, and a collision for the planner (:mod:`vstrong.costmap.levels`). The cost is the
    model's calibrated probability that the terrain is not traversable; 0.5 was measured
    as the knee on the synthetic worlds and the real frames (0.4 gains little recall, 0.6
    loses much; docs/deploy.md)."""

    uncertainty_policy: Literal["ignore", "cost", "lethal", "unknown"] = "cost"
    """What a cell the model is uncertain about becomes in the published costmap (for a
    model with a feature memory; :func:`vstrong.costmap.levels.apply_uncertainty`):
    ``ignore`` (its cost as it is; the uncertainty is published on its own grid),
    ``cost`` (raised toward lethal by the uncertainty), ``lethal`` or ``unknown`` (-1)
    when the uncertainty reaches ``uncertainty_threshold``. ``cost`` is the default: on
    worlds with unfamiliar boulders on the driven line (forest-hazards) it lowered the
    MPPI collision rate in four measurements of four, at about the same success rate,
    changed nothing on familiar worlds, and never walls the robot in as ``lethal`` can
    (docs/model.md)."""
    uncertainty_threshold: float = 0.5
    """Uncertainty at or above which ``lethal`` and ``unknown`` act, in (0, 1]."""

    def __post_init__(self) -> None:
        # ConfigFieldError (a UserError and a ValueError) names the key of the bad value.
        for name in ("extent_x", "extent_y", "resolution", "max_range"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ConfigFieldError(name, f"must be a positive number, got {value}")
        cols = max(1, round(self.extent_x / self.resolution))
        rows = max(1, round(self.extent_y / self.resolution))
        if rows * cols > MAX_GRID_CELLS:
            # Named by the extent, the usual culprit (a resolution below a millimetre is
            # as rare as an extent of a thousand kilometres is common as a typo).
            key = "extent_x" if cols >= rows else "extent_y"
            raise ConfigFieldError(
                key,
                f"{self.extent_x:g} m x {self.extent_y:g} m at resolution "
                f"{self.resolution:g} m is {cols} x {rows} = {rows * cols:.3g} cells, more than "
                f"the {MAX_GRID_CELLS} a costmap may have: a smaller extent or a coarser "
                "resolution",
            )
        if self.aggregation not in ("mean", "max"):
            raise ConfigFieldError(
                "aggregation", f"must be 'mean' or 'max', got {self.aggregation!r}"
            )
        if not math.isfinite(self.forward_offset):
            raise ConfigFieldError(
                "forward_offset", f"must be a finite number, got {self.forward_offset}"
            )
        problem = lethal_probability_problem(self.lethal_probability)
        if problem is not None:
            raise ConfigFieldError("lethal_probability", problem)
        if self.uncertainty_policy not in UNCERTAINTY_POLICIES:
            raise ConfigFieldError(
                "uncertainty_policy",
                f"must be one of {', '.join(UNCERTAINTY_POLICIES)}, got "
                f"{self.uncertainty_policy!r}",
            )
        t = self.uncertainty_threshold
        if isinstance(t, bool) or not isinstance(t, int | float) or not 0 < t <= 1:
            raise ConfigFieldError("uncertainty_threshold", f"must be in (0, 1], got {t!r}")
        if not self.min_height < self.max_height:
            raise ConfigFieldError(
                "min_height",
                f"must be below max_height ({self.max_height}), got {self.min_height}",
            )


def vehicle_grid(config: CostmapConfig | None = None) -> GridSpec:
    """The vehicle-frame grid of a config.

    Columns run along vehicle x (forward), rows along vehicle y (left); the grid is
    centred at (forward_offset, 0), so with the defaults the vehicle origin sits at the
    centre of a 200 x 200 grid of 0.2 m cells spanning [-20, 20) m on both axes.

    Returns:
        GridSpec with shape (round(extent_y / res), round(extent_x / res)).
    """
    c = config or CostmapConfig()
    cols = max(1, round(c.extent_x / c.resolution))
    rows = max(1, round(c.extent_y / c.resolution))
    origin = (c.forward_offset - 0.5 * cols * c.resolution, -0.5 * rows * c.resolution)
    return GridSpec(origin=origin, resolution=c.resolution, shape=(rows, cols))
