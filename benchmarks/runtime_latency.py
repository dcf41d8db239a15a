"""Image-in to costmap-out latency of the live runtime at 640x480, default model.

    .venv/bin/python benchmarks/runtime_latency.py [--threads 2] [--frames 40]
        [--backends torch,openvino]

Rows (one process, same model, same frames):

- ``Predictor (bare)``: ``vstrong.inference.Predictor`` alone (resize, model, cost).
- ``Runtime``: ``Runtime.add_pose`` / ``add_frame`` / ``step``: prediction, flat-ground
  depth, projection into the 40 m x 40 m rolling map (0.2 m cells), fusion and the
  OccupancyGrid data.
- ``replay loop``: ``vstrong replay``'s loop (``run_loop``) over the same frames, writing
  every output (OccupancyGrid, 32FC1 cost image, input image, camera_info, tf) into a
  ROS 2 MCAP bag in a temporary folder.

Each row runs once per encoder backend of ``--backends`` (default: torch, plus openvino
when it is installed; ``Predictor(backend=...)``, the same model: only who runs the frozen
encoder differs), with the backend as a column and ``ratio`` = its frames/s over torch's
on the same path.

Latency is the median (and p90) of image-in to costmap-out per frame; frames/s is the
sustained rate, processed frames over the summed time of that row's calls (everything it
does per frame, the bag writes included). Rows (every path of every backend) run
round-robin, one frame each per round, so load from other processes hits them alike. The
model is random-initialised: its speed does not depend on the weights. Another transport
(a ROS master) adds its row as one more entry of the ``rows`` mapping given to
:func:`measure`: a ``Process`` callable that publishes the image and returns once its
costmap arrived; see :func:`main`.

Target on 2 cores: median <= 120 ms and >= 8 processed frames/s.
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
import tempfile
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TypeVar

import cv2
import numpy as np
import torch
import torch.nn.functional as F  # noqa: N812
from skimage import data

from vstrong.geometry import make_se3, rotation_about_z
from vstrong.inference import Predictor
from vstrong.inference.files import compiled_line
from vstrong.models import ModelConfig, TraversabilityModel
from vstrong.models.backends import available_backends
from vstrong.models.encoders import DEFAULT_ENCODER, create_encoder
from vstrong.runtime import CameraInfo, ImageFrame, PoseSample, Runtime, RuntimeConfig
from vstrong.runtime.replay import BagSink, run_loop

W, H = 640, 480
RATE_HZ = 10.0
"""Stamp spacing of the synthetic frames (a 10 Hz camera); poses come at 4x that."""


Key = TypeVar("Key")
Item = TypeVar("Item")


@dataclass
class Context:
    """What every row shares: the predictor, camera, extrinsics and the drive."""

    predictor: Predictor
    camera: CameraInfo
    T_base_camera: np.ndarray
    frames: list[ImageFrame]
    poses: list[PoseSample]
    config: RuntimeConfig


@dataclass
class Row:
    label: str
    median_ms: float
    p90_ms: float
    fps: float
    processed: int
    backend: str = ""
    """Encoder backend of the row's predictor ("": not this process's, e.g. a ROS node)."""


def make_context(frames: int, seed: int = 0) -> Context:
    """The default model (random weights, its encoder run by torch) and a 640x480 forward
    camera 1.4 m up, pitched down 15 degrees, driving at 2 m/s while turning (flat-ground
    depth)."""
    torch.manual_seed(seed)
    model = TraversabilityModel(ModelConfig(), encoder=create_encoder(DEFAULT_ENCODER))
    model.update_z(F.normalize(torch.randn(8, model.dim), dim=1))
    predictor = Predictor(model, backend="torch")
    K = np.array([[500.0, 0.0, 319.5], [0.0, 500.0, 239.5], [0.0, 0.0, 1.0]])
    camera = CameraInfo(W, H, K, frame_id="camera_optical")
    c, s = np.cos(np.radians(15)), np.sin(np.radians(15))
    R_fwd = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    R_pitch = np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])
    T_base_camera = make_se3(R_pitch @ R_fwd, [0.5, 0.0, 1.4])
    imgs = noisy_images(W, H, seed)
    fr = [ImageFrame(i / RATE_HZ, imgs[i % len(imgs)], camera) for i in range(frames)]
    return Context(predictor, camera, T_base_camera, fr, drive_poses(frames), RuntimeConfig())


def noisy_images(w: int, h: int, seed: int = 0, n: int = 4) -> list[np.ndarray]:
    """``n`` (h, w, 3) uint8 copies of a natural image with a little noise each."""
    base = cv2.resize(data.astronaut(), (w, h), interpolation=cv2.INTER_AREA)
    rng = np.random.default_rng(seed)
    return [
        np.clip(base.astype(np.int16) + rng.integers(-8, 9, base.shape), 0, 255).astype(np.uint8)
        for _ in range(n)
    ]


def drive_poses(frames: int) -> list[PoseSample]:
    """Poses at 4x the frame rate over ``frames`` frame periods: 2 m/s while turning."""
    pt = np.arange(-1, 4 * frames + 4) / (4 * RATE_HZ)
    return [
        PoseSample(float(t), make_se3(rotation_about_z(0.2 * t), [2.0 * t, 0.1 * t, 0.0]))
        for t in pt
    ]


def add_common_args(ap: argparse.ArgumentParser) -> None:
    """``--threads`` and ``--backends`` (default: torch and the installed backends)."""
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument(
        "--backends",
        default=",".join(n for n, ok, _ in available_backends() if ok and n != "auto"),
        help="encoder backends, side by side (default: torch and those installed)",
    )


def events(ctx: Context) -> Iterator[PoseSample | ImageFrame]:
    """Poses and frames in stamp order, each pose one frame period early (odometry
    arriving promptly, as ``vstrong replay`` feeds it)."""
    lead = 1.0 / RATE_HZ
    items = [(p.stamp - lead, 0, p) for p in ctx.poses] + [(f.stamp, 1, f) for f in ctx.frames]
    for _, _, ev in sorted(items, key=lambda e: (e[0], e[1])):
        yield ev


RUNTIME_ROW = "Runtime (predict+project+fuse)"

Process = Callable[[ImageFrame], bool]
"""Everything from image-in to costmap-out for one frame; True when a costmap came out."""


def with_backend(ctx: Context, backend: str) -> Context:
    """``ctx`` with its model's encoder run by ``backend`` (the same model, frames, poses)."""
    if backend == "torch":
        return ctx
    return dataclasses.replace(ctx, predictor=Predictor(ctx.predictor.model, backend=backend))


def measure(
    rows: dict[str, Process] | dict[tuple[str, str], Process], ctx: Context, warmup: int = 3
) -> list[Row]:
    """Time each row's ``process(frame)`` over the context's frames, round-robin (one frame
    of every row per round, so load from other processes on a shared machine hits every
    row alike).

    A transport row (e.g. through a ROS master) passes a callable that publishes the image
    and waits for its costmap; poses are its own business (:func:`events` gives them in
    order). The first ``warmup`` frames are run but not timed. Frames/s is the processed
    frames over the summed time of the row's calls. A key is a label, or ``(label,
    backend)``.
    """
    lat, busy = round_robin(rows, ctx.frames, warmup)
    out = []
    for k in rows:
        label, backend = k if isinstance(k, tuple) else (k, "")
        out.append(latency_row(label, lat[k], busy[k], backend))
    return out


def round_robin(
    rows: Mapping[Key, Callable[[Item], bool]], items: Sequence[Item], warmup: int = 3
) -> tuple[dict[Key, list[float]], dict[Key, float]]:
    """Run every row's ``process(item)`` over ``items``, one item of every row per round
    (the first ``warmup`` untimed); each row's latencies of the calls that returned True
    and its summed time of all its timed calls."""
    for item in items[:warmup]:
        for process in rows.values():
            process(item)
    lat: dict[Key, list[float]] = {k: [] for k in rows}
    busy = dict.fromkeys(rows, 0.0)
    for item in items[warmup:]:
        for key, process in rows.items():
            t0 = time.perf_counter()
            ok = process(item)
            dt = time.perf_counter() - t0
            busy[key] += dt
            if ok:
                lat[key].append(dt)
    return lat, busy


def latency_row(label: str, lat: list[float], wall: float, backend: str = "") -> Row:
    if not lat:
        return Row(label, float("nan"), float("nan"), 0.0, 0, backend)
    return Row(
        label,
        1e3 * statistics.median(lat),
        1e3 * float(np.percentile(lat, 90)),
        len(lat) / wall if wall > 0 else float("nan"),
        len(lat),
        backend,
    )


def bare_predictor(ctx: Context) -> Process:
    """``Predictor`` alone."""

    def process(f: ImageFrame) -> bool:
        ctx.predictor(f.image)
        return True

    return process


def runtime_direct(ctx: Context) -> Process:
    """The Runtime with its odometry already buffered (as on a robot, odometry is ahead)."""
    rt = Runtime(ctx.predictor, ctx.T_base_camera, ctx.config)
    for p in ctx.poses:
        rt.add_pose(p)

    def process(f: ImageFrame) -> bool:
        rt.add_frame(f)
        return rt.step() is not None

    return process


def replay_loop(ctx: Context, folder: Path) -> Process:
    """``run_loop`` (replay's loop) fed each frame's share of the event stream, writing
    every message into an MCAP bag under ``folder``."""
    rt = Runtime(ctx.predictor, ctx.T_base_camera, ctx.config)
    sink = BagSink(folder / "bag", "/camera/image_raw", ctx.config)
    stream = events(ctx)
    pending: list[PoseSample | ImageFrame] = []

    def process(f: ImageFrame) -> bool:
        chunk = pending[:]
        pending.clear()
        for ev in stream:  # the poses up to (and including) this frame
            chunk.append(ev)
            if ev is f:
                break
        before = rt.stats.processed
        run_loop(
            rt,
            iter(chunk),
            on_frame=lambda fr: sink.frame(fr, ctx.T_base_camera),
            on_output=sink.output,
        )
        return rt.stats.processed > before

    process.close = sink.close  # type: ignore[attr-defined]
    return process


def print_table(rows: list[Row]) -> None:
    """One line per row; ``ratio``: frames/s over the torch row of the same path."""
    torch_fps = {r.label: r.fps for r in rows if r.backend == "torch"}
    print(
        f"{'path':<34} {'backend':>8} {'median ms':>10} {'p90 ms':>8} {'frames/s':>9} "
        f"{'ratio':>6} {'frames':>7}"
    )
    for r in rows:
        base = torch_fps.get(r.label, 0.0)
        ratio = f"{r.fps / base:6.2f}" if r.backend and base > 0 else f"{'':>6}"
        print(
            f"{r.label:<34} {r.backend:>8} {r.median_ms:10.1f} {r.p90_ms:8.1f} {r.fps:9.1f} "
            f"{ratio} {r.processed:7d}"
        )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    add_common_args(ap)
    ap.add_argument("--frames", type=int, default=40)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    ctx = make_context(args.frames)
    backends = list(dict.fromkeys(b for b in args.backends.split(",") if b))
    print(
        f"image {W}x{H} uint8 -> {ctx.config.costmap.extent_x:.0f} m rolling costmap at "
        f"{ctx.config.costmap.resolution} m, model input {ctx.predictor.input_size[0]}x"
        f"{ctx.predictor.input_size[1]} {DEFAULT_ENCODER}, flat-ground depth, "
        f"torch {torch.__version__}, threads={torch.get_num_threads()}, "
        f"backends {', '.join(backends)}"
    )
    ctxs = {b: with_backend(ctx, b) for b in backends}
    for c in ctxs.values():
        if c.predictor.encoder_backend is not None:
            print(f"  {compiled_line(c.predictor.encoder_backend)}")
    from ros1_latency import ros1_session  # the ROS 1 node's row where ROS 1 is installed

    with tempfile.TemporaryDirectory() as tmp, ros1_session(ctx) as ros1:
        loops = {b: replay_loop(c, Path(tmp) / b) for b, c in ctxs.items()}
        procs: dict[tuple[str, str], Process] = {}
        # Path by path, each backend beside the other (the table's order too).
        for b, c in ctxs.items():
            procs[("Predictor (bare)", b)] = bare_predictor(c)
        for b, c in ctxs.items():
            procs[(RUNTIME_ROW, b)] = runtime_direct(c)
        for b in ctxs:
            procs[("replay loop (+ MCAP bag)", b)] = loops[b]
        if ros1:
            procs[("ROS 1 node (publish->costmap)", "")] = ros1.lockstep
        rows = measure(procs, ctx)
        for loop in loops.values():
            loop.close()  # type: ignore[attr-defined]
    print_table(rows)
    for r in rows:
        if r.label == RUNTIME_ROW:
            ok = r.median_ms <= 120 and r.fps >= 8
            print(
                f"target (Runtime median <= 120 ms, >= 8 frames/s), {r.backend}: "
                f"{'met' if ok else 'NOT met'}"
            )


if __name__ == "__main__":
    main()
