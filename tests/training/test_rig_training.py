"""Training and evaluation across the cameras of a rig: one decoder and z, per-camera
figures, and the run's record of which cameras it trained on."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from tests.support.sim import make_two_camera_rig
from tests.support.training import small_config
from vstrong.evaluation.evaluate import EvalConfig, evaluate
from vstrong.logs import Log, Rig, RigLogError, open_cameras
from vstrong.logs.combine import combine_logs
from vstrong.sim import SimConfig, synthesize
from vstrong.training import train


@pytest.fixture(scope="module")
def two_camera_rig(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_two_camera_rig(tmp_path_factory.mktemp("rig"))


def test_combined_rig_keeps_each_camera(two_camera_rig: Path, tmp_path: Path) -> None:
    rig = Rig.open(two_camera_rig)
    assert rig.names == ("front", "low")
    src = Log.open(two_camera_rig.parent / "low-8f")
    low = rig["low"]
    assert np.array_equal(low.load_image(3), src.load_image(3))
    assert np.array_equal(low.load_label(3), src.load_label(3))
    assert np.allclose(low.meta.T_vehicle_camera, src.meta.T_vehicle_camera)
    assert not np.allclose(low.meta.T_vehicle_camera, rig["front"].meta.T_vehicle_camera)
    assert np.array_equal(low.ego_mask, src.ego_mask) and low.bev_map is not None
    other = synthesize(
        SimConfig(frames=8, seed=1, width=96, height=72), tmp_path / "other", progress=False
    )
    with pytest.raises(RigLogError, match="poses differ"):
        combine_logs({"front": two_camera_rig.parent / "front-8f", "b": other}, tmp_path / "x")


@pytest.mark.slow
def test_train_on_a_rig_and_evaluate_per_camera(two_camera_rig: Path, tmp_path: Path) -> None:
    run = tmp_path / "run"
    result = train(small_config(), open_cameras([two_camera_rig]), run, progress=False)
    summary = json.loads((run / "train_summary.json").read_text())
    assert set(summary["cameras"]) == {"front", "low"}
    assert sum(summary["cameras"].values()) == result.frames
    state = json.loads((run / "state" / "state.json").read_text())
    assert [d["camera"] for d in state["data"]] == ["front", "low"]
    cfg = EvalConfig(backend="torch", report_frames=2)
    m = evaluate(run, two_camera_rig, tmp_path / "eval", cfg, progress=False)
    cams = m["cameras"]
    assert set(cams) == {"front", "low"} and m["planning_cameras"] == ["front", "low"]
    assert m["frames_evaluated"] == 16 and all(c["frames_evaluated"] == 8 for c in cams.values())
    # Pooled pixel counts are the cameras' sums; each camera's AUROC is its own.
    assert m["n_positive"] == sum(c["n_positive"] for c in cams.values())
    front = evaluate(run, two_camera_rig, tmp_path / "e1", cfg, progress=False, cameras=["front"])
    assert front["auroc"] == pytest.approx(cams["front"]["auroc"])
    assert set(front["cameras"]) == {"front"}


def test_cli_names_the_rig_cameras_when_one_is_unknown(two_camera_rig: Path, tmp_path: Path):
    from tests.cli.bad_input import run_vstrong

    for args in (
        ["train", "--log", two_camera_rig, "--out", tmp_path / "run", "--cameras", "rear"],
        [
            "evaluate",
            "--checkpoint",
            tmp_path,
            "--log",
            two_camera_rig,
            "--out",
            tmp_path / "e",
            "--cameras",
            "front,rear",
        ],
        [
            "plan",
            "--checkpoint",
            tmp_path,
            "--log",
            two_camera_rig,
            "--frame",
            "0",
            "--camera",
            "rear",
        ],
    ):
        r = run_vstrong(args)
        assert r.returncode == 1, r.stderr
        lines = r.stderr.strip().splitlines()
        assert len(lines) == 1 and "no camera 'rear'" in lines[0], r.stderr
        assert "front, low" in lines[0] and not (tmp_path / "run").exists()


@pytest.mark.slow
def test_adapt_on_a_rig_takes_the_frames_from_every_camera(two_camera_rig: Path, tmp_path: Path):
    from vstrong.training import adapt

    run = tmp_path / "run"
    train(small_config(), open_cameras([two_camera_rig], ["front"]), run, progress=False)
    adapt(run, two_camera_rig, tmp_path / "adapted", frames=2, epochs=1, progress=False)
    summary = json.loads((tmp_path / "adapted" / "train_summary.json").read_text())
    assert summary["cameras"] == {"front": 2, "low": 2}
