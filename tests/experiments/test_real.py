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
def test_real_frame_floors(tmp_path):
    result = run_real(DATA, tmp_path, RealConfig(), progress=False)
    (frame,) = result["results"]
    q = frame["label_quality"]
    assert q["trajectory_mask"]["precision"] >= 0.95
    # The proposer grows the footprint over the drivable ground without swallowing the
    # bushes and the person.
    assert q["proposer_mask"]["precision"] >= 0.9
    assert q["mask_over_traj_area"] >= 2.0
    models = frame["models"]
    ref = frame["reference_rows"]["auroc"]
    with_mask = models["self-supervised w=0.05"]["auroc"]
    assert with_mask >= max(0.93, ref - 0.005)
    # The paper's mask ablation: with mask beats both w/o mask and solely mask.
    assert with_mask > models["self-supervised w=0"]["auroc"]
    assert with_mask > models["self-supervised w=1"]["auroc"]
    assert (tmp_path / "tables.md").is_file() and (tmp_path / "rellis3d-example" / "scores.png")
    assert json.loads((tmp_path / "results.json").read_text())["results"][0]["frame"]


def test_incomplete_frame_folder_is_one_clear_error(tmp_path):
    from vstrong.experiments.real import RealDataError

    with pytest.raises(RealDataError, match="no camera image"):
        find_frame_files(tmp_path)
    (tmp_path / "frame000007-1581624663_149.jpg").write_bytes(b"")
    with pytest.raises(RealDataError, match="label-id image is missing"):
        find_frame_files(tmp_path)
