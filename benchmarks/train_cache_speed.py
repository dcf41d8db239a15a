"""A training epoch from the feature cache against one that recomputes the frozen encoder
(target: the cached epoch >= 5x faster, so that ablations and seeds are cheap),
measured side by side in one run.

Both loops run the trainer's own decoder step (forward, loss on the label samples, backward,
Adam step); they differ only in where the encoder features come from: the cache files, or
the images decoded and run through the encoder the way the cache computes them (only the
scales the decoder reads, as a trainer without a cache would).

    .venv/bin/python benchmarks/train_cache_speed.py [--frames 24] [--rounds 2] [--vit-frames 8]
        [--backends torch,openvino]

Two encoders: the default EfficientNet-Lite1 (the decoder step beside it has two 3x3
convolutions at stride 8 and the specified loss, 256 + 512 positives against 1024
negatives each), and a ViT of
dinov2-small's size (the paper's encoders are ViTs, SAM ViT-B/H being far larger still).

Each backend of ``--backends`` (``TrainConfig.backend``; default torch and, when installed,
openvino) fills its own empty feature cache of the frames (the cache build of a first
run: ``FeatureCache.ensure`` with a ``FeatureEncoder``, the graph compiled beforehand and
its compile time reported apart) and runs the recomputing epoch; the backends take turns
within each round (round-robin), so machine load hits them alike, and the best round is
reported. The largest difference between the backends' cached features is printed too.
"""

from __future__ import annotations

import argparse
import dataclasses
import tempfile
import time
from pathlib import Path

import torch

from vstrong.logs import Log
from vstrong.models.backends import CompiledEncoder, compile_encoder
from vstrong.models.model import TraversabilityModel
from vstrong.sim import SimConfig, synthesize
from vstrong.training import TrainConfig
from vstrong.training.data import prepare_log
from vstrong.training.distributed import DistContext
from vstrong.training.features import FeatureCache, FeatureEncoder, encode_images, feature_key
from vstrong.training.trainer import decoder_step
from vstrong.utils.optional import package_version, require


def epoch(
    model: TraversabilityModel,
    samples: list,
    opt: torch.optim.Optimizer,
    cfg: TrainConfig,
    from_cache: bool,
    compiled: CompiledEncoder | None = None,
) -> float:
    """Seconds of one epoch over ``samples``: features from the cache, or recomputed by
    the encoder (``compiled``: by that compiled graph)."""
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
            feats = encode_images(
                model.encoder, images, (w, h), levels=model.decoder.used, compiled=compiled
            )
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


@dataclasses.dataclass
class BackendTimes:
    """One backend's figures (seconds; the best round)."""

    build: float
    """Filling an empty feature cache of the frames (every level, stored as float16)."""
    recomputed: float
    """One epoch recomputing the decoder's levels of the encoder."""
    compile_build: float
    """Converting / loading and compiling the graph of every level (0 for torch)."""
    from_compiled_cache: bool


def measure(
    log: Log, cfg: TrainConfig, rounds: int, backends: list[str], tmp: Path
) -> tuple[int, float, dict[str, BackendTimes], float]:
    """(frames, cached-epoch seconds, per-backend times, largest feature difference between
    the backends' caches), best of ``rounds``; backends take turns within each round."""
    model = TraversabilityModel(cfg.model)
    mc = cfg.model
    size = (mc.input_width, mc.input_height)
    key = feature_key(mc.encoder, mc.encoder_weights, *size)
    prepared = prepare_log(
        log,
        cfg.labels,
        key,
        mc.input_width,
        mc.input_height,
        FeatureEncoder(model.encoder, size, "torch"),
        "cpu",
        None,
        DistContext(),
        max_frames=cfg.max_frames,
        progress=False,
    )
    samples = prepared.samples
    positions = [s.position for s in samples]
    compiled_dir = tmp / "compiled"
    runners = {b: FeatureEncoder(model.encoder, size, b, cache_dir=compiled_dir) for b in backends}
    # the epoch's graphs: the decoder's levels only, as a cache-less trainer would run
    epoch_graphs: dict[str, CompiledEncoder | None] = {"torch": None}
    compile_s: dict[str, tuple[float, bool]] = {"torch": (0.0, False)}
    for b, r in runners.items():
        if b == "torch":
            continue
        r([log.load_image(positions[0])])  # compiles every level, outside the timing
        assert r.compiled is not None
        compile_s[b] = (r.compiled.compile_seconds, r.compiled.from_cache)
        epoch_graphs[b] = compile_encoder(
            model.encoder, size, b, levels=model.decoder.used, cache_dir=compiled_dir
        )
    opt = torch.optim.Adam(model.decoder.parameters(), lr=cfg.optim.lr)
    cached: list[float] = []
    build: dict[str, list[float]] = {b: [] for b in backends}
    recomputed: dict[str, list[float]] = {b: [] for b in backends}
    caches: dict[str, FeatureCache] = {}
    for i in range(rounds):  # interleaved, so machine load hits every column alike
        cached.append(epoch(model, samples, opt, cfg, from_cache=True))
        for b in backends:
            cache = FeatureCache(log, key, tmp / f"build-{b}-{i}", backend=b)
            t0 = time.perf_counter()
            cache.ensure(runners[b], positions, *size, progress=False)
            build[b].append(time.perf_counter() - t0)
            caches[b] = cache
            recomputed[b].append(
                epoch(model, samples, opt, cfg, from_cache=False, compiled=epoch_graphs[b])
            )
    diff = 0.0
    first = caches[backends[0]]
    for b in backends[1:]:
        for p in positions:
            for fa, fb in zip(first.load(p), caches[b].load(p), strict=True):
                diff = max(diff, float((fa - fb).abs().max()))
    times = {b: BackendTimes(min(build[b]), min(recomputed[b]), *compile_s[b]) for b in backends}
    return len(samples), min(cached), times, diff


def report(
    name: str, n: int, c: float, times: dict[str, BackendTimes], diff: float, note: str = ""
) -> None:
    print(f"{name}: {n} frames{note}")
    print(f"  epoch from feature cache: {c:7.2f} s  ({1000 * c / n:6.1f} ms/frame)")
    print(
        "  | backend | cache build s (ms/frame) | epoch recomputing s (ms/frame) "
        "| speed-up of the cache (target >= 5x) | compile s |"
    )
    print("  | --- | ---: | ---: | ---: | ---: |")
    for b, t in times.items():
        comp = (
            "-"
            if b == "torch"
            else f"{t.compile_build:.2f}"
            + (" (cached graph)" if t.from_compiled_cache else " (converted)")
        )
        print(
            f"  | {b} | {t.build:6.2f} ({1000 * t.build / n:6.1f}) | {t.recomputed:6.2f} "
            f"({1000 * t.recomputed / n:6.1f}) | {t.recomputed / c:4.1f}x | {comp} |"
        )
    if len(times) > 1:
        base = next(iter(times.values())).build
        for b, t in list(times.items())[1:]:
            print(f"  cache build {next(iter(times))} / {b}: {base / t.build:.2f}x")
        print(f"  largest difference of the cached (float16) features: {diff:.3g}")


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
    ap.add_argument(
        "--backends",
        default="torch,openvino" if package_version("openvino") else "torch",
        help="comma-separated encoder backends to fill the cache with, side by side",
    )
    args = ap.parse_args()
    backends = [b.strip() for b in args.backends.split(",") if b.strip()]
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
        n, c, t, d = measure(log, cfg, args.rounds, backends, Path(tmp))
        report(f"{mc.encoder} (the default encoder)", n, c, t, d)
        if args.vit_frames > 0:
            vit = dataclasses.replace(cfg, max_frames=args.vit_frames)
            vit.model = dataclasses.replace(
                mc,
                encoder="dinov2-small",
                encoder_weights=str(random_vit(Path(tmp) / "dinov2-small")),
            )
            n, c, t, d = measure(log, vit, args.rounds, backends, Path(tmp))
            report("dinov2-small (ViT-S/14, random weights: same cost as the real one)", n, c, t, d)


if __name__ == "__main__":
    main()
