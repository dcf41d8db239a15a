"""What the baselines train from: the V-STRONG samples (same label cache, same feature
cache) plus, where a method needs them, the frames' images and trajectory masks at the
model input size."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import torch
from torch import Tensor

from vstrong.baselines.config import BaselineConfig
from vstrong.labels import ensure_labels
from vstrong.logs import Log, open_cameras
from vstrong.models.encoders import Encoder
from vstrong.models.preprocess import resize_images
from vstrong.training.data import PreparedLog, Sample, prepare_log
from vstrong.training.distributed import DistContext
from vstrong.training.features import feature_key


@dataclass
class BaselineData:
    """Labelled frames of all logs, in one list.

    Attributes:
        samples: per frame, the points and feature cache entry (as V-STRONG trains on).
        images: per frame ``(3, H, W)`` uint8 image at the model input size (only when
            requested).
        masks: per frame ``(H, W)`` bool trajectory mask at the model input size (only
            when requested).
        skipped: frames without labels, by reason.
    """

    samples: list[Sample]
    images: list[Tensor] = field(default_factory=list)
    masks: list[Tensor] = field(default_factory=list)
    skipped: dict[str, int] = field(default_factory=dict)
    logs: list[Log] = field(default_factory=list)
    prepared: list[PreparedLog] = field(default_factory=list)
    """Per log, what was prepared (its samples; recorded in a resumable state)."""


def load_baseline_data(
    logs: Sequence[str | Path | Log],
    config: BaselineConfig,
    encoder: Encoder,
    with_images: bool,
    with_masks: bool,
    progress: bool = True,
) -> BaselineData:
    """Labels (cached), encoder features (cached) and optionally images / masks.

    Args:
        config: the run's config (labels, model input size, caches, max_frames).
        encoder: the frozen encoder whose features are cached.
    """
    opened = open_cameras(logs)  # a rig trains on every camera
    if not opened:
        raise ValueError("training needs at least one log")
    mc = config.model
    w, h = mc.input_width, mc.input_height
    key = feature_key(mc.encoder, mc.encoder_weights, w, h)
    ctx = DistContext()
    prepared: list[PreparedLog] = [
        prepare_log(
            log,
            config.labels,
            key,
            w,
            h,
            encoder,
            config.device,
            config.cache_dir,
            ctx,
            max_frames=config.max_frames,
            progress=progress,
            holdout_every=config.calibration.holdout_every if config.calibration.enabled else 0,
            holdout_block=config.calibration.holdout_block,
        )
        for log in opened
    ]
    data = BaselineData(
        samples=[s for p in prepared for s in p.samples], logs=opened, prepared=prepared
    )
    for p in prepared:
        for k, v in p.skipped.items():
            data.skipped[k] = data.skipped.get(k, 0) + v
    if not data.samples:
        raise ValueError(
            f"no labelled frames to train on (skipped: {data.skipped or 'none'}); "
            "check the logs' poses and depth with `vstrong labels`"
        )
    if with_masks:
        for p in prepared:
            positions = [s.position for s in p.samples]
            labelset = ensure_labels(
                p.log, config.labels, cache_dir=config.cache_dir, progress=False, indices=positions
            )
            for pos in positions:
                m = labelset.labels[pos].traj_mask.astype(np.uint8)
                # nearest: a mask stays a mask; the ego vehicle is already removed from it
                m = cv2.resize(m, (w, h), interpolation=cv2.INTER_NEAREST)
                data.masks.append(torch.from_numpy(m.astype(bool)))
    if with_images:
        for s in data.samples:
            img = resize_images([s.cache.log.load_image(s.position)], (w, h))[0]
            data.images.append(torch.from_numpy(np.ascontiguousarray(img)).permute(2, 0, 1))
    return data


def stack_features(samples: Sequence[Sample], device: str) -> list[Tensor]:
    """Cached encoder features of a batch of frames: one ``(B, C_i, h_i, w_i)`` per scale."""
    return [
        torch.stack(level).to(device)
        for level in zip(*(s.cache.load(s.position) for s in samples), strict=True)
    ]
