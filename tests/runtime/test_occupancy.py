"""nav_msgs/OccupancyGrid layout and values, and how Nav2's StaticLayer reads them."""

from __future__ import annotations

import json

import numpy as np
import pytest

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
    cost = np.array([[0.00, 0.10, 0.20], [0.45, np.nan, 1.00]], np.float32)
    grid = GridSpec(origin=(1.0, -2.0), resolution=0.5, shape=(2, 3))
    data = occupancy_from_cost(cost)
    assert data.dtype == np.int8 and data.shape == (6,)
    assert data.tolist() == [0, 10, 20, 45, -1, 100]
    # The message's rule: data[r * width + c] is the cell with lower-left corner
    # origin + (c, r) * resolution. Look up world points through GridSpec.
    width = 3
    for (x, y), expect in {
        (1.1, -1.9): 0,  # bottom-left cell
        (2.4, -1.9): 20,  # bottom row, right end (+x)
        (1.1, -1.1): 45,  # top row (+y), left end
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
    cost = np.array([[0.0, 0.2, 0.4], [0.6, 0.4, 0.2]], np.float32)
    grid = GridSpec(origin=(0.0, 0.0), resolution=1.0, shape=(2, 3))
    pgm, yml = save_map_server(cost, grid, tmp_path / "m")
    raw = pgm.read_bytes()
    pixels = np.frombuffer(raw[-6:], np.uint8).reshape(2, 3)
    # Image row 0 (the top) is the highest y, i.e. grid row 1; 0.6 is lethal (black).
    assert pixels[0].tolist() == [0, round(255 * 0.6), round(255 * 0.8)]
    assert pixels[1].tolist() == [255, round(255 * 0.8), round(255 * 0.6)]
    back, _ = load_map_server(yml)
    expect = np.where(cost >= 0.5, 1.0, cost)  # lethal reads back as 1
    np.testing.assert_allclose(back, expect, atol=1.5 / 255)
    # The OccupancyGrid keeps grid order (row 0 first).
    assert to_occupancy_grid(cost).reshape(-1).tolist() == [0, 20, 40, 100, 40, 20]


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
    # Nav2 versions with inscribed_obstacle_cost_value (default 99): 99 is INSCRIBED.
    assert nav2_static_layer_cost(occ, inscribed_obstacle_cost_value=99).tolist() == [
        255, 0, 2, 127, 253, 254
    ]  # fmt: skip


def test_cost_to_nav2_end_to_end_is_monotonic_and_never_free_for_unknown() -> None:
    c = np.linspace(0.0, 1.0, 101)
    nav = nav2_static_layer_cost(occupancy_from_cost(c[None, :])).astype(int)
    assert (np.diff(nav) >= 0).all() and nav[0] == 0 and nav[-1] == NAV2_LETHAL
    assert nav2_static_layer_cost(occupancy_from_cost(np.array([[np.nan]])))[0] == 255


# ---- a published grid read as Nav2 reads it ----------------------------------------------


def nav2_interpret_value(
    value: int,
    *,
    trinary_costmap: bool,
    lethal_cost_threshold: int = 100,
    track_unknown_space: bool = True,
    unknown_cost_value: int = 255,
    inscribed_obstacle_cost_value: int | None = None,
) -> int:
    """Nav2's StaticLayer::interpretValue (nav2_costmap_2d/plugins/static_layer.cpp), one
    OccupancyGrid cell: the int8 is taken as an unsigned char (-1 -> 255); equal to
    unknown_cost_value -> NO_INFORMATION 255 when track_unknown_space (else FREE 0);
    equal to inscribed_obstacle_cost_value (the parameter newer Nav2 has, default 99;
    None for versions without it) -> INSCRIBED 253; >= lethal_cost_threshold -> LETHAL
    254; otherwise FREE 0 when trinary_costmap, else (unsigned char)(v / threshold * 254),
    the C++ truncation. Written here from that rule, independently of the library's
    mirror of it."""
    v = value & 0xFF
    if v == unknown_cost_value & 0xFF:
        return 255 if track_unknown_space else 0
    if inscribed_obstacle_cost_value is not None and v == inscribed_obstacle_cost_value:
        return 253
    if v >= lethal_cost_threshold:
        return 254
    if trinary_costmap:
        return 0
    return int(v / lethal_cost_threshold * 254)


def _check_both_readings(data: np.ndarray, cost: np.ndarray, lethal_probability: float) -> None:
    """Cells at or above the lethal probability are LETHAL, cost-0 cells FREE, other
    cells below it non-lethal (free in the trinary reading, graded below 253 in the
    other), unknown cells NO_INFORMATION, in both of Nav2's readings (with and without
    the inscribed value, lethal_cost_threshold 100)."""
    c = cost.reshape(-1).astype(np.float64)  # the grid is made from float64 costs
    known = np.isfinite(c)
    lethal = known & (c >= lethal_probability)
    assert lethal.any() and (known & ~lethal).any() and (~known).any()
    for inscribed in (None, 99):
        for trinary in (True, False):
            nav = np.array(
                [
                    nav2_interpret_value(int(v), trinary_costmap=trinary,
                                         inscribed_obstacle_cost_value=inscribed)
                    for v in data
                ]
            )  # fmt: skip
            np.testing.assert_array_equal(nav == 254, lethal)
            np.testing.assert_array_equal(nav == 255, ~known)
            assert (nav[known & (c == 0.0)] == 0).all()
            below = nav[known & ~lethal]
            assert (below == 0).all() if trinary else (below < 253).all()
            if not trinary:  # the graded cost survives: round(100 c) / 100 * 254
                graded = known & ~lethal
                expect = np.floor(np.rint(100 * c[graded]) / 100 * 254)
                np.testing.assert_array_equal(below, expect)


def _banded_cost(img: np.ndarray) -> np.ndarray:
    """Column bands of the image: 0.9 (lethal), 0.45 (lethal at 0.4, graded at 0.5), 0.2,
    0.0, NaN (unknown): lateral bands on the ground."""
    band = np.arange(img.shape[1]) * 5 // img.shape[1]
    values = np.array([0.9, 0.45, 0.2, 0.0, np.nan], np.float32)
    return np.broadcast_to(values[band], img.shape[:2]).copy()


def test_runtime_grid_read_by_nav2_both_readings() -> None:
    from tests.runtime._helpers import ScriptedPredictor, down_camera, frame
    from vstrong.costmap import CostmapConfig
    from vstrong.geometry import make_se3
    from vstrong.runtime import PoseSample, Runtime, RuntimeConfig

    lp = 0.4  # not the default: the setting must reach the published grid
    cfg = RuntimeConfig(
        costmap=CostmapConfig(extent_x=8.0, extent_y=8.0, resolution=0.25, lethal_probability=lp)
    )
    rt = Runtime(ScriptedPredictor(_banded_cost), down_camera(), cfg, backend="numpy")
    rt.add_pose(PoseSample(0.0, make_se3(np.eye(3), [0.0, 0.0, 0.0])))
    out = rt.process(frame(0.0))
    assert out is not None
    assert ((out.cost > 0.0) & (out.cost < lp)).any() and (out.cost == 0.0).any()
    _check_both_readings(out.occupancy, out.cost, lp)


@pytest.mark.slow
def test_replay_bag_grid_read_by_nav2_both_readings(tmp_path) -> None:
    """The OccupancyGrids of a replay bag, read back with the independent mcap reader,
    carry the configured lethal probability to Nav2 in both readings."""
    pytest.importorskip("rosbags", reason="rosbags (the 'ros' extra) is not installed")
    mcap_reader = pytest.importorskip("mcap.reader", reason="mcap is not installed")
    mcap_ros2 = pytest.importorskip("mcap_ros2.decoder", reason="mcap-ros2-support is missing")
    from tests.runtime import _bags
    from tests.runtime._helpers import ScriptedPredictor
    from vstrong.costmap import CostmapConfig
    from vstrong.runtime import Runtime, RuntimeConfig
    from vstrong.runtime.replay import BagTopics, merged_events, open_source, replay, run_loop

    lp = 0.4
    cfg = RuntimeConfig(
        costmap=CostmapConfig(extent_x=12.0, extent_y=12.0, resolution=0.5, lethal_probability=lp)
    )
    src_path = _bags.write_bag(tmp_path / "in", "ros2-mcap")
    topics = BagTopics(_bags.IMAGE, _bags.INFO, f"odom:{_bags.ODOM}")
    src = open_source(src_path, topics, need_extrinsics=True)
    # replay() closes the source when done.
    replay(src, ScriptedPredictor(_banded_cost), tmp_path / "out", config=cfg, show_progress=False)
    grids = []
    with next((tmp_path / "out").glob("*.mcap")).open("rb") as fh:
        reader = mcap_reader.make_reader(fh, decoder_factories=[mcap_ros2.DecoderFactory()])
        for *_, msg in reader.iter_decoded_messages(topics=["/vstrong/costmap"]):
            grids.append(np.asarray(msg.data, dtype=np.int8))
    # The same drive through the runtime alone gives each cell's fused cost.
    src = open_source(src_path, topics, need_extrinsics=True)
    outs: list = []
    rt = Runtime(ScriptedPredictor(_banded_cost), src.T_base_camera, cfg)
    run_loop(rt, merged_events(src, cfg.max_pose_gap_s), on_output=outs.append)
    src.close()
    assert len(grids) == len(outs) == len(_bags.IMAGE_T)
    for data, out in zip(grids, outs, strict=True):
        np.testing.assert_array_equal(data, out.occupancy)
        _check_both_readings(data, out.cost, lp)
    marker = json.loads((tmp_path / "out" / "vstrong_replay.json").read_text())
    assert marker["lethal_probability"] == lp
