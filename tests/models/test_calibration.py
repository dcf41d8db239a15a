"""The score -> cost calibration: the isotonic fit against known answers and a naive
reference, the ranking it keeps, its torch / ONNX form, and how checkpoints carry it."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch
import torch.nn.functional as F  # noqa: N812
import yaml

from vstrong.evaluation.metrics import pixel_metrics
from vstrong.models import CheckpointError, load_model, save_model
from vstrong.models.calibration import (
    LEGACY,
    Calibration,
    CalibrationError,
    fit_calibration,
    isotonic_decreasing,
    model_calibration,
)
from vstrong.models.checkpoint import UncalibratedModelWarning


def naive_isotonic_decreasing(y: np.ndarray, w: np.ndarray) -> np.ndarray:
    """The min-max formula of isotonic regression: for a non-increasing fit,
    f_i = min_{j <= i} max_{k >= i} mean(y[j..k]) (weighted)."""
    n = len(y)
    f = np.empty(n)
    for i in range(n):
        best = np.inf
        for j in range(i + 1):
            worst = -np.inf
            for k in range(i, n):
                worst = max(worst, np.sum(w[j : k + 1] * y[j : k + 1]) / np.sum(w[j : k + 1]))
            best = min(best, worst)
        f[i] = best
    return f


@pytest.mark.parametrize("seed", range(5))
def test_pav_matches_the_naive_min_max_formula(seed):
    rng = np.random.default_rng(seed)
    n = 25
    x = np.arange(n, dtype=float)
    y = rng.random(n) + np.linspace(1, 0, n) * rng.random()
    w = rng.random(n) + 0.1
    bx, by, bw = isotonic_decreasing(x, y, w)
    expected = naive_isotonic_decreasing(y, w)
    # Expand the blocks back to the points: block k covers bw[k] of the weight.
    fitted = np.empty(n)
    cw = np.cumsum(w)
    ends = np.searchsorted(cw, np.cumsum(bw) - 1e-9) + 1
    start = 0
    for end, value in zip(ends, by, strict=True):
        fitted[start:end] = value
        start = end
    np.testing.assert_allclose(fitted, expected, atol=1e-12)
    assert np.all(np.diff(by) <= 1e-15) and np.all(np.diff(bx) > 0)
    assert np.isclose(bw.sum(), w.sum())


def test_fit_recovers_a_known_probability_curve():
    """Pixels whose true P(not traversable | s) is a known smooth curve: the fitted
    calibration reads it back within sampling error."""
    rng = np.random.default_rng(0)
    s = rng.uniform(-1, 1, 200_000)
    p = 1.0 / (1.0 + np.exp(12.0 * (s - 0.2)))  # obstacles below s ~ 0.2
    y = (rng.random(len(s)) < p).astype(float)
    cal = fit_calibration(s, y)
    grid = np.linspace(-0.95, 0.95, 39)
    truth = 1.0 / (1.0 + np.exp(12.0 * (grid - 0.2)))
    assert np.max(np.abs(cal.cost(grid) - truth)) < 0.05
    assert cal.source == "isotonic" and len(cal.scores) <= 200


def test_calibration_keeps_the_ranking_so_auroc_is_unchanged():
    rng = np.random.default_rng(1)
    s = np.clip(np.concatenate([rng.normal(0.6, 0.2, 5000), rng.normal(-0.1, 0.3, 5000)]), -1, 1)
    trav = np.r_[np.ones(5000, bool), np.zeros(5000, bool)]
    y = (~trav).astype(float)
    cal = fit_calibration(s, y)
    cost = cal.cost(s)
    # strictly decreasing in the score: the order of the pixels is the score's
    order = np.argsort(s)
    assert np.all(np.diff(cost[order].astype(np.float64)) <= 0)
    grid = np.linspace(-1, 1, 2001)
    assert np.all(np.diff(cal.cost(grid).astype(np.float64)) < 0)
    raw = pixel_metrics(s, trav)
    calibrated = pixel_metrics(1.0 - 2.0 * cost.astype(np.float64), trav)
    assert abs(raw.auroc - calibrated.auroc) < 1e-4


def test_perfectly_separated_scores_reach_zero_and_one():
    s = np.r_[np.linspace(-1, 0, 500), np.linspace(0.3, 1, 500)]
    y = np.r_[np.ones(500), np.zeros(500)]
    cal = fit_calibration(s, y)
    assert cal.cost(-0.5) > 0.99 and cal.cost(0.8) < 0.01


def test_numpy_and_torch_forms_agree_and_nan_stays_unknown():
    rng = np.random.default_rng(2)
    s = rng.uniform(-1, 1, 5000)
    y = (rng.random(5000) < (1 - s) ** 2 / 4).astype(float)
    cal = fit_calibration(s, y)
    grid = np.linspace(-1.2, 1.2, 997)
    np.testing.assert_allclose(
        cal.cost_torch(torch.from_numpy(grid)).numpy(), cal.cost(grid), atol=1e-6
    )
    assert np.isnan(cal.cost(np.array([np.nan, 0.0]))[0])
    inside = np.linspace(-1, 1, 101)
    np.testing.assert_allclose(LEGACY.cost(inside), (1 - inside) / 2, atol=1e-6)
    assert LEGACY.cost(1.2) == 0.0 and LEGACY.cost(-1.2) == 1.0


@pytest.mark.parametrize(
    ("scores", "costs", "problem"),
    [
        ((-1.0, float("nan")), (1.0, 0.0), "NaN"),
        ((-1.0, 0.0, 1.0), (0.2, 0.8, 0.0), "non-monotone"),
        ((0.5, 0.0), (1.0, 0.0), "strictly increase"),
        ((-1.0, 1.0), (1.5, 0.0), r"\[0, 1\]"),
        ((-1.0,), (1.0,), "knots"),
    ],
)
def test_broken_calibration_refused(scores, costs, problem):
    with pytest.raises(CalibrationError, match=problem):
        Calibration(scores, costs)
    with pytest.raises(CalibrationError, match=problem):
        Calibration.from_dict({"scores": list(scores), "costs": list(costs)})


@pytest.fixture
def trained(small_model, tmp_path):
    small_model.update_z(F.normalize(torch.randn(6, 64), dim=1))
    small_model.calibration = Calibration(
        (-0.5, 0.0, 0.5), (0.9, 0.4, 0.05), 1e-3, "isotonic", {"frames": 3}
    )
    save_model(small_model, tmp_path / "run")
    return small_model, tmp_path / "run"


def test_checkpoint_round_trip_keeps_the_calibration(trained):
    from vstrong.methods import load_checkpoint

    model, folder = trained
    with warnings.catch_warnings():
        warnings.simplefilter("error", UncalibratedModelWarning)
        for loaded in (load_model(folder), load_checkpoint(folder)):
            assert model_calibration(loaded) == model.calibration


def test_old_checkpoint_loads_with_one_warning_and_the_old_mapping(trained):
    from vstrong.inference import Predictor

    _, folder = trained
    doc = yaml.safe_load((folder / "model.yaml").read_text())
    del doc["calibration"]
    (folder / "model.yaml").write_text(yaml.safe_dump(doc))
    with pytest.warns(UncalibratedModelWarning, match="no cost calibration") as record:
        loaded = load_model(folder)
    assert len(record) == 1 and "\n" not in str(record[0].message)
    assert model_calibration(loaded) is LEGACY
    img = np.random.default_rng(0).integers(0, 255, (64, 96, 3), dtype=np.uint8)
    pred = Predictor(loaded)(img)
    np.testing.assert_allclose(pred.cost, (1 - pred.score) / 2, atol=1e-6)


@pytest.mark.parametrize(
    "edit",
    [
        {"scores": [-1.0, 0.0, 1.0], "costs": [0.1, 0.9, 0.0]},
        {"scores": [-1.0, ".nan"], "costs": [1.0, 0.0]},
        {"scores": [-1.0, 1.0], "costs": [1.0, float("nan")]},
        "not a mapping",
    ],
)
def test_broken_calibration_in_a_checkpoint_is_refused_at_load(trained, edit):
    _, folder = trained
    doc = yaml.safe_load((folder / "model.yaml").read_text())
    doc["calibration"] = edit if isinstance(edit, str) else {**doc["calibration"], **edit}
    (folder / "model.yaml").write_text(yaml.safe_dump(doc))
    with pytest.raises(CheckpointError, match=r"model.yaml.*broken calibration"):
        load_model(folder)


def test_predictor_and_model_cost_use_the_calibration(trained):
    from vstrong.inference import Predictor

    model, _ = trained
    img = np.random.default_rng(3).integers(0, 255, (64, 96, 3), dtype=np.uint8)
    pred = Predictor(model)(img)
    np.testing.assert_allclose(pred.cost, model.calibration.cost(pred.score), atol=1e-6)
