"""The planning costmap of a rig: every camera of a frame group fused into one map."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from tests.support.sim import make_two_camera_rig
from vstrong.costmap import vehicle_grid
from vstrong.evaluation.evaluate import (
    EvalConfig,
    PlanningView,
    _fuse_views,
    _planning_costmap,
    group_views,
)
from vstrong.logs import Rig


def test_fuse_views_pools_pixels_or_takes_the_maximum() -> None:
    nan = np.nan
    a = np.array([[0.2, nan], [0.6, nan]], np.float32)
    b = np.array([[0.8, 0.4], [nan, nan]], np.float32)
    na = np.array([[3, 0], [1, 0]])
    nb = np.array([[1, 2], [0, 0]])
    mean = _fuse_views([a, b], [na, nb], "mean")
    # Cell (0, 0): (3 * 0.2 + 1 * 0.8) / 4; the others come from the one camera that saw them.
    np.testing.assert_allclose(mean[0], [0.35, 0.4], rtol=1e-6)
    assert mean[1, 0] == pytest.approx(0.6) and np.isnan(mean[1, 1])
    top = _fuse_views([a, b], [na, nb], "max")
    np.testing.assert_allclose(top[0], [0.8, 0.4])
    assert top[1, 0] == pytest.approx(0.6) and np.isnan(top[1, 1])


class _Cost:
    """A predictor stand-in: a constant cost per camera, so each camera's cells are known."""

    def __init__(self, value: float) -> None:
        self.value = value

    def __call__(self, shape: tuple[int, int]) -> object:
        return type("P", (), {"cost": np.full(shape, self.value, np.float32)})()


def test_rig_costmap_is_the_union_where_cameras_do_not_overlap(tmp_path: Path) -> None:
    rig = Rig.open(make_two_camera_rig(tmp_path))
    front, low = rig["front"], rig["low"]
    views = group_views(rig, "front")
    assert [[(v.log.camera_name, v.position) for v in views[i]] for i in range(3)] == [
        [("low", 0)],
        [("low", 1)],
        [("low", 2)],
    ]
    cfg = EvalConfig()
    grid = vehicle_grid(cfg.costmap)
    shape = front.load_image(0).shape[:2]
    only_front = _planning_costmap(front, _Cost(0.2)(shape), 2, grid, cfg)
    only_low = _planning_costmap(low, _Cost(0.8)(shape), 2, grid, cfg)
    fused = _planning_costmap(
        front, _Cost(0.2)(shape), 2, grid, cfg, [(PlanningView(low, 2), _Cost(0.8)(shape))]
    )
    f, lo = np.isfinite(only_front), np.isfinite(only_low)
    assert (np.isfinite(fused) == (f | lo)).all()
    assert np.allclose(fused[f & ~lo], 0.2) and np.allclose(fused[lo & ~f], 0.8)
    both = f & lo
    assert both.any() and ((fused[both] > 0.2) & (fused[both] < 0.8)).all()


def test_a_camera_without_depth_is_left_out_of_geometric_scoring(tmp_path: Path) -> None:
    import shutil

    from tests.support.models import save_tiny_checkpoint
    from vstrong.evaluation.evaluate import EvaluationError, evaluate
    from vstrong.logs.imageio import encode_depth_png16

    src = make_two_camera_rig(tmp_path / "src")
    rig_dir = tmp_path / "rig"
    shutil.copytree(src, rig_dir)
    low = Rig.open(rig_dir)["low"]
    empty = encode_depth_png16(np.full((72, 96), np.nan, np.float32), low.meta.depth.scale)
    for r in low.records:  # the low camera now looks at the sky: no depth anywhere
        (rig_dir / r.depth).write_bytes(empty)
    run = save_tiny_checkpoint(tmp_path / "run")
    cfg = EvalConfig(truth="geometric", backend="torch", report_frames=1)
    m = evaluate(run, rig_dir, tmp_path / "eval", cfg, progress=False)
    assert set(m["cameras"]) == {"front"} and set(m["cameras_skipped"]) == {"low"}
    assert "no frame has depth" in m["cameras_skipped"]["low"]
    assert m["planning_cameras"] == ["front", "low"] and m["frames_evaluated"] == 8
    report = (tmp_path / "eval" / "report.html").read_text()
    assert "<h2>Per camera</h2>" in report and "camera low not scored: no frame has depth" in report
    assert report.count("<td style='text-align:left'>front</td>") == 1
    with pytest.raises(
        EvaluationError, match=r"no camera can be scored \(camera low: no frame has depth"
    ):
        evaluate(run, rig_dir, tmp_path / "e2", cfg, progress=False, cameras=["low"])
