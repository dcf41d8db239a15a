"""The runtime's uncertainty: the fused uncertainty grid against a hand-computed footprint,
what each costmap policy publishes, and a predictor without uncertainty leaving the
costmap as it was."""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import pytest

from tests.runtime._helpers import ScriptedPredictor, down_camera, frame, small_config
from tests.runtime._memory import UncertainPredictor, down_footprint
from vstrong.costmap import CostmapConfig
from vstrong.runtime import PoseSample, Runtime, RuntimeConfig, RuntimeOutput
from vstrong.runtime.core import occupancy_from_uncertainty
from vstrong.runtime.online import UnknownPrediction

ORIGIN, RES = (-4.0, -4.0), 0.5
"""small_config()'s 16 x 16 window of 0.5 m cells around a robot at the odom origin."""


def run_one(predictor: object, config: RuntimeConfig | None = None) -> RuntimeOutput:
    """One frame of the downward camera, the robot at the odom origin."""
    rt = Runtime(predictor, down_camera(), config or small_config(), backend="numpy")
    rt.add_pose(PoseSample(0.0, np.eye(4)))
    out = rt.process(frame(0.0))
    assert out is not None and out.origin_xy == ORIGIN
    return out


def with_policy(policy: str, threshold: float = 0.5) -> RuntimeConfig:
    cm = replace(small_config().costmap, uncertainty_policy=policy, uncertainty_threshold=threshold)
    return replace(small_config(), costmap=cm)


def test_occupancy_from_uncertainty_known_values() -> None:
    u = np.array([[0.0, 0.004, 0.006, 0.5], [1.0, 1.2, -0.1, np.nan], [np.inf, 0.37, 0.99, 0.2]])
    data = occupancy_from_uncertainty(u)
    assert data.dtype == np.int8 and data.shape == (12,)
    assert data.tolist() == [0, 0, 1, 50, 100, 100, 0, -1, -1, 37, 99, 20]
    with pytest.raises(ValueError, match="rows, cols"):
        occupancy_from_uncertainty(np.zeros(4))


def test_uncertainty_grid_matches_the_hand_computed_footprint() -> None:
    # Each pixel's uncertainty is a value of the cell it falls in (by hand), different in
    # neighbouring cells, so the fused mean of every cell is that value: 0.01 k + 0.003,
    # published as k. Image rows 0..6 look at x in [0.5, 0.705] m, exactly grid column 9:
    # their uncertainty is NaN, so that column is unknown in the uncertainty grid while
    # its cost is known.
    r, c = down_footprint(ORIGIN, RES)
    k = (7 * r + 3 * c) % 90
    u_img = (0.01 * k + 0.003).astype(np.float32)
    u_img[:7] = np.nan
    assert set(c[:7].ravel().tolist()) == {9} and 9 not in set(c[7:].ravel().tolist())
    out = run_one(UncertainPredictor(unc_fn=lambda img: u_img), with_policy("ignore"))

    expected = np.full((16, 16), -1)
    known = np.isfinite(u_img)
    expected[r[known], c[known]] = k[known]
    assert out.uncertainty_occupancy is not None and out.uncertainty is not None
    assert out.uncertainty_occupancy.dtype == np.int8 and out.uncertainty_occupancy.shape == (256,)
    np.testing.assert_array_equal(out.uncertainty_occupancy, expected.reshape(-1))
    seen = expected >= 0
    np.testing.assert_allclose(out.uncertainty[seen], 0.01 * expected[seen] + 0.003, atol=1e-6)
    assert np.isnan(out.uncertainty[~seen]).all()
    # The cost is known wherever a pixel fell, column 9 included; the policy is "ignore",
    # so the costmap is exactly the one of a predictor without uncertainty.
    cost_seen = np.zeros((16, 16), bool)
    cost_seen[r, c] = True
    occ = out.occupancy.reshape(16, 16)
    assert (occ[cost_seen] == 30).all() and (occ[~cost_seen] == -1).all()
    assert cost_seen[:, 9].any() and (expected[:, 9] == -1).all()
    plain = run_one(ScriptedPredictor(), with_policy("ignore"))
    np.testing.assert_array_equal(out.occupancy, plain.occupancy)
    np.testing.assert_array_equal(out.cost, plain.cost)
    np.testing.assert_array_equal(out.uncertainty_image, u_img)
    assert plain.uncertainty is plain.uncertainty_occupancy is plain.uncertainty_image is None


def test_uncertainty_fuses_over_frames_like_the_cost() -> None:
    values = iter([0.2, 0.6])
    pred = UncertainPredictor(unc_fn=lambda img: np.full(img.shape[:2], next(values)))
    rt = Runtime(pred, down_camera(), small_config(), backend="numpy")
    rt.add_pose(PoseSample(0.0, np.eye(4)))
    rt.add_pose(PoseSample(0.25, np.eye(4)))
    rt.process(frame(0.1))
    out = rt.process(frame(0.2))
    assert out is not None and out.uncertainty_occupancy is not None
    known = out.uncertainty_occupancy >= 0
    assert known.sum() > 0 and (out.uncertainty_occupancy[known] == 40).all()  # the mean
    np.testing.assert_array_equal(known, out.occupancy >= 0)


def _quadrants(img: np.ndarray, x_pos: float, x_neg: float, y_pos: float, y_neg: float):
    """(H, W) values by the side of the base frame each pixel looks at: image rows above
    the centre look at +x, columns left of it at +y (the downward camera)."""
    h, w = img.shape[:2]
    out = np.empty((h, w), np.float32)
    out[:] = np.where(np.arange(w) < w // 2, y_pos, y_neg)[None, :]
    out += np.where(np.arange(h) < h // 2, x_pos, x_neg)[:, None]
    return out


# Cost 0.2 ahead (+x) and 0.6 behind (-x); uncertainty 0.1 on the left (+y), 0.9 on the
# right (-y); lethal at 0.5. Quadrants (x side, y side) -> published value, by hand:
# cost: c + u (0.5 - c) below lethal: 0.2 + 0.1 * 0.3 = 0.23, 0.2 + 0.9 * 0.3 = 0.47.
POLICIES = [
    ("ignore", 0.5, {("+", "+"): 20, ("+", "-"): 20, ("-", "+"): 100, ("-", "-"): 100}),
    ("cost", 0.5, {("+", "+"): 23, ("+", "-"): 47, ("-", "+"): 100, ("-", "-"): 100}),
    ("lethal", 0.5, {("+", "+"): 20, ("+", "-"): 100, ("-", "+"): 100, ("-", "-"): 100}),
    ("unknown", 0.5, {("+", "+"): 20, ("+", "-"): -1, ("-", "+"): 100, ("-", "-"): -1}),
    # A threshold above every uncertainty: lethal and unknown change nothing.
    ("lethal", 0.95, {("+", "+"): 20, ("+", "-"): 20, ("-", "+"): 100, ("-", "-"): 100}),
    ("unknown", 0.95, {("+", "+"): 20, ("+", "-"): 20, ("-", "+"): 100, ("-", "-"): 100}),
]


@pytest.mark.parametrize(("policy", "threshold", "expect"), POLICIES)
def test_each_policy_publishes_what_apply_uncertainty_says(policy, threshold, expect) -> None:
    pred = UncertainPredictor(
        cost_fn=lambda img: _quadrants(img, 0.2, 0.6, 0.0, 0.0),
        unc_fn=lambda img: _quadrants(img, 0.0, 0.0, 0.1, 0.9),
    )
    out = run_one(pred, with_policy(policy, threshold))
    occ = out.occupancy.reshape(16, 16)
    u_occ = out.uncertainty_occupancy.reshape(16, 16)
    r, c = down_footprint(ORIGIN, RES)
    seen = np.zeros((16, 16), bool)
    seen[r, c] = True
    # Cells at or past index 8 lie on the + side (the window's centre is the origin).
    side = np.array(["-"] * 8 + ["+"] * 8)
    got: dict[tuple[str, str], set[int]] = {}
    for i, j in zip(*np.nonzero(seen), strict=True):
        got.setdefault((side[j], side[i]), set()).add(int(occ[i, j]))
        # The uncertainty grid is the same whatever the policy.
        assert u_occ[i, j] == (10 if side[i] == "+" else 90)
    assert got == {q: {v} for q, v in expect.items()}
    assert (occ[~seen] == -1).all() and (u_occ[~seen] == -1).all()
    # RuntimeOutput.cost is the published cost: unknown exactly where the grid is -1.
    np.testing.assert_array_equal(np.isnan(out.cost).reshape(-1), out.occupancy == -1)


@pytest.mark.parametrize("policy", ["cost", "lethal", "unknown"])
def test_a_predictor_without_uncertainty_leaves_the_costmap_unchanged(policy) -> None:
    def cost(img: np.ndarray) -> np.ndarray:
        return _quadrants(img, 0.2, 0.6, 0.0, 0.1)

    ignore = run_one(ScriptedPredictor(cost), with_policy("ignore"))
    for pred in (ScriptedPredictor(cost), UncertainPredictor(cost_fn=cost)):  # no attribute, None
        out = run_one(pred, with_policy(policy, 0.1))
        np.testing.assert_array_equal(out.occupancy, ignore.occupancy)
        np.testing.assert_array_equal(out.cost, ignore.cost)
        assert out.uncertainty is out.uncertainty_occupancy is out.uncertainty_image is None


def test_a_frame_without_a_model_has_an_unknown_uncertainty() -> None:
    # Learning from nothing with a model that has a feature memory: the uncertainty grid
    # is there from the first frame, all unknown, like the costmap.
    @dataclass
    class NoModel:
        cost: np.ndarray
        uncertainty: np.ndarray
        no_model: bool = True

    def pred(img: np.ndarray) -> NoModel:
        return NoModel(np.full(img.shape[:2], 0.5, np.float32), np.zeros(img.shape[:2]))

    out = run_one(pred, with_policy("cost"))
    assert (out.occupancy == -1).all() and (out.uncertainty_occupancy == -1).all()
    assert np.isnan(out.uncertainty_image).all()
    # What the online learner serves then: NaN, and an uncertainty only for a memory.
    p = UnknownPrediction.of((4, 6), uncertainty=True)
    assert p.uncertainty.shape == (4, 6) and np.isnan(p.uncertainty).all() and p.no_model
    assert UnknownPrediction.of((4, 6)).uncertainty is None


def test_nonfinite_uncertainty_is_unknown_and_a_wrong_shape_is_refused() -> None:
    def unc(img: np.ndarray) -> np.ndarray:
        u = np.full(img.shape[:2], 0.7, np.float32)
        u[:, : img.shape[1] // 2] = np.inf  # the +y half
        return u

    out = run_one(UncertainPredictor(unc_fn=unc))
    u_occ = out.uncertainty_occupancy.reshape(16, 16)
    seen = out.occupancy.reshape(16, 16) >= 0
    assert (u_occ[8:][seen[8:]] == -1).all() and (u_occ[:8][seen[:8]] == 70).all()
    assert out.uncertainty_image is not None and np.isnan(out.uncertainty_image[:, :32]).all()
    with pytest.raises(ValueError, match="uncertainty"):
        run_one(UncertainPredictor(unc_fn=lambda img: np.zeros((3, 3))))


def test_costmap_config_policy_reaches_the_runtime_from_plain_keys() -> None:
    from vstrong.utils.config import from_plain

    cfg = from_plain(
        RuntimeConfig, {"costmap": {"uncertainty_policy": "unknown", "uncertainty_threshold": 0.3}}
    )
    assert cfg.costmap == CostmapConfig(uncertainty_policy="unknown", uncertainty_threshold=0.3)


def test_ego_mask_pixels_stay_out_of_the_costmap() -> None:
    # The bottom 20 image rows are "the hood": the cells only they reach stay unknown,
    # in the cost and in the uncertainty, while the cost image keeps them.
    r, c = down_footprint(ORIGIN, RES)
    ego = np.zeros((48, 64), dtype=bool)
    ego[28:] = True
    pred = UncertainPredictor(unc_fn=lambda img: np.full(img.shape[:2], 0.2, np.float32))
    rt = Runtime(pred, down_camera(), with_policy("ignore"), backend="numpy", ego_mask=ego)
    rt.add_pose(PoseSample(0.0, np.eye(4)))
    out = rt.process(frame(0.0))
    assert out is not None
    seen = np.zeros((16, 16), dtype=bool)
    seen[r[~ego], c[~ego]] = True
    grid = out.occupancy.reshape(16, 16)
    assert (grid[seen] == 30).all() and (grid[~seen] == -1).all()
    assert ((out.uncertainty_occupancy.reshape(16, 16) >= 0) == seen).all()
    hood_only = np.zeros((16, 16), dtype=bool)
    hood_only[r[ego], c[ego]] = True
    assert (hood_only & ~seen).any()  # the mask did hide cells
    assert np.isfinite(out.cost_image[ego]).all()
    # a frame of another size than the mask is skipped, not fused without it
    rt2 = Runtime(pred, down_camera(), small_config(), backend="numpy", ego_mask=ego[:, :32])
    rt2.add_pose(PoseSample(0.0, np.eye(4)))
    assert rt2.process(frame(0.0)) is None and rt2.stats.skipped_ego_mask_size == 1
    with pytest.raises(ValueError, match="ego_mask"):
        Runtime(pred, down_camera(), small_config(), ego_mask=np.zeros((48, 64)))
