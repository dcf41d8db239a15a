"""Which runtime runs the frozen encoder fastest on this CPU: torch (channels-last, the
feature cache's and the Predictor's torch path), OpenVINO (``compile_encoder``, the
``openvino`` backend) and ONNX Runtime (the encoder exported with ``torch.onnx.export``),
measured side by side in one round-robin, with the features' parity per level.

    .venv/bin/python benchmarks/encoder_runtimes.py [--size 320x240] [--threads 2]
        [--batches 1,4] [--frames 30] [--encoder efficientnet-lite1] [--ort-spinning]

Every runtime gets the same normalised ``(B, 3, H, W)`` float32 input (real-looking
frames of a small synthetic forest-trail log) and returns every feature level as torch
tensors; the time of a call includes the copies in and out (what a caller pays). Each
round times one call of each runtime in turn (each round starting with the next one), so
machine load hits all of them alike; the median of the rounds is reported. ONNX Runtime:
the legacy TorchScript exporter (opset 17, dynamic batch), ``InferenceSession`` on the CPU
provider with ``intra_op_num_threads = threads``, one inter-op thread, sequential
execution, every graph optimisation (``ORT_ENABLE_ALL``: constant folding, fusions, the
NCHWc layout) and its workers waiting passively between calls (``--ort-spinning``: its
default, spinning, which takes the cores from the runtime timed after it). Parity is the
largest absolute difference of each level against torch.

ONNX Runtime is only measured here: it is an encoder backend of the library only if it
ever beats OpenVINO (``vstrong.models.backends``).
"""

from __future__ import annotations

import argparse
import copy
import os
import statistics
import tempfile
import time
import warnings
from collections.abc import Callable
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # as the CLI, before torch loads

import numpy as np
import torch
from torch import Tensor, nn

from vstrong.logs import Log
from vstrong.models.backends import compile_encoder
from vstrong.models.encoders import Encoder, create_encoder
from vstrong.models.preprocess import prepare_images
from vstrong.sim import SimConfig, synthesize
from vstrong.utils.optional import package_version, require

Runner = Callable[[Tensor], list[Tensor]]


class _Levels(nn.Module):
    """Every level of the encoder as a tuple (what the ONNX exporter traces)."""

    def __init__(self, encoder: Encoder) -> None:
        super().__init__()
        self.encoder = encoder

    def forward(self, x: Tensor) -> tuple[Tensor, ...]:
        return tuple(self.encoder(x))


def torch_runner(encoder: Encoder) -> Runner:
    """Torch with channels-last weights and input (oneDNN's fast layout on the CPU)."""
    encoder.to(memory_format=torch.channels_last)

    def run(x: Tensor) -> list[Tensor]:
        with torch.inference_mode():
            out = encoder(x.contiguous(memory_format=torch.channels_last))
        return [o.contiguous() for o in out]

    return run


def openvino_runner(encoder: Encoder, size: tuple[int, int], folder: Path) -> Runner:
    """The library's OpenVINO backend (converted once into ``folder``)."""
    compiled = compile_encoder(encoder, size, "openvino", cache_dir=folder)
    print(f"openvino: compiled in {compiled.compile_seconds:.2f} s")
    return compiled


def onnxruntime_runner(
    encoder: Encoder, size: tuple[int, int], folder: Path, threads: int, spinning: bool
) -> Runner:
    """The encoder exported to ONNX and run by an ONNX Runtime session."""
    ort = require("onnxruntime", "the ONNX Runtime column of this benchmark")
    w, h = size
    path = folder / "encoder.onnx"
    levels = len(encoder.meta.strides)
    names = [f"s{i}" for i in range(levels)]
    # a copy: the torch column's encoder keeps its channels-last weights
    module = _Levels(copy.deepcopy(encoder)).eval().to(memory_format=torch.contiguous_format)
    t0 = time.perf_counter()
    with warnings.catch_warnings(), torch.no_grad():
        warnings.simplefilter("ignore")  # tracer warnings about the fixed SAME padding
        torch.onnx.export(
            module,
            (torch.zeros(1, 3, h, w),),
            str(path),
            dynamo=False,
            opset_version=17,
            input_names=["image"],
            output_names=names,
            dynamic_axes={"image": {0: "batch"}, **{n: {0: "batch"} for n in names}},
        )
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = threads
    opts.inter_op_num_threads = 1
    opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    # ORT's workers spin after each call by default, taking the cores from whichever
    # runtime is timed next; off, they wait passively as torch's do (OMP_WAIT_POLICY)
    opts.add_session_config_entry("session.intra_op.allow_spinning", "1" if spinning else "0")
    session = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
    print(f"onnxruntime {ort.__version__}: exported and loaded in {time.perf_counter() - t0:.2f} s")

    def run(x: Tensor) -> list[Tensor]:
        arr = np.ascontiguousarray(x.detach().numpy(), dtype=np.float32)
        return [torch.from_numpy(o) for o in session.run(names, {"image": arr})]

    return run


def frames(n: int, size: tuple[int, int], folder: Path) -> list[np.ndarray]:
    """``n`` uint8 RGB frames of a synthetic forest-trail log rendered at ``size``."""
    w, h = size
    log_dir = folder / "log"
    synthesize(
        SimConfig(biome="forest-trail", frames=n, seed=0, width=w, height=h),
        log_dir,
        progress=False,
    )
    log = Log.open(log_dir)
    return [log.load_image(i) for i in range(len(log))]


def parity(runners: dict[str, Runner], x: Tensor) -> dict[str, list[float]]:
    """Largest absolute difference per level of each runtime against torch."""
    ref = runners["torch"](x)
    return {
        name: [float((a - b).abs().max()) for a, b in zip(ref, run(x), strict=True)]
        for name, run in runners.items()
        if name != "torch"
    }


def round_robin(
    runners: dict[str, Runner], inputs: list[Tensor], rounds: int, warmup: int = 3
) -> dict[str, list[float]]:
    """Seconds of each call, ``rounds`` per runtime, the runtimes taking turns."""
    for run in runners.values():
        for x in inputs[:warmup]:
            run(x)
    times: dict[str, list[float]] = {n: [] for n in runners}
    names = list(runners)
    for i in range(rounds):
        x = inputs[i % len(inputs)]
        # each round starts with the next runtime, so none always follows the same one
        for name in names[i % len(names) :] + names[: i % len(names)]:
            t0 = time.perf_counter()
            runners[name](x)
            times[name].append(time.perf_counter() - t0)
    return times


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--encoder", default="efficientnet-lite1")
    ap.add_argument("--size", default="320x240", help="model input WxH")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--batches", default="1,4", help="comma-separated batch sizes")
    ap.add_argument("--frames", type=int, default=30, help="timed calls per runtime and batch")
    ap.add_argument(
        "--ort-spinning",
        action="store_true",
        help="leave ONNX Runtime's spinning workers on (its default; they slow the others)",
    )
    args = ap.parse_args()
    w, h = (int(v) for v in args.size.lower().split("x"))
    size = (w, h)
    torch.set_num_threads(args.threads)
    encoder = create_encoder(args.encoder)
    print(
        f"{args.encoder} at {w}x{h}, {args.threads} threads, torch {torch.__version__}, "
        f"openvino {package_version('openvino')}, onnxruntime {package_version('onnxruntime')}"
    )
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        images = frames(8, size, folder)
        mean, std = encoder.meta.mean, encoder.meta.std
        runners: dict[str, Runner] = {"torch": torch_runner(encoder)}
        if package_version("openvino"):
            runners["openvino"] = openvino_runner(encoder, size, folder / "compiled")
        if package_version("onnxruntime"):
            runners["onnxruntime"] = onnxruntime_runner(
                encoder, size, folder, args.threads, args.ort_spinning
            )
        for batch in (int(b) for b in args.batches.split(",")):
            inputs = [
                prepare_images(
                    [images[(i + j) % len(images)] for j in range(batch)], size, mean, std
                )
                for i in range(len(images))
            ]
            diffs = parity(runners, inputs[0])
            times = round_robin(runners, inputs, args.frames)
            base = statistics.median(times["torch"])
            print(f"\nbatch {batch}: median of {args.frames} round-robin calls")
            print("| runtime | ms per call | ms per frame | vs torch | max abs diff per level |")
            print("| --- | ---: | ---: | ---: | --- |")
            for name, ts in times.items():
                med = statistics.median(ts)
                d = ", ".join(f"{v:.2g}" for v in diffs.get(name, [0.0] * len(inputs[0])))
                d = "(reference)" if name == "torch" else d
                print(
                    f"| {name} | {1000 * med:.1f} | {1000 * med / batch:.1f} | "
                    f"{base / med:.2f}x | {d} |"
                )


if __name__ == "__main__":
    main()
