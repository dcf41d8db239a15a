"""MPPI ``command()`` speed: K=1000 samples x T=30 steps over a 40 m x 40 m, 0.2 m
costmap (target < 10 ms on 2 cores). Rows are timed round-robin in one run (so load
from other processes hits them alike) and printed as median and min:

* the planner as configured by default (vectorised rollout, arcs on, one torch thread
  inside command());
* pytorch-mppi's own per-step rollout loop (vectorised_rollout=False);
* plain MPPI (no arc samples);
* the default planner with torch's default thread count (num_threads=None);
* the per-step running cost alone (T calls of K lookups) and the per-step dynamics
  alone, as pytorch-mppi's loop calls them; and the vectorised rollout + batched cost.

    .venv/bin/python benchmarks/mppi_speed.py [--repeats 50] [--samples 1000] [--horizon 30]
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from _timing import interleaved
from vstrong.geometry import GridSpec
from vstrong.planning import MPPIConfig, MPPIPlanner


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--repeats", type=int, default=50)
    ap.add_argument("--samples", type=int, default=1000)
    ap.add_argument("--horizon", type=int, default=30)
    args = ap.parse_args()
    grid = GridSpec(origin=(-20.0, -20.0), resolution=0.2, shape=(200, 200))
    rng = np.random.default_rng(0)
    costmap = rng.random(grid.shape).astype(np.float32) * 0.5
    costmap[90:110, 120:130] = 1.0  # a lethal block ahead
    goal = (15.0, 0.0)
    base = dict(num_samples=args.samples, horizon=args.horizon)
    default = MPPIPlanner(costmap, grid, goal, MPPIConfig(**base))
    looped = MPPIPlanner(costmap, grid, goal, MPPIConfig(**base, vectorised_rollout=False))
    plain = MPPIPlanner(costmap, grid, goal, MPPIConfig(**base, arc_steps=0))
    threads = MPPIPlanner(costmap, grid, goal, MPPIConfig(**base, num_threads=None))
    state = np.zeros(3, dtype=np.float32)
    K, T = args.samples, args.horizon
    states = torch.randn(K, 3) * torch.tensor([5.0, 5.0, 1.0])
    controls = torch.rand(K, 2)
    cost, model = default.cost, default.model

    def cost_only():
        torch.set_num_threads(1)
        with torch.no_grad():
            for t in range(T):
                cost(states, controls, t)

    def dynamics_only():
        torch.set_num_threads(1)
        with torch.no_grad():
            s = states
            for _ in range(T):
                s = model(s, controls)

    U = torch.rand(K, T, 2)

    def batched():
        torch.set_num_threads(1)
        with torch.no_grad():
            cost.total_components(*model.rollout_components(torch.zeros(3), U))

    n0 = torch.get_num_threads()
    rows = [
        (f"command() K={K} T={T} (default)", lambda: default.command(state)),
        ("command(), per-step loop (pytorch-mppi)", lambda: looped.command(state)),
        ("command(), plain MPPI (arc_steps=0)", lambda: plain.command(state)),
        (f"command(), torch threads = {n0}", lambda: threads.command(state)),
        (f"running cost only, {T} calls", cost_only),
        (f"dynamics only, {T} calls", dynamics_only),
        ("vectorised rollout + batched cost", batched),
    ]
    stats = interleaved([fn for _, fn in rows], args.repeats)
    torch.set_num_threads(n0)
    print(f"torch {torch.__version__}, {n0} threads available")
    print(f"{'':40s} {'median':>8s} {'min':>8s}  (ms, {args.repeats} interleaved rounds)")
    for (name, _), (med, best) in zip(rows, stats, strict=True):
        print(f"{name:40s} {med:8.2f} {best:8.2f}")
    print("target: command() < 10 ms")


if __name__ == "__main__":
    main()
