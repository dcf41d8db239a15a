"""End to end: train a tiny model, evaluate it, check metrics.json and the report."""

import base64
import dataclasses
import json
import re
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest

from tests.support.training import small_config
from vstrong.evaluation.evaluate import EvalConfig, PlanningEvalConfig, evaluate, expert_ahead
from vstrong.logs import Log
from vstrong.training import train

KEYS = (
    "auroc",
    "ap",
    "f1",
    "fpr",
    "fnr",
    "precision",
    "recall",
    "threshold",
    "collision_rate",
    "success_rate",
)


@pytest.fixture(scope="module")
def evaluated(tiny_forest_log, sim_root, tmp_path_factory):
    from tests.support.sim import make_sim_log

    root = tmp_path_factory.mktemp("eval")
    log = root / "train"
    shutil.copytree(tiny_forest_log, log)
    run = root / "run"
    train(small_config(), [log], run, progress=False)
    test_log = make_sim_log(sim_root, "forest-trail", frames=10, seed=5)
    cfg = EvalConfig(
        report_frames=2,
        planning=PlanningEvalConfig(
            runs=2, samples=200, horizon=20, goal_distance=6.0, max_steps=60
        ),
    )
    metrics = evaluate(run, test_log, root / "out", cfg, progress=False)
    return metrics, root / "out", test_log, run


@pytest.mark.slow
def test_metrics_json(evaluated):
    metrics, out, _, _ = evaluated
    on_disk = json.loads((out / "metrics.json").read_text())
    for key in KEYS:
        assert key in on_disk
    assert 0.5 < on_disk["auroc"] <= 1.0  # better than chance even when tiny
    assert on_disk["n_pixels"] == on_disk["n_positive"] + on_disk["n_negative"] > 0
    assert on_disk["planning_runs"] == 2
    assert on_disk["frames_evaluated"] == 10
    assert metrics["auroc"] == on_disk["auroc"]


@pytest.mark.slow
def test_report_embeds_pngs(evaluated):
    _, out, _, _ = evaluated
    page = (out / "report.html").read_text()
    images = re.findall(r'src="data:image/png;base64,([^"]+)"', page)
    # curves + 2 frames x 4 panels + 2 BEV plans
    assert len(images) == 1 + 2 * 4 + 2
    for b64 in images:
        assert base64.b64decode(b64)[:8] == b"\x89PNG\r\n\x1a\n"
    assert "MPPI" in page and "ROC" in page


@pytest.mark.skipif(shutil.which("chromium") is None, reason="Debian's chromium is not installed")
@pytest.mark.slow
def test_report_renders_in_chromium(evaluated):
    sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "scripts"))
    from check_report import check

    total, ok = check(evaluated[1] / "report.html")
    assert total == ok == 11


@pytest.mark.slow
def test_expert_ahead_known_answer(evaluated):
    _, _, test_log, _ = evaluated
    log = Log.open(test_log)
    t = log.records[0].timestamp
    path, goal = expert_ahead(log, t, 3.0)
    assert np.allclose(path[0], 0, atol=1e-9)  # starts at the vehicle, heading 0
    steps = np.linalg.norm(np.diff(path[:, :2], axis=0), axis=1)
    # Arc length is measured on the world xy plane; the path is in the (tilted) vehicle
    # frame, so lengths agree to the terrain's slope.
    assert steps.sum() >= 3.0 * 0.99 and steps[:-1].sum() < 3.0 * 1.01
    assert goal[0] > 2.0  # mostly ahead of the vehicle
    assert expert_ahead(log, log.records[-1].timestamp, 1000.0) is None


@pytest.mark.slow
def test_evaluate_needs_labels(evaluated, tmp_path):
    _, _, test_log, run = evaluated
    from vstrong.logs import LogWriter

    log = Log.open(test_log)
    unlabelled = tmp_path / "nolabels"
    meta = dataclasses.replace(log.meta, ego_mask=None, bev_map=None)
    with LogWriter(unlabelled, meta) as w:
        f = log[0]
        w.add_frame(f.timestamp, f.image, f.depth)
        w.set_poses(log.pose_times, log.poses)
    with pytest.raises(ValueError, match="no ground-truth label"):
        evaluate(run, unlabelled, tmp_path / "o", progress=False)


@pytest.mark.slow
def test_plan_command_writes_picture(evaluated, tmp_path, capsys):
    from vstrong.cli.main import main

    _, _, test_log, run = evaluated
    png = tmp_path / "plan.png"
    rc = main(
        [
            "plan",
            "--checkpoint",
            str(run),
            "--log",
            str(test_log),
            "--frame",
            "0",
            "--out",
            str(png),
            "--config.planning.samples",
            "200",
            "--config.planning.goal-distance",
            "6",
            "--config.planning.max-steps",
            "60",
        ]
    )
    assert rc == 0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "picture" in capsys.readouterr().out
    assert (
        main(
            [
                "plan",
                "--checkpoint",
                str(run),
                "--log",
                str(test_log),
                "--frame",
                "9",
                "--config.planning.goal-distance",
                "500",
            ]
        )
        == 1
    )


class _FlatPredictor:
    """Cost 0.1 everywhere: enough to plan without a trained model."""

    def predict(self, image):
        from types import SimpleNamespace

        return SimpleNamespace(cost=np.full(image.shape[:2], 0.1, np.float32))


def _without_bev(tiny_forest_log, tmp_path) -> Path:
    log = tmp_path / "nobev"
    shutil.copytree(tiny_forest_log, log)
    y = log / "log.yaml"
    y.write_text("".join(s for s in y.read_text().splitlines(True) if not s.startswith("bev_map")))
    (log / "bev_map.npz").unlink()
    return log


def test_plan_without_ground_truth_is_unknown_not_safe(tiny_forest_log, tmp_path) -> None:
    from vstrong.evaluation.evaluate import plan_frame

    log = Log.open(_without_bev(tiny_forest_log, tmp_path))
    cfg = EvalConfig(planning=PlanningEvalConfig(samples=64, horizon=10, max_steps=5))
    r = plan_frame(log, _FlatPredictor(), 0, cfg)
    assert r.collided is None
    assert "no collision" not in r.verdict and "no ground truth" in r.verdict


def test_plan_frame_out_of_range(tiny_forest_log) -> None:
    from vstrong.evaluation.evaluate import EvaluationError, plan_frame

    log = Log.open(tiny_forest_log)
    with pytest.raises(EvaluationError, match=r"frame 999 is out of range \(0\.\.11\)"):
        plan_frame(log, _FlatPredictor(), 999, EvalConfig())


def test_plan_command_says_there_is_no_ground_truth(
    tiny_forest_log, tmp_path, capsys, monkeypatch
) -> None:
    from vstrong.cli.main import main
    from vstrong.inference import Predictor

    flat = staticmethod(lambda *a, **k: _FlatPredictor())
    monkeypatch.setattr(Predictor, "from_checkpoint", flat)
    log = _without_bev(tiny_forest_log, tmp_path)
    rc = main(
        [
            "plan",
            "--checkpoint",
            str(tmp_path),
            "--log",
            str(log),
            "--frame",
            "0",
            "--out",
            str(tmp_path / "p.png"),
            "--config.planning.samples",
            "64",
            "--config.planning.horizon",
            "10",
            "--config.planning.max-steps",
            "5",
        ]
    )
    assert rc == 0
    out = capsys.readouterr().out
    assert "no ground truth" in out and "no collision" not in out
