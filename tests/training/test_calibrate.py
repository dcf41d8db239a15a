"""The calibration fit of a training run: which frames it uses, what the drive says of
their pixels, and what a run stores and reports."""

from __future__ import annotations

import json
import shutil
from dataclasses import replace

import numpy as np
import pytest
import yaml

from tests.support.training import small_config
from vstrong.labels.geometric import GROUND, IGNORED, OBSTACLE, GeometricTruthConfig
from vstrong.models import load_model
from vstrong.models.calibration import model_calibration
from vstrong.training import adapt, train
from vstrong.training.calibrate import (
    NOT_TRAVERSABLE_PIXEL,
    TRAVERSABLE_PIXEL,
    UNLABELLED_PIXEL,
    CalibrationConfig,
    calibration_targets,
    fit_pixels,
    frame_pixels,
    split_holdout,
)
from vstrong.utils.errors import ConfigError


@pytest.mark.parametrize(
    ("n", "every", "held"),
    [
        (20, 10, [5, 15]),
        (12, 3, [1, 4, 7, 10]),
        (3, 10, [2]),  # a short log still holds one frame back
        (1, 10, []),  # one frame: fitted on it
        (8, 0, []),
    ],
)
def test_split_holdout_known_answers(n, every, held):
    train_, out = split_holdout(list(range(n)), every)
    assert out == held
    assert sorted(train_ + out) == list(range(n)) and not set(train_) & set(out)


def test_split_holdout_in_blocks():
    # Groups of every * block = 20 positions; the 5 in the middle of each are held out.
    train_, out = split_holdout(list(range(100, 140)), 4, block=5)
    assert out == [*range(110, 115), *range(130, 135)]
    assert sorted(train_ + out) == list(range(100, 140))


def test_targets_geometry_wins_over_a_mask_that_climbed_an_obstacle():
    truth = np.array([[GROUND, OBSTACLE, IGNORED, IGNORED]], np.uint8)
    vouched = np.array([[False, True, True, False]])
    allowed = np.array([[True, True, True, True]])
    t = calibration_targets(truth, vouched, allowed)
    assert t.tolist() == [[TRAVERSABLE_PIXEL, NOT_TRAVERSABLE_PIXEL, TRAVERSABLE_PIXEL, 255]]
    t = calibration_targets(truth, None, np.array([[False, True, True, True]]))
    assert t.tolist() == [[UNLABELLED_PIXEL, NOT_TRAVERSABLE_PIXEL, 255, 255]]


def test_frame_pixels_samples_uniformly_and_skips_nan_scores():
    rng = np.random.default_rng(0)
    targets = np.full((40, 50), UNLABELLED_PIXEL, np.uint8)
    targets[:10] = NOT_TRAVERSABLE_PIXEL
    targets[20:] = TRAVERSABLE_PIXEL
    scores = np.linspace(-1, 1, 2000).reshape(40, 50)
    scores[0, 0] = np.nan
    s, y = frame_pixels(scores, targets, 10_000, rng)
    assert len(s) == 499 + 1000 and y.sum() == 499 and np.isfinite(s).all()
    s, y = frame_pixels(scores, targets, 300, rng)
    assert len(s) == 300 and 60 < y.sum() < 140  # about a third are obstacles


def test_fit_pixels_without_negatives_keeps_the_old_mapping_and_says_why():
    cfg = CalibrationConfig(min_pixels=50)
    cal = fit_pixels([np.linspace(0, 1, 500)], [np.zeros(500)], cfg, {"frames": 1})
    assert cal.is_legacy and "too few not-traversable" in cal.info["reason"]
    y = np.r_[np.zeros(250), np.ones(250)]
    cal = fit_pixels([np.r_[np.linspace(0.2, 1, 250), np.linspace(-1, 0.1, 250)]], [y], cfg, {})
    assert cal.source == "isotonic" and cal.info["fit_ece"] < 0.05 < cal.info["legacy_ece"]


@pytest.mark.parametrize(
    ("field", "value"), [("holdout_every", -1), ("bins", 1), ("max_frames", 0)]
)
def test_bad_calibration_settings_are_refused_naming_the_flag(field, value):
    cfg = small_config()
    setattr(cfg.calibration, field, value)
    with pytest.raises(ConfigError, match="--config.calibration." + field.replace("_", "-")):
        cfg.validate()


@pytest.fixture(scope="module")
def log_copy(tiny_forest_log, tmp_path_factory):
    log = tmp_path_factory.mktemp("cal") / "log"
    shutil.copytree(tiny_forest_log, log)
    return log


@pytest.mark.slow
def test_a_run_fits_its_calibration_on_held_back_frames_and_stores_it(log_copy, tmp_path):
    cfg = small_config()
    cfg.calibration = replace(cfg.calibration, holdout_every=4, min_pixels=20)
    run = tmp_path / "run"
    result = train(cfg, [log_copy], run, progress=False)
    summary = json.loads((run / "train_summary.json").read_text())
    cal = summary["calibration"]
    assert cal["source"] == "isotonic" and cal["held_out"] is True
    assert cal["frames"] >= 2 and cal["not_traversable_pixels"] >= 20
    # the held-back frames were not trained on
    assert result.frames == summary["frames"] <= 12 - cal["frames"]
    doc = yaml.safe_load((run / "model.yaml").read_text())
    assert doc["calibration"]["source"] == "isotonic"
    model = load_model(run)
    assert model_calibration(model).scores == tuple(doc["calibration"]["scores"])
    # adaptation refits it on frames it did not train on
    res = adapt(run, log_copy, tmp_path / "fs", frames=4, epochs=1, progress=False)
    fs = json.loads((tmp_path / "fs" / "train_summary.json").read_text())["calibration"]
    assert res.frames == 4 and fs["held_out"] is True and fs["source"] == "isotonic"


@pytest.mark.slow
def test_no_negatives_leaves_the_costs_uncalibrated_with_the_reason(log_copy, tmp_path, capsys):
    cfg = small_config()
    # Geometry that sees nothing (every point beyond range): only footprint positives.
    cfg.calibration = replace(cfg.calibration, geometry=GeometricTruthConfig(max_range_m=0.01))
    train(cfg, [log_copy], tmp_path / "run", progress=False)
    cal = json.loads((tmp_path / "run" / "train_summary.json").read_text())["calibration"]
    assert cal["source"] == "legacy" and cal["held_out"] is False
    assert "too few not-traversable pixels" in cal["reason"]
    assert "costs left uncalibrated" in capsys.readouterr().err
    with pytest.warns(UserWarning, match="uncalibrated"):
        load_model(tmp_path / "run")


def test_a_bad_geometry_threshold_names_its_train_flag():
    cfg = small_config()
    cfg.calibration = replace(cfg.calibration, geometry=GeometricTruthConfig(ground_tol=-1.0))
    with pytest.raises(ConfigError) as e:
        cfg.validate()
    assert str(e.value) == (
        "--config.calibration.geometry.ground-tol must be >= 0, got -1.0 "
        "(config key calibration.geometry.ground_tol)"
    )
