"""`vstrong experiment real` on the real RELLIS-3D frame: label quality and AUROC floors.

The frame's licence keeps it out of the repository; the test reads it from the shared
data folder beside the checkout and skips (with the reason) when that is absent.
"""

from __future__ import annotations

import dataclasses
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
def test_real_frame_label_floors_with_the_defaults(tmp_path):
    result = run_real(DATA, tmp_path, RealConfig(mask_weights=(0.05,)), progress=False)
    (frame,) = result["results"]
    q = frame["label_quality"]
    assert q["trajectory_mask"]["precision"] >= 0.95
    # The proposer grows the footprint over the drivable ground without swallowing the
    # bushes and the person (colour alone: precision 0.38).
    assert q["proposer_mask"]["precision"] >= 0.9
    assert q["mask_over_traj_area"] >= 2.0
    # Well above the paper's negatives (0.659) with the default share; the 0.93 target
    # is open (docs/real-images.md).
    assert frame["models"]["self-supervised w=0.05"]["auroc"] >= 0.85
    assert frame["reference_rows"]["auroc"] == pytest.approx(0.9326, abs=1e-3)
    assert (tmp_path / "tables.md").is_file()
    assert (tmp_path / "rellis3d-example" / "scores.png").is_file()
    assert json.loads((tmp_path / "results.json").read_text())["results"][0]["frame"]


@needs_rellis
@pytest.mark.slow
def test_real_frame_auroc_with_all_negatives_outside_the_mask(tmp_path):
    # Every trajectory negative kept off the accepted mask: on the real frame the model then
    # learns "ground like the footprint", passes the row-index reference and "with mask"
    # beats "w/o mask" (not the default share: all of them cost the synthetic desert and
    # the planner, docs/real-images.md).
    cfg = RealConfig(mask_weights=(0.0, 0.05))
    labels = cfg.train.labels
    cfg.train.labels = dataclasses.replace(
        labels, sampling=dataclasses.replace(labels.sampling, traj_negatives_outside_mask=1.0)
    )
    result = run_real(DATA, tmp_path, cfg, progress=False)
    models = result["results"][0]["models"]
    with_mask = models["self-supervised w=0.05"]["auroc"]
    assert with_mask >= 0.93
    assert with_mask > models["self-supervised w=0"]["auroc"]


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
