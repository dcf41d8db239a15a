"""Simulator speed with a camera rig: ``write_log`` frames/s for one camera and a rig.

For each ``--cameras`` value (default: ``front`` and ``ring4``) a world is built once and
the whole log is written (render on the worker threads, encode and write on the main
thread, as ``vstrong synth`` does), at 320x240 by default. Printed per row: frame groups
per second (one group = every camera at one time), images per second, and the process
CPU seconds per image, which tells a busy shared machine (low wall rate, same CPU per
image) from a slow rig (more CPU per image than one camera).

Target: a rig costs no more per image than one camera; 400 frame groups of ``ring4`` at
320x240 write in about 4x the time of 400 one-camera frames.

Usage: python benchmarks/sim_rig_speed.py [--frames 400] [--cameras front ring4]
       [--width 320] [--height 240]
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time

from vstrong.sim import SimConfig, build_simulation, write_log


def row(cameras: str, frames: int, width: int, height: int) -> None:
    sim = build_simulation(SimConfig(frames=frames, cameras=cameras, width=width, height=height))
    n = len(sim.cameras)
    with tempfile.TemporaryDirectory() as d:
        t0, c0 = time.perf_counter(), time.process_time()
        write_log(sim, os.path.join(d, "log"), progress=False)
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    print(
        f"{cameras:>8} ({n} camera{'s' if n > 1 else ''}) {frames} groups {width}x{height}: "
        f"{wall:6.1f} s, {frames / wall:5.1f} groups/s, {frames * n / wall:5.1f} images/s, "
        f"{1e3 * cpu / (frames * n):5.1f} CPU ms/image"
    )


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=400)
    p.add_argument("--cameras", nargs="+", default=["front", "ring4"])
    p.add_argument("--width", type=int, default=320)
    p.add_argument("--height", type=int, default=240)
    a = p.parse_args()
    print(f"{os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f}")
    for cameras in a.cameras:
        row(cameras, a.frames, a.width, a.height)


if __name__ == "__main__":
    main()
