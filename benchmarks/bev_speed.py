"""BEV projection speed: a 640x480 cost + depth frame into the default 40 m x 40 m, 0.2 m
grid. Prints the cached-ray ``BevProjector`` with both backends (target < 10 ms), max
aggregation, the world-frame path used by fusion (numba), ``project_to_bev`` (which
caches the projector), building a projector (rays, once per camera) and
``fill_nearest``; all measured in one run, round-robin, median and min.

    .venv/bin/python benchmarks/bev_speed.py [--repeats 50]
"""

from __future__ import annotations

import argparse

import numpy as np

from _timing import interleaved
from vstrong.costmap import (
    BevProjector,
    CostmapConfig,
    RollingCostmap,
    fill_nearest,
    project_to_bev,
    vehicle_grid,
)
from vstrong.geometry import make_se3, pixel_grid, pixel_rays, rotation_about_z, rotation_from_rpy


def scene(width: int = 640, height: int = 480):
    f = 0.8 * width
    K = np.array([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1.0]])
    R_v_opt = np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0]], dtype=float)
    T_vc = make_se3(rotation_from_rpy(0.0, 0.2, 0.0) @ R_v_opt, [0.5, 0.0, 1.5])
    rays_v = pixel_rays(pixel_grid(width, height), K) @ T_vc[:3, :3].T
    with np.errstate(divide="ignore", invalid="ignore"):
        s = -T_vc[2, 3] / rays_v[..., 2]
    depth = np.where(s > 0, s, np.nan).astype(np.float32)  # flat ground, NaN sky
    cost = np.random.default_rng(0).random((height, width), dtype=np.float32)
    return K, T_vc, cost, depth


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--repeats", type=int, default=50)
    args = ap.parse_args()
    K, T_vc, cost, depth = scene()
    cfg = CostmapConfig()
    grid = vehicle_grid(cfg)
    proj = BevProjector(K, T_vc, grid, (640, 480), config=cfg, backend="numba")
    proj_np = BevProjector(K, T_vc, grid, (640, 480), config=cfg, backend="numpy")
    proj_max = BevProjector(
        K, T_vc, grid, (640, 480), config=CostmapConfig(aggregation="max"), backend="numba"
    )
    proj_max_np = BevProjector(
        K, T_vc, grid, (640, 480), config=CostmapConfig(aggregation="max"), backend="numpy"
    )
    roll = RollingCostmap(proj)
    T_wv = make_se3(rotation_about_z(0.4), [3.0, 1.0, 0.0])
    cm, counts = proj(cost, depth)
    print(
        f"frame 640x480, grid {grid.shape} at {grid.resolution} m, "
        f"{int(counts.sum())} pixels in {int((counts > 0).sum())} cells"
    )
    rows = [
        ("BevProjector numba (default), mean", lambda: proj(cost, depth)),
        ("BevProjector numpy backend, mean", lambda: proj_np(cost, depth)),
        ("BevProjector numba, max aggregation", lambda: proj_max(cost, depth)),
        ("BevProjector numpy, max aggregation", lambda: proj_max_np(cost, depth)),
        ("RollingCostmap.update (world frame)", lambda: roll.update(cost, depth, T_wv)),
        (
            "project_to_bev (projector cached)",
            lambda: project_to_bev(cost, depth, K, T_vc, grid, config=cfg),
        ),
        (
            "BevProjector construction (once/camera)",
            lambda: BevProjector(K, T_vc, grid, (640, 480), config=cfg),
        ),
        ("fill_nearest 200x200", lambda: fill_nearest(cm)),
    ]
    stats = interleaved([fn for _, fn in rows], args.repeats)
    print(f"{'':42s} {'median':>8s} {'min':>8s}  (ms, {args.repeats} interleaved rounds)")
    for (name, _), (med, best) in zip(rows, stats, strict=True):
        print(f"{name:42s} {med:8.2f} {best:8.2f}")
    print("target: BevProjector < 10 ms")


if __name__ == "__main__":
    main()
