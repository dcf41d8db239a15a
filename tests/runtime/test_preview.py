"""The replay picture: evenly spaced rows with bounded memory, and the costmap drawn with
+y up and unknown cells grey."""

from __future__ import annotations

import numpy as np

from vstrong.runtime.preview import UNKNOWN_GREY, PreviewSheet, cost_rgb
from vstrong.runtime.types import RuntimeOutput


def _output(stamp: float, cost: np.ndarray) -> RuntimeOutput:
    h, w = cost.shape
    T = np.eye(4)
    T[:2, 3] = (w * 0.1 / 2, h * 0.1 / 2)  # the robot at the centre, heading +x
    return RuntimeOutput(
        stamp=stamp,
        frame_id="odom",
        resolution=0.1,
        width=w,
        height=h,
        origin_xy=(0.0, 0.0),
        cost=cost.astype(np.float32),
        occupancy=np.zeros(h * w, np.int8),
        cost_image=np.zeros((24, 32), np.float32),
        camera_frame_id="camera",
        T_odom_base=T,
        latency_s={},
    )


def test_rows_stay_evenly_spaced_and_bounded_over_a_long_stream() -> None:
    sheet = PreviewSheet(max_rows=4, row_height=32)
    img = np.zeros((24, 32, 3), np.uint8)
    for i in range(37):
        sheet.add(img, _output(float(i), np.zeros((20, 20))))
        assert len(sheet.kept) <= 8
    # Kept: every 8th frame after three doublings (9 > 8 rows at strides 1, 2 and 4).
    assert sheet.kept == [0.0, 8.0, 16.0, 24.0, 32.0]
    assert sheet.stamps == [0.0, 8.0, 24.0, 32.0]  # 4 of them, first and last included
    drawn = sheet.render()
    assert drawn is not None and drawn.shape[0] == 4 * 32
    short = PreviewSheet(max_rows=4, row_height=32)
    for i in range(3):
        short.add(img, _output(float(i), np.zeros((20, 20))))
    assert short.stamps == [0.0, 1.0, 2.0]  # fewer frames than rows: all of them


def test_costmap_is_drawn_with_the_origin_row_at_the_bottom() -> None:
    cost = np.zeros((20, 20))
    cost[0, :] = 1.0  # the row at the origin (lowest y) is lethal
    cost[-1, :] = np.nan  # the top row (highest y) is unknown
    sheet = PreviewSheet(max_rows=1, row_height=20)
    sheet.add(np.zeros((20, 20, 3), np.uint8), _output(0.0, cost))
    drawn = sheet.render()
    assert drawn is not None
    grid = drawn[:, -20:]  # the last tile is the costmap at 20 px for 20 cells
    assert tuple(grid[-1, 10]) == tuple(cost_rgb(np.array([[1.0]]))[0, 0])  # bottom: red
    assert tuple(grid[0, 10]) == UNKNOWN_GREY


def test_cost_colours_span_green_to_red_and_nan_is_grey() -> None:
    rgb = cost_rgb(np.array([[0.0, 1.0, np.nan]]))
    assert rgb[0, 0, 1] > rgb[0, 0, 0] and rgb[0, 1, 0] > rgb[0, 1, 1]
    mid = cost_rgb(np.array([[0.5]]))[0, 0]
    assert mid[0] > 200 and mid[1] > 200  # yellow half way
    assert tuple(rgb[0, 2]) == UNKNOWN_GREY
    assert sheet_is_empty()


def sheet_is_empty() -> bool:
    return PreviewSheet().render() is None


def test_robot_arrow_points_along_its_heading() -> None:
    sheet = PreviewSheet(max_rows=1, row_height=100)
    out = _output(0.0, np.zeros((50, 50)))
    yaw = np.pi / 2  # heading +y: the arrow must point up in the drawing
    out.T_odom_base[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
    sheet.add(np.zeros((100, 100, 3), np.uint8), out)
    drawn = sheet.render()
    assert drawn is not None
    grid = drawn[:, -100:].astype(int)
    blue = (grid[..., 2] > 200) & (grid[..., 0] < 100)
    rows, cols = np.nonzero(blue)
    assert rows.min() < 45 and rows.max() <= 52  # from the centre (50, 50) upwards
    assert abs(cols.mean() - 50) < 3
