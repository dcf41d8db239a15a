"""Training samples: per-frame label points (scaled to the model input) + cached features."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from vstrong.labels import LabelConfig, LabelSet, ensure_labels
from vstrong.logs import Log
from vstrong.models.encoders import Encoder
from vstrong.models.preprocess import scale_uv
from vstrong.training.distributed import DistContext
from vstrong.training.features import FeatureCache, FeatureEncoder


@dataclass
class Sample:
    """One labelled frame, as the trainer needs it (points only; masks are not kept)."""

    cache: FeatureCache
    position: int
    traj_pos: torch.Tensor
    """(N, 2) uv in model-input pixels."""
    traj_neg: torch.Tensor
    mask_pos: torch.Tensor
    """(K, 2), empty when the frame has no accepted mask."""
    mask_neg: torch.Tensor

    @property
    def has_mask(self) -> bool:
        return self.mask_pos.shape[0] >= 2 and self.mask_neg.shape[0] >= 1


def _points(uv: np.ndarray, from_size: tuple[int, int], to_size: tuple[int, int]) -> torch.Tensor:
    """(N, 2) label pixels of the log image -> float32 pixels of the model input."""
    t = torch.from_numpy(np.asarray(uv, dtype=np.float32).reshape(-1, 2))
    return scale_uv(t, from_size, to_size)


def evenly_spaced(items: list[int], n: int | None) -> list[int]:
    """At most n items spread evenly over the list (all when n is None or large)."""
    if n is None or n >= len(items):
        return list(items)
    if n <= 0:
        return []
    idx = np.round(np.linspace(0, len(items) - 1, n)).astype(int)
    return [items[i] for i in idx]


@dataclass
class PreparedLog:
    log: Log
    samples: list[Sample]
    skipped: dict[str, int]
    """Skipped frames by reason."""
    held_out: list[int] = field(default_factory=list)
    """Labelled frame positions not trained on: held back for the calibration fit (and,
    under ``max_frames``, the labelled frames it left out)."""
    labelset: LabelSet | None = None
    """The log's labels (cached), for the held-out frames' footprints and masks."""


def prepare_log(
    log: Log,
    labels: LabelConfig,
    feature_key: str,
    width: int,
    height: int,
    encoder: Encoder | FeatureEncoder,
    device: str,
    cache_dir: Path | None,
    ctx: DistContext,
    max_frames: int | None = None,
    frames: list[int] | None = None,
    progress: bool = True,
    holdout_every: int = 0,
    holdout_block: int = 1,
) -> PreparedLog:
    """Labels and features for one log, computed on demand (sharded over ranks) and cached.

    Args:
        encoder: fills the missing features: a :class:`FeatureEncoder` (its backend; one
            shared by several logs compiles once), or the torch encoder (backend
            ``auto``).
        frames: frame positions to consider (default: all); ``max_frames`` then picks
            evenly spaced ones among those that have labels.
        holdout_every: hold every this-many-th labelled frame back from training (before
            ``max_frames`` picks), for the calibration fit
            (:func:`vstrong.training.calibrate.split_holdout`); 0 holds none back.
    """
    from vstrong.training.calibrate import split_holdout

    positions = list(range(len(log))) if frames is None else list(frames)

    # Each rank labels its shard; then every rank reads the full, now cached, set.
    ensure_labels(
        log,
        labels,
        cache_dir=cache_dir,
        progress=progress and ctx.is_main,
        indices=ctx.shard(positions),
    )
    ctx.barrier()
    labelset = ensure_labels(log, labels, cache_dir=cache_dir, progress=False, indices=positions)
    labelled = [p for p in positions if labelset.labels.get(p) is not None]
    trainable, held = split_holdout(labelled, holdout_every, holdout_block)
    usable = evenly_spaced(trainable, max_frames)
    picked = set(usable)
    held_out = sorted([*held, *(p for p in trainable if p not in picked)])
    backend = encoder.backend if isinstance(encoder, FeatureEncoder) else "auto"
    cache = FeatureCache(log, feature_key, cache_dir, backend=backend)
    cache.ensure(
        encoder, usable, width, height, device=device, ctx=ctx, progress=progress and ctx.is_main
    )
    src, dst = log.meta.camera.size, (width, height)
    samples = []
    for p in usable:
        fl = labelset.labels[p]
        samples.append(
            Sample(
                cache=cache,
                position=p,
                traj_pos=_points(fl.traj_pos, src, dst),
                traj_neg=_points(fl.traj_neg, src, dst),
                mask_pos=_points(fl.mask_pos, src, dst),
                mask_neg=_points(fl.mask_neg, src, dst),
            )
        )
    skipped: dict[str, int] = {}
    for p in positions:
        reason = labelset.skipped.get(p)
        if reason is not None:
            key = getattr(reason, "reason", str(reason))
            skipped[key] = skipped.get(key, 0) + 1
    return PreparedLog(log, samples, skipped, held_out, labelset)
