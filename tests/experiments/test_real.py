"""`vstrong experiment real` on the real RELLIS-3D frame: label quality and AUROC floors.

The frame's licence keeps it out of the repository; the test reads it from the shared
data folder beside the checkout and skips (with the reason) when that is absent.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from vstrong.experiments.real import RealConfig, find_frame_files, run_real

DATA = Path(__file__).resolve().parents[2].parent / "shared" / "data"
RELLIS = DATA / "rellis3d-example"

needs_rellis = pytest.mark.skipif(
    not (RELLIS / "frame000104-1581624663_149.jpg").is_file(),
    reason=f"the real RELLIS-3D example frame is not at {RELLIS}",
)


@needs_rellis
@pytest.mark.slow
def test_real_frame_label_and_auroc_floors_with_the_defaults(tmp_path):
    result = run_real(
        DATA,
        tmp_path,
        RealConfig(frames=("rellis3d-example",), mask_weights=(0.0, 0.05, 1.0)),
        progress=False,
    )
    (frame,) = result["results"]
    q = frame["label_quality"]
    assert q["trajectory_mask"]["precision"] >= 0.95
    # The proposer grows the footprint over the drivable ground without swallowing the
    # bushes and the person (colour alone: precision 0.38).
    assert q["proposer_mask"]["precision"] >= 0.9
    assert q["mask_over_traj_area"] >= 2.0
    models = frame["models"]
    with_mask = models["self-supervised w=0.05"]
    without, solely = models["self-supervised w=0"], models["self-supervised w=1"]
    assert sorted(with_mask["seeds"]) == ["0", "1", "2"]
    assert with_mask["auroc_min"] <= with_mask["auroc"] <= with_mask["auroc_max"]
    reference = frame["reference_rows"]["auroc"]
    assert reference == pytest.approx(0.9326, abs=1e-3)
    # Means over three seeds (measured 0.958 / 0.428 / 0.961). At least the row-index
    # reference; far above "w/o mask" (the trajectory alone says the grass beside the muddy
    # ruts is not the ground driven on); level with "solely mask", whose ground-bounded
    # mask is nearly the human label on this frame (the margin is within the seed spread).
    assert with_mask["auroc"] >= max(0.93, reference)
    assert with_mask["auroc"] > without["auroc"] + 0.1
    assert with_mask["auroc"] >= solely["auroc"] - 0.01
    # Every one-frame model has a feature memory: the frame's person and bushes are groups.
    u = frame["uncertainty"]["self-supervised w=0.05"]
    assert 0.0 <= u["mean"] <= 1.0 and sorted(u["seeds"]) == ["0", "1", "2"]
    assert {"ground", "person", "bush", "other obstacle"} == set(with_mask["uncertainty_groups"])
    tables = (tmp_path / "tables.md").read_text()
    assert "self-supervised w=0.05 | " + str(with_mask["auroc"]) + " (" in tables
    assert "### Uncertainty against the human labels" in tables
    assert (tmp_path / "rellis3d-example" / "scores.png").is_file()
    assert json.loads((tmp_path / "results.json").read_text())["results"][0]["frame"]


def test_seed_summary_and_checkpoint_labels():
    from vstrong.experiments.real import checkpoint_label, seed_summary, tables_markdown

    s = seed_summary({"0": {"auroc": 0.8, "ap": 0.7}, "1": {"auroc": 0.9, "ap": 0.9}})
    assert s["auroc"] == pytest.approx(0.85) and (s["auroc_min"], s["auroc_max"]) == (0.8, 0.9)
    assert s["ap"] == pytest.approx(0.8) and s["seeds"]["1"]["auroc"] == 0.9
    runs = (Path("a/demo-out/run"), Path("b/other/run"), Path("c/solo"))
    assert [checkpoint_label(r, runs) for r in runs] == [
        "checkpoint demo-out/run",
        "checkpoint other/run",
        "checkpoint solo",
    ]
    q = {
        "trajectory_mask": {"precision": 1.0, "coverage": 0.2},
        "proposer_mask": None,
        "mask_over_traj_area": 0.0,
    }
    md = tables_markdown(
        [
            {
                "frame": "f",
                "label_quality": q,
                "reference_rows": {"auroc": 0.9, "ap": 0.8},
                "models": {
                    "self-supervised w=0.05": s,
                    "checkpoint run": {"auroc": 0.7, "ap": 0.6},
                },
            }
        ]
    )
    assert "| f | self-supervised w=0.05 | 0.85 (0.8 / 0.9) | 0.8 |" in md
    assert "| f | checkpoint run | 0.7 | 0.6 |" in md
    assert "| f | 1.0 / 0.2 | no mask |" in md


def test_no_seeds_is_a_user_error(tmp_path):
    from vstrong.utils.errors import UserError

    with pytest.raises(UserError, match="seeds"):
        run_real(tmp_path, tmp_path / "out", RealConfig(seeds=()), progress=False)


def test_incomplete_frame_folder_is_one_clear_error(tmp_path):
    from vstrong.experiments.real import RealDataError

    with pytest.raises(RealDataError, match="no camera image"):
        find_frame_files(tmp_path)
    (tmp_path / "frame000007-1581624663_149.jpg").write_bytes(b"")
    with pytest.raises(RealDataError, match="label-id image is missing"):
        find_frame_files(tmp_path)


def test_the_frame_log_is_keyed_by_the_bytes_of_its_inputs(tmp_path):
    # A rerun after editing a pose file (or any input) must rebuild the one-frame log
    # and retrain, not reuse what an earlier run left in --out.
    from vstrong.experiments.real import FrameFiles, frame_log_stage

    names = ("image", "label", "scan", "poses", "camera_info", "transforms")
    paths = {n: tmp_path / f"{n}.bin" for n in names}
    for n, p in paths.items():
        p.write_bytes(n.encode())
    files = FrameFiles(name="f", index=0, **paths)
    key = frame_log_stage(files, tmp_path / "out", (640, 400)).key
    assert frame_log_stage(files, tmp_path / "out", (640, 400)).key == key
    assert frame_log_stage(files, tmp_path / "out", (320, 200)).key != key
    paths["poses"].write_bytes(b"other poses")
    assert frame_log_stage(files, tmp_path / "out", (640, 400)).key != key
