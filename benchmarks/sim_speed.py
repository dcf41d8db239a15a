"""Simulator speed: frames per second at 320x240 and 640x480.

Targets on 2 cores: 300 frames at 320x240 in under 20 s end to end (world generation,
rendering, writing the log), and 640x480 under 150 ms per frame.

For each size this prints
  - end to end: ``synthesize`` wall time for the whole log (including world generation,
    numba start-up, image encoding and fsync), and frames/s over it, with RGB as PNG
    (the default) and as JPEG;
  - render only: ``Renderer.render`` per frame on one thread (no writing);
  - CPU seconds of the process, which tells a busy shared machine from a slow simulator.

Usage: python benchmarks/sim_speed.py [--biome forest-trail] [--frames 300] [--big-frames 60]
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

from vstrong.sim import SimConfig, build_simulation, synthesize


def end_to_end(
    biome: str, frames: int, width: int, height: int, root: Path, image_format: str = "png"
) -> None:
    cfg = SimConfig(
        biome=biome, frames=frames, width=width, height=height, seed=0, image_format=image_format
    )  # type: ignore[arg-type]
    wall, cpu = time.perf_counter(), time.process_time()
    synthesize(cfg, root / f"{biome}-{width}x{height}-{image_format}", progress=False)
    wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    print(
        f"{width}x{height} {image_format} end to end: {frames} frames in {wall:.2f} s "
        f"({frames / wall:.1f} frames/s, {1000 * wall / frames:.1f} ms/frame; "
        f"CPU {cpu:.1f} s over {os.cpu_count()} cores)"
    )


def render_only(biome: str, frames: int, width: int, height: int) -> None:
    sim = build_simulation(SimConfig(biome=biome, frames=frames, width=width, height=height))
    sim.renderer.render(sim.frame_pose(0))  # numba JIT / texture caches
    wall, cpu = time.perf_counter(), time.process_time()
    for i in range(frames):
        sim.renderer.render(sim.frame_pose(i), frame_seed=i)
    wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    print(
        f"{width}x{height} render only (1 thread): {1000 * wall / frames:.1f} ms/frame "
        f"({frames / wall:.1f} frames/s; CPU {1000 * cpu / frames:.1f} ms/frame)"
    )


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--biome", default="forest-trail")
    p.add_argument("--frames", type=int, default=300, help="frames at 320x240")
    p.add_argument("--big-frames", type=int, default=60, help="frames at 640x480")
    a = p.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        end_to_end(a.biome, a.frames, 320, 240, root)
        end_to_end(a.biome, a.frames, 320, 240, root, "jpg")
        end_to_end(a.biome, a.big_frames, 640, 480, root)
    render_only(a.biome, min(a.frames, 60), 320, 240)
    render_only(a.biome, min(a.big_frames, 30), 640, 480)


if __name__ == "__main__":
    main()
