"""Simulator speed: time to the first frame and frames per second of ``vstrong synth``.

Targets on a quiet 2-core machine, for ``vstrong synth --biome forest-trail --frames 150
--width 320 --height 240``: the first frame written within 3 s of starting the process
(interpreter start and imports included) and >= 15 frames/s after it; 640x480 under
150 ms per frame.

Rows:
  - ``synth`` (first, the headline): ``synthesize`` as the command runs it, each time in
    a fresh Python process, so start-up is measured as a user meets it: interpreter
    start, imports, world generation, textures, loading the numba kernels and the first
    frame, up to the moment its files are written (time to first frame); then frames/s
    over the remaining frames (rendering on the worker threads while the main thread
    encodes and writes); the finish (poses, BEV map, preview, one sync) and the process
    CPU time. Runs are repeated (``--runs``) and the median is shown with the range.
    ``--cold`` adds one run with an empty numba cache (what the first run after an
    install or an edit of the kernels pays: the kernels are compiled, once).
    ``--compare SRC`` runs the same rows, interleaved, with another source tree on
    ``PYTHONPATH`` (e.g. a checkout of an older commit's ``src``) and prints the ratios, so
    load from other processes hits both alike.
  - end to end: ``synthesize`` in this process for the whole log (PNG and JPEG at
    320x240, PNG at 640x480), frames/s over the wall time and the CPU seconds (which tell
    a busy shared machine from a slow simulator).
  - render only: ``Renderer.render`` per frame on one thread (no writing).

Usage: python benchmarks/sim_speed.py [--biome forest-trail] [--frames 150] [--runs 3]
       [--cold] [--compare OLD/src] [--synth-only] [--big-frames 60]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from vstrong.sim import SimConfig, build_simulation, kernels, synthesize

# Runs in a fresh interpreter: times come from time.time(), comparable across processes.
_CHILD = r"""
import json, sys, time
t_start = time.time()
from vstrong.logs import LogWriter
from vstrong.sim import SimConfig, synthesize
t_imported = time.time()
written = []
add_frame = LogWriter.add_frame
def timed_add_frame(self, *args, **kwargs):
    add_frame(self, *args, **kwargs)
    written.append(time.time())
LogWriter.add_frame = timed_add_frame
biome, frames, width, height, out = sys.argv[1:6]
config = SimConfig(biome=biome, frames=int(frames), width=int(width), height=int(height))
synthesize(config, out, progress=False)
print(json.dumps({"start": t_start, "imported": t_imported, "frames": written,
                  "end": time.time(), "cpu": time.process_time()}))
"""


def synth_run(
    biome: str, frames: int, width: int, height: int, src: str | None, cold: bool
) -> dict[str, float]:
    """One ``synthesize`` in a fresh process; seconds from the process's start."""
    env = dict(os.environ)
    if src is not None:
        env["PYTHONPATH"] = os.pathsep.join(filter(None, [src, env.get("PYTHONPATH")]))
    with tempfile.TemporaryDirectory() as tmp:
        if cold:  # numba looks in NUMBA_CACHE_DIR first: an empty one compiles everything
            env["NUMBA_CACHE_DIR"] = str(Path(tmp) / "numba-cache")
        args = [biome, str(frames), str(width), str(height), str(Path(tmp) / "log")]
        t0 = time.time()
        done = subprocess.run(
            [sys.executable, "-c", _CHILD, *args], env=env, capture_output=True, text=True
        )
    if done.returncode != 0:
        raise SystemExit(f"synth run failed:\n{done.stderr}")
    r = json.loads(done.stdout.strip().splitlines()[-1])
    first, last = r["frames"][0], r["frames"][-1]
    return {
        "interpreter": r["start"] - t0,
        "imports": r["imported"] - r["start"],
        "first_frame": first - t0,
        "fps": (len(r["frames"]) - 1) / (last - first) if last > first else float("nan"),
        "finish": r["end"] - last,
        "total": r["end"] - t0,
        "cpu": r["cpu"],
    }


def _summary(runs: list[dict[str, float]], key: str, fmt: str = ".2f") -> str:
    values = [r[key] for r in runs]
    med = statistics.median(values)
    if len(values) == 1:
        return f"{med:{fmt}}"
    return f"{med:{fmt}} ({min(values):{fmt}}-{max(values):{fmt}})"


def synth_rows(
    biome: str, frames: int, runs: int, cold: bool, compare: str | None, size: tuple[int, int]
) -> None:
    width, height = size
    trees: dict[str, str | None] = {"this tree": None}
    if compare is not None:
        trees[f"--compare {compare}"] = compare
    results: dict[str, list[dict[str, float]]] = {name: [] for name in trees}
    for _ in range(runs):  # interleaved, so load from other processes hits every tree alike
        for name, src in trees.items():
            results[name].append(synth_run(biome, frames, width, height, src, cold=False))
    print(
        f"synth {biome} {width}x{height}, {frames} frames, fresh process each "
        f"(median (range) of {runs} run(s); {os.cpu_count()} cores):"
    )
    for name, rs in results.items():
        print(
            f"  {name}: first frame {_summary(rs, 'first_frame')} s (interpreter "
            f"{_summary(rs, 'interpreter')} s, imports {_summary(rs, 'imports')} s), then "
            f"{_summary(rs, 'fps', '.1f')} frames/s; finish {_summary(rs, 'finish')} s, "
            f"total {_summary(rs, 'total')} s, CPU {_summary(rs, 'cpu', '.1f')} s"
        )
    if compare is not None:
        new, old = (statistics.median(r["first_frame"] for r in rs) for rs in results.values())
        fps_new, fps_old = (statistics.median(r["fps"] for r in rs) for rs in results.values())
        print(
            f"  ratio this / compared: first frame {new / old:.2f}x, frames/s "
            f"{fps_new / fps_old:.2f}x"
        )
    if cold:
        for name, src in trees.items():
            r = synth_run(biome, frames, width, height, src, cold=True)
            print(
                f"  {name}, cold numba cache (kernels compiled): first frame "
                f"{r['first_frame']:.2f} s, then {r['fps']:.1f} frames/s"
            )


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
    kernels.warm_up()  # numba kernels loaded (until then frames shade with numpy)
    sim.renderer.render(sim.frame_pose(0))  # texture caches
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
    p.add_argument("--frames", type=int, default=150, help="frames at 320x240")
    p.add_argument("--runs", type=int, default=3, help="fresh-process synth runs")
    p.add_argument("--cold", action="store_true", help="one more run with an empty numba cache")
    p.add_argument("--compare", metavar="SRC", help="another source tree to run side by side")
    p.add_argument("--synth-only", action="store_true", help="only the fresh-process rows")
    p.add_argument("--big-frames", type=int, default=60, help="frames at 640x480")
    a = p.parse_args()
    synth_rows(a.biome, a.frames, a.runs, a.cold, a.compare, (320, 240))
    if a.synth_only:
        return
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        end_to_end(a.biome, a.frames, 320, 240, root)
        end_to_end(a.biome, a.frames, 320, 240, root, "jpg")
        end_to_end(a.biome, a.big_frames, 640, 480, root)
    render_only(a.biome, min(a.frames, 60), 320, 240)
    render_only(a.biome, min(a.big_frames, 30), 640, 480)


if __name__ == "__main__":
    main()
