"""A training epoch from the feature cache against one that recomputes the frozen encoder
(issue 5 target: the cached epoch >= 5x faster), measured side by side in one run.

Both loops do exactly the same decoder work (forward, loss on the label samples, backward,
Adam step); they differ only in where the encoder features come from.

    .venv/bin/python benchmarks/train_cache_speed.py [--frames 24] [--rounds 2]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import torch

from vstrong.models.model import TraversabilityModel
from vstrong.models.preprocess import prepare_images
from vstrong.sim import SimConfig, synthesize
from vstrong.training import TrainConfig
from vstrong.training.data import prepare_log
from vstrong.training.distributed import DistContext
from vstrong.training.features import feature_key
from vstrong.training.trainer import frame_loss


def epoch(
    model: TraversabilityModel,
    samples: list,
    opt: torch.optim.Optimizer,
    cfg: TrainConfig,
    from_cache: bool,
) -> float:
    mc, w, h = cfg.model, cfg.model.input_width, cfg.model.input_height
    t0 = time.perf_counter()
    for start in range(0, len(samples), cfg.optim.batch_size):
        batch = samples[start : start + cfg.optim.batch_size]
        if from_cache:
            feats = [
                torch.stack(x) for x in zip(*(s.cache.load(s.position) for s in batch), strict=True)
            ]
        else:
            images = [s.cache.log.load_image(s.position) for s in batch]
            x = prepare_images(images, (w, h), model.encoder.meta.mean, model.encoder.meta.std)
            feats = model.encode(x)
        dense = model.decode(feats)
        loss = torch.stack(
            [
                frame_loss(dense[j : j + 1], s, w, h, cfg.loss.tau, cfg.loss.mask_weight)[0]
                for j, s in enumerate(batch)
            ]
        ).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    del mc
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=24)
    ap.add_argument("--rounds", type=int, default=2)
    args = ap.parse_args()
    cfg = TrainConfig()
    with tempfile.TemporaryDirectory() as tmp:
        log_dir = Path(tmp) / "log"
        synthesize(
            SimConfig(biome="forest-trail", frames=args.frames, seed=0), log_dir, progress=False
        )
        from vstrong.logs import Log

        log = Log.open(log_dir)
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
            progress=False,
        )
        samples = prepared.samples
        opt = torch.optim.Adam(model.decoder.parameters(), lr=cfg.optim.lr)
        cached, recomputed = [], []
        for _ in range(args.rounds):  # interleaved, so machine load hits both alike
            cached.append(epoch(model, samples, opt, cfg, from_cache=True))
            recomputed.append(epoch(model, samples, opt, cfg, from_cache=False))
    n = len(samples)
    c, r = min(cached), min(recomputed)
    print(
        f"frames per epoch: {n} at {mc.input_width}x{mc.input_height}, "
        f"batch {cfg.optim.batch_size}, "
        f"threads {torch.get_num_threads()}"
    )
    print(f"epoch from feature cache : {c:7.2f} s  ({1000 * c / n:6.1f} ms/frame)")
    print(f"epoch recomputing encoder: {r:7.2f} s  ({1000 * r / n:6.1f} ms/frame)")
    print(f"speed-up: {r / c:.1f}x (target >= 5x)")


if __name__ == "__main__":
    main()
