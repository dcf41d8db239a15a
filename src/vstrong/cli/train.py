"""``vstrong train`` and ``vstrong adapt``."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Annotated, Literal

import tyro

from vstrong.training import TrainConfig
from vstrong.training import adapt as adapt_run
from vstrong.training import train as train_run


def train(
    log: Annotated[list[Path], tyro.conf.arg(help="log folder(s) to train on, together")],
    out: Path,
    method: Literal["vstrong", "schmid", "seo"] = "vstrong",
    encoder: str | None = None,
    mask_weight: float | None = None,
    epochs: int | None = None,
    lr: float | None = None,
    batch_size: int | None = None,
    proposer: str | None = None,
    device: str | None = None,
    cache_dir: Path | None = None,
    max_frames: int | None = None,
    seed: int | None = None,
    config: TrainConfig = TrainConfig(),  # noqa: B008 - tyro reads the default as flags
    no_resume: bool = False,
    quiet: bool = False,
) -> int:
    """Train a V-STRONG traversability model on driving logs.

    Labels (footprints, mask proposals, samples) and encoder features are computed on
    demand and cached in each log folder (or --cache-dir), then reused by later runs.
    The run folder gets model.safetensors + model.yaml, config.yaml, metrics.jsonl and a
    resumable state/; rerunning the same command after an interruption resumes it. For
    several GPUs or nodes launch with torchrun (see docs/training.md).

    Args:
        log: log folder(s) to train on, together.
        out: run folder to write.
        method: vstrong (the paper's method), or a baseline: schmid (reconstruction
            autoencoder, Schmid et al. 2022) or seo (PU learning with a normalising flow,
            Seo et al. 2023); see docs/baselines.md.
        encoder: frozen image encoder (vstrong info lists them); default efficientnet-lite0.
        mask_weight: w in (1-w) L(traj) + w L(mask); 0 = w/o mask, 1 = solely mask. Paper: 0.05.
        epochs: passes over the labelled frames (paper: 1).
        lr: Adam learning rate (paper: 1e-3).
        batch_size: frames per step over all processes (paper: 2).
        proposer: mask proposer: classical, sam or none.
        device: torch device (cpu, cuda, ...).
        cache_dir: where label / feature caches go (default: inside each log folder).
        max_frames: use at most this many labelled frames per log, evenly spaced.
        seed: seed of decoder initialisation and frame order.
        config: the full configuration; the flags above override it.
        no_resume: start over instead of continuing an interrupted run in --out: its
            state/ is deleted, but only if vstrong wrote it (baselines never resume).
        quiet: no progress bars.
    """
    cfg = _override(
        config,
        encoder=encoder,
        mask_weight=mask_weight,
        epochs=epochs,
        lr=lr,
        batch_size=batch_size,
        proposer=proposer,
        device=device,
        cache_dir=cache_dir,
        max_frames=max_frames,
        seed=seed,
    )
    # Starting over (deleting out/state, and only a state vstrong wrote) happens inside
    # the run, under the run folder's lock; baselines never resume and leave state/ alone.
    if method == "vstrong":
        result = train_run(cfg, log, out, resume=not no_resume, progress=not quiet)
    else:
        from vstrong.baselines import train_method

        result = train_method(method, cfg, log, out, progress=not quiet)
    print(
        f"trained {result.steps} steps on {result.frames} frames "
        f"(skipped {sum(result.skipped.values())}: {result.skipped or 'none'}) "
        f"in {result.seconds:.1f} s; final loss {result.final_loss:.4f}"
    )
    print(f"model: {out / 'model.safetensors'}")
    return 0


def adapt(
    checkpoint: Path,
    log: Path,
    out: Path,
    frames: int = 10,
    epochs: int = 2,
    lr: float | None = None,
    keep_z: bool = False,
    quiet: bool = False,
) -> int:
    """Few-shot adaptation: continue training a model on a few frames of a new log.

    The paper adapts with 10 frames for 2 epochs. Frames are evenly spaced over the log's
    labelled frames; z continues from the checkpoint.

    Args:
        checkpoint: run folder of the trained model.
        log: log folder of the new environment.
        out: run folder to write the adapted model to.
        frames: number of labelled frames to adapt on.
        epochs: passes over those frames.
        lr: learning rate (default: the checkpoint's).
        keep_z: continue the checkpoint's traversability vector instead of re-initialising
            it from the new log's first batch (the default).
        quiet: no progress bars.
    """
    result = adapt_run(
        checkpoint,
        log,
        out,
        frames=frames,
        epochs=epochs,
        lr=lr,
        progress=not quiet,
        reset_z=not keep_z,
    )
    print(
        f"adapted on {result.frames} frames, {result.steps} steps, "
        f"final loss {result.final_loss:.4f}; model: {out / 'model.safetensors'}"
    )
    return 0


def _override(config: TrainConfig, **kw: object) -> TrainConfig:
    cfg = dataclasses.replace(config)
    if kw.get("encoder") is not None:
        cfg.model = dataclasses.replace(cfg.model, encoder=str(kw["encoder"]))
    if kw.get("proposer") is not None:
        cfg.labels = dataclasses.replace(
            cfg.labels, proposer=dataclasses.replace(cfg.labels.proposer, name=str(kw["proposer"]))
        )
    for name in ("mask_weight",):
        if kw.get(name) is not None:
            cfg.loss = dataclasses.replace(cfg.loss, **{name: kw[name]})
    for name in ("epochs", "lr", "batch_size"):
        if kw.get(name) is not None:
            cfg.optim = dataclasses.replace(cfg.optim, **{name: kw[name]})
    for name in ("device", "cache_dir", "max_frames", "seed"):
        if kw.get(name) is not None:
            setattr(cfg, name, kw[name])
    return cfg
