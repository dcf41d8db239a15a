"""The one cost -> grid value mapping: lethal is 100 (black in the PGM), below it graded and
never 100, unknown -1 / 205; the PGM's YAML thresholds read the lethal cells, and only
them, as occupied."""

from __future__ import annotations

import math

import numpy as np
import pytest
import yaml

from vstrong.costmap import (
    CostmapConfig,
    lethal_mask,
    load_map_server,
    map_server_thresholds,
    occupancy_values,
    pgm_values,
    save_map_server,
    to_occupancy_grid,
)
from vstrong.costmap.levels import (
    DEFAULT_LETHAL_PROBABILITY,
    UNKNOWN_PGM,
    darkest_graded_pgm,
    lethal_probability_problem,
)
from vstrong.geometry import GridSpec
from vstrong.utils.config import ConfigFieldError

COSTS = np.array([np.nan, np.inf, -np.inf, -0.5, 0.0, 0.1, 0.294, 0.3, 0.49, 0.5, 0.99, 1.0, 1.7])
LETHAL_PROBABILITIES = [1e-3, 0.1, 0.196, 0.2, 0.3, 0.5, 0.8, 0.985, 0.999, 1.0]


def _map_server_trinary(pixels: np.ndarray, occupied_thresh: float, free_thresh: float):
    """map_server's / nav2_map_server's trinary reading of a greyscale image with
    ``negate: 0`` (map_io loadMapFromFile): occupancy = 1 - p / 255; occupied (100) when
    occupancy > occupied_thresh, free (0) when occupancy < free_thresh, else unknown (-1)."""
    occ = 1.0 - pixels.astype(np.float64) / 255.0
    return np.where(occ > occupied_thresh, 100, np.where(occ < free_thresh, 0, -1))


def test_occupancy_known_answers() -> None:
    got = occupancy_values(COSTS).tolist()
    assert got == [-1, -1, -1, 0, 0, 10, 29, 30, 49, 100, 100, 100, 100]
    assert DEFAULT_LETHAL_PROBABILITY == 0.5
    assert occupancy_values(COSTS, 0.3).tolist() == [-1, -1, -1, 0, 0, 10, 29, 100, 100, 100,
                                                     100, 100, 100]  # fmt: skip
    # At 1.0 only cost 1 (or more) is lethal; 0.99 stays graded and is capped at 99.
    assert occupancy_values(COSTS, 1.0).tolist() == [-1, -1, -1, 0, 0, 10, 29, 30, 49, 50,
                                                     99, 100, 100]  # fmt: skip
    assert to_occupancy_grid(COSTS.reshape(1, -1), 0.3).tolist() == [
        occupancy_values(COSTS, 0.3).tolist()
    ]
    assert occupancy_values(COSTS).dtype == np.int8


@pytest.mark.parametrize("lp", LETHAL_PROBABILITIES)
def test_lethal_means_lethal_in_the_grid(lp: float) -> None:
    c = np.concatenate([np.linspace(-0.1, 1.1, 2401), [lp, np.nextafter(lp, 0), np.nan]])
    occ = occupancy_values(c, lp).astype(int)
    lethal = np.isfinite(c) & (np.clip(c, 0, 1) >= lp)
    np.testing.assert_array_equal(occ == 100, lethal)
    np.testing.assert_array_equal(lethal_mask(c, lp), lethal)
    known = np.isfinite(c)
    graded = known & ~lethal
    assert (occ[graded] >= 0).all() and (occ[graded] <= 99).all()
    np.testing.assert_array_equal(
        occ[graded], np.minimum(np.rint(100 * np.clip(c[graded], 0, 1)), 99)
    )
    assert (occ[~known] == -1).all()
    order = np.argsort(c[known], kind="stable")
    assert (np.diff(occ[known][order]) >= 0).all()  # monotonic in the cost


@pytest.mark.parametrize("lp", LETHAL_PROBABILITIES)
def test_map_server_reads_exactly_the_lethal_cells_as_occupied(lp: float) -> None:
    c = np.concatenate([np.linspace(-0.1, 1.1, 2401), [lp, np.nextafter(lp, 0), 50 / 255, np.nan]])
    p = pgm_values(c, lp)
    occupied_thresh, free_thresh = map_server_thresholds(lp)
    assert free_thresh <= occupied_thresh <= 1.0
    read = _map_server_trinary(p, occupied_thresh, free_thresh)
    lethal = np.isfinite(c) & (np.clip(c, 0, 1) >= lp)
    unknown = ~np.isfinite(c)
    np.testing.assert_array_equal(read[~unknown] == 100, lethal[~unknown])
    assert (p[unknown] == UNKNOWN_PGM).all() and (p[~unknown] != UNKNOWN_PGM).all()
    # Unknown is never free: unknown, or occupied when the lethal level is below its
    # occupancy 50/255.
    assert (read[unknown] == (-1 if lp > 50 / 255 else 100)).all()
    assert (p[lethal] == 0).all()
    graded = ~unknown & ~lethal
    assert (p[graded] >= darkest_graded_pgm(lp)).all()
    # The graded pixel is the cost, within 1.5 levels (2 where the darkest graded level
    # is the reserved 205).
    err = np.abs((255.0 - p[graded]) / 255.0 - np.clip(c[graded], 0, 1))
    assert err.max() <= (2.0 if darkest_graded_pgm(lp) == UNKNOWN_PGM else 1.5) / 255 + 1e-12
    # Reading the pixel occupancy with thresholds moved by a quarter level either way
    # (float rounding in a reader) changes nothing.
    for d in (-0.25 / 255, 0.25 / 255):
        moved = _map_server_trinary(p, occupied_thresh + d, free_thresh)
        np.testing.assert_array_equal(moved[~unknown] == 100, lethal[~unknown])


def test_map_server_thresholds_known_answers() -> None:
    assert map_server_thresholds(0.5) == (0.5, 0.196)  # 127.5 / 255
    occ, free = map_server_thresholds(1.0)
    assert occ == pytest.approx(254.5 / 255) and free == 0.196
    assert map_server_thresholds(0.1) == pytest.approx((0.1, 0.1))  # free lowered to occupied
    with pytest.raises(ValueError, match="never read as free"):
        map_server_thresholds(0.5, free_thresh=0.2)


def test_save_map_server_yaml_thresholds_follow_the_lethal_level(tmp_path) -> None:
    grid = GridSpec(origin=(0.0, 0.0), resolution=1.0, shape=(2, 4))
    cost = np.array([[0.0, 0.29, 0.3, 0.8], [np.nan, 0.1, 0.31, 1.0]], np.float32)
    pgm, yml = save_map_server(cost, grid, tmp_path / "m", lethal_probability=0.3)
    meta = yaml.safe_load(yml.read_text())
    assert meta["mode"] == "trinary" and meta["negate"] == 0
    assert meta["occupied_thresh"] == pytest.approx(0.3) and meta["free_thresh"] == 0.196
    pixels = np.flipud(np.frombuffer(pgm.read_bytes()[-8:], np.uint8).reshape(2, 4))
    read = _map_server_trinary(pixels, meta["occupied_thresh"], meta["free_thresh"])
    assert read.tolist() == [[0, -1, 100, 100], [-1, 0, 100, 100]]
    back, _ = load_map_server(yml)
    assert np.isnan(back[1, 0]) and back[0, 3] == 1.0 and back[1, 2] == 1.0
    assert back[0, 1] == pytest.approx(0.29, abs=1.5 / 255) and back[0, 1] < 0.3
    # The same cells are 100 in the OccupancyGrid.
    assert to_occupancy_grid(cost, 0.3).tolist() == [[0, 29, 100, 100], [-1, 10, 100, 100]]


@pytest.mark.parametrize("bad", [0, 0.0, -0.1, 1.01, math.nan, math.inf, True, "0.5", None])
def test_bad_lethal_probability_is_refused_naming_the_key(bad) -> None:
    assert lethal_probability_problem(bad) is not None
    with pytest.raises(ConfigFieldError) as e:
        CostmapConfig(lethal_probability=bad)
    assert e.value.key == "lethal_probability"
    assert "(0, 1]" in str(e.value) and "\n" not in str(e.value)
    with pytest.raises(ValueError, match="lethal_probability"):
        occupancy_values(COSTS, bad)


def test_good_lethal_probabilities_are_accepted() -> None:
    for ok in (1, 1.0, 0.5, 1e-9):
        assert lethal_probability_problem(ok) is None
        assert CostmapConfig(lethal_probability=ok).lethal_probability == ok
    assert CostmapConfig().lethal_probability == DEFAULT_LETHAL_PROBABILITY


def test_apply_uncertainty_for_each_policy():
    from vstrong.costmap.levels import apply_uncertainty

    cost = np.array([0.1, 0.1, 0.3, 0.8, np.nan, 0.2], np.float32)
    unc = np.array([0.0, 1.0, 0.5, 0.9, 0.9, np.nan], np.float32)
    np.testing.assert_array_equal(apply_uncertainty(cost, unc, "ignore"), cost.astype(np.float32))
    # raised toward lethal (0.5) by the uncertainty; at or above lethal it stays
    np.testing.assert_allclose(
        apply_uncertainty(cost, unc, "cost", 0.5),
        [0.1, 0.5, 0.4, 0.8, np.nan, 0.2],
        atol=1e-7,
    )
    np.testing.assert_allclose(
        apply_uncertainty(cost, unc, "lethal", 0.5, threshold=0.5),
        [0.1, 0.5, 0.5, 0.8, np.nan, 0.2],
    )
    np.testing.assert_allclose(
        apply_uncertainty(cost, unc, "unknown", 0.5, threshold=0.6),
        [0.1, np.nan, 0.3, np.nan, np.nan, 0.2],
    )
    # the published grid: lethal cells are 100, unknown -1
    occ = occupancy_values(apply_uncertainty(cost, unc, "lethal", 0.5), 0.5)
    assert occ.tolist() == [10, 100, 100, 100, -1, 20]
    with pytest.raises(ValueError, match="uncertainty policy"):
        apply_uncertainty(cost, unc, "panic")
    with pytest.raises(ValueError, match="differ in shape"):
        apply_uncertainty(cost, unc[:2], "cost")


def test_costmap_config_refuses_a_bad_uncertainty_policy():
    from vstrong.costmap import CostmapConfig
    from vstrong.utils.config import ConfigFieldError

    with pytest.raises(ConfigFieldError, match="uncertainty_policy"):
        CostmapConfig(uncertainty_policy="panic")  # type: ignore[arg-type]
    with pytest.raises(ConfigFieldError, match="uncertainty_threshold"):
        CostmapConfig(uncertainty_threshold=0.0)
