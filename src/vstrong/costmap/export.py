"""Costmap files: ROS map_server (PGM + YAML) and NPZ.

Every cost-to-value mapping here is :mod:`vstrong.costmap.levels`' (one definition, one
``lethal_probability``, normally ``CostmapConfig.lethal_probability``).

**map_server** (ROS 1 ``map_server`` / ROS 2 ``nav2_map_server``): ``<stem>.pgm`` is an
8-bit binary (P5) greyscale image whose *bottom-left* pixel is the cell at ``origin``
(so grid row 0, the lowest y, is the last image row), and ``<stem>.yaml`` holds::

    image: <stem>.pgm        # relative to the YAML
    resolution: 0.2          # metres per pixel
    origin: [x, y, 0.0]      # pose of the bottom-left pixel's outer corner (yaw 0)
    negate: 0
    occupied_thresh: 0.5     # from lethal_probability (0.5 here), see below
    free_thresh: 0.196
    mode: trinary

With ``negate: 0`` map_server reads a pixel p (0..255) as occupancy (255 - p) / 255. A
lethal cell (cost >= ``lethal_probability``) is written black (0, occupancy 1); a graded
cost c below it as p = round(255 (1 - c)), never darker than the darkest pixel whose
occupancy is below ``lethal_probability``; ``occupied_thresh`` sits half a pixel level
above that one (:func:`vstrong.costmap.levels.map_server_thresholds`), so map_server's
trinary reading (occupied when occupancy > occupied_thresh) marks exactly the lethal
cells occupied. Unknown (NaN) cells are written as 205, map_saver's unknown value
(occupancy 0.19608, above ``free_thresh`` 0.196, so never read as free). To keep 205
unambiguous, a known cost that would round to 205 is written as 204 or 206, whichever is
nearer. :func:`load_map_server` reads 205 back as NaN and a pixel as cost = occupancy:
graded costs within 1.5 / 255 < 0.006 (2 / 255 for a ``lethal_probability`` in
(0.196, 0.2], where 205 would be the darkest graded level) and still below
``lethal_probability``, lethal cells as 1.0.

**nav_msgs/OccupancyGrid** (ROS 1 and 2, what Nav2 / costmap_2d consume): ``info.origin``
is the pose of the outer (bottom-left) corner of cell (0, 0), the same corner as
:class:`~vstrong.geometry.GridSpec` ``origin``; ``data[row * width + col]`` is the cell
whose lower-left corner is ``origin + (col, row) * resolution``, so rows grow with +y,
which is GridSpec's row order: the message needs **no flip**, only ``reshape(-1)``
(only the map_server *image* is flipped, because image row 0 is the top). Values
(:func:`to_occupancy_grid`): **100 lethal** (cost >= ``lethal_probability``),
min(round(100 c), 99) below it, -1 for unknown; a non-finite cost is unknown, never free.
Nav2's StaticLayer reads a cell value v as :func:`nav2_static_layer_cost` does (254
lethal, 255 no information): with ``lethal_cost_threshold: 100`` exactly the lethal
cells are lethal in both its trinary and its graded reading, and with
``trinary_costmap: false`` the graded cost survives as ``v / 100 * 254``.

**NPZ**: ``costmap`` float32 (rows, cols) with NaN unknown, ``origin`` (2,) float64,
``resolution`` () float64, optional ``counts`` (rows, cols); rows grow with +y as in
:class:`~vstrong.geometry.GridSpec`. Lossless. Both writers are atomic.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike, NDArray

from vstrong.costmap.levels import (
    DEFAULT_LETHAL_PROBABILITY,
    MAP_SAVER_FREE_THRESH,
    UNKNOWN_PGM,
    map_server_thresholds,
    occupancy_values,
    pgm_values,
)
from vstrong.geometry import GridSpec
from vstrong.utils.atomic import atomic_write_bytes, atomic_write_text

PathLike = str | os.PathLike[str]


def costmap_to_pgm_values(
    costmap: ArrayLike, lethal_probability: float = DEFAULT_LETHAL_PROBABILITY
) -> NDArray[np.uint8]:
    """(rows, cols) costs in [0, 1] (NaN unknown) to map_server pixel values, grid order
    (not yet flipped): :func:`vstrong.costmap.levels.pgm_values`."""
    return pgm_values(costmap, lethal_probability)


def to_occupancy_grid(
    costmap: ArrayLike, lethal_probability: float = DEFAULT_LETHAL_PROBABILITY
) -> NDArray[np.int8]:
    """nav_msgs/OccupancyGrid data: 100 where cost >= ``lethal_probability``,
    min(round(100 c), 99) below, -1 unknown (NaN or any other non-finite cost);
    (rows, cols) row-major starting at the origin cell (no flip; ``.reshape(-1)`` is the
    message's ``data``). :func:`vstrong.costmap.levels.occupancy_values`."""
    return occupancy_values(costmap, lethal_probability)


NAV2_LETHAL = 254
"""Nav2 / costmap_2d ``LETHAL_OBSTACLE``."""
NAV2_NO_INFORMATION = 255
"""Nav2 / costmap_2d ``NO_INFORMATION`` (unknown)."""
NAV2_FREE = 0
"""Nav2 / costmap_2d ``FREE_SPACE``."""


NAV2_INSCRIBED = 253
"""Nav2 / costmap_2d ``INSCRIBED_INFLATED_OBSTACLE``."""


def nav2_static_layer_cost(
    occupancy: ArrayLike,
    lethal_cost_threshold: int = 100,
    trinary_costmap: bool = False,
    track_unknown_space: bool = True,
    unknown_cost_value: int = -1,
    inscribed_obstacle_cost_value: int | None = None,
) -> NDArray[np.uint8]:
    """The Nav2 costmap cell values a StaticLayer makes of OccupancyGrid data.

    Mirrors ``nav2_costmap_2d::StaticLayer::interpretValue`` (the same rule as ROS 1
    costmap_2d): the int8 value is read as an unsigned char (-1 -> 255), then

    - ``unknown_cost_value`` (-1): NO_INFORMATION (255) when ``track_unknown_space``,
      else FREE (0);
    - ``inscribed_obstacle_cost_value`` (Nav2 versions that have this parameter,
      default 99; None: versions without it): INSCRIBED (253), in both readings;
    - ``>= lethal_cost_threshold``: LETHAL (254);
    - otherwise FREE (0) with ``trinary_costmap``, else ``int(v / threshold * 254)``
      (truncated, as the C++ double-to-uchar conversion does).

    Args:
        occupancy: int OccupancyGrid values (any shape), -1..100.
        lethal_cost_threshold, trinary_costmap, track_unknown_space, unknown_cost_value,
        inscribed_obstacle_cost_value: the StaticLayer / costmap parameters of the same
            names.

    Returns:
        uint8 array of the same shape.
    """
    v = np.asarray(occupancy).astype(np.int64) & 0xFF  # int8 -> unsigned char
    unknown_u8 = int(unknown_cost_value) & 0xFF
    scaled = np.floor(v.astype(np.float64) / lethal_cost_threshold * NAV2_LETHAL)
    out = np.where(trinary_costmap, NAV2_FREE, scaled)
    out = np.where(v >= lethal_cost_threshold, NAV2_LETHAL, out)
    if inscribed_obstacle_cost_value is not None:
        out = np.where(v == int(inscribed_obstacle_cost_value) & 0xFF, NAV2_INSCRIBED, out)
    out = np.where(v == unknown_u8, NAV2_NO_INFORMATION if track_unknown_space else NAV2_FREE, out)
    return out.astype(np.uint8)


def save_map_server(
    costmap: ArrayLike,
    grid: GridSpec,
    path_stem: PathLike,
    lethal_probability: float = DEFAULT_LETHAL_PROBABILITY,
    free_thresh: float = MAP_SAVER_FREE_THRESH,
) -> tuple[Path, Path]:
    """Write ``<stem>.pgm`` and ``<stem>.yaml`` (see the module doc).

    Args:
        costmap: (rows, cols) float cost in [0, 1], NaN unknown.
        grid: its grid (shape must match).
        path_stem: path without suffix.
        lethal_probability: cost at or above which a cell is lethal (written black);
            normally ``CostmapConfig.lethal_probability``. The YAML's
            ``occupied_thresh`` follows from it
            (:func:`vstrong.costmap.levels.map_server_thresholds`).
        free_thresh: the YAML's ``free_thresh``, below 50/255 so that unknown (205) is
            never read as free.

    Returns:
        (pgm path, yaml path).
    """
    c = np.asarray(costmap)
    if c.shape != grid.shape:
        raise ValueError(f"costmap {c.shape} does not match grid {grid.shape}")
    occupied_thresh, free_thresh = map_server_thresholds(lethal_probability, free_thresh)
    stem = Path(path_stem)
    pgm, yml = stem.with_name(stem.name + ".pgm"), stem.with_name(stem.name + ".yaml")
    # Image row 0 is the top = highest y.
    pixels = np.flipud(costmap_to_pgm_values(c, lethal_probability))
    rows, cols = grid.shape
    header = f"P5\n# vstrong costmap, resolution {grid.resolution} m\n{cols} {rows}\n255\n"
    atomic_write_bytes(pgm, header.encode("ascii") + np.ascontiguousarray(pixels).tobytes())
    text = (
        f"image: {pgm.name}\n"
        f"resolution: {float(grid.resolution)!r}\n"
        f"origin: [{float(grid.origin[0])!r}, {float(grid.origin[1])!r}, 0.0]\n"
        "negate: 0\n"
        f"occupied_thresh: {float(occupied_thresh)!r}\n"
        f"free_thresh: {float(free_thresh)!r}\n"
        "mode: trinary\n"
    )
    atomic_write_text(yml, text)
    return pgm, yml


def _read_pgm(path: Path) -> NDArray[np.uint8]:
    data = path.read_bytes()
    # Header: magic, width, height, maxval, separated by whitespace, '#' comments allowed.
    tokens: list[bytes] = []
    pos = 0
    while len(tokens) < 4:
        m = re.compile(rb"\s*(#[^\n]*\n)?").match(data, pos)
        if m and m.end() > pos:
            pos = m.end()
            continue
        m = re.compile(rb"\S+").match(data, pos)
        if not m:
            raise ValueError(f"{path}: truncated PGM header")
        tokens.append(m.group())
        pos = m.end()
    if tokens[0] != b"P5":
        raise ValueError(f"{path}: not a binary PGM (P5), magic {tokens[0]!r}")
    width, height, maxval = (int(t) for t in tokens[1:])
    if maxval > 255:
        raise ValueError(f"{path}: 16-bit PGM is not supported")
    pos += 1  # the single whitespace after maxval
    pixels = np.frombuffer(data, dtype=np.uint8, count=width * height, offset=pos)
    return pixels.reshape(height, width)


def load_map_server(yaml_path: PathLike) -> tuple[NDArray[np.float32], GridSpec]:
    """Read a map_server YAML + image back as (costmap (rows, cols) float32, grid).

    Cost = occupancy = (255 - p) / 255 (p / 255 with ``negate: 1``); 205 is NaN (only
    for ``negate: 0``, the value :func:`save_map_server` reserves). A non-zero origin yaw
    is rejected (GridSpec is axis-aligned).
    """
    import yaml

    yml = Path(yaml_path)
    meta = yaml.safe_load(yml.read_text())
    origin = [float(v) for v in meta["origin"]]
    if len(origin) > 2 and origin[2] != 0:
        raise ValueError(f"{yml}: rotated map origins (yaw {origin[2]}) are not supported")
    pixels = np.flipud(_read_pgm(yml.parent / meta["image"]))
    negate = int(meta.get("negate", 0))
    p = pixels.astype(np.float32)
    cost = p / 255.0 if negate else (255.0 - p) / 255.0
    if not negate:
        cost[pixels == UNKNOWN_PGM] = np.nan
    grid = GridSpec(
        origin=(origin[0], origin[1]), resolution=float(meta["resolution"]), shape=pixels.shape
    )
    return np.ascontiguousarray(cost, dtype=np.float32), grid


def save_npz(
    costmap: ArrayLike, grid: GridSpec, path: PathLike, counts: ArrayLike | None = None
) -> Path:
    """Write a costmap with its grid as NPZ (lossless, atomic, deterministic bytes)."""
    from vstrong.logs.format import deterministic_npz

    c = np.asarray(costmap, dtype=np.float32)
    if c.shape != grid.shape:
        raise ValueError(f"costmap {c.shape} does not match grid {grid.shape}")
    arrays: dict[str, np.ndarray] = {
        "costmap": c,
        "origin": np.asarray(grid.origin, dtype=np.float64),
        "resolution": np.asarray(grid.resolution, dtype=np.float64),
    }
    if counts is not None:
        arrays["counts"] = np.asarray(counts)
    return atomic_write_bytes(path, deterministic_npz(arrays))


def load_npz(path: PathLike) -> tuple[NDArray[np.float32], GridSpec]:
    """Read :func:`save_npz` output as (costmap (rows, cols) float32, grid); ``counts``,
    if saved, is in the file under that name."""
    with np.load(Path(path), allow_pickle=False) as z:
        c = z["costmap"].astype(np.float32)
        origin = z["origin"]
        grid = GridSpec(
            origin=(float(origin[0]), float(origin[1])),
            resolution=float(z["resolution"]),
            shape=c.shape,
        )
    return c, grid
