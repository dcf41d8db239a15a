"""The feature memory a training run fits: which frames it reads, what it stores and
reports, and that it follows the config."""

from __future__ import annotations

import json
import shutil
from dataclasses import replace

import numpy as np
import pytest
import yaml

from tests.support.training import small_config
from vstrong.inference import Predictor
from vstrong.logs import Log
from vstrong.models import load_model
from vstrong.training import train
from vstrong.training.uncertainty import memory_frames


@pytest.fixture(scope="module")
def log_copy(tiny_forest_log, tmp_path_factory):
    # one copy for the module: the second run reuses the first one's label cache
    out = tmp_path_factory.mktemp("unc") / "log"
    shutil.copytree(tiny_forest_log, out)
    return out


def test_a_run_fits_its_memory_and_the_model_predicts_uncertainty(log_copy, tmp_path):
    cfg = small_config()
    cfg.calibration = replace(cfg.calibration, holdout_every=4, min_pixels=20)
    cfg.uncertainty = replace(cfg.uncertainty, size=64, dim=8, candidates=400)
    run = tmp_path / "run"
    train(cfg, [log_copy], run, progress=False)
    summary = json.loads((run / "train_summary.json").read_text())["uncertainty"]
    assert summary["size"] == 64 and summary["dim"] == 8 and summary["levels"] == 3
    assert 0 <= summary["d50"] < summary["d99"]
    info = summary["info"]
    assert info["reference"] == "held-out frames" and info["reference_frames"] >= 2
    # the forest world's classes, as its label images name them
    log = Log.open(log_copy)
    assert "trail" in info["classes_seen"] and "cactus" not in info["classes_seen"]
    doc = yaml.safe_load((run / "model.yaml").read_text())
    assert doc["uncertainty"]["size"] == 64
    model = load_model(run)
    assert model.memory is not None and model.memory.size == 64
    pred = Predictor(model)(log.load_image(0))
    u = pred.uncertainty
    assert u is not None and u.shape == pred.cost.shape
    assert np.isfinite(u).all() and u.min() >= 0 and u.max() <= 1


def test_memory_off_saves_a_model_without_uncertainty(log_copy, tmp_path):
    cfg = small_config()
    cfg.uncertainty = replace(cfg.uncertainty, enabled=False)
    train(cfg, [log_copy], tmp_path / "run", progress=False)
    summary = json.loads((tmp_path / "run" / "train_summary.json").read_text())
    assert summary["uncertainty"] == {"enabled": False}
    model = load_model(tmp_path / "run")
    assert model.memory is None
    assert Predictor(model)(Log.open(log_copy).load_image(0)).uncertainty is None


def test_memory_frames_share_the_frames_over_the_logs():
    class _P:  # the parts of a PreparedLog memory_frames reads
        def __init__(self, n: int, held: list[int]) -> None:
            self.samples = [type("S", (), {"position": i})() for i in range(n)]
            self.held_out = held

    a, b = _P(30, [5, 15, 25]), _P(10, [7])
    train_, ref = memory_frames([a, b], 8)  # type: ignore[list-item]
    per_log = [sum(1 for p, _ in train_ if p is q) for q in (a, b)]
    assert per_log == [6, 2]  # 8 frames shared 3:1
    assert [i for p, i in train_ if p is a] == [0, 6, 12, 17, 23, 29]
    assert sorted(i for _, i in ref) == [5, 7, 15, 25]
