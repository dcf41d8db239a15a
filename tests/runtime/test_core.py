"""The runtime core: pose buffer and interpolation, refusals, newest wins, camera changes,
unknown cost, the fused grid against a hand-computed footprint."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pytest

from tests.runtime._helpers import (
    HEIGHT,
    ScriptedPredictor,
    camera,
    down_camera,
    frame,
    small_config,
)
from vstrong.costmap import CostmapConfig, vehicle_grid
from vstrong.costmap.config import MAX_GRID_CELLS
from vstrong.geometry import make_se3, rotation_about_z
from vstrong.runtime import (
    CameraInfo,
    ImageFrame,
    PoseBuffer,
    PoseSample,
    RateLimitedLog,
    Runtime,
    RuntimeConfig,
    flat_ground_depth,
)
from vstrong.runtime.core import extrinsics_problem
from vstrong.runtime.types import frame_matches_camera
from vstrong.utils.config import ConfigFieldError


def pose(t: float, x: float = 0.0, y: float = 0.0, yaw: float = 0.0) -> PoseSample:
    return PoseSample(t, make_se3(rotation_about_z(yaw), [x, y, 0.0]))


def runtime(**kw: object) -> tuple[Runtime, ScriptedPredictor]:
    pred = ScriptedPredictor()
    return Runtime(pred, down_camera(), small_config(**kw), backend="numpy"), pred


# ---- pose interpolation ---------------------------------------------------------------------


def test_pose_interpolation_matches_hand_computed_answer() -> None:
    # Between (0, 0, yaw 0) at t=1 and (2, 4, yaw 90 deg) at t=1.2, t=1.05 is a quarter of
    # the way: translation (0.5, 1), rotation about z by 22.5 degrees.
    buf = PoseBuffer(10)
    buf.add(1.2, make_se3(rotation_about_z(math.pi / 2), [2.0, 4.0, 0.0]))
    buf.add(1.0, np.eye(4))  # out of order on purpose
    reason, T = buf.lookup(1.05, max_gap=0.25)
    assert reason == "ok"
    c, s = math.cos(math.pi / 8), math.sin(math.pi / 8)
    expected = np.array(
        [[c, -s, 0.0, 0.5], [s, c, 0.0, 1.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]]
    )
    np.testing.assert_allclose(T, expected, atol=1e-12)


def test_runtime_output_carries_the_interpolated_pose() -> None:
    rt, _ = runtime()
    for p in (pose(0.2, x=2.0, yaw=0.4), pose(0.0), pose(0.1, x=1.0, yaw=0.2)):
        rt.add_pose(p)
    out = rt.process(frame(0.15))
    assert out is not None
    np.testing.assert_allclose(out.T_odom_base[:3, 3], [1.5, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(out.T_odom_base[:3, :3], rotation_about_z(0.3), atol=1e-12)


def test_pose_buffer_is_bounded_and_sorted() -> None:
    buf = PoseBuffer(3)
    for t in (5.0, 1.0, 3.0, 4.0, 2.0):
        buf.add(t, np.eye(4))
    # Capacity 3: 1.0 was dropped when 4.0 arrived; 2.0 is older than the full buffer's
    # oldest (3.0) and is refused.
    assert (buf.oldest, buf.newest, len(buf)) == (3.0, 5.0, 3)
    assert not buf.add(4.0, np.eye(4))  # duplicate stamp


# ---- refusals ------------------------------------------------------------------------------


def test_gap_larger_than_max_pose_gap_is_skipped_never_projected() -> None:
    rt, pred = runtime(max_pose_gap_s=0.25)
    rt.add_pose(pose(0.0))
    rt.add_pose(pose(1.0, x=5.0))
    assert rt.process(frame(0.5)) is None
    assert rt.stats.skipped_gap == 1 and rt.stats.processed == 0 and not pred.calls
    assert rt.last_skip == "gap"
    # An exact-stamp sample is always good, even with a long gap on both sides.
    out = rt.process(frame(1.0))
    assert out is not None and out.T_odom_base[0, 3] == 5.0


def test_future_frame_waits_for_odometry_then_is_processed() -> None:
    rt, pred = runtime()
    rt.add_pose(pose(0.0))
    rt.add_pose(pose(0.1, x=1.0))
    rt.add_frame(frame(0.2))
    assert rt.step() is None and rt.pending is not None  # waiting, not skipped
    assert rt.stats.skipped == 0 and not pred.calls
    rt.add_pose(pose(0.3, x=3.0))
    out = rt.step()
    assert out is not None and out.stamp == 0.2
    np.testing.assert_allclose(out.T_odom_base[0, 3], 2.0)


def test_future_frame_replaced_or_flushed_is_counted_as_future() -> None:
    rt, pred = runtime()
    rt.add_pose(pose(0.0))
    rt.add_frame(frame(0.5))
    assert rt.step() is None
    rt.add_frame(frame(0.6))  # the waiting one can never be processed now
    assert rt.stats.skipped_future == 1 and rt.stats.replaced == 0
    rt.flush()
    assert rt.stats.skipped_future == 2 and rt.pending is None and not pred.calls


def test_frame_older_than_the_pose_buffer_is_skipped() -> None:
    rt, pred = runtime(pose_buffer=3)
    for t in (1.0, 1.1, 1.2, 1.3):
        rt.add_pose(pose(t))
    assert rt.process(frame(1.05)) is None  # 1.0 has left the buffer
    assert rt.stats.skipped_no_pose == 1 and not pred.calls


def test_duplicate_and_out_of_order_frames_are_skipped() -> None:
    rt, pred = runtime()
    for t in (0.0, 0.1, 0.2, 0.3):
        rt.add_pose(pose(t))
    assert rt.process(frame(0.2)) is not None
    assert rt.process(frame(0.2)) is None  # duplicate
    assert rt.process(frame(0.1)) is None  # older than the last processed
    rt.add_frame(frame(0.3))
    rt.add_frame(frame(0.25))  # older than the pending one: the pending one stays
    assert rt.stats.skipped_out_of_order == 3
    out = rt.step()
    assert out is not None and out.stamp == 0.3 and len(pred.calls) == 2


def test_newest_frame_wins_when_inference_falls_behind() -> None:
    rt, pred = runtime()
    for t in np.arange(0.0, 1.01, 0.05):
        rt.add_pose(pose(float(t), x=float(t)))
    for i, t in enumerate((0.1, 0.2, 0.3, 0.4)):
        rt.add_frame(frame(t, value=i))
    out = rt.step()
    assert out is not None and out.stamp == 0.4
    assert len(pred.calls) == 1 and pred.calls[0][0, 0, 0] == 3  # the newest image
    assert rt.stats.replaced == 3 and rt.stats.processed == 1
    assert rt.step() is None  # nothing queued behind it


def test_bad_frame_and_bad_pose_are_counted_not_raised() -> None:
    rt, pred = runtime()
    rt.add_pose(PoseSample(0.0, np.full((4, 4), np.nan)))
    rt.add_pose(PoseSample(float("nan"), np.eye(4)))
    assert rt.stats.poses_dropped == 2
    rt.add_pose(pose(0.0))
    rt.add_pose(pose(0.1))
    cam = camera()
    wrong = ImageFrame(0.05, np.zeros((10, 10, 3), np.uint8), cam)
    assert rt.process(wrong) is None and rt.stats.skipped_bad_frame == 1 and not pred.calls


def test_max_rate_hz_drops_frames_within_the_period() -> None:
    rt, _ = runtime(max_rate_hz=5.0)  # at most one frame per 0.2 s of stamps
    for t in np.arange(0.0, 1.01, 0.05):
        rt.add_pose(pose(float(t)))
    done = [t for t in (0.1, 0.2, 0.3, 0.35, 0.5) if rt.process(frame(t)) is not None]
    assert done == [0.1, 0.3, 0.5] and rt.stats.skipped_rate == 2


# ---- camera changes --------------------------------------------------------------------------


def test_camera_info_change_rebuilds_the_projector_and_keeps_the_map() -> None:
    rt, _ = runtime()
    for t in (0.0, 0.25, 0.5):
        rt.add_pose(pose(t))
    big = rt.process(frame(0.1, camera()))
    assert big is not None and big.cost_image.shape == (48, 64)
    small = camera(32, 24, f=25.0)  # same field of view at half the size
    out = rt.process(frame(0.2, small))
    assert out is not None and out.cost_image.shape == (24, 32)
    assert rt.stats.camera_changes == 1
    # Same footprint, so the fused map covers the same cells.
    np.testing.assert_array_equal(np.isnan(out.cost), np.isnan(big.cost))
    # A K change at the same size is a change too (different rays).
    zoom = camera(32, 24, f=40.0)
    out = rt.process(frame(0.3, zoom))
    assert out is not None and rt.stats.camera_changes == 2
    # A frame-id-only change is not.
    assert rt.process(frame(0.4, camera(32, 24, f=40.0, frame_id="other"))) is not None
    assert rt.stats.camera_changes == 2


# ---- the grid ----------------------------------------------------------------------------


def test_fused_grid_matches_the_hand_computed_footprint_and_layout() -> None:
    """A downward camera 1.5 m up at (1, 2) of the base, the robot at odom (10, 5): the
    image covers |x - 11| <= 0.72 (image rows along -x) and |y - 7| <= 0.96 m."""
    pred = ScriptedPredictor()
    rt = Runtime(pred, down_camera(1.0, 2.0), small_config(), backend="numpy")
    rt.add_pose(pose(0.0, 10.0, 5.0))
    out = rt.process(frame(0.0))
    assert out is not None
    assert (out.width, out.height, out.resolution, out.frame_id) == (16, 16, 0.5, "odom")
    # The window is centred on the robot and snapped to whole cells.
    assert out.origin_xy == (6.0, 1.0)
    k = np.flatnonzero(out.occupancy >= 0)
    row, col = k // out.width, k % out.width
    x0 = out.origin_xy[0] + col * out.resolution  # lower-left corner of each known cell
    y0 = out.origin_xy[1] + row * out.resolution
    half_x, half_y = HEIGHT * 24 / 50, HEIGHT * 32 / 50  # 0.72, 0.96
    assert np.all(x0 + 0.5 > 11 - half_x) and np.all(x0 < 11 + half_x)
    assert np.all(y0 + 0.5 > 7 - half_y) and np.all(y0 < 7 + half_y)
    # Cells [10.5, 11.5) x [6, 8) are fully inside: 2 x 4 = 8 cells.
    inside = (x0 >= 10.5) & (x0 < 11.5) & (y0 >= 6.0) & (y0 < 8.0)
    assert inside.sum() == 8 and k.size >= 8
    assert set(out.occupancy[k].tolist()) == {30}  # the predictor's 0.3
    # The 2-D cost has row 0 at the origin: the same cells, reshaped.
    np.testing.assert_array_equal(np.flatnonzero(~np.isnan(out.cost.reshape(-1))), k)
    assert set(out.latency_s) >= {"predict", "project", "fuse", "total"}


def test_nonfinite_cost_becomes_unknown_never_free() -> None:
    # Left half of the image (x_cam < 0 -> +y_base) NaN / inf / -inf, right half free (0).
    def cost(img: np.ndarray) -> np.ndarray:
        c = np.zeros(img.shape[:2], np.float32)
        c[:, :32] = np.nan
        c[:8, :32] = np.inf
        c[8:16, :32] = -np.inf
        return c

    pred = ScriptedPredictor(cost)
    rt = Runtime(pred, down_camera(), small_config(), backend="numpy")
    rt.add_pose(pose(0.0))
    out = rt.process(frame(0.0))
    assert out is not None
    assert rt.stats.nonfinite_pixels == 48 * 32
    assert np.isnan(out.cost_image[:, :32]).all() and (out.cost_image[:, 32:] == 0).all()
    occ = out.occupancy.reshape(out.height, out.width)
    y_lo = out.origin_xy[1] + np.arange(out.height) * out.resolution
    # Rows entirely on the +y side (the non-finite half) are all unknown.
    assert (occ[y_lo >= 0.0] == -1).all()
    assert (occ[y_lo < 0.0] == 0).any()  # the finite half is free
    # All NaN: nothing known at all.
    rt2 = Runtime(
        ScriptedPredictor(lambda i: np.full(i.shape[:2], np.nan)),
        down_camera(),
        small_config(),
        backend="numpy",
    )
    rt2.add_pose(pose(0.0))
    out2 = rt2.process(frame(0.0))
    assert out2 is not None and (out2.occupancy == -1).all()


def test_rolling_fusion_with_decay_averages_frames() -> None:
    values = iter([0.2, 0.6])
    pred = ScriptedPredictor(lambda img: np.full(img.shape[:2], next(values), np.float32))
    rt = Runtime(pred, down_camera(), small_config(), backend="numpy")
    rt.add_pose(pose(0.0))
    rt.add_pose(pose(0.25))
    rt.process(frame(0.1))
    out = rt.process(frame(0.2))
    assert out is not None
    known = out.cost[~np.isnan(out.cost)]
    np.testing.assert_allclose(known, 0.4, atol=1e-6)  # running mean of the two frames


# ---- flat ground ----------------------------------------------------------------------------


def test_flat_ground_depth_known_answers() -> None:
    cam = camera()
    np.testing.assert_allclose(flat_ground_depth(cam, down_camera()), HEIGHT, rtol=1e-6)
    # A level forward camera 1.5 m up: pixel row v below the centre sees the ground at
    # z-depth h * f / (v - cy); rows at or above the centre never hit it.
    R_fwd = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    d = flat_ground_depth(cam, make_se3(R_fwd, [0.0, 0.0, HEIGHT]), max_depth=1e9)
    cy = (cam.height - 1) / 2
    v = np.arange(cam.height)
    below = v > cy
    np.testing.assert_allclose(d[below, 5], HEIGHT * 50.0 / (v[below] - cy), rtol=1e-6)
    assert np.isnan(d[~below]).all()
    # max_depth cuts the far rows.
    assert np.isnan(flat_ground_depth(cam, make_se3(R_fwd, [0, 0, HEIGHT]), max_depth=10)[24]).all()


# ---- the rate-limited log --------------------------------------------------------------------


def test_rate_limited_log_one_message_per_reason_per_period() -> None:
    now = [0.0]
    got: list[str] = []
    log = RateLimitedLog(period_s=5.0, sink=got.append, clock=lambda: now[0])
    assert log("gap", "a") and log("future", "b")
    assert not log("gap", "c") and not log("gap", "d")
    now[0] = 5.0
    assert log("gap", "e")
    assert got == ["a", "b", "e (2 more suppressed)"]


def test_runtime_reports_skips_through_the_log() -> None:
    got: list[str] = []
    log = RateLimitedLog(period_s=60.0, sink=got.append, clock=lambda: 0.0)
    rt = Runtime(ScriptedPredictor(), down_camera(), small_config(), log=log, backend="numpy")
    rt.add_pose(pose(0.0))
    rt.add_pose(pose(1.0))
    for t in (0.3, 0.4, 0.5):
        rt.process(frame(t))
    assert rt.stats.skipped_gap == 3
    assert len(got) == 1 and "0.300" in got[0] and "max_pose_gap_s" in got[0]


def test_config_and_camera_validation() -> None:
    with pytest.raises(ValueError, match="decay"):
        RuntimeConfig(decay=0.0)
    with pytest.raises(ValueError, match="max_pose_gap_s"):
        RuntimeConfig(max_pose_gap_s=-1)
    with pytest.raises(ValueError, match="K"):
        CameraInfo(4, 4, np.eye(2))
    with pytest.raises(ValueError, match="T_base_camera"):
        Runtime(ScriptedPredictor(), np.eye(3))


# ---- hostile input -----------------------------------------------------------------------


def test_a_mirrored_or_scaled_camera_pose_is_refused_by_the_runtime() -> None:
    mirror = down_camera() @ np.diag([-1.0, 1.0, 1.0, 1.0])  # orthonormal, determinant -1
    assert abs(np.linalg.det(mirror[:3, :3]) + 1) < 1e-12
    with pytest.raises(ValueError, match=r"T_base_camera.*determinant -1"):
        Runtime(ScriptedPredictor(), mirror, small_config())
    assert extrinsics_problem(mirror) is not None
    assert extrinsics_problem(2 * down_camera()) is not None
    assert extrinsics_problem(np.eye(3)) is not None
    assert extrinsics_problem([[1, 2], [3]]) is not None  # ragged: not a matrix at all
    assert extrinsics_problem(down_camera()) is None


@pytest.mark.parametrize("key", ["odom_frame", "base_frame"])
@pytest.mark.parametrize("value", ["", "/", "  "])
def test_an_empty_frame_id_is_refused(key: str, value: str) -> None:
    with pytest.raises(ConfigFieldError, match=key):
        RuntimeConfig(**{key: value})  # type: ignore[arg-type]


def test_a_grid_of_too_many_cells_is_refused_before_any_allocation() -> None:
    # 1e7 m at 0.2 m would be 5e7 x 5e7 cells (17.8 PiB of float64).
    with pytest.raises(ConfigFieldError, match=r"extent_x.*cells"):
        CostmapConfig(extent_x=1e7, extent_y=1e7)
    with pytest.raises(ConfigFieldError, match="cells"):
        CostmapConfig(resolution=1e-6)
    side = int(np.sqrt(MAX_GRID_CELLS)) * 0.2
    assert vehicle_grid(CostmapConfig(extent_x=side, extent_y=side)).shape == (4096, 4096)


def test_a_prediction_without_a_model_is_unknown_not_medium_cost() -> None:
    # What OnlinePredictor returns while learning from nothing has no z yet: cost NaN,
    # marked no_model. A plain cost of 0.5 would be published as 50 (known, medium).
    @dataclass
    class NoModel:
        cost: np.ndarray
        no_model: bool = True

    rt = Runtime(
        lambda img: NoModel(np.full(img.shape[:2], 0.5, np.float32)),
        down_camera(),
        small_config(),
        backend="numpy",
    )
    rt.add_pose(pose(0.0))
    out = rt.process(frame(0.0))
    assert out is not None
    assert (out.occupancy == -1).all() and np.isnan(out.cost).all()
    assert np.isnan(out.cost_image).all()
    assert rt.stats.unknown_frames == 1 and rt.stats.nonfinite_pixels == 0


def test_frame_matches_camera() -> None:
    cam = camera()
    assert frame_matches_camera(frame(0.0, cam))
    assert not frame_matches_camera(ImageFrame(0.0, np.zeros((0, 0, 3), np.uint8), cam))
    assert not frame_matches_camera(ImageFrame(0.0, np.zeros((48, 64, 3), np.float32), cam))
    depth = np.zeros((10, 10), np.float32)
    assert not frame_matches_camera(ImageFrame(0.0, np.zeros((48, 64, 3), np.uint8), cam, depth))
