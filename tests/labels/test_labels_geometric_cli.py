"""``vstrong labels --geometric``: the geometric truth of the labelled frames in --out
(pictures, geometric.json, the summary line), on small simulator logs."""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from tests.cli.bad_input import assert_one_line_error, run_vstrong

from vstrong.cli.main import main
from vstrong.labels.geometric import (
    GROUND,
    IGNORED,
    OBSTACLE,
    GeometricTruthConfig,
    TruthAgreement,
    frame_geometric_truth,
    truth_agreement,
)
from vstrong.labels.overlay import geometric_truth_panels
from vstrong.logs import Log, LogWriter
from vstrong.logs.imageio import read_rgb
from vstrong.utils.config import to_plain

# --- helpers --------------------------------------------------------------------------


def _labels(log: Path, out: Path, cache: Path, *extra: str) -> int:
    args = ["labels", "--log", str(log), "--out", str(out), "--cache-dir", str(cache)]
    return main([*args, "--quiet", "--proposer", "none", *extra])


def _rewrite(
    src: Path,
    dst: Path,
    frames: list[int],
    depth: Callable[[int], bool] = lambda i: True,
    pose_keep: Callable[[np.ndarray], np.ndarray] | None = None,
) -> Path:
    """A copy of ``src`` with only ``frames`` (labels and ego mask kept, no BEV map); the
    depth of the frames ``depth`` refuses all unknown, only the poses ``pose_keep`` keeps."""
    log = Log.open(src)
    with LogWriter(dst, dataclasses.replace(log.meta, bev_map=None)) as w:
        for i in frames:
            f = log[i]
            d = f.depth if depth(i) else np.full_like(f.depth, np.nan)
            w.add_frame(f.timestamp, f.image, d, f.label)
        keep = (
            np.ones(len(log.pose_times), bool) if pose_keep is None else pose_keep(log.pose_times)
        )
        w.set_poses(log.pose_times[keep], log.poses[keep])
        w.set_ego_mask(log.ego_mask)
    return dst


def _tinted(image: np.ndarray, colour: tuple[int, int, int], alpha: float) -> np.ndarray:
    """What the overlay makes of pixels of one class: the naive blend, truncated."""
    return ((1 - alpha) * image.astype(np.float32) + alpha * np.float32(colour)).astype(np.uint8)


@pytest.fixture(scope="module")
def forest_run(tiny_forest_log, tmp_path_factory):
    """``vstrong labels --geometric --overlays 3`` on the 12-frame forest log."""
    root = tmp_path_factory.mktemp("geometric-cli")
    rc = _labels(tiny_forest_log, root / "out", root / "cache", "--geometric", "--overlays", "3")
    return rc, root


# --- the forest log: every figure against a direct computation ------------------------


def test_geometric_json_matches_the_truth_of_each_frame(forest_run, tiny_forest_log, capsys):
    rc, root = forest_run
    assert rc == 0
    g = json.loads((root / "out" / "geometric.json").read_text())
    log = Log.open(tiny_forest_log)
    assert g["config"] == to_plain(GeometricTruthConfig())
    assert g["frames"] == g["frames_with_truth"] == 12 and g["note"] is None
    assert g["frames_without_truth"] == {"no_pose": 0, "no_depth": 0, "depth_shape": 0}
    keep = ~log.ego_mask
    total = np.zeros(3, int)
    agreement = TruthAgreement(0, 0, 0, 0, 0, 0)
    for i in range(12):
        label = frame_geometric_truth(log, i).label
        counts = np.array([np.sum(label[keep] == v) for v in (GROUND, OBSTACLE, IGNORED)])
        total += counts
        entry = g["per_frame"][str(i)]
        assert entry["pixels"] == keep.sum() == counts.sum()
        for name, c in zip(("ground", "obstacle", "ignored"), counts, strict=True):
            assert entry[name] == round(c / counts.sum(), 4)
        # Reference agreement by hand: the ego pixels are judged by neither.
        trav = log.meta.ontology.traversability(log.load_label(i)).copy()
        trav[log.ego_mask] = -1
        agreement += truth_agreement(label, trav)
        assert entry["agreement"] == round(truth_agreement(label, trav).agreement, 4)
    assert g["pixels"] == dict(zip(("ground", "obstacle", "ignored"), total.tolist(), strict=True))
    assert g["shares"]["ground"] == round(total[0] / total.sum(), 4)
    a = g["agreement"]
    assert a["pixels"] == dataclasses.asdict(agreement)
    assert a["agreement"] == round(agreement.agreement, 4)
    assert a["ground_precision"] == round(agreement.ground_precision, 4)
    assert a["obstacle_precision"] == round(agreement.obstacle_precision, 4)
    assert a["ignored_share"] == round(agreement.ignored_share, 4)
    # docs/labels.md, "Measured": 0.997 on this log; the bar with a margin.
    assert a["agreement"] >= 0.99 and a["ignored_share"] < 0.25


def test_pictures_are_the_overlays_frames_with_the_truth_drawn(forest_run, tiny_forest_log):
    _, root = forest_run
    out = root / "out"
    names = sorted(p.name for p in (out / "geometric").glob("*.png"))
    assert names == sorted(p.name for p in (out / "overlays").glob("*.png"))
    assert names == ["000000.png", "000006.png", "000011.png"]
    assert json.loads((out / "geometric.json").read_text())["pictures"] == [0, 6, 11]
    log = Log.open(tiny_forest_log)
    pic = read_rgb(out / "geometric" / "000006.png")
    assert pic.shape == (72 + 15, 2 * 96, 3)  # image | truth over a legend strip
    image, label = log.load_image(6), frame_geometric_truth(log, 6).label
    # Below the titles: the image unchanged, the truth tinted by class.
    assert (pic[25:72, :96] == image[25:]).all()
    truth, img, lab = pic[25:72, 96:], image[25:], label[25:]
    for value, colour, alpha in ((GROUND, (40, 220, 40), 0.45), (OBSTACLE, (230, 30, 30), 0.45)):
        m = lab == value
        assert m.sum() > 20 and (truth[m] == _tinted(img[m], colour, alpha)).all()
    m = lab == IGNORED
    assert (truth[m] == _tinted(img[m], (128, 128, 128), 0.6)).all()
    assert (pic[72:, 0] == 255).all()  # the legend strip is white at its left margin


def test_summary_line_gives_frames_shares_and_agreement(tiny_forest_log, tmp_path, capsys):
    assert (
        _labels(
            tiny_forest_log, tmp_path / "out", tmp_path / "c", "--geometric", "--frames", "2", "5"
        )
        == 0
    )
    printed = capsys.readouterr().out
    g = json.loads((tmp_path / "out" / "geometric.json").read_text())
    assert sorted(g["per_frame"]) == ["2", "5"]
    line = next(x for x in printed.splitlines() if "geometric truth" in x)
    sh, a = g["shares"], g["agreement"]
    assert line.startswith("  geometric truth: 2 of 2 frames: ")
    assert f"ground {sh['ground']} obstacle {sh['obstacle']} ignored {sh['ignored']}" in line
    assert f"agreement {a['agreement']}" in line and f"ignored {a['ignored_share']} of" in line


def test_threshold_flags_reach_the_truth(tiny_forest_log, tmp_path):
    args = ("--geometric", "--ground-tol", "0.05", "--obstacle-height", "0.6", "--frames", "3")
    assert _labels(tiny_forest_log, tmp_path / "out", tmp_path / "c", *args) == 0
    g = json.loads((tmp_path / "out" / "geometric.json").read_text())
    config = GeometricTruthConfig(ground_tol=0.05, obstacle_height=0.6)
    assert g["config"] == to_plain(config)
    log = Log.open(tiny_forest_log)
    label = frame_geometric_truth(log, 3, config).label[~log.ego_mask]
    assert g["pixels"]["obstacle"] == np.sum(label == OBSTACLE)
    assert g["pixels"]["ground"] == np.sum(label == GROUND)
    # Different from the defaults' truth, so the flags did change something.
    default = frame_geometric_truth(log, 3).label[~log.ego_mask]
    assert np.sum(default == OBSTACLE) != g["pixels"]["obstacle"]


def test_rerun_without_geometric_replaces_the_whole_output(forest_run, tiny_forest_log, tmp_path):
    out = tmp_path / "out"
    assert _labels(tiny_forest_log, out, tmp_path / "c", "--geometric", "--frames", "0") == 0
    assert (out / "geometric.json").is_file() and (out / "geometric").is_dir()
    assert _labels(tiny_forest_log, out, tmp_path / "c", "--frames", "0") == 0
    assert not (out / "geometric.json").exists() and not (out / "geometric").exists()


# --- small and incomplete logs ----------------------------------------------------------


def test_one_frame_log(tiny_forest_log, tmp_path, capsys):
    log = _rewrite(tiny_forest_log, tmp_path / "one", [5])
    assert _labels(log, tmp_path / "out", tmp_path / "c", "--geometric") == 0
    assert "geometric truth: 1 of 1 frames: " in capsys.readouterr().out
    g = json.loads((tmp_path / "out" / "geometric.json").read_text())
    assert g["frames_with_truth"] == 1 and g["pictures"] == [0]
    assert read_rgb(tmp_path / "out" / "geometric" / "000000.png").shape == (87, 192, 3)


def test_log_without_depth_says_so_and_writes_the_rest(tiny_forest_log, tmp_path, capsys):
    log = _rewrite(tiny_forest_log, tmp_path / "nodepth", [0, 1], depth=lambda i: False)
    out = tmp_path / "out"
    assert _labels(log, out, tmp_path / "c", "--geometric") == 0
    lines = [x for x in capsys.readouterr().out.splitlines() if "geometric" in x]
    assert (
        len(lines) == 1 and "needs depth or LiDAR" in lines[0] and "no frame has depth" in lines[0]
    )
    g = json.loads((out / "geometric.json").read_text())
    assert g["frames_with_truth"] == 0 and g["frames_without_truth"]["no_depth"] == 2
    assert g["per_frame"]["1"]["reason"] == "no_depth" and "depth or LiDAR" in g["note"]
    assert g["shares"] == {"ground": None, "obstacle": None, "ignored": None}
    assert (out / "summary.json").is_file() and (out / "config.yaml").is_file()
    assert not (out / "geometric").exists()


def test_frames_without_depth_or_pose_are_counted(tiny_forest_log, tmp_path, capsys):
    # Frame 1 loses its depth; the poses between 0.25 s and 1.5 s go, so frames 3..5
    # (0.3 .. 0.5 s) fall in a gap longer than max_pose_gap_s.
    log = _rewrite(
        tiny_forest_log,
        tmp_path / "mixed",
        [0, 1, 2, 3, 4, 5],
        depth=lambda i: i != 1,
        pose_keep=lambda t: (t <= 0.25) | (t >= 1.5),
    )
    assert _labels(log, tmp_path / "out", tmp_path / "c", "--geometric") == 0
    g = json.loads((tmp_path / "out" / "geometric.json").read_text())
    assert g["frames_with_truth"] == 2
    assert g["frames_without_truth"] == {"no_pose": 3, "no_depth": 1, "depth_shape": 0}
    assert g["per_frame"]["4"]["reason"] == "no_pose" and "gap" in g["per_frame"]["4"]["detail"]
    assert set(g["per_frame"]["0"]) == {"pixels", "ground", "obstacle", "ignored", "agreement"}
    line = next(x for x in capsys.readouterr().out.splitlines() if "geometric truth" in x)
    assert "2 of 6 frames (3 no pose, 1 no depth): ground" in line


# --- bad flags ------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("flags", "named"),
    [
        (["--geometric", "--ground-tol", "-0.1"], "--ground-tol must be >= 0"),
        (["--geometric", "--ground-tol", "nan"], "--ground-tol must be a finite number"),
        (["--geometric", "--obstacle-height", "0.05"], "greater than --ground-tol"),
        (["--geometric", "--ground-tol", "0.4"], "--obstacle-height must be greater"),
        (["--obstacle-height", "0.5"], "add --geometric"),
    ],
)
def test_bad_thresholds_are_one_line_errors(tiny_forest_log, tmp_path, flags, named):
    out = tmp_path / "out"
    r = run_vstrong(["labels", "--log", tiny_forest_log, "--out", out, "--quiet", *flags])
    assert_one_line_error(r, named)
    assert not out.exists()


def test_panels_known_answer_and_size_checks():
    image = np.full((40, 300, 3), 100, np.uint8)
    label = np.full((40, 300), IGNORED, np.uint8)
    label[:, :100], label[:, 100:200] = GROUND, OBSTACLE
    pic = geometric_truth_panels(image, label, (1 / 3, 1 / 3, 1 / 3))
    scale = 300 / 800
    assert pic.shape == (40 + int(8 + 28 * scale), 600, 3)
    truth = pic[30:40, 300:]
    # 0.55 * 100 + 0.45 * (40, 220, 40) = (73, 154, 73), truncated
    assert (truth[:, :100] == (73, 154, 73)).all()
    assert (truth[:, 100:200] == (158, 68, 68)).all()
    assert (truth[:, 200:] == (116, 116, 116)).all()  # 0.4 * 100 + 0.6 * 128 = 116.8
    assert (pic[30:40, :300] == 100).all()
    with pytest.raises(ValueError, match="does not match"):
        geometric_truth_panels(image, label[:20])
