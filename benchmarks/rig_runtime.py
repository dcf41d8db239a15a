"""Several cameras fused into one costmap: the rig runtime's rate and latency per group.

    .venv/bin/python benchmarks/rig_runtime.py [--threads 2] [--groups 30] [--cameras 4]
        [--backends torch,openvino] [--run RUN]

Rows (one process, same model, same frames), for each encoder backend of ``--backends``
(default: torch, plus openvino when installed):

- ``1 camera (Runtime)``: the one-camera :class:`vstrong.runtime.Runtime`, one 320x240
  frame in, its costmap out.
- ``N cameras (RigRuntime)``: the :class:`vstrong.runtime.rig.RigRuntime` of N cameras
  (yawed 360/N degrees apart, 1.4 m up, pitched 15 degrees down, flat-ground depth), one
  frame of every camera in, one batched prediction, N projections, one fused costmap out.

Latency is the median (and p90) from the group's first ``add_frame`` to the fused output;
``maps/s`` the sustained rate of fused costmaps (groups over the summed time of the row's
calls), ``frames/s`` N times that; ``x 1 cam`` the group's median over the one-camera
row's on the same backend. Rows run round-robin, one group each per round, so load from
other processes hits them alike. The model is random-initialised (the default encoder at
a 320x240 input, as ``tests/support/models.py`` ``save_tiny_checkpoint(..., 320, 240)``
writes it): its speed does not depend on the weights; ``--run`` times a checkpoint instead.

Targets on 2 cores with 4 cameras: >= 4 fused maps/s and median <= 250 ms per group.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F  # noqa: N812

from vstrong.geometry import make_se3, rotation_about_z
from vstrong.inference import Predictor
from vstrong.inference.files import compiled_line
from vstrong.models import ModelConfig, TraversabilityModel
from vstrong.models.encoders import DEFAULT_ENCODER, create_encoder
from vstrong.runtime import CameraInfo, ImageFrame, PoseSample, Runtime, RuntimeConfig
from vstrong.runtime.rig import CameraSpec, RigRuntime

from runtime_latency import (  # isort: skip
    RATE_HZ,
    add_common_args,
    drive_poses,
    latency_row,
    noisy_images,
    round_robin,
)

W, H = 320, 240


@dataclass
class Row:
    label: str
    backend: str
    cameras: int
    median_ms: float
    p90_ms: float
    maps_per_s: float
    groups: int


def make_model(run: Path | None, seed: int = 0) -> torch.nn.Module:
    """``run``'s model, or the default encoder at 320x240 with a random decoder and z."""
    if run is not None:
        from vstrong.methods import load_checkpoint

        return load_checkpoint(run)
    torch.manual_seed(seed)
    model = TraversabilityModel(
        ModelConfig(input_width=W, input_height=H), encoder=create_encoder(DEFAULT_ENCODER)
    )
    model.update_z(F.normalize(torch.randn(8, model.dim), dim=1))
    return model.eval()


def rig_cameras(n: int) -> list[CameraSpec]:
    """``n`` cameras 1.4 m up, pitched 15 degrees down, yawed 360 / n degrees apart."""
    c, s = np.cos(np.radians(15)), np.sin(np.radians(15))
    R_fwd = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    R_pitch = np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])
    specs = []
    for i in range(n):
        R = rotation_about_z(2 * np.pi * i / n) @ R_pitch @ R_fwd
        specs.append(CameraSpec(f"cam{i}", make_se3(R, [0.0, 0.0, 1.4])))
    return specs


def make_drive(
    n: int, groups: int, seed: int = 0
) -> tuple[list[list[ImageFrame]], list[PoseSample]]:
    """``groups`` groups of one 320x240 frame per camera and the poses (2 m/s, turning)."""
    K = np.array([[250.0, 0.0, 159.5], [0.0, 250.0, 119.5], [0.0, 0.0, 1.0]])
    cams = [CameraInfo(W, H, K, frame_id=f"cam{i}") for i in range(n)]
    imgs = noisy_images(W, H, seed)
    drive = [
        [ImageFrame(g / RATE_HZ, imgs[(g + i) % len(imgs)], cam) for i, cam in enumerate(cams)]
        for g in range(groups)
    ]
    return drive, drive_poses(groups)


Process = Callable[[list[ImageFrame]], bool]


def one_camera(predictor: Predictor, spec: CameraSpec, poses: list[PoseSample]) -> Process:
    rt = Runtime(predictor, spec.T_base_camera, RuntimeConfig())
    for p in poses:
        rt.add_pose(p)

    def process(group: list[ImageFrame]) -> bool:
        rt.add_frame(group[0])
        return rt.step() is not None

    return process


def rig(predictor: Predictor, specs: list[CameraSpec], poses: list[PoseSample]) -> Process:
    rt = RigRuntime(predictor, specs, RuntimeConfig())
    for p in poses:
        rt.add_pose(p)

    def process(group: list[ImageFrame]) -> bool:
        for f in group:
            rt.add_frame(f)
        out = rt.step()
        return out is not None and len(out.cameras) == len(group)

    return process


def measure(
    rows: dict[tuple[str, str, int], Process], drive: list[list[ImageFrame]], warmup: int = 3
) -> list[Row]:
    """Time each row over the groups, round-robin (one group of every row per round)."""
    lat, busy = round_robin(rows, drive, warmup)
    out = []
    for key in rows:
        label, backend, n = key
        r = latency_row(label, lat[key], busy[key], backend)
        out.append(Row(label, backend, n, r.median_ms, r.p90_ms, r.fps, r.processed))
    return out


def print_table(rows: list[Row]) -> None:
    one = {r.backend: r.median_ms for r in rows if r.cameras == 1}
    print(
        f"{'path':<26} {'backend':>8} {'median ms':>10} {'p90 ms':>8} {'maps/s':>7} "
        f"{'frames/s':>9} {'x 1 cam':>8} {'groups':>7}"
    )
    for r in rows:
        ratio = r.median_ms / one[r.backend] if one.get(r.backend) else float("nan")
        print(
            f"{r.label:<26} {r.backend:>8} {r.median_ms:10.1f} {r.p90_ms:8.1f} "
            f"{r.maps_per_s:7.2f} {r.maps_per_s * r.cameras:9.1f} {ratio:8.2f} {r.groups:7d}"
        )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    add_common_args(ap)
    ap.add_argument("--groups", type=int, default=30)
    ap.add_argument("--cameras", type=int, default=4)
    ap.add_argument("--run", type=Path, default=None, help="a checkpoint folder to time")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    model = make_model(args.run)
    specs = rig_cameras(args.cameras)
    drive, poses = make_drive(args.cameras, args.groups)
    backends = list(dict.fromkeys(b for b in args.backends.split(",") if b))
    cfg = RuntimeConfig().costmap
    print(
        f"{args.cameras} cameras at {W}x{H} uint8 -> one {cfg.extent_x:.0f} m rolling costmap "
        f"at {cfg.resolution} m, model input {model.input_size[0]}x{model.input_size[1]} "
        f"{DEFAULT_ENCODER}, flat-ground depth, torch {torch.__version__}, "
        f"threads={torch.get_num_threads()}, backends {', '.join(backends)}"
    )
    rows: dict[tuple[str, str, int], Process] = {}
    for b in backends:
        predictor = Predictor(model, backend=b)
        if predictor.encoder_backend is not None:
            print(f"  {compiled_line(predictor.encoder_backend)}")
        rows[("1 camera (Runtime)", b, 1)] = one_camera(predictor, specs[0], poses)
        rows[(f"{args.cameras} cameras (RigRuntime)", b, args.cameras)] = rig(
            predictor, specs, poses
        )
    result = measure(rows, drive)
    print_table(result)
    for r in result:
        if r.cameras > 1:
            ok = r.maps_per_s >= 4 and r.median_ms <= 250
            print(
                f"target ({r.cameras} cameras: >= 4 fused maps/s, median <= 250 ms), "
                f"{r.backend}: {'met' if ok else 'NOT met'}"
            )


if __name__ == "__main__":
    main()
