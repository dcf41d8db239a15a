"""The one mapping from cost to published grid values: lethal, graded, unknown.

A cost c in [0, 1] (NaN or any other non-finite value: unknown) becomes

============================  ==========================  ==========================
cost                          nav_msgs/OccupancyGrid      map_server PGM pixel
============================  ==========================  ==========================
non-finite (unknown)          -1                          205 (``UNKNOWN_PGM``)
c >= lethal_probability       100 (lethal)                0 (black: occupied)
c < lethal_probability        min(round(100 c), 99)       round(255 (1 - c)), never
                                                          darker than the lightest
                                                          pixel map_server reads as
                                                          occupied, never 205
============================  ==========================  ==========================

(costs outside [0, 1] are clipped first). **Lethal means lethal**: a grid value of 100,
or a pixel map_server reads as occupied, is always a cost at or above
``lethal_probability``, and every such cost is one. Below it the cost stays graded and
never reaches 100, so a consumer that thresholds at 100 (Nav2's
``lethal_cost_threshold: 100``) sees exactly the lethal cells as lethal. Every producer
(the runtime's OccupancyGrid, hence replay bags and the ROS 1 node; the map_server
export) and the planner's lethal cells go through this module; nothing else turns a cost
into 0..100 or a PGM value.

**map_server** (``negate: 0``) reads pixel p as occupancy (255 - p) / 255 and, in
``mode: trinary``, calls a cell occupied when occupancy > ``occupied_thresh``, free when
occupancy < ``free_thresh``, unknown otherwise. :func:`map_server_thresholds` puts
``occupied_thresh`` half a pixel level above the darkest graded pixel (within 1/510 of
``lethal_probability``), so the lethal pixel 0 reads as occupied and no graded pixel
does, whichever way a reader rounds; ``free_thresh`` (0.196, map_saver's) stays below
the unknown pixel's occupancy 50/255 = 0.19608, so unknown is never read as free.
Graded costs between ``free_thresh`` and ``lethal_probability`` read as unknown in
map_server's trinary mode (its three values cannot carry them); their pixels keep the
cost for :func:`vstrong.costmap.export.load_map_server`.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

DEFAULT_LETHAL_PROBABILITY = 0.5
"""Default cost at or above which a cell is lethal. The cost is a calibrated probability
that the terrain is not traversable, and 0.5 was chosen by measurement (lethal recall
against false-lethal rate on unseen synthetic worlds and on every real frame, seeds 0-2):
it is the knee, where 0.4 gains at most 0.10 recall and 0.6 loses up to 0.33
(docs/real-images.md). ``CostmapConfig.lethal_probability`` and
``MPPIConfig.lethal_probability`` both default to it."""

OCC_UNKNOWN = -1
"""OccupancyGrid value of an unknown cell."""
OCC_LETHAL = 100
"""OccupancyGrid value of a lethal cell (cost >= lethal_probability), and only of one."""
OCC_MAX_GRADED = 99
"""Largest OccupancyGrid value of a cell below the lethal probability."""

UNKNOWN_PGM = 205
"""map_server pixel of an unknown cell (map_saver's; occupancy 50/255 = 0.196)."""
LETHAL_PGM = 0
"""map_server pixel of a lethal cell (black, occupancy 1)."""
MAP_SAVER_FREE_THRESH = 0.196
"""map_saver's ``free_thresh``: just below the unknown pixel's occupancy 50/255."""


def lethal_probability_problem(value: object) -> str | None:
    """Why ``value`` is not a usable lethal probability (a number in (0, 1]), or None.

    The one check: ``CostmapConfig``, ``MPPIConfig`` and the functions below use it, so
    every place that takes the setting refuses the same values with the same words.
    """
    if isinstance(value, bool) or not isinstance(value, int | float):
        return f"must be a number in (0, 1], got {value!r}"
    if not (math.isfinite(value) and 0 < value <= 1):
        return f"must be a number in (0, 1], got {value}"
    return None


def _checked(lethal_probability: float) -> float:
    problem = lethal_probability_problem(lethal_probability)
    if problem is not None:
        raise ValueError(f"lethal_probability {problem}")
    return float(lethal_probability)


def _known_clipped(cost: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
    """(cost clipped to [0, 1] with unknown cells 0, unknown mask), same shape."""
    raw = np.asarray(cost, dtype=np.float64)
    unknown = ~np.isfinite(raw)
    return np.clip(np.where(unknown, 0.0, raw), 0.0, 1.0), unknown


def lethal_mask(
    cost: ArrayLike, lethal_probability: float = DEFAULT_LETHAL_PROBABILITY
) -> NDArray[np.bool_]:
    """Cells that are lethal: finite cost (clipped to [0, 1]) >= ``lethal_probability``.

    Args:
        cost: costs of any shape, NaN / non-finite unknown (never lethal here).
        lethal_probability: in (0, 1].

    Returns:
        bool array of the same shape; exactly the cells :func:`occupancy_values` writes
        as 100.
    """
    lp = _checked(lethal_probability)
    c, unknown = _known_clipped(cost)
    return (c >= lp) & ~unknown


def occupancy_values(
    cost: ArrayLike, lethal_probability: float = DEFAULT_LETHAL_PROBABILITY
) -> NDArray[np.int8]:
    """nav_msgs/OccupancyGrid values of costs (see the module table).

    Args:
        cost: costs of any shape in [0, 1] (clipped), NaN / non-finite unknown.
        lethal_probability: in (0, 1].

    Returns:
        int8 array of the same shape: 100 where lethal, min(round(100 c), 99) below,
        -1 unknown.
    """
    lp = _checked(lethal_probability)
    c, unknown = _known_clipped(cost)
    graded = np.minimum(np.rint(100.0 * c), OCC_MAX_GRADED)
    out = np.where(c >= lp, OCC_LETHAL, graded).astype(np.int8)
    out[unknown] = OCC_UNKNOWN
    return out


def darkest_graded_pgm(lethal_probability: float = DEFAULT_LETHAL_PROBABILITY) -> int:
    """Smallest map_server pixel a graded (below-lethal) cost is written as: the darkest
    p whose occupancy (255 - p) / 255 is below ``lethal_probability`` (at least 1, so it
    is never the lethal pixel 0)."""
    lp = _checked(lethal_probability)
    return int(min(255, max(1, math.floor(255.0 * (1.0 - lp)) + 1)))


def pgm_values(
    cost: ArrayLike, lethal_probability: float = DEFAULT_LETHAL_PROBABILITY
) -> NDArray[np.uint8]:
    """map_server (``negate: 0``) pixel values of costs (see the module table).

    Graded costs are ``round(255 (1 - c))``, raised to :func:`darkest_graded_pgm` when
    darker, and moved to the nearer of 204 / 206 (206 if 204 is too dark) when they
    would be the unknown value 205.

    Args:
        cost: costs of any shape in [0, 1] (clipped), NaN / non-finite unknown.
        lethal_probability: in (0, 1].

    Returns:
        uint8 array of the same shape (grid order: not flipped into image rows).
    """
    lp = _checked(lethal_probability)
    c, unknown = _known_clipped(cost)
    floor = darkest_graded_pgm(lp)
    exact = 255.0 * (1.0 - c)
    p = np.maximum(np.rint(exact), floor)
    clash = p == UNKNOWN_PGM
    below = UNKNOWN_PGM - 1 if floor <= UNKNOWN_PGM - 1 else UNKNOWN_PGM + 1
    p = np.where(clash, np.where(exact < UNKNOWN_PGM, below, UNKNOWN_PGM + 1), p)
    p = np.where(c >= lp, LETHAL_PGM, p)
    p[unknown] = UNKNOWN_PGM
    return p.astype(np.uint8)


def map_server_thresholds(
    lethal_probability: float = DEFAULT_LETHAL_PROBABILITY,
    free_thresh: float = MAP_SAVER_FREE_THRESH,
) -> tuple[float, float]:
    """The YAML's ``(occupied_thresh, free_thresh)`` for :func:`pgm_values` output.

    ``occupied_thresh`` lies half a pixel level above the darkest graded pixel's
    occupancy, so map_server (occupied when occupancy > occupied_thresh) reads exactly
    the lethal cells as occupied. ``free_thresh`` is the given one, lowered to
    ``occupied_thresh`` when the lethal probability is below it (thresholds in that
    order; then unknown cells read as occupied, never free).

    Args:
        lethal_probability: in (0, 1].
        free_thresh: in [0, 50/255): occupancy below it reads as free; above 50/255 the
            unknown pixel 205 would read as free, which is refused.

    Returns:
        (occupied_thresh, free_thresh).
    """
    unknown_occ = (255 - UNKNOWN_PGM) / 255.0
    if not (math.isfinite(free_thresh) and 0 <= free_thresh < unknown_occ):
        raise ValueError(
            f"free_thresh must be in [0, {unknown_occ:.5f}) so the unknown pixel "
            f"{UNKNOWN_PGM} is never read as free, got {free_thresh}"
        )
    occupied = (255 - darkest_graded_pgm(lethal_probability) + 0.5) / 255.0
    return occupied, min(float(free_thresh), occupied)


UNCERTAINTY_POLICIES = ("ignore", "cost", "lethal", "unknown")
"""What an uncertain cell of the costmap becomes (:func:`apply_uncertainty`)."""


def apply_uncertainty(
    cost: ArrayLike,
    uncertainty: ArrayLike,
    policy: str,
    lethal_probability: float = DEFAULT_LETHAL_PROBABILITY,
    threshold: float = 0.5,
) -> NDArray[np.float32]:
    """The cost a cell publishes given its uncertainty (both ``(...)`` in [0, 1], NaN
    unknown; a NaN uncertainty leaves the cost as it is).

    - ``ignore``: the cost unchanged.
    - ``cost``: raised toward the lethal level by the uncertainty,
      ``c + u * max(lethal_probability - c, 0)``: an unfamiliar cell (u = 1) is lethal,
      a familiar one (u = 0) keeps its cost, and a cost already at or above lethal stays.
    - ``lethal``: lethal (``max(c, lethal_probability)``) where ``u >= threshold``.
    - ``unknown``: unknown (NaN, published as -1) where ``u >= threshold``.

    Returns float32 costs, NaN unknown, for :func:`occupancy_values` and the planner.
    """
    if policy not in UNCERTAINTY_POLICIES:
        raise ValueError(
            f"uncertainty policy must be one of {', '.join(UNCERTAINTY_POLICIES)}, got {policy!r}"
        )
    lp = _checked(lethal_probability)
    c = np.asarray(cost, dtype=np.float64)
    u = np.asarray(uncertainty, dtype=np.float64)
    if c.shape != u.shape:
        raise ValueError(f"cost {c.shape} and uncertainty {u.shape} differ in shape")
    known = np.isfinite(u)
    uu = np.where(known, np.clip(u, 0.0, 1.0), 0.0)
    if policy == "ignore":
        out = c
    elif policy == "cost":
        out = c + uu * np.maximum(lp - c, 0.0)
    else:
        high = known & (uu >= threshold)
        out = np.where(high, np.maximum(c, lp) if policy == "lethal" else np.nan, c)
    return out.astype(np.float32)
