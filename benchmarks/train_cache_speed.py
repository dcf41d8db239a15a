"""A training epoch from the feature cache against one that recomputes the frozen encoder
(target: the cached epoch >= 5x faster, so that ablations and seeds are cheap),
measured side by side in one run.

Both loops run the trainer's own decoder step (forward, loss on the label samples, backward,
Adam step); they differ only in where the encoder features come from: the cache files, or
the images decoded and run through the encoder the way the cache computes them (only the
scales the decoder reads, as a trainer without a cache would).

    .venv/bin/python benchmarks/train_cache_speed.py [--frames 24] [--rounds 2] [--vit-frames 8]

Two encoders: the default EfficientNet-Lite0 (0.6 GMAC per 320x240 frame, about as much
work as the decoder step itself: the step has two 3x3 convolutions at stride 8 and the
specified loss, 256 + 512 positives against 1024 negatives each), and a ViT of
dinov2-small's size (the paper's encoders are ViTs, SAM ViT-B/H being far larger still).
"""

from __future__ import annotations

import argparse
import dataclasses
import tempfile
import time
from pathlib import Path

import torch

from vstrong.logs import Log
from vstrong.models.model import TraversabilityModel
from vstrong.sim import SimConfig, synthesize
from vstrong.training import TrainConfig
from vstrong.training.data import prepare_log
from vstrong.training.distributed import DistContext
from vstrong.training.features import encode_images, feature_key
from vstrong.training.trainer import decoder_step
from vstrong.utils.optional import require


def epoch(
    model: TraversabilityModel,
    samples: list,
    opt: torch.optim.Optimizer,
    cfg: TrainConfig,
    from_cache: bool,
) -> float:
    w, h = cfg.model.input_width, cfg.model.input_height
    t0 = time.perf_counter()
    for start in range(0, len(samples), cfg.optim.batch_size):
        batch = samples[start : start + cfg.optim.batch_size]
        if from_cache:
            feats = [
                torch.stack(x) for x in zip(*(s.cache.load(s.position) for s in batch), strict=True)
            ]
        else:
            images = [s.cache.log.load_image(s.position) for s in batch]
            # without a cache a trainer would run only the scales its decoder reads
            feats = encode_images(model.encoder, images, (w, h), levels=model.decoder.used)
        decoder_step(model.decoder, opt, feats, batch, w, h, cfg.loss.tau, cfg.loss.mask_weight)
    return time.perf_counter() - t0


def random_vit(folder: Path) -> Path:
    """A DINOv2 with dinov2-small's architecture (22M parameters) and random weights: it
    costs what the real one costs, and nothing is downloaded."""
    transformers = require("transformers", "the ViT part of this benchmark")
    transformers.utils.logging.disable_progress_bar()
    cfg = transformers.Dinov2Config(
        hidden_size=384,
        num_hidden_layers=12,
        num_attention_heads=6,
        intermediate_size=1536,
        image_size=518,
        patch_size=14,
    )
    torch.manual_seed(0)
    transformers.Dinov2Model(cfg).save_pretrained(folder)
    return folder


def measure(log: Log, cfg: TrainConfig, rounds: int) -> tuple[int, float, float]:
    """(frames, cached seconds, recomputed seconds) of one epoch, best of ``rounds``."""
    model = TraversabilityModel(cfg.model)
    mc = cfg.model
    key = feature_key(mc.encoder, mc.encoder_weights, mc.input_width, mc.input_height)
    prepared = prepare_log(
        log,
        cfg.labels,
        key,
        mc.input_width,
        mc.input_height,
        model.encoder,
        "cpu",
        None,
        DistContext(),
        max_frames=cfg.max_frames,
        progress=False,
    )
    samples = prepared.samples
    opt = torch.optim.Adam(model.decoder.parameters(), lr=cfg.optim.lr)
    cached, recomputed = [], []
    for _ in range(rounds):  # interleaved, so machine load hits both alike
        cached.append(epoch(model, samples, opt, cfg, from_cache=True))
        recomputed.append(epoch(model, samples, opt, cfg, from_cache=False))
    return len(samples), min(cached), min(recomputed)


def report(name: str, n: int, c: float, r: float, note: str = "") -> None:
    print(f"{name}: {n} frames{note}")
    print(f"  epoch from feature cache : {c:7.2f} s  ({1000 * c / n:6.1f} ms/frame)")
    print(f"  epoch recomputing encoder: {r:7.2f} s  ({1000 * r / n:6.1f} ms/frame)")
    print(f"  speed-up: {r / c:.1f}x (target >= 5x)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=24)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument(
        "--vit-frames",
        type=int,
        default=8,
        help="frames for the ViT (dinov2-small-sized) run; 0 skips it",
    )
    args = ap.parse_args()
    cfg = TrainConfig()
    mc = cfg.model
    print(
        f"model input {mc.input_width}x{mc.input_height}, batch {cfg.optim.batch_size}, "
        f"threads {torch.get_num_threads()}"
    )
    with tempfile.TemporaryDirectory() as tmp:
        log_dir = Path(tmp) / "log"
        synthesize(
            SimConfig(biome="forest-trail", frames=max(args.frames, args.vit_frames), seed=0),
            log_dir,
            progress=False,
        )
        log = Log.open(log_dir)
        cfg.max_frames = args.frames
        n, c, r = measure(log, cfg, args.rounds)
        report(f"{mc.encoder} (the default encoder)", n, c, r)
        if args.vit_frames > 0:
            vit = dataclasses.replace(cfg, max_frames=args.vit_frames)
            vit.model = dataclasses.replace(
                mc,
                encoder="dinov2-small",
                encoder_weights=str(random_vit(Path(tmp) / "dinov2-small")),
            )
            n, c, r = measure(log, vit, args.rounds)
            report("dinov2-small (ViT-S/14, random weights: same cost as the real one)", n, c, r)


if __name__ == "__main__":
    main()
