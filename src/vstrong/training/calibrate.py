"""Fitting the score -> cost calibration from what the drive itself says, no human labels.

After training, the model scores frames it was not trained on (every
``holdout_every``-th labelled frame is held back from training for this; a one-frame log
can only be fitted on its training frame, which the summary says). On each such frame the
drive vouches for two kinds of pixels:

- **traversable**: the trajectory footprint (the vehicle drove there), the accepted mask
  proposal grown from it, and ground the depth shows within ``ground_tol`` of the local
  ground surface (:mod:`vstrong.labels.geometric`);
- **not traversable**: what the depth shows standing at least ``obstacle_height`` above
  that surface (trunks, bushes, rocks, people, walls). Geometry wins where it disagrees
  with a mask: a proposal that climbed a bush is the proposal's mistake.

Pixels of both kinds are taken at their natural frequency in the image (a uniform sample
of each frame), so the fitted probability is that of a pixel of this drive's images, the
population a costmap is made of. The isotonic fit itself is
:func:`vstrong.models.calibration.fit_calibration`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import torch
import torch.nn.functional as F  # noqa: N812 - the usual torch idiom
from numpy.typing import NDArray
from torch import nn

from vstrong.labels.errors import LabelError
from vstrong.labels.geometric import (
    GROUND,
    OBSTACLE,
    GeometricTruthConfig,
    frame_geometric_truth,
)
from vstrong.logs import Log
from vstrong.models.calibration import LEGACY, Calibration, fit_calibration
from vstrong.models.model import TraversabilityModel
from vstrong.models.preprocess import prepare_images
from vstrong.training.data import PreparedLog, evenly_spaced
from vstrong.training.distributed import DistContext
from vstrong.training.features import FeatureCache
from vstrong.utils.errors import ConfigError
from vstrong.utils.progress import progress as progress_bar


@dataclass
class CalibrationConfig:
    """How the score -> cost calibration is fitted after training (see the module)."""

    enabled: bool = True
    """Fit a calibration; False keeps the uncalibrated ``(1 - score) / 2``."""
    holdout_every: int = 10
    """Every this-many-th labelled frame of a log is held back from training and used for
    the fit (10: a tenth of the drive); 0 fits on the training frames. A log with one
    labelled frame is always fitted on it (``held_out: false`` in the summary)."""
    holdout_block: int = 1
    """Consecutive frames per held-back block (1: single frames). Longer blocks hold back
    stretches of the drive whose neighbours were not trained on either."""
    max_frames: int = 40
    """At most this many held-back frames per log, evenly spaced."""
    pixels_per_frame: int = 4000
    """Labelled pixels sampled uniformly per frame (both kinds at their image frequency)."""
    min_pixels: int = 200
    """Fewer traversable or fewer not-traversable pixels than this over all frames: no
    fit (the summary says why) and the model keeps ``(1 - score) / 2``."""
    bins: int = 200
    """Equal-count score bins of the isotonic fit."""
    geometry: GeometricTruthConfig = field(default_factory=GeometricTruthConfig)
    """Ground / obstacle from depth (``vstrong.labels.geometric``)."""

    def validate(self) -> None:
        """Raise :class:`ConfigError` naming the flag of a bad value."""
        for name, low in (
            ("holdout_every", 0),
            ("holdout_block", 1),
            ("max_frames", 1),
            ("pixels_per_frame", 1),
            ("min_pixels", 1),
            ("bins", 2),
        ):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < low:
                flag = "--config.calibration." + name.replace("_", "-")
                raise ConfigError(f"{flag}: must be an integer >= {low}, got {v!r}")
        self.geometry.validate("--config.calibration.geometry")


def split_holdout(
    positions: Sequence[int], every: int, block: int = 1
) -> tuple[list[int], list[int]]:
    """``(train, held_out)``: of every ``every * block`` consecutive positions, the
    ``block`` in the middle are held out (``block`` 1: every ``every``-th position, from
    the middle of the first group, so a short log does not hold back its first frame);
    nothing when ``every`` is 0 or fewer than two positions."""
    items = list(positions)
    if every <= 0 or len(items) < 2:
        return items, []
    block = max(int(block), 1)
    start = min((every // 2) * block, len(items) - 1)
    held = {p for i, p in enumerate(items) if i >= start and (i - start) % (every * block) < block}
    if len(held) == len(items):
        held = {items[-1]}
    return [p for p in items if p not in held], [p for p in items if p in held]


TRAVERSABLE_PIXEL, NOT_TRAVERSABLE_PIXEL, UNLABELLED_PIXEL = 0, 1, 255
"""Values of a calibration target image (:func:`calibration_targets`)."""


def calibration_targets(
    truth: NDArray[np.uint8],
    vouched: NDArray[np.bool_] | None,
    allowed: NDArray[np.bool_] | None = None,
) -> NDArray[np.uint8]:
    """What the drive says of each pixel, for the fit.

    Args:
        truth: (H, W) geometric label (``GROUND`` / ``OBSTACLE`` / ``IGNORED``).
        vouched: (H, W) pixels the drive vouches for as traversable (footprint, accepted
            mask), or None.
        allowed: (H, W) pixels that may be used (not the ego vehicle), or None for all.

    Returns:
        (H, W) uint8: ``TRAVERSABLE_PIXEL`` (ground or vouched, not an obstacle),
        ``NOT_TRAVERSABLE_PIXEL`` (an obstacle: geometry wins over a mask that climbed
        it) or ``UNLABELLED_PIXEL``.
    """
    out = np.full(truth.shape, UNLABELLED_PIXEL, np.uint8)
    trav = truth == GROUND
    if vouched is not None:
        trav = trav | np.asarray(vouched, dtype=bool)
    out[trav] = TRAVERSABLE_PIXEL
    out[truth == OBSTACLE] = NOT_TRAVERSABLE_PIXEL
    if allowed is not None:
        out[~np.asarray(allowed, dtype=bool)] = UNLABELLED_PIXEL
    return out


def frame_pixels(
    scores: NDArray[np.floating], targets: NDArray[np.uint8], n: int, rng: np.random.Generator
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """One frame's labelled pixels, a uniform sample of at most ``n``.

    Args:
        scores: (H, W) the model's score.
        targets: (H, W) :func:`calibration_targets` of the frame (same size).

    Returns:
        ``(score, not_traversable)``, each (M,), M <= n.
    """
    keep = (targets != UNLABELLED_PIXEL) & np.isfinite(scores)
    idx = np.flatnonzero(keep)
    if len(idx) > n:
        idx = np.sort(rng.choice(idx, size=n, replace=False))
    y = targets.ravel()[idx] == NOT_TRAVERSABLE_PIXEL
    return scores.ravel()[idx].astype(np.float64), y.astype(np.float64)


def fit_pixels(
    scores: Sequence[NDArray[np.float64]],
    labels: Sequence[NDArray[np.float64]],
    config: CalibrationConfig,
    info: dict[str, object],
) -> Calibration:
    """The calibration of pooled frame pixels (:func:`frame_pixels` of each frame), or
    the old mapping marked ``legacy`` with ``info["reason"]`` when one kind of pixel is
    short of ``config.min_pixels``."""
    s = np.concatenate(scores) if scores else np.zeros(0)
    y = np.concatenate(labels) if labels else np.zeros(0)
    neg, pos = int(y.sum()), int(len(y) - y.sum())
    info = {
        **info,
        "pixels": len(y),
        "traversable_pixels": pos,
        "not_traversable_pixels": neg,
    }
    if pos < config.min_pixels or neg < config.min_pixels:
        kind = "not-traversable" if neg < config.min_pixels else "traversable"
        info["reason"] = (
            f"too few {kind} pixels to fit on ({min(pos, neg)} < {config.min_pixels}; "
            "negatives need depth showing obstacles in the calibration frames)"
        )
        return Calibration(LEGACY.scores, LEGACY.costs, 0.0, "legacy", info)
    cal = fit_calibration(s, y, bins=config.bins)
    info["fit_ece"] = round(float(_ece(cal.cost(s), y)), 4)
    info["legacy_ece"] = round(float(_ece(LEGACY.cost(s), y)), 4)
    return Calibration(cal.scores, cal.costs, cal.slope, cal.source, info)


@dataclass
class CalibrationFrames:
    """Which frames of one log the calibration is fitted on."""

    log: Log
    positions: list[int]
    held_out: bool
    """The frames were not trained on."""
    prepared: PreparedLog | None = None
    cache: FeatureCache | None = None
    """The log's feature cache (V-STRONG models are scored from it: the encoder runs once
    per frame, and a rerun not at all)."""


def calibration_frames(prepared: PreparedLog, max_frames: int) -> CalibrationFrames:
    """The held-back frames of a prepared log (at most ``max_frames``, evenly spaced), or
    its training frames when it held none back."""
    cache = prepared.samples[0].cache if prepared.samples else None
    if prepared.held_out:
        positions = evenly_spaced(prepared.held_out, max_frames)
        return CalibrationFrames(prepared.log, positions, True, prepared, cache)
    trained = [s.position for s in prepared.samples]
    return CalibrationFrames(
        prepared.log, evenly_spaced(trained, max_frames), False, prepared, cache
    )


def _scores(
    model: nn.Module, log: Log, position: int, cache: FeatureCache | None
) -> NDArray[np.float32]:
    """(H, W) score of one frame at the image size, as the Predictor computes it (same
    resize and normalisation, bilinear upsampling of the model-size score); a V-STRONG
    model reads the frame's cached encoder features instead of running the encoder."""
    cam = log.meta.camera
    size = (cam.height, cam.width)
    with torch.no_grad():
        if isinstance(model, TraversabilityModel) and cache is not None:
            device = model.z.device
            feats = [f[None].to(device) for f in cache.load(position)]
            w, h = model.input_size
            s = model.score_raw(model.decode(feats), (h, w)).float()
        else:
            meta = model.encoder.meta  # type: ignore[union-attr]
            image = log.load_image(position)
            x = prepare_images([image], model.input_size, meta.mean, meta.std)  # type: ignore[union-attr]
            s = model(x).float()
        s = F.interpolate(s[:, None], size=size, mode="bilinear", align_corners=False)
    return s[0, 0].clamp(-1.0, 1.0).cpu().numpy()


def fit_model_calibration(
    model: nn.Module,
    sources: Sequence[CalibrationFrames],
    config: CalibrationConfig,
    progress: bool = True,
    seed: int = 0,
    ctx: DistContext | None = None,
) -> Calibration:
    """Score the given frames with ``model`` and fit its calibration.

    Returns :data:`~vstrong.models.calibration.LEGACY` with ``info.reason`` when there is
    too little of one kind of pixel (no depth in the log, a drive with no obstacle in
    view); the caller stores and reports it either way.
    """
    rng = np.random.default_rng(seed)
    all_s: list[NDArray[np.float64]] = []
    all_y: list[NDArray[np.float64]] = []
    total = sum(len(src.positions) for src in sources)
    bar = progress_bar(total=total, desc="calibrate", unit="frame", enabled=progress)
    was_training = model.training
    model.eval()
    if isinstance(model, TraversabilityModel):
        w, h = model.input_size
        for src in sources:
            if src.cache is not None:
                src.cache.ensure(
                    model.encoder, src.positions, w, h, str(model.z.device), ctx=ctx, progress=False
                )
    try:
        for src in sources:
            labelset = None if src.prepared is None else src.prepared.labelset
            for p in src.positions:
                bar.update(1)
                try:
                    truth = frame_geometric_truth(src.log, p, config.geometry)
                except LabelError:
                    # No pose at the frame (a gap) or depth of the wrong size: the frame
                    # vouches for nothing; the count says how many frames were used.
                    continue
                fl = None if labelset is None else labelset.labels.get(p)
                vouched = None
                if fl is not None:
                    vouched = np.asarray(fl.traj_mask, dtype=bool)
                    if fl.mask is not None:
                        vouched = vouched | np.asarray(fl.mask, dtype=bool)
                targets = calibration_targets(truth.label, vouched, ~src.log.ego_mask)
                if not np.any(targets != UNLABELLED_PIXEL):
                    continue
                scores = _scores(model, src.log, p, src.cache)
                s, y = frame_pixels(scores, targets, config.pixels_per_frame, rng)
                all_s.append(s)
                all_y.append(y)
    finally:
        bar.close()
        model.train(was_training)
    info: dict[str, object] = {
        "frames": len(all_s),
        "held_out": all(src.held_out for src in sources) if sources else False,
    }
    return fit_pixels(all_s, all_y, config, info)


def _ece(cost: NDArray[np.floating], y: NDArray[np.floating], bins: int = 10) -> float:
    """Expected calibration error of ``cost`` against ``y`` (10 equal-width bins)."""
    b = np.minimum((np.asarray(cost) * bins).astype(int), bins - 1)
    err = 0.0
    for k in range(bins):
        m = b == k
        if m.any():
            err += m.sum() * abs(float(cost[m].mean()) - float(y[m].mean()))
    return err / max(len(y), 1)
