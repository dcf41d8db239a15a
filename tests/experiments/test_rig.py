"""The rig experiment's coverage measure and tables."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from tests.support.sim import make_two_camera_rig
from vstrong.costmap import CostmapConfig
from vstrong.experiments.rig import (
    RigExperimentConfig,
    coverage,
    coverage_grid,
    known_cells,
    render_markdown,
)
from vstrong.logs import Rig


def test_coverage_grid_disk_has_the_circle_area() -> None:
    grid, disk = coverage_grid(10.0, 0.2)
    assert grid.shape == (100, 100) and grid.origin == (-10.0, -10.0)
    assert disk.sum() * 0.04 == pytest.approx(np.pi * 100, rel=0.01)


def test_rig_coverage_is_the_union_of_the_cameras(tmp_path: Path) -> None:
    rig = Rig.open(make_two_camera_rig(tmp_path))
    cfg = CostmapConfig()
    grid, _ = coverage_grid(10.0, cfg.resolution)
    t = rig["front"].records[3].timestamp
    front = known_cells([(rig["front"], 3)], t, grid, cfg)
    low = known_cells([(rig["low"], 3)], t, grid, cfg)
    both = known_cells([(rig["front"], 3), (rig["low"], 3)], t, grid, cfg)
    assert (both == (front | low)).all() and front.any() and low.any()
    # Both cameras look forward: every known cell is ahead of the robot.
    c = grid.cell_centres()
    assert (c[..., 0][both] > 0).all()
    cov = coverage(rig, 10.0, cfg, progress=False)
    assert cov["groups"] == 8 and cov["rig"] >= max(cov["front"], cov["low"])
    assert cov["ratio"] == pytest.approx(cov["rig"] / cov["front"])


def test_tables_show_every_camera() -> None:
    cams = ["front", "left"]
    per = {n: {"auroc": 0.9, "ap": 0.8} for n in cams}
    m = {
        "auroc": 0.91,
        "ap": 0.81,
        "cameras": per,
        "planning_runs": 16,
        "success_rate": 1.0,
        "collision_rate": 0.0625,
        "planning_collisions": 1,
        "planning_blocked": 0,
    }
    result = {
        "cameras": cams,
        "rig_model": m,
        "rig_model_front_only": {**m, "collision_rate": 0.25},
        "trained_frames": {"front": 10, "left": 3},
        "coverage": {
            "front": 0.1,
            "left": 0.12,
            "rig": 0.22,
            "ratio": 2.2,
            "groups": 5,
            "radius_m": 10.0,
        },
        "seconds": 1.0,
    }
    md = render_markdown(result, RigExperimentConfig())
    assert "| rig model (every camera) | 0.900 / 0.800 | 0.900 / 0.800 | 0.910 / 0.810 |" in md
    assert "| front camera only | 16 | 1.000 | 0.250 | 1 | 0 |" in md
    assert "| 0.100 | 0.120 | 0.220 | 2.200 |" in md and "front 10, left 3 (of 13)" in md
