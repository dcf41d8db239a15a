"""`vstrong demo` reuses its logs and model only when they were made with the same
settings: another validation size regenerates that log alone."""

import json

import pytest

from tests.support.training import small_config
from vstrong.evaluation.demo import DemoConfig, run_demo
from vstrong.evaluation.evaluate import EvalConfig, PlanningEvalConfig
from vstrong.logs import Log


def _mtime(path):
    return path.stat().st_mtime_ns


@pytest.mark.slow
def test_demo_stages_are_keyed_by_their_settings(tmp_path):
    cfg = DemoConfig(
        train_frames=8,
        val_frames=6,
        width=96,
        height=72,
        train=small_config(),
        eval=EvalConfig(report_frames=1, planning=PlanningEvalConfig(runs=0)),
    )
    metrics = run_demo(tmp_path, cfg, progress=False)
    assert 0 <= metrics["auroc"] <= 1
    summary = json.loads((tmp_path / "eval" / "demo_summary.json").read_text())
    assert summary["auroc"] == metrics["auroc"]
    assert summary["ece"] == metrics["ece"] and summary["lethal_recall"] == metrics["lethal_recall"]
    train_log = tmp_path / "logs" / "train" / "log.yaml"
    val_log = tmp_path / "logs" / "val" / "log.yaml"
    model = tmp_path / "run" / "model.safetensors"
    before = {p: _mtime(p) for p in (train_log, val_log, model)}
    assert (tmp_path / "logs" / "train.stage.json").is_file()
    assert (tmp_path / "run.stage.json").is_file()

    # Identical settings: logs and model are reused.
    run_demo(tmp_path, cfg, progress=False)
    assert {p: _mtime(p) for p in before} == before

    # A larger validation log: regenerated; the training log and the model are not.
    bigger = DemoConfig(**{**cfg.__dict__, "val_frames": 7})
    metrics = run_demo(tmp_path, bigger, progress=False)
    assert len(Log.open(val_log.parent)) == 7 and metrics["frames_evaluated"] == 7
    assert _mtime(val_log) != before[val_log]
    assert _mtime(train_log) == before[train_log] and _mtime(model) == before[model]
