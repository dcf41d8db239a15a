"""Image-to-cost speed: 640x480 uint8 RGB in, 640x480 float32 cost out.

    .venv/bin/python benchmarks/inference_speed.py [--threads 2] [--frames 20] [--compile]
        [--extra-threads 1] [--encoders efficientnet-lite1,efficientnet-lite0]
        [--sizes 320x240,256x192,640x480] [--scales 0,2]

Every variant runs through ``vstrong.inference.Predictor`` (resize, normalise, encoder,
decoder, upsampling, score, cost, back to numpy) in one process, one after another, so
the figures are comparable; frames/s is 1 / median frame time. ``--scales`` compares
decoders over every encoder scale (0, the default: strides 8, 16, 32) and over the two
finest (2: the encoder then skips its stride-32 stage). A stage breakdown of the
default configuration follows. The decoder is random-initialised: its speed does not
depend on the weights. ``--encoders`` compares encoders (the first is the one the other
variants use; the others run at the first size and scale, default layout only).

On a shared machine where other processes compete for the 2 cores, OpenMP threads that
spin-wait slow each other down badly: compare ``--extra-threads 1`` and run with
``OMP_WAIT_POLICY=PASSIVE`` in the environment (it must be set before torch starts).
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import statistics
import time

import cv2
import numpy as np
import torch
import torch.nn.functional as F  # noqa: N812
from skimage import data

from vstrong.inference import Predictor
from vstrong.models import ModelConfig, TraversabilityModel
from vstrong.models.encoders import DEFAULT_ENCODER, create_encoder


def camera_image(width: int = 640, height: int = 480) -> np.ndarray:
    """A natural-looking RGB test image (skimage's astronaut photo, resized)."""
    return cv2.resize(data.astronaut(), (width, height), interpolation=cv2.INTER_AREA)


def median_time(fn, frames: int, warmup: int = 3) -> float:
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(frames):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--frames", type=int, default=20)
    ap.add_argument(
        "--sizes",
        default="320x240,256x192,640x480",
        help="model input sizes WxH to compare (the image stays 640x480)",
    )
    ap.add_argument(
        "--scales",
        default="0,2",
        help="decoder scales to compare (0: every encoder scale, the default)",
    )
    ap.add_argument(
        "--encoders",
        default=f"{DEFAULT_ENCODER},efficientnet-lite0",
        help="encoders to compare (the first is used for every other variant)",
    )
    ap.add_argument("--compile", action="store_true", help="also measure torch.compile")
    ap.add_argument(
        "--extra-threads",
        type=int,
        default=0,
        help="also measure the default configuration with this many threads",
    )
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    img = camera_image()
    names = [n for n in args.encoders.split(",") if n]
    encoders = {n: create_encoder(n) for n in dict.fromkeys(names)}
    encoder = encoders[names[0]]
    sizes = [tuple(int(v) for v in s.split("x")) for s in args.sizes.split(",")]
    print(
        f"image 640x480 uint8 -> cost 640x480 float32, {names[0]}, "
        f"torch {torch.__version__}, threads={torch.get_num_threads()}"
    )
    scales = [int(v) for v in args.scales.split(",")]
    print(
        f"{'encoder':>18} {'model input':>12} {'scales':>6} {'layout':>14} {'dtype':>6} "
        f"{'compile':>8} {'threads':>7} {'ms/frame':>9} {'fps':>6}"
    )
    variants = []  # (label, predictor)
    default = None
    # The first encoder at every size / scale / layout; the others at the first size and
    # scale in the default layout (fp32 and bf16).
    grid = [(names[0], size, sc) for size in sizes for sc in scales]
    grid += [(n, sizes[0], scales[0]) for n in list(encoders)[1:]]
    for name, (W, H), sc in grid:
        encoder = encoders[name]
        cfg = ModelConfig(encoder=name, input_width=W, input_height=H)
        cfg = dataclasses.replace(cfg, decoder=dataclasses.replace(cfg.decoder, scales=sc))
        model = TraversabilityModel(cfg, encoder=encoder)
        model.update_z(F.normalize(torch.randn(8, model.dim), dim=1))
        nt = args.threads
        combos = [(cl, ac, False, nt) for cl in (False, True) for ac in (False, True)]
        if sc != scales[0] or name != names[0]:  # the default layout only
            combos = [(True, False, False, nt), (True, True, False, nt)]
        first = sizes[0] == (W, H) and sc == scales[0] and name == names[0]
        if args.compile and first:
            combos += [(True, False, True, nt), (True, True, True, nt)]
        if args.extra_threads and first:
            combos += [
                (True, False, False, args.extra_threads),
                (True, True, False, args.extra_threads),
            ]
        for cl, ac, comp, threads in combos:
            # each predictor gets its own copy: the memory format is set on the module
            m = copy.deepcopy(model)
            pred = Predictor(m, channels_last=cl, autocast=ac, compile=comp)
            label = (
                f"{name:>18} {f'{W}x{H}':>12} {sc:>6} "
                f"{'channels_last' if cl else 'contiguous':>14} "
                f"{'bf16' if ac else 'fp32':>6} {comp!s:>8} {threads:>7}"
            )
            torch.set_num_threads(threads)
            for _ in range(5 if comp else 3):  # warm-up (compile happens here)
                pred(img)
            variants.append((label, pred, threads))
            if (
                (W, H) == (320, 240)
                and name == names[0]
                and sc == scales[0]
                and cl
                and not ac
                and not comp
                and threads == nt
            ):
                default = (m, pred)
    # round-robin: one frame of each variant per round, so load from other processes on a
    # shared machine hits all variants alike; the median over rounds is reported
    times: dict[str, list[float]] = {label: [] for label, _, _ in variants}
    for _ in range(args.frames):
        for label, pred, threads in variants:
            torch.set_num_threads(threads)
            t = time.perf_counter()
            pred(img)
            times[label].append(time.perf_counter() - t)
    for label, _, _ in variants:
        t = statistics.median(times[label])
        print(f"{label} {t * 1e3:9.1f} {1 / t:6.1f}")
    torch.set_num_threads(args.threads)

    if default is None:
        return
    model, pred = default
    print(f"\nstage breakdown, {names[0]}, 320x240 channels_last fp32 (median ms):")
    with torch.no_grad():
        x = pred.preprocess([img])
        feats = model.encode(x, levels=model.decoder.used)
        raw = model.decode(feats)
        dense = model.dense_features(x)
        score = model.score(dense)
        stages = {
            "resize + normalise": lambda: pred.preprocess([img]),
            "encoder (the scales the decoder reads)": lambda: model.encode(
                x, levels=model.decoder.used
            ),
            "decoder": lambda: model.decode(feats),
            "upsample to input + L2-normalise": lambda: F.normalize(
                F.interpolate(raw, size=(240, 320), mode="bilinear", align_corners=False), dim=1
            ),
            "score": lambda: model.score(dense),
            "upsample score to image + numpy": lambda: pred._to_image_size(score, [(480, 640)]),
        }
        for name, fn in stages.items():
            print(f"  {name:<36}{median_time(fn, args.frames) * 1e3:8.1f}")


if __name__ == "__main__":
    main()
