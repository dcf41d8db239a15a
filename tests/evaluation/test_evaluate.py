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
from vstrong.costmap import CostmapConfig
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
    assert 0 <= on_disk["ece"] <= 1 and 0 <= on_disk["lethal_recall"] <= 1
    assert sum(b["count"] for b in on_disk["reliability"]) == on_disk["n_pixels"]
    assert {"trail", "tree_trunk"} <= set(on_disk["class_mean_cost"])


@pytest.mark.slow
def test_report_embeds_pngs(evaluated):
    _, out, _, _ = evaluated
    page = (out / "report.html").read_text()
    images = re.findall(r'src="data:image/png;base64,([^"]+)"', page)
    # curves + reliability diagram + 2 frames x 5 panels (RGB, truth, cost, error and the
    # uncertainty of the trained model's feature memory) + 2 BEV plans
    assert len(images) == 2 + 2 * 5 + 2
    assert "frame 0: uncertainty" in page or "uncertainty</div>" in page
    for b64 in images:
        assert base64.b64decode(b64)[:8] == b"\x89PNG\r\n\x1a\n"
    assert "MPPI" in page and "ROC" in page and "reliability diagram" in page


@pytest.mark.skipif(shutil.which("chromium") is None, reason="Debian's chromium is not installed")
@pytest.mark.slow
def test_report_renders_in_chromium(evaluated):
    sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "scripts"))
    from check_report import check

    total, ok = check(evaluated[1] / "report.html")
    assert total == ok == 14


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


# --- Calibration ----------------------------------------------------------------------


class _ConstCostPredictor:
    """Cost 0.3 everywhere (score 1 - 2 cost, as the model defines it)."""

    cost = 0.3

    def predict(self, image):
        from types import SimpleNamespace

        cost = np.full(image.shape[:2], self.cost, np.float32)
        return SimpleNamespace(score=1.0 - 2.0 * cost, cost=cost)


CALIBRATION_KEYS = (
    "ece",
    "ece_bins",
    "lethal_probability",
    "lethal_recall",
    "false_lethal_rate",
    "traversable_cost_le_0p2",
    "traversable_cost_ge_0p5",
    "nontraversable_cost_ge_0p5",
    "calibration_n_pixels",
    "reliability",
    "class_mean_cost",
    "class_costs",
)


def test_metrics_json_and_report_have_the_calibration(tiny_forest_log, tmp_path, monkeypatch):
    from vstrong.inference import Predictor

    monkeypatch.setattr(
        Predictor, "from_checkpoint", staticmethod(lambda *a, **k: _ConstCostPredictor())
    )
    cfg = EvalConfig(
        report_frames=1,
        ece_bins=5,
        costmap=CostmapConfig(lethal_probability=0.25),
        planning=PlanningEvalConfig(runs=0),
    )
    evaluate(tmp_path / "run", tiny_forest_log, tmp_path / "out", cfg, progress=False)
    m = json.loads((tmp_path / "out" / "metrics.json").read_text())
    for key in CALIBRATION_KEYS:
        assert key in m, key
    # What the log's labels say, counted here pixel by pixel.
    log = Log.open(tiny_forest_log)
    onto, not_ego = log.meta.ontology, ~log.ego_mask
    n = n_non = 0
    names = set()
    for i in range(len(log)):
        label = log.load_label(i)
        trav = onto.traversability(label)
        kept = (trav >= 0) & not_ego
        n += int(kept.sum())
        n_non += int((kept & (trav == 0)).sum())
        names |= {onto.by_id(int(c)).name for c in np.unique(label[kept])}
    assert 0 < n_non < n and m["calibration_n_pixels"] == m["n_pixels"] == n
    assert m["ece"] == pytest.approx(abs(0.3 - n_non / n), abs=1e-6)
    # cost 0.3 >= the costmap's lethal probability 0.25 (the level the map makes lethal
    # and the planner avoids): every pixel is called lethal.
    assert m["lethal_probability"] == 0.25 and m["lethal_recall"] == 1.0
    assert m["false_lethal_rate"] == 1.0
    assert m["traversable_cost_le_0p2"] == 0.0 and m["nontraversable_cost_ge_0p5"] == 0.0
    assert m["ece_bins"] == 5 and [b["count"] for b in m["reliability"]] == [0, n, 0, 0, 0]
    assert m["reliability"][1]["nontraversable_fraction"] == pytest.approx(n_non / n)
    assert set(m["class_mean_cost"]) == names and "trail" in names
    assert all(v == pytest.approx(0.3) for v in m["class_mean_cost"].values())
    assert sum(c["pixels"] for c in m["class_costs"]) == n
    assert m["config"]["costmap"]["lethal_probability"] == 0.25 and m["config"]["ece_bins"] == 5
    assert "lethal_probability" not in m["config"]  # one number, the costmap's
    page = (tmp_path / "out" / "report.html").read_text()
    assert 'alt="reliability diagram"' in page and "<h2>Calibration</h2>" in page
    assert "Mean cost per class" in page and "<td style='text-align:left'>trail</td>" in page
    images = re.findall(r'alt="([^"]+)" src="data:image/png;base64,([^"]+)"', page)
    assert [alt for alt, _ in images][:2] == ["ROC and PR curves", "reliability diagram"]
    assert base64.b64decode(images[1][1])[:8] == b"\x89PNG\r\n\x1a\n"
    assert "<th>ece</th>" in page and "<th>lethal_recall</th>" in page


_LP_FLAG = "--config.costmap.lethal-probability"


@pytest.mark.parametrize(
    ("field", "value", "flag"),
    [
        ("costmap.lethal_probability", 0.0, _LP_FLAG),
        ("costmap.lethal_probability", 1.5, _LP_FLAG),
        ("costmap.lethal_probability", float("nan"), _LP_FLAG),
        ("costmap.lethal_probability", -0.1, _LP_FLAG),
        ("costmap.lethal_probability", True, _LP_FLAG),
        ("ece_bins", 0, "--config.ece-bins"),
        ("ece_bins", 1001, "--config.ece-bins"),
        ("ece_bins", 2.5, "--config.ece-bins"),
        ("ece_bins", True, "--config.ece-bins"),
    ],
)
def test_eval_config_validation_names_the_flag(field, value, flag):
    from vstrong.utils.errors import ConfigError

    if field.startswith("costmap."):
        # CostmapConfig refuses the value when it is built; a config altered in code
        # afterwards (the dataclass is frozen, so only by force) is still caught.
        cfg = EvalConfig()
        object.__setattr__(cfg.costmap, field.split(".")[1], value)
    else:
        cfg = dataclasses.replace(EvalConfig(), **{field: value})
    with pytest.raises(ConfigError) as e:
        cfg.validate()
    msg = str(e.value)
    assert "\n" not in msg and msg.startswith(flag) and f"config key {field}" in msg
    with pytest.raises(ConfigError, match=r"^--config\.eval\." + flag[len("--config.") :]):
        cfg.validate("--config.eval")
    # evaluate() refuses it before it opens the log or loads a model.
    with pytest.raises(ConfigError, match=flag):
        evaluate("no-such-run", "no-such-log", "no-such-out", cfg, progress=False)


def test_eval_config_defaults_and_edges_are_valid():
    EvalConfig().validate()
    EvalConfig(costmap=CostmapConfig(lethal_probability=1.0), ece_bins=1).validate()
    EvalConfig(costmap=CostmapConfig(lethal_probability=1), ece_bins=1000).validate()
    assert (EvalConfig().costmap.lethal_probability, EvalConfig().ece_bins) == (0.5, 10)


def test_eval_config_has_one_lethal_probability_the_costmaps():
    # The calibration metrics, the published map and the planner share one lethal level.
    names = {f.name for f in dataclasses.fields(EvalConfig)}
    assert "lethal_probability" not in names and "costmap" in names
    with pytest.raises(TypeError, match="lethal_probability"):
        EvalConfig(lethal_probability=0.3)  # type: ignore[call-arg]


def test_printed_line_has_ece_and_lethal_recall(tmp_path, capsys, monkeypatch):
    import vstrong.cli.evaluate as cli
    from vstrong.cli.main import main

    m = {
        "auroc": 0.91,
        "ap": 0.8,
        "f1": 0.7,
        "ece": 0.123,
        "lethal_recall": 0.876,
        "lethal_probability": 0.5,
        "collision_rate": None,
        "success_rate": 1.0,
        "demo_seconds": 3.0,
    }
    monkeypatch.setattr(cli, "run_demo", lambda *a, **k: m)
    assert main(["demo", "--out", str(tmp_path / "d"), "--quiet"]) == 0
    line = capsys.readouterr().out.splitlines()[0]
    assert "AUROC 0.910" in line and "ECE 0.123" in line
    assert "lethal recall 0.876 (cost >= 0.5)" in line
    monkeypatch.setattr(cli, "evaluate_run", lambda *a, **k: {**m, "ece": None})
    args = ["evaluate", "--checkpoint", str(tmp_path), "--log", str(tmp_path)]
    assert main([*args, "--out", str(tmp_path / "e"), "--quiet"]) == 0
    assert "ECE n/a" in capsys.readouterr().out


_EVAL = ["evaluate", "--checkpoint", "R", "--log", "L", "--out", "O"]
_DEMO = ["demo", "--out", "O", "--quiet"]


@pytest.mark.slow
@pytest.mark.parametrize(
    ("args", "flag", "value"),
    [
        (_EVAL, "costmap.lethal-probability", "1.5"),
        (_EVAL, "ece-bins", "0"),
        (_DEMO, "eval.costmap.lethal-probability", "0"),
        (_DEMO, "eval.ece-bins", "5000"),
    ],
)
def test_cli_refuses_bad_calibration_flags_in_one_line(args, flag, value, tmp_path):
    from tests.cli.bad_input import assert_one_line_error, run_vstrong

    argv = [str(tmp_path / a) if a in ("R", "L", "O") else a for a in args]
    result = run_vstrong([*argv, f"--config.{flag}", value], timeout=120)
    # "must be": the value is refused, not the flag unknown.
    assert_one_line_error(result, f"--config.{flag}", value, "must be")
    assert not (tmp_path / "O").exists()  # refused before any work


@pytest.mark.slow
@pytest.mark.parametrize(
    ("args", "old", "new"),
    [
        (_EVAL, "--config.lethal-probability", "--config.costmap.lethal-probability"),
        (_DEMO, "--config.eval.lethal-probability", "--config.eval.costmap.lethal-probability"),
    ],
)
def test_cli_refuses_the_removed_lethal_probability_flag(args, old, new, tmp_path):
    from tests.cli.bad_input import assert_one_line_error, run_vstrong

    argv = [str(tmp_path / a) if a in ("R", "L", "O") else a for a in args]
    result = run_vstrong([*argv, old, "0.3"], timeout=120)
    # Refused as unknown, pointing at the one lethal probability, before any work.
    assert_one_line_error(result, old, "Unrecognized", new)
    assert not (tmp_path / "O").exists()


# --- Uncertainty ----------------------------------------------------------------------


class _UncertainPredictor:
    """A cost that is right on the left half of the image and wrong on the right half
    and on every bush pixel (the "novel" class of the test), with an uncertainty that
    says so: 0.1 where the cost is right, 0.9 on the wrong half, 0.95 on bushes."""

    model = None

    def __init__(self, log: Log) -> None:
        self.log = log
        self.calls = 0

    def predict(self, image):
        from types import SimpleNamespace

        i = self.calls
        self.calls += 1
        label = self.log.load_label(i)
        trav = self.log.meta.ontology.traversability(label)
        right = np.where(trav == 1, 0.1, 0.9).astype(np.float32)
        cost = right.copy()
        w = image.shape[1]
        cost[:, w // 2 :] = 1.0 - right[:, w // 2 :]  # the wrong side of 0.5
        bush = label == self.log.meta.ontology.id_of("bush")
        cost[bush] = 1.0 - right[bush]
        unc = np.full(image.shape[:2], 0.1, np.float32)
        unc[:, w // 2 :] = 0.9
        unc[bush] = 0.95
        return SimpleNamespace(score=1.0 - 2.0 * cost, cost=cost, uncertainty=unc)


def test_evaluate_reports_the_uncertainty(tiny_forest_log, tmp_path, monkeypatch):
    from vstrong.inference import Predictor

    log = Log.open(tiny_forest_log)
    fake = _UncertainPredictor(log)
    monkeypatch.setattr(Predictor, "from_checkpoint", staticmethod(lambda *a, **k: fake))
    cfg = EvalConfig(report_frames=1, novel_classes=("bush",), planning=PlanningEvalConfig(runs=0))
    m = evaluate(tmp_path / "run", tiny_forest_log, tmp_path / "out", cfg, progress=False)
    # errors are exactly the right half; the uncertainty ranks every one of them first
    assert m["uncertainty_error_auroc"] == pytest.approx(1.0)
    assert m["novel_classes"] == ["bush"] and m["novel_pixels"] > 0
    # bush pixels (0.95) above everything else, which is at most 0.9
    assert m["uncertainty_novel_auroc"] == pytest.approx(1.0)
    onto, not_ego = log.meta.ontology, ~log.ego_mask
    trav = [onto.traversability(log.load_label(i)) for i in range(len(log))]
    t = np.stack([(x == 1) & not_ego for x in trav])
    half = np.zeros_like(t)
    half[..., t.shape[-1] // 2 :] = True
    assert m["uncertainty_high_traversable_share"] == pytest.approx((t & half).sum() / t.sum())
    html = (tmp_path / "out" / "report.html").read_text()
    assert "<h2>Uncertainty</h2>" in html and "novel classes: bush" in html
    assert "frame 0: uncertainty" in html


def test_evaluate_refuses_an_unknown_novel_class(tiny_forest_log, tmp_path, monkeypatch):
    from vstrong.evaluation.evaluate import EvaluationError
    from vstrong.inference import Predictor

    log = Log.open(tiny_forest_log)
    monkeypatch.setattr(
        Predictor, "from_checkpoint", staticmethod(lambda *a, **k: _UncertainPredictor(log))
    )
    cfg = EvalConfig(novel_classes=("unicorn",), planning=PlanningEvalConfig(runs=0))
    with pytest.raises(EvaluationError, match=r"novel-classes names \['unicorn'\]"):
        evaluate(tmp_path / "run", tiny_forest_log, tmp_path / "out", cfg, progress=False)


class _UnsurePredictor:
    """Cost 0.1 everywhere, uncertainty 1 on the left half of the image, 0 elsewhere."""

    def predict(self, image):
        from types import SimpleNamespace

        unc = np.zeros(image.shape[:2], np.float32)
        unc[:, : image.shape[1] // 2] = 1.0
        return SimpleNamespace(cost=np.full(image.shape[:2], 0.1, np.float32), uncertainty=unc)


@pytest.mark.parametrize("policy", ["ignore", "cost", "lethal", "unknown"])
def test_the_planner_plans_on_the_costmap_the_policy_makes(tiny_forest_log, policy) -> None:
    from vstrong.costmap import CostmapConfig
    from vstrong.evaluation.evaluate import plan_frame

    log = Log.open(tiny_forest_log)
    cfg = EvalConfig(
        costmap=CostmapConfig(uncertainty_policy=policy),
        planning=PlanningEvalConfig(samples=64, horizon=10, max_steps=3),
    )
    costmap = plan_frame(log, _UnsurePredictor(), 0, cfg).costmap
    seen = np.isfinite(costmap)
    high = seen & (costmap >= 0.5)
    if policy in ("ignore", "unknown"):
        # unknown cells are filled from their neighbours like any hole of the projection
        assert np.nanmax(costmap) == pytest.approx(0.1) and not high.any()
    else:
        # the camera's left half lands left of the vehicle (+y, the upper rows of the
        # grid): lethal there (0.1 + 1 * (0.5 - 0.1) for "cost"), 0.1 on the right
        # (the nearest filling spreads it a few cells into holes on the other side)
        rows = np.nonzero(high)[0]
        assert high.sum() > 20
        assert np.mean(rows >= costmap.shape[0] // 2) > 0.9
        assert np.nanmin(costmap) == pytest.approx(0.1)


class _HoodPredictor:
    """Cost and uncertainty 1 on the own vehicle's pixels, 0.1 and 0 elsewhere."""

    def __init__(self, ego: np.ndarray) -> None:
        self.ego = ego

    def predict(self, image):
        from types import SimpleNamespace

        cost = np.where(self.ego, 1.0, 0.1).astype(np.float32)
        return SimpleNamespace(cost=cost, uncertainty=self.ego.astype(np.float32))


@pytest.mark.parametrize("policy", ["ignore", "lethal"])
def test_the_planning_costmap_leaves_the_own_vehicle_out(tiny_forest_log, policy) -> None:
    from vstrong.costmap import CostmapConfig
    from vstrong.evaluation.evaluate import plan_frame

    log = Log.open(tiny_forest_log)
    ego = log.ego_mask
    # the hood has depth inside the costmap's height band: it would land ahead of the
    # vehicle's origin, under its own front, and block every path with "lethal"
    assert ego.any() and np.isfinite(log.load_depth(0)[ego]).any()
    cfg = EvalConfig(
        costmap=CostmapConfig(uncertainty_policy=policy),
        planning=PlanningEvalConfig(samples=64, horizon=10, max_steps=3),
    )
    run = plan_frame(log, _HoodPredictor(ego), 0, cfg)
    assert np.nanmax(run.costmap) == pytest.approx(0.1) and not run.blocked
