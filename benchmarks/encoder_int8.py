"""A study, not library code: post-training int8 quantisation of the frozen encoder with
NNCF, its speed against the float32 OpenVINO encoder and its cost in held-out AUROC.

    .venv/bin/pip install nncf
    .venv/bin/python benchmarks/encoder_int8.py --run RUN --calib-log TRAIN_LOG \\
        --test-log TEST_LOG [--rellis-run RUN ...] [--rellis-data DIR]

- The float32 graph is the library's OpenVINO encoder (``compile_encoder``: ``convert_model``
  of the torch module, the decoder's levels). ``nncf.quantize`` quantises that graph
  (preset ``PERFORMANCE``: symmetric int8 weights and activations, fast bias correction)
  on ``--calib-frames`` frames of ``--calib-log`` (evenly spaced, prepared by
  ``prepare_images`` as the Predictor prepares them: a drive the model was trained on).
  Both graphs are compiled alike (``PERFORMANCE_HINT=LATENCY``, ``--threads`` threads,
  float32 for whatever stays unquantised).
- Speed: torch (channels-last), OpenVINO float32 and OpenVINO int8 take turns in one
  round-robin of single-frame calls; medians.
- AUROC: the same decoder and ``z`` score the features of each encoder
  (``model.decode(feats)`` then ``model.score_raw(raw, (H, W))``, bilinear to the image
  size as the Predictor does; the calibration is monotone and leaves AUROC alone), pooled
  over every labelled pixel of ``--test-log`` (held-out frames, a drive not trained on),
  and on the real RELLIS-3D frame (``--rellis-data``, its human labels) for each
  ``--rellis-run`` (runs trained on that frame's own drive) and for ``--run`` (trained
  on synthetic drives only). Without ``--run`` a small model is trained on a synthetic
  log first (``--train-frames`` frames; the test log then is another seed's drive).

The rule it checks: int8 is worth keeping only if AUROC drops by at most 0.005 on the
synthetic held-out frames and on the real frame.
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # as the CLI, before torch loads

import numpy as np
import torch
import torch.nn.functional as F  # noqa: N812
from torch import Tensor

from vstrong.evaluation.metrics import PixelMetricAccumulator
from vstrong.logs import Log
from vstrong.models import TraversabilityModel, load_model
from vstrong.models.backends import compile_encoder, encoder_digest
from vstrong.models.preprocess import prepare_images
from vstrong.utils.optional import require

Runner = Callable[[Tensor], list[Tensor]]

RULE = 0.005
"""The largest AUROC drop int8 may cost, on each data set."""


def calibration_inputs(
    log: Log, n: int, size: tuple[int, int], model: TraversabilityModel
) -> list[np.ndarray]:
    """``n`` evenly spaced frames of ``log`` as ``(1, 3, H, W)`` float32 model inputs."""
    meta = model.encoder.meta
    picks = np.unique(np.round(np.linspace(0, len(log) - 1, min(n, len(log)))).astype(int))
    return [
        prepare_images([log.load_image(int(p))], size, meta.mean, meta.std).numpy() for p in picks
    ]


def ov_runner(compiled_model: Any, levels: int) -> Runner:
    request = compiled_model.create_infer_request()

    def run(x: Tensor) -> list[Tensor]:
        request.infer({0: np.ascontiguousarray(x.numpy(), dtype=np.float32)})
        return [
            torch.from_numpy(np.array(request.get_output_tensor(i).data, copy=True))
            for i in range(levels)
        ]

    return run


def build_runners(
    model: TraversabilityModel, calib: list[np.ndarray], threads: int, folder: Path
) -> tuple[dict[str, Runner], float]:
    """torch, OpenVINO float32 and OpenVINO int8 encoders of the decoder's levels, and the
    seconds NNCF took to quantise."""
    ov = require("openvino", "this study")
    nncf = require("nncf", "this study (pip install nncf)")
    enc = model.encoder
    size = model.input_size
    levels = model.decoder.used
    fp32 = compile_encoder(enc, size, "openvino", levels=levels, cache_dir=folder)
    assert fp32.path is not None, "the float32 IR could not be stored"
    core = ov.Core()
    graph = core.read_model(str(fp32.path / "encoder.xml"))
    t0 = time.perf_counter()
    quantised = nncf.quantize(
        graph,
        nncf.Dataset(calib),
        preset=nncf.QuantizationPreset.PERFORMANCE,
        subset_size=len(calib),
        fast_bias_correction=True,
    )
    seconds = time.perf_counter() - t0
    config = {
        "PERFORMANCE_HINT": "LATENCY",
        "INFERENCE_NUM_THREADS": threads,
        "INFERENCE_PRECISION_HINT": "f32",
    }
    int8 = ov_runner(core.compile_model(quantised, "CPU", config), levels)
    torch_enc = enc.to(memory_format=torch.channels_last)

    def run_torch(x: Tensor) -> list[Tensor]:
        with torch.inference_mode():
            out = torch_enc(x.contiguous(memory_format=torch.channels_last), levels=levels)
        return [o.contiguous() for o in out]

    return {"torch": run_torch, "openvino-fp32": fp32, "openvino-int8": int8}, seconds


def speed(
    runners: dict[str, Runner], inputs: Sequence[np.ndarray], rounds: int
) -> dict[str, float]:
    """Median seconds of a single-frame call of each runner, taking turns."""
    xs = [torch.from_numpy(a) for a in inputs]
    for run in runners.values():
        for x in xs[:3]:
            run(x)
    times: dict[str, list[float]] = {n: [] for n in runners}
    for i in range(rounds):
        for name, run in runners.items():
            t0 = time.perf_counter()
            run(xs[i % len(xs)])
            times[name].append(time.perf_counter() - t0)
    return {n: statistics.median(t) for n, t in times.items()}


def feature_error(runners: dict[str, Runner], inputs: Sequence[np.ndarray]) -> list[float]:
    """Per level, ``||int8 - fp32|| / ||fp32||`` over ``inputs`` (relative L2 error)."""
    num: list[float] = []
    den: list[float] = []
    for a in inputs:
        x = torch.from_numpy(a)
        ref, q = runners["openvino-fp32"](x), runners["openvino-int8"](x)
        if not num:
            num, den = [0.0] * len(ref), [0.0] * len(ref)
        for i, (fr, fq) in enumerate(zip(ref, q, strict=True)):
            num[i] += float(((fq - fr) ** 2).sum())
            den[i] += float((fr**2).sum())
    return [(n / d) ** 0.5 for n, d in zip(num, den, strict=True)]


def score(model: TraversabilityModel, run: Runner, image: np.ndarray) -> np.ndarray:
    """(H, W) score of one uint8 image at its own size, from ``run``'s features."""
    meta = model.encoder.meta
    w, h = model.input_size
    x = prepare_images([image], (w, h), meta.mean, meta.std)
    with torch.no_grad():
        s = model.score_raw(model.decode(run(x)), (h, w)).float()
        s = F.interpolate(s[:, None], size=image.shape[:2], mode="bilinear", align_corners=False)
    return s[0, 0].numpy()


def auroc(
    model: TraversabilityModel,
    runners: dict[str, Runner],
    frames: Sequence[tuple[np.ndarray, np.ndarray]],
) -> dict[str, float]:
    """AUROC (exact, pooled over every labelled pixel of ``frames``) of each runner's
    features; ``frames`` are (uint8 image, traversability 1 / 0 / -1) pairs."""
    accs = {n: PixelMetricAccumulator(mode="exact") for n in runners}
    for image, trav in frames:
        for name, run in runners.items():
            s = score(model, run, image)
            accs[name].update(s.reshape(1, -1), np.asarray(trav).reshape(1, -1), None)
    return {n: float(a.compute().auroc) for n, a in accs.items()}


def log_frames(log: Log) -> list[tuple[np.ndarray, np.ndarray]]:
    out = []
    for i in range(len(log)):
        ids = log.load_label(i)
        if ids is not None:
            out.append((log.load_image(i), log.meta.ontology.traversability(ids)))
    return out


def rellis_frame(data: Path, work: Path) -> tuple[np.ndarray, np.ndarray]:
    """The RELLIS-3D example image and its traversability from the human labels, as
    ``vstrong experiment real`` scores it (full resolution, the importer's ontology)."""
    from vstrong.experiments.real import find_frames, import_frame
    from vstrong.logs.imageio import read_label, read_rgb

    (files,) = find_frames(data.parent, data.name)
    log, _ = import_frame(files, work, (640, 400))
    return read_rgb(files.image), log.meta.ontology.traversability(read_label(files.label))


def train_small(folder: Path, frames: int) -> tuple[Path, Path, Path]:
    """(run, its training log, a held-out log of another seed) trained here (a few
    minutes of CPU)."""
    from vstrong.sim import SimConfig, synthesize
    from vstrong.training import TrainConfig, train

    train_log, test_log = folder / "train-log", folder / "test-log"
    synthesize(SimConfig(biome="forest-trail", frames=frames, seed=0), train_log, progress=False)
    synthesize(SimConfig(biome="forest-trail", frames=30, seed=100), test_log, progress=False)
    run = folder / "run"
    train(TrainConfig(backend="auto"), [train_log], run, progress=False)
    return run, train_log, test_log


def row(name: str, values: dict[str, float], ref: str = "openvino-fp32") -> str:
    drop = values[ref] - values["openvino-int8"]
    verdict = "within" if drop <= RULE else "over"
    return (
        f"| {name} | {values['torch']:.4f} | {values['openvino-fp32']:.4f} | "
        f"{values['openvino-int8']:.4f} | {drop:+.4f} ({verdict} {RULE}) |"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", type=Path, help="a V-STRONG run trained on synthetic drives")
    ap.add_argument("--calib-log", type=Path, help="the frames NNCF calibrates on")
    ap.add_argument("--test-log", type=Path, help="held-out labelled synthetic frames")
    ap.add_argument("--rellis-run", type=Path, nargs="*", default=[])
    ap.add_argument("--rellis-data", type=Path, default=Path("/work/shared/data/rellis3d-example"))
    ap.add_argument("--calib-frames", type=int, default=100)
    ap.add_argument("--train-frames", type=int, default=60)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--rounds", type=int, default=30, help="timed calls per encoder")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        run, calib_log, test_log = args.run, args.calib_log, args.test_log
        if run is None:
            run, calib_log, test_log = train_small(folder / "small", args.train_frames)
        assert calib_log is not None and test_log is not None, "--calib-log and --test-log"
        model = load_model(run).eval()
        calib = calibration_inputs(Log.open(calib_log), args.calib_frames, model.input_size, model)
        runners, q_seconds = build_runners(model, calib, args.threads, folder / "compiled")
        w, h = model.input_size
        print(
            f"{model.encoder.meta.name} at {w}x{h}, {model.decoder.used} levels, "
            f"{args.threads} threads; NNCF quantised on {len(calib)} frames of {calib_log} "
            f"in {q_seconds:.1f} s"
        )
        med = speed(runners, calib, args.rounds)
        print(f"\nencoder, one frame, median of {args.rounds} round-robin calls")
        print("| encoder | ms | vs OpenVINO fp32 |")
        print("| --- | ---: | ---: |")
        for name, t in med.items():
            print(f"| {name} | {1000 * t:.1f} | {med['openvino-fp32'] / t:.2f}x |")
        test = Log.open(test_log)
        err = feature_error(runners, calibration_inputs(test, 10, model.input_size, model))
        print(
            "int8 features' relative L2 error per level (10 held-out frames): "
            + ", ".join(f"{e:.3f}" for e in err)
        )
        print("\nAUROC (exact, pooled pixels)")
        print("| data | torch | OpenVINO fp32 | OpenVINO int8 | int8 drop |")
        print("| --- | ---: | ---: | ---: | ---: |")
        frames = log_frames(test)
        print(
            row(
                f"{test_log.name}: {len(frames)} held-out frames, {run.name}",
                auroc(model, runners, frames),
            ),
            flush=True,
        )
        real = rellis_frame(args.rellis_data, folder / "rellis")
        print(row(f"RELLIS-3D frame, {run.name} (synthetic only)", auroc(model, runners, [real])))
        same = (encoder_digest(model.encoder), model.decoder.used)
        for r in args.rellis_run:
            m = load_model(r).eval()
            # the encoder is frozen: the same weights and levels share one int8 graph
            rr = runners
            if (encoder_digest(m.encoder), m.decoder.used) != same:
                rr, _ = build_runners(m, calib, args.threads, folder / "compiled")
            print(row(f"RELLIS-3D frame, {r.parent.name}/{r.name}", auroc(m, rr, [real])))


if __name__ == "__main__":
    main()
