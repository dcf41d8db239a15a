"""An imported RELLIS-3D-layout log goes through labels, train and evaluate: an importer's
log must serve every later stage, not only pass validation."""

import dataclasses
import json

import pytest

from tests.support.rellis3d import make_synthetic
from tests.support.training import small_config
from vstrong.cli.main import main
from vstrong.evaluation.evaluate import EvalConfig
from vstrong.labels import FootprintConfig
from vstrong.logs import Log, validate
from vstrong.logs.rellis3d import Rellis3DConfig, import_rellis3d


@pytest.fixture(scope="module")
def imported(tmp_path_factory):
    root = tmp_path_factory.mktemp("rellis")
    make_synthetic(root, frames=30, label_missing=(), pitch=0.35)
    return import_rellis3d(Rellis3DConfig(root=root), root / "log", progress=False)


@pytest.mark.slow
def test_labels_train_evaluate_on_imported_log(imported, tmp_path, capsys):
    assert validate(imported, deep=True).ok
    log = Log.open(imported)
    assert log.has_labels and log.bev_map is None
    labels_out = tmp_path / "labels"
    rc = main(
        [
            "labels",
            "--log",
            str(imported),
            "--out",
            str(labels_out),
            "--horizon",
            "6",
            "--horizon-unit",
            "metres",
            "--quiet",
        ]
    )
    assert rc == 0, capsys.readouterr().err
    summary = json.loads((labels_out / "summary.json").read_text())
    assert summary["labelled"] >= 20

    cfg = small_config()
    cfg.labels = dataclasses.replace(
        cfg.labels, footprint=FootprintConfig(horizon=6, horizon_unit="metres")
    )
    from vstrong.training import train

    run = tmp_path / "run"
    result = train(cfg, [imported], run, progress=False)
    assert result.frames >= 20

    from vstrong.evaluation.evaluate import evaluate

    metrics = evaluate(
        run, imported, tmp_path / "eval", EvalConfig(report_frames=2), progress=False
    )
    assert 0.0 <= metrics["auroc"] <= 1.0 and metrics["n_pixels"] > 0
    # No ground-truth BEV map in RELLIS-3D: the planning protocol is skipped, not faked.
    assert metrics["planning_runs"] == 0 and metrics["collision_rate"] is None
    assert (tmp_path / "eval" / "report.html").is_file()
