"""Fit a trained model's feature memory (``vstrong.models.uncertainty``) from its logs.

The memory is built from training frames spread over every log, read from the feature
cache (the encoder has already run on them, so this costs no encoder pass); its distance
scale comes from the frames training held back for calibration, which the memory never
saw. A log that held back no frame lends part of its training frames' cells instead (the
cells the k-center search did not pick from).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from vstrong.models import TraversabilityModel
from vstrong.models.uncertainty import FeatureMemory, UncertaintyConfig, fit_memory
from vstrong.training.data import PreparedLog, evenly_spaced
from vstrong.utils.progress import progress as progress_bar


def memory_frames(
    prepared: Sequence[PreparedLog], frames: int
) -> tuple[list[tuple[PreparedLog, int]], list[tuple[PreparedLog, int]]]:
    """``(training, reference)`` ``(log, position)`` pairs: at most ``frames`` training
    frames in all, shared over the logs by their size and evenly spaced in each, and
    every held-back frame (at most ``frames`` too)."""
    total = sum(len(p.samples) for p in prepared) or 1
    train: list[tuple[PreparedLog, int]] = []
    ref: list[tuple[PreparedLog, int]] = []
    for p in prepared:
        share = max(1, round(frames * len(p.samples) / total))
        train += [(p, i) for i in evenly_spaced([s.position for s in p.samples], share)]
        ref += [(p, i) for i in p.held_out]
    ref = [ref[i] for i in evenly_spaced(list(range(len(ref))), frames)]
    return train, ref


def classes_seen(frames: Sequence[tuple[PreparedLog, int]]) -> list[str] | None:
    """Names of the ontology classes in the label images of ``frames`` (what the memory
    has seen; evaluation calls the others novel); None when a log has no labels."""
    names: set[str] = set()
    for p, i in frames:
        label = p.log.load_label(i) if p.log.has_labels else None
        if label is None:
            return None
        onto = p.log.meta.ontology
        known = {c.id: c.name for c in onto.classes}
        names |= {known[int(k)] for k in np.unique(label) if int(k) in known}
    return sorted(names)


def fit_model_memory(
    model: TraversabilityModel,
    prepared: Sequence[PreparedLog],
    config: UncertaintyConfig,
    progress: bool = True,
    seed: int = 0,
) -> FeatureMemory:
    """Build ``model``'s feature memory from its prepared logs' cached features.

    Raises:
        UncertaintyError: no training frame.
    """
    train, ref = memory_frames(prepared, config.frames)
    w, h = model.input_size
    device = str(model.z.device)
    for p in prepared:
        cache = p.samples[0].cache if p.samples else None
        if cache is not None:
            wanted = [i for q, i in train + ref if q is p]
            cache.ensure(model.encoder, wanted, w, h, device, progress=False)
    levels = model.decoder.used
    bar = progress_bar(
        total=len(train) + len(ref), desc="uncertainty", unit="frame", enabled=progress
    )

    def load(pairs: list[tuple[PreparedLog, int]]) -> list[list[torch.Tensor]]:
        out = []
        for p, i in pairs:
            cache = p.samples[0].cache
            assert cache is not None
            out.append([f.float() for f in cache.load(i)[:levels]])
            bar.update(1)
        return out

    try:
        train_feats, ref_feats = load(train), load(ref)
    finally:
        bar.close()
    info: dict[str, object] = {
        "train_frames": len(train_feats),
        "reference": "held-out frames" if ref_feats else "training cells not in the memory",
    }
    seen = classes_seen(train)
    if seen is not None:
        info["classes_seen"] = seen
    memory = fit_memory(train_feats, ref_feats, config, levels, seed=seed, info=info)
    return memory.to(model.z.device)
