"""``vstrong evaluate --truth geometric``: a model evaluated against the geometric truth of
each frame's depth, on logs without human labels."""

from __future__ import annotations

import base64
import dataclasses
import hashlib
import json
import re
import shutil
from collections.abc import Callable
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from tests.cli.bad_input import assert_one_line_error, run_vstrong
from tests.support.training import small_config
from vstrong.evaluation.evaluate import (
    EvalConfig,
    EvaluationError,
    PlanningEvalConfig,
    evaluate,
    geometric_traversability,
    row_reference_score,
)
from vstrong.evaluation.metrics import pixel_metrics
from vstrong.evaluation.pictures import panels_rgb
from vstrong.labels.geometric import GROUND, IGNORED, OBSTACLE, frame_geometric_truth
from vstrong.logs import Log, LogWriter
from vstrong.utils.errors import ConfigError

NO_PLANNING = PlanningEvalConfig(runs=0)


# --- helpers --------------------------------------------------------------------------


def _key(image: np.ndarray) -> str:
    return hashlib.sha1(np.ascontiguousarray(image).tobytes()).hexdigest()


class _OraclePredictor:
    """Knows each frame's geometric truth by its image: score 1 on ground, -1 on
    obstacles, 0 elsewhere (cost = (1 - score) / 2, so 0 on ground and 1 on obstacles)."""

    def __init__(self, log: Log) -> None:
        self.truth = {}
        for i in range(len(log)):
            t = geometric_traversability(log, i, EvalConfig().geometry)
            if not isinstance(t, str):
                self.truth[_key(log.load_image(i))] = t

    def predict(self, image: np.ndarray) -> SimpleNamespace:
        t = self.truth[_key(image)]
        score = np.where(t == 1, 1.0, np.where(t == 0, -1.0, 0.0)).astype(np.float32)
        return SimpleNamespace(score=score, cost=(1.0 - score) / 2.0)


class _RowPredictor:
    """The row reference itself as the model's score."""

    def predict(self, image: np.ndarray) -> SimpleNamespace:
        score = row_reference_score(image.shape[:2]).astype(np.float32)
        return SimpleNamespace(score=score, cost=(1.0 - score) / 2.0)


def _use(monkeypatch, predictor) -> None:
    from vstrong.inference import Predictor

    monkeypatch.setattr(Predictor, "from_checkpoint", staticmethod(lambda *a, **k: predictor))


def _rewrite(
    src: Path,
    dst: Path,
    frames: list[int],
    depth: bool = True,
    pose_keep: Callable[[np.ndarray], np.ndarray] | None = None,
) -> Path:
    """A copy of ``src`` with only ``frames``, no labels, no BEV map, no ego mask;
    optionally all depth unknown, or only the poses whose (N,) times ``pose_keep`` keeps."""
    log = Log.open(src)
    meta = dataclasses.replace(log.meta, ego_mask=None, bev_map=None)
    with LogWriter(dst, meta) as w:
        for i in frames:
            f = log[i]
            w.add_frame(f.timestamp, f.image, f.depth if depth else np.full_like(f.depth, np.nan))
        keep = (
            np.ones(len(log.pose_times), bool) if pose_keep is None else pose_keep(log.pose_times)
        )
        w.set_poses(log.pose_times[keep], log.poses[keep])
    return dst


# --- known answers with stand-in predictors (fast) -----------------------------------


def test_oracle_scores_perfectly_and_counts_match_the_truth(tiny_forest_log, tmp_path, monkeypatch):
    log = Log.open(tiny_forest_log)
    _use(monkeypatch, _OraclePredictor(log))
    cfg = EvalConfig(truth="geometric", report_frames=2, planning=NO_PLANNING)
    m = evaluate(tmp_path / "run", tiny_forest_log, tmp_path / "out", cfg, progress=False)
    # The truth counted here, frame by frame, from the public API.
    ground = obstacle = considered = 0
    not_ego = ~log.ego_mask
    for i in range(len(log)):
        label = frame_geometric_truth(log, i).label
        ground += int(((label == GROUND) & not_ego).sum())
        obstacle += int(((label == OBSTACLE) & not_ego).sum())
        considered += int(not_ego.sum())
    assert ground > 0 and obstacle > 0
    assert (m["n_positive"], m["n_negative"]) == (ground, obstacle)
    assert m["truth_ignored_share"] == pytest.approx(1 - (ground + obstacle) / considered)
    assert m["auroc"] == 1.0 and m["ap"] == 1.0 and m["ece"] == 0.0
    assert m["lethal_recall"] == 1.0 and m["false_lethal_rate"] == 0.0
    assert m["class_mean_cost"] == {"ground": 0.0, "obstacle": 1.0}
    assert [(c["name"], c["ground_truth"]) for c in m["class_costs"]] == [
        ("ground", "traversable"),
        ("obstacle", "non_traversable"),
    ]
    assert m["truth"] == "geometric" and m["frames_with_truth"] == m["frames_evaluated"] == 12
    assert m["frames_skipped"] == {"no_pose": 0, "no_depth": 0, "no_truth_pixels": 0}
    assert m["geometric_truth"] == m["config"]["geometry"]
    assert m["geometric_truth"]["ground_tol"] == 0.1
    assert m["geometric_truth"]["obstacle_height"] == 0.3
    # The row reference scored on the same pixels, with the exact metrics of its rows.
    trav = [geometric_traversability(log, i, cfg.geometry) for i in range(len(log))]
    rows = np.concatenate([row_reference_score(t.shape)[t >= 0] for t in trav])
    ref = pixel_metrics(rows, np.concatenate([t[t >= 0] for t in trav]).astype(np.int8))
    assert m["row_reference_auroc"] == pytest.approx(ref.auroc, abs=1e-9)
    assert m["row_reference_ap"] == pytest.approx(ref.ap, abs=1e-9)
    assert 0.5 < m["row_reference_auroc"] < 1.0
    on_disk = json.loads((tmp_path / "out" / "metrics.json").read_text())
    assert on_disk["truth"] == "geometric" and on_disk["auroc"] == 1.0


def test_row_predictor_scores_exactly_the_row_reference(tiny_forest_log, tmp_path, monkeypatch):
    _use(monkeypatch, _RowPredictor())
    cfg = EvalConfig(truth="geometric", report_frames=1, planning=NO_PLANNING)
    m = evaluate(tmp_path / "run", tiny_forest_log, tmp_path / "out", cfg, progress=False)
    assert m["auroc"] == m["row_reference_auroc"] and m["ap"] == m["row_reference_ap"]


def test_row_reference_score_known_answer():
    s = row_reference_score((5, 3))
    assert s.shape == (5, 3) and np.array_equal(s[:, 0], [-1.0, -0.5, 0.0, 0.5, 1.0])
    assert (s == s[:, :1]).all()
    assert np.array_equal(row_reference_score((1, 4)), np.zeros((1, 4)))


def test_report_shows_truth_pictures_reference_and_planning_note(
    tiny_forest_log, tmp_path, monkeypatch
):
    log = _rewrite(tiny_forest_log, tmp_path / "one", [3])
    _use(monkeypatch, _OraclePredictor(Log.open(log)))
    cfg = EvalConfig(truth="geometric", report_frames=3)
    m = evaluate(tmp_path / "run", log, tmp_path / "out", cfg, progress=False)
    # A one-frame log (what a real frame is imported as) with no BEV map: one frame with
    # truth, the collision protocol skipped and saying why.
    assert m["frames_evaluated"] == m["frames_with_truth"] == 1
    assert m["planning_runs"] == 0 and "no ground-truth BEV map" in m["planning_skipped"]
    page = (tmp_path / "out" / "report.html").read_text()
    images = dict(re.findall(r'alt="([^"]+)" src="data:image/png;base64,([^"]+)"', page))
    assert list(images) == [
        "ROC and PR curves",
        "reliability diagram",
        "frame 0 image, geometric truth, cost",
    ]
    import cv2

    png = base64.b64decode(images["frame 0 image, geometric truth, cost"])
    pic = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)[..., ::-1]
    assert pic.shape == (72, 3 * 96 + 2 * 4, 3)  # image | truth | cost at 96x72
    truth_panel = pic[:, 96 + 4 : 2 * 96 + 4]
    t = geometric_traversability(Log.open(log), 0, cfg.geometry)
    assert (truth_panel[t == 1] == (60, 200, 80)).all()  # ground green
    assert (truth_panel[t == 0] == (220, 50, 40)).all()  # obstacle red
    assert (truth_panel[t == -1] == 90).all()  # ignored grey
    assert "Against the row reference" in page and "geometric truth" in page
    assert "<th>frames_with_truth</th>" in page and "<th>truth_ignored_share</th>" in page
    assert "Collision protocol</h2><p>skipped: the log has no ground-truth BEV map" in page
    assert "<td style='text-align:left'>ground</td>" in page
    assert "<td style='text-align:left'>obstacle</td>" in page


def test_frames_without_a_pose_are_skipped_and_counted(tiny_forest_log, tmp_path, monkeypatch):
    # Poses removed between 0.25 s and 1.5 s: frames 3..11 (0.3 .. 1.1 s) fall in a gap
    # longer than max_pose_gap_s, frames 0..2 keep theirs.
    log = _rewrite(
        tiny_forest_log,
        tmp_path / "gap",
        list(range(12)),
        pose_keep=lambda t: (t <= 0.25) | (t >= 1.5),
    )
    _use(monkeypatch, _RowPredictor())
    cfg = EvalConfig(truth="geometric", report_frames=12, planning=NO_PLANNING)
    m = evaluate(tmp_path / "run", log, tmp_path / "out", cfg, progress=False)
    assert m["frames_evaluated"] == 12 and m["frames_with_truth"] == 3
    assert m["frames_skipped"] == {"no_pose": 9, "no_depth": 0, "no_truth_pixels": 0}
    page = (tmp_path / "out" / "report.html").read_text()
    assert page.count("image, geometric truth, cost") == 3
    assert "skipped: 9 no pose" in page


def test_frames_without_depth_are_skipped_and_counted(tiny_forest_log, tmp_path, monkeypatch):
    src = Log.open(tiny_forest_log)
    meta = dataclasses.replace(src.meta, ego_mask=None, bev_map=None)
    with LogWriter(tmp_path / "mixed", meta) as w:
        for i in range(4):
            f = src[i]
            w.add_frame(f.timestamp, f.image, f.depth if i % 2 else np.full_like(f.depth, np.nan))
        w.set_poses(src.pose_times, src.poses)
    _use(monkeypatch, _RowPredictor())
    cfg = EvalConfig(truth="geometric", planning=NO_PLANNING)
    m = evaluate(tmp_path / "run", tmp_path / "mixed", tmp_path / "out", cfg, progress=False)
    assert m["frames_with_truth"] == 2 and m["frames_skipped"]["no_depth"] == 2


def test_log_without_depth_is_one_line_error_before_the_model(tiny_forest_log, tmp_path):
    log = _rewrite(tiny_forest_log, tmp_path / "nodepth", [0, 1], depth=False)
    cfg = EvalConfig(truth="geometric")
    # No such checkpoint: the log is refused before a model would be loaded.
    with pytest.raises(EvaluationError) as e:
        evaluate(tmp_path / "no-run", log, tmp_path / "out", cfg, progress=False)
    msg = str(e.value)
    assert "\n" not in msg and str(log) in msg and "needs depth or LiDAR" in msg
    assert not (tmp_path / "out").exists()


def test_log_without_labels_suggests_geometric_truth(tiny_forest_log, tmp_path):
    log = _rewrite(tiny_forest_log, tmp_path / "nolabels", [0])
    with pytest.raises(EvaluationError, match="no ground-truth label") as e:
        evaluate(tmp_path / "no-run", log, tmp_path / "out", progress=False)
    assert "--truth geometric" in str(e.value) and str(log) in str(e.value)


@pytest.mark.parametrize(
    ("change", "flag"),
    [
        ({"truth": "lidar"}, "--config.truth"),
        ({"geometry": {"ground_tol": -0.1}}, "--config.geometry.ground-tol"),
        ({"geometry": {"obstacle_height": 0.05}}, "--config.geometry.obstacle-height"),
        ({"geometry": {"min_points": 0}}, "--config.geometry.min-points"),
    ],
)
def test_config_problems_name_the_flag(change, flag):
    from vstrong.labels.geometric import GeometricTruthConfig

    if "geometry" in change:
        change = {"geometry": GeometricTruthConfig(**change["geometry"])}
    cfg = dataclasses.replace(EvalConfig(), **change)
    with pytest.raises(ConfigError) as e:
        cfg.validate()
    msg = str(e.value)
    assert "\n" not in msg and msg.startswith(flag + " "), msg
    key = flag[len("--config.") :].replace("-", "_")
    assert msg.endswith(f"(config key {key})")


def test_panels_rgb_sizes_and_nearest():
    a = np.zeros((100, 200, 3), np.uint8)
    b = np.zeros((100, 200, 3), np.uint8)
    b[:, ::2] = 255  # a stripe pattern: averaging would make it grey
    out = panels_rgb([a, b], max_width=100, gap=3, nearest=(False, True))
    assert out.shape == (50, 100 + 3 + 100, 3)
    assert (out[:, 100:103] == 255).all()
    assert set(np.unique(out[:, 103:])) <= {0, 255}
    assert panels_rgb([a], max_width=None).shape == (100, 200, 3)
    assert panels_rgb([a, a], max_width=400).shape == (100, 404, 3)
    with pytest.raises(ValueError, match="differ in size"):
        panels_rgb([a, a[:50]])


def test_geometric_traversability_values(tiny_forest_log):
    log = Log.open(tiny_forest_log)
    t = geometric_traversability(log, 0, EvalConfig().geometry)
    label = frame_geometric_truth(log, 0).label
    assert t.dtype == np.int8 and set(np.unique(t)) <= {-1, 0, 1}
    assert ((t == 1) == ((label == GROUND) & ~log.ego_mask)).all()
    assert ((t == -1) == ((label == IGNORED) | log.ego_mask)).all()


# --- a trained model (slow) -----------------------------------------------------------


@pytest.fixture(scope="module")
def trained(tiny_forest_log, sim_root, tmp_path_factory):
    from tests.support.sim import make_sim_log
    from vstrong.training import train

    root = tmp_path_factory.mktemp("geo-eval")
    shutil.copytree(tiny_forest_log, root / "train")
    train(small_config(), [root / "train"], root / "run", progress=False)
    return root / "run", make_sim_log(sim_root, "forest-trail", frames=10, seed=5)


@pytest.mark.slow
def test_geometric_auroc_is_close_to_the_labels_auroc(trained, tmp_path):
    run, test_log = trained
    planning = PlanningEvalConfig(runs=1, samples=100, horizon=15, goal_distance=6, max_steps=40)
    by_labels = evaluate(
        run, test_log, tmp_path / "l", EvalConfig(planning=NO_PLANNING), progress=False
    )
    cfg = EvalConfig(truth="geometric", report_frames=2, planning=planning)
    geo = evaluate(run, test_log, tmp_path / "g", cfg, progress=False)
    # One model, two truths of the same frames: the geometric truth agrees with the
    # simulator's labels closely enough that the ranking figure barely moves.
    assert geo["auroc"] > 0.5 and abs(geo["auroc"] - by_labels["auroc"]) < 0.1
    assert by_labels["truth"] == "labels" and geo["truth"] == "geometric"
    assert 0.5 < geo["row_reference_auroc"] <= 1.0 and 0 < geo["row_reference_ap"] <= 1.0
    assert 0 <= geo["ece"] <= 1 and 0 <= geo["lethal_recall"] <= 1
    assert geo["frames_with_truth"] == 10 and 0 < geo["truth_ignored_share"] < 0.5
    # The log has a BEV map: the collision protocol runs with geometric truth too.
    assert geo["planning_runs"] == 1 and geo["planning_skipped"] is None
    page = (tmp_path / "g" / "report.html").read_text()
    assert "BEV costmaps and plans" in page and page.count("image, geometric truth, cost") == 2


@pytest.mark.slow
def test_cli_truth_geometric(trained, tmp_path):
    run, test_log = trained
    one = _rewrite(test_log, tmp_path / "one", [0])
    args = ["evaluate", "--checkpoint", run, "--log", one, "--out", tmp_path / "o", "--quiet"]
    r = run_vstrong([*args, "--truth", "geometric"])
    assert r.returncode == 0, r.stderr
    assert "row reference (lower in the image = more drivable): AUROC" in r.stdout
    assert "truth geometric: 1 of 1 frames with truth" in r.stdout
    assert "collision protocol skipped: the log has no ground-truth BEV map" in r.stdout
    m = json.loads((tmp_path / "o" / "metrics.json").read_text())
    assert m["truth"] == "geometric" and m["config"]["truth"] == "geometric"
    assert m["auroc"] is not None and m["row_reference_auroc"] is not None
    # The default truth (labels) on the unlabelled log: one line pointing at the flag.
    line = assert_one_line_error(run_vstrong(args), str(one), "--truth geometric")
    assert "no ground-truth label" in line
    nodepth = _rewrite(test_log, tmp_path / "nodepth", [0], depth=False)
    bad = ["evaluate", "--checkpoint", run, "--log", nodepth, "--out", tmp_path / "x"]
    assert_one_line_error(run_vstrong([*bad, "--truth", "geometric"]), str(nodepth), "LiDAR")
