"""`vstrong experiment real` reports the uncertainty of models with a feature memory: the
figures against human labels and the geometric truth, and a column in ``scores.png``.
Small frames in the RELLIS-3D example and the monoforce layouts are made here."""

from __future__ import annotations

import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from tests.experiments.test_real_layouts import make_monoforce
from tests.runtime._memory import save_checkpoint_with_memory
from tests.support.models import save_tiny_checkpoint
from tests.support.rellis3d import SH, SKY, SW, make_synthetic
from vstrong.experiments.real import (
    UNCERTAINTY_GROUPS,
    RealConfig,
    evaluate_frame,
    find_frame_files,
    find_frames,
    label_groups,
    seed_summary,
    tables_markdown,
    uncertainty_metrics,
    uncertainty_summary,
)

# RELLIS-3D class ids (vstrong.logs.rellis3d.RELLIS3D_CLASSES).
GRASS, TREE, PERSON, BUSH, PUDDLE = 3, 4, 17, 19, 31
NAMES = {GRASS: "grass", TREE: "tree", PERSON: "person", BUSH: "bush", PUDDLE: "puddle"}


def _labels() -> np.ndarray:
    """(SH, SW) class ids: sky above, grass and a puddle trail below, a tree, a bush and
    a person standing on the ground."""
    lab = np.full((SH, SW), GRASS, np.uint8)
    lab[:16] = SKY
    lab[30:, 24:40] = PUDDLE
    lab[16:30, 50:] = TREE
    lab[22:34, :14] = BUSH
    lab[18:32, 28:34] = PERSON
    return lab


def make_rellis_example(root: Path) -> Path:
    """A folder in the RELLIS-3D example layout: frame 0 of the tiny synthetic sequence
    with the labels above, its scan, calibration and poses."""
    seq = make_synthetic(root / "seq", frames=1, label_missing=(), pitch=0.3) / "00000"
    folder = root / "rellis-like"
    folder.mkdir()
    (image,) = (seq / "pylon_camera_node").glob("*.jpg")
    shutil.copyfile(image, folder / image.name)
    cv2.imwrite(str(folder / image.with_suffix(".png").name), _labels())
    for name in ("camera_info.txt", "transforms.yaml", "poses.txt"):
        shutil.copyfile(seq / name, folder / name)
    shutil.copyfile(seq / "os1_cloud_node_kitti_bin" / "000000.bin", folder / "000000.bin")
    return folder


@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory) -> tuple[Path, Path]:
    """(a run with a feature memory, a run without one)."""
    root = tmp_path_factory.mktemp("runs")
    return (
        save_checkpoint_with_memory(root / "memory", SW, SH),
        save_tiny_checkpoint(root / "plain", SW, SH),
    )


def test_the_uncertainty_figures_against_a_truth() -> None:
    # Errors: the cost is on the wrong side of 0.5 in the left column. An uncertainty
    # that is high exactly there finds them (AUROC 1); the reverse finds them never (0).
    trav = np.array([[1, 1, 0], [0, 0, -1]], np.int8)
    ids = np.array([[GRASS, GRASS, PERSON], [BUSH, TREE, SKY]])
    cost = np.array([[0.9, 0.1, 0.8], [0.2, 0.7, 0.5]], np.float32)
    wrong = np.array([[1, 0, 0], [1, 0, 0]], bool)
    u = np.where(wrong, 0.9, 0.1).astype(np.float32)
    names = {**NAMES, SKY: "sky"}
    m = uncertainty_metrics(u, cost, trav, ids, names)
    assert m["uncertainty_error_auroc"] == pytest.approx(1.0)
    assert m["uncertainty_error_share"] == pytest.approx(0.4)  # 2 of the 5 judged pixels
    flipped = uncertainty_metrics(1.0 - u, cost, trav, ids, names)
    assert flipped["uncertainty_error_auroc"] == pytest.approx(0.0)
    # Per class and per group (sky is not judged): grass 0.9 and 0.1.
    assert m["class_mean_uncertainty"] == {"grass": 0.5, "person": 0.1, "bush": 0.9, "tree": 0.1}
    assert m["uncertainty_groups"] == {
        "ground": 0.5,
        "person": 0.1,
        "bush": 0.9,
        "other obstacle": 0.1,
    }
    assert m["uncertainty_group_ge_0p5"] == {
        "ground": 0.5,
        "person": 0.0,
        "bush": 1.0,
        "other obstacle": 0.0,
    }
    # No error at all: the AUROC is undefined and says so (None), not a number.
    right = uncertainty_metrics(u, np.where(trav == 1, 0.1, 0.9), trav, ids, names)
    assert right["uncertainty_error_auroc"] is None and right["uncertainty_error_share"] == 0
    # A frame without a person has no person group.
    assert "person" not in label_groups(trav, np.where(ids == PERSON, TREE, ids), names)
    assert uncertainty_summary(u) == {"mean": pytest.approx(0.3667, abs=1e-4), "ge_0p5": 0.3333}
    # Seeds: the mean of the AUROCs a seed could compute, the groups averaged.
    s = seed_summary(
        {
            "0": {"auroc": 0.8, "ap": 0.7, **m},
            "1": {"auroc": 0.9, "ap": 0.9, **right},
        }
    )
    assert s["uncertainty_error_auroc"] == pytest.approx(1.0)
    assert s["uncertainty_groups"]["bush"] == pytest.approx(0.9)
    assert s["uncertainty_error_share"] == pytest.approx(0.2)


@pytest.mark.slow
def test_a_labelled_frame_reports_the_uncertainty_and_draws_its_column(
    tmp_path, checkpoints
) -> None:
    from vstrong.inference import Predictor

    memory, plain = checkpoints
    files = find_frame_files(make_rellis_example(tmp_path))
    cfg = RealConfig(resize=(SW, SH), mask_weights=(), checkpoints=(memory, plain))
    r = evaluate_frame(files, tmp_path / "out", cfg)
    with_u, without = "checkpoint memory", "checkpoint plain"
    assert r["uncertainty"][without] is None
    summary = r["uncertainty"][with_u]
    image = cv2.imread(str(files.image))[..., ::-1].copy()
    u = Predictor.from_checkpoint(memory)(image).uncertainty
    assert u is not None and u.shape == (SH, SW)
    assert summary["mean"] == pytest.approx(float(u.mean()), abs=1e-4)
    assert summary["ge_0p5"] == pytest.approx(float((u >= 0.5).mean()), abs=1e-4)
    m = r["models"][with_u]
    assert m["uncertainty_error_auroc"] is None or 0.0 <= m["uncertainty_error_auroc"] <= 1.0
    # Every group of the labels is there, each its pixels' mean of the same uncertainty.
    labels = _labels()
    assert list(m["uncertainty_groups"]) == list(UNCERTAINTY_GROUPS)
    assert m["uncertainty_groups"]["person"] == pytest.approx(
        float(u[labels == PERSON].mean()), abs=1e-4
    )
    ground = (labels == GRASS) | (labels == PUDDLE)
    assert m["uncertainty_groups"]["ground"] == pytest.approx(float(u[ground].mean()), abs=1e-4)
    assert set(m["class_mean_uncertainty"]) == {"grass", "puddle", "tree", "bush", "person"}
    assert not any(k.startswith("uncertainty") for k in r["models"][without])
    # The geometric truth's scoring carries the uncertainty on ground and obstacles.
    gm = r["geometric"]["models"][with_u]
    assert set(gm["class_mean_uncertainty"]) == {"ground", "obstacle"}
    assert "uncertainty_groups" not in gm and "uncertainty_error_auroc" in gm
    assert not any(k.startswith("uncertainty") for k in r["geometric"]["models"][without])
    # The picture: image | truth, then per model a row of score | uncertainty (320 x 240
    # tiles for a 4:3 frame); the model without one gets a black tile.
    pic = cv2.imread(str(tmp_path / "out" / "scores.png"))
    assert pic.shape == (3 * 240, 2 * 320, 3)
    u_tile, none_tile = pic[240 + 30 : 480, 320:], pic[480 + 30 :, 320:]
    assert none_tile.max() == 0 and u_tile.std() > 1.0
    md = tables_markdown([r])
    assert "## Uncertainty" in md and "### Uncertainty against the human labels" in md
    assert f"| {r['frame']} | {with_u} | {summary['mean']} | {summary['ge_0p5']} |" in md
    assert f"| {r['frame']} | {without} |" not in md.split("## Uncertainty")[1]
    # Without a model with an uncertainty the picture keeps its two-by-two grid.
    cfg = RealConfig(resize=(SW, SH), mask_weights=(), checkpoints=(plain,))
    r = evaluate_frame(files, tmp_path / "out", cfg)
    assert cv2.imread(str(tmp_path / "out" / "scores.png")).shape == (2 * 240, 2 * 320, 3)
    assert "## Uncertainty" not in tables_markdown([r])


@pytest.mark.slow
def test_a_frame_without_labels_reports_the_uncertainty(tmp_path, checkpoints) -> None:
    memory, plain = checkpoints
    make_monoforce(tmp_path / "monoforce-tradr-x", ("camera_front",))
    (front,) = find_frames(tmp_path, "monoforce-tradr-x")
    cfg = RealConfig(resize=(SW, SH), seeds=(), checkpoints=(memory, plain))
    r = evaluate_frame(front, tmp_path / "out", cfg)
    assert r["labels"] is None and r["uncertainty"]["checkpoint plain"] is None
    s = r["uncertainty"]["checkpoint memory"]
    assert 0.0 <= s["mean"] <= 1.0 and 0.0 <= s["ge_0p5"] <= 1.0
    g = r["geometric"]
    assert "skipped" not in g, g
    if not g["models"]:  # a made-up scene whose truth holds one class
        pytest.skip(g.get("note", "no geometric scoring"))
    gm = g["models"]["checkpoint memory"]
    cls = gm["class_mean_uncertainty"]
    assert set(cls) == {"ground", "obstacle"} and all(0.0 <= v <= 1.0 for v in cls.values())
    row = f"| {r['frame']} | checkpoint memory | {s['mean']} | {s['ge_0p5']} | {cls['ground']} |"
    assert row in tables_markdown([r])
