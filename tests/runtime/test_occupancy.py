"""nav_msgs/OccupancyGrid layout and values, and how Nav2's StaticLayer reads them."""

from __future__ import annotations

import numpy as np

from vstrong.costmap import save_map_server, to_occupancy_grid
from vstrong.costmap.export import (
    NAV2_LETHAL,
    NAV2_NO_INFORMATION,
    load_map_server,
    nav2_static_layer_cost,
)
from vstrong.geometry import GridSpec
from vstrong.runtime import occupancy_from_cost


def test_occupancy_layout_of_an_asymmetric_grid() -> None:
    # 2 rows x 3 columns, origin (1, -2), 0.5 m cells: every cell a different value.
    cost = np.array([[0.00, 0.10, 0.20], [0.50, np.nan, 1.00]], np.float32)
    grid = GridSpec(origin=(1.0, -2.0), resolution=0.5, shape=(2, 3))
    data = occupancy_from_cost(cost)
    assert data.dtype == np.int8 and data.shape == (6,)
    assert data.tolist() == [0, 10, 20, 50, -1, 100]
    # The message's rule: data[r * width + c] is the cell with lower-left corner
    # origin + (c, r) * resolution. Look up world points through GridSpec.
    width = 3
    for (x, y), expect in {
        (1.1, -1.9): 0,  # bottom-left cell
        (2.4, -1.9): 20,  # bottom row, right end (+x)
        (1.1, -1.1): 50,  # top row (+y), left end
        (2.4, -1.1): 100,
        (1.7, -1.4): -1,
    }.items():
        rc, inside = grid.world_to_cell(np.array([x, y]))
        assert inside
        r = int(np.floor((y - grid.origin[1]) / grid.resolution))
        c = int(np.floor((x - grid.origin[0]) / grid.resolution))
        assert (int(rc[0]), int(rc[1])) == (r, c)
        assert data[r * width + c] == expect


def test_map_server_image_is_flipped_but_the_message_is_not(tmp_path) -> None:
    cost = np.array([[0.0, 0.2, 0.4], [0.6, 0.8, 1.0]], np.float32)
    grid = GridSpec(origin=(0.0, 0.0), resolution=1.0, shape=(2, 3))
    pgm, yml = save_map_server(cost, grid, tmp_path / "m")
    raw = pgm.read_bytes()
    pixels = np.frombuffer(raw[-6:], np.uint8).reshape(2, 3)
    # Image row 0 (the top) is the highest y, i.e. grid row 1.
    assert pixels[0].tolist() == [round(255 * 0.4), round(255 * 0.2), 0]
    back, _ = load_map_server(yml)
    np.testing.assert_allclose(back, cost, atol=1.5 / 255)
    # The OccupancyGrid keeps grid order (row 0 first).
    assert to_occupancy_grid(cost).reshape(-1).tolist() == [0, 20, 40, 60, 80, 100]


def test_nonfinite_costs_are_unknown_in_the_message() -> None:
    cost = np.array([[np.nan, np.inf, -np.inf, 0.0, -0.5, 1.7]])
    assert occupancy_from_cost(cost).tolist() == [-1, -1, -1, 0, 0, 100]


def test_nav2_static_layer_value_mapping() -> None:
    occ = np.array([-1, 0, 1, 50, 99, 100], np.int8)
    # trinary_costmap false: graded, v / 100 * 254 truncated; 100 lethal; -1 unknown.
    got = nav2_static_layer_cost(occ).tolist()
    assert got == [NAV2_NO_INFORMATION, 0, 2, 127, 251, NAV2_LETHAL]
    # trinary (Nav2's default): everything below the threshold is free.
    assert nav2_static_layer_cost(occ, trinary_costmap=True).tolist() == [255, 0, 0, 0, 0, 254]
    # A lower lethal threshold: 50 and up lethal, below rescaled to the threshold.
    assert nav2_static_layer_cost(occ, lethal_cost_threshold=50).tolist() == [
        255, 0, 5, 254, 254, 254
    ]  # fmt: skip
    # Not tracking unknown space: unknown is free.
    assert nav2_static_layer_cost(occ, track_unknown_space=False)[0] == 0


def test_cost_to_nav2_end_to_end_is_monotonic_and_never_free_for_unknown() -> None:
    c = np.linspace(0.0, 1.0, 101)
    nav = nav2_static_layer_cost(occupancy_from_cost(c[None, :])).astype(int)
    assert (np.diff(nav) >= 0).all() and nav[0] == 0 and nav[-1] == NAV2_LETHAL
    assert nav2_static_layer_cost(occupancy_from_cost(np.array([[np.nan]])))[0] == 255
