"""Per-frame labels: the footprint, the mask proposal and the point samples together."""

from __future__ import annotations

import os
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from vstrong.labels.config import LabelConfig
from vstrong.labels.errors import HorizonError, LabelError, SkipFrame
from vstrong.labels.footprint import (
    BEHIND,
    OCCLUDED,
    OUTSIDE,
    VISIBLE,
    Footprint,
    footprint_labels,
    horizon_poses,
)
from vstrong.labels.ground import ground_context
from vstrong.labels.proposers import Proposer, bound_by_ground, select_mask
from vstrong.labels.sampling import frame_rng, sample_inside_outside, sample_pixels
from vstrong.logs import Log
from vstrong.logs.format import deterministic_npz
from vstrong.utils.atomic import atomic_write_bytes

BoolArray = NDArray[np.bool_]
Points = NDArray[np.float32]


def _no_points() -> Points:
    return np.zeros((0, 2), dtype=np.float32)


@dataclass
class FrameLabels:
    """Self-supervision labels of one frame.

    Sample coordinates are (u, v) pixel centres (column, row) as float32, ready for
    bilinear feature sampling. Mask samples are empty arrays when no mask was selected.
    """

    frame: int
    """Frame position in the log (0-based)."""
    timestamp: float
    traj_mask: BoolArray
    """(H, W) trajectory mask (filled footprint, ego vehicle removed)."""
    traj_pos: Points
    """(N, 2) positives inside the trajectory mask."""
    traj_neg: Points
    """(M, 2) negatives outside it."""
    mask: BoolArray | None = None
    """(H, W) selected mask proposal, or None (see ``mask_reason``)."""
    mask_pos: Points = field(default_factory=_no_points)
    """(N', 2) positives inside the selected mask."""
    mask_neg: Points = field(default_factory=_no_points)
    """(M', 2) negatives outside the selected mask and the trajectory mask."""
    mask_score: float = float("nan")
    """Confidence of the selected proposal (SAM: predicted IoU)."""
    mask_reason: str = ""
    """Why there is no mask ("" when there is one; "proposer_none", "no_proposal",
    "mask_too_small", "mask_area_out_of_range")."""
    trace_uv: NDArray[np.float32] = field(default_factory=lambda: np.zeros((2, 0, 2), np.float32))
    """(2, T, 2) projected left / right traces (NaN behind the camera)."""
    trace_state: NDArray[np.uint8] = field(default_factory=lambda: np.zeros((2, 0), np.uint8))
    """(2, T) per point: 0 visible, 1 behind camera, 2 outside image, 3 occluded. Points in
    state 0 or 3 are the traces before occlusion filtering, state 0 after."""

    @property
    def has_mask(self) -> bool:
        return self.mask is not None

    @property
    def counts(self) -> dict[str, int]:
        """Diagnostics: trace point states, mask areas, sample counts."""
        st = self.trace_state
        return {
            "trace_points": int(st.size),
            "visible": int((st == VISIBLE).sum()),
            "occluded": int((st == OCCLUDED).sum()),
            "behind": int((st == BEHIND).sum()),
            "outside": int((st == OUTSIDE).sum()),
            "traj_pixels": int(self.traj_mask.sum()),
            "mask_pixels": int(self.mask.sum()) if self.mask is not None else 0,
            "traj_pos": len(self.traj_pos),
            "traj_neg": len(self.traj_neg),
            "mask_pos": len(self.mask_pos),
            "mask_neg": len(self.mask_neg),
        }

    # -- persistence ------------------------------------------------------------
    def to_arrays(self) -> dict[str, np.ndarray]:
        h, w = self.traj_mask.shape
        return {
            "frame": np.asarray(self.frame, dtype=np.int64),
            "timestamp": np.asarray(self.timestamp, dtype=np.float64),
            "traj_mask": np.packbits(self.traj_mask.ravel()),
            "shape": np.asarray([h, w], dtype=np.int64),
            "has_mask": np.asarray(self.mask is not None),
            "mask": np.packbits(self.mask.ravel())
            if self.mask is not None
            else np.zeros(0, np.uint8),
            "traj_pos": self.traj_pos.astype(np.float32),
            "traj_neg": self.traj_neg.astype(np.float32),
            "mask_pos": self.mask_pos.astype(np.float32),
            "mask_neg": self.mask_neg.astype(np.float32),
            "mask_score": np.asarray(self.mask_score, dtype=np.float64),
            "mask_reason": np.asarray(self.mask_reason),
            "trace_uv": self.trace_uv.astype(np.float32),
            "trace_state": self.trace_state.astype(np.uint8),
        }

    def save(self, path: str | os.PathLike[str]) -> Path:
        """Write as NPZ atomically (masks bit-packed)."""
        return atomic_write_bytes(path, deterministic_npz(self.to_arrays()))

    @staticmethod
    def load(path: str | os.PathLike[str]) -> FrameLabels:
        """Read a file written by :meth:`save`; LabelError when it is not one."""
        path = Path(path)
        try:
            with np.load(path, allow_pickle=False) as z:
                a = {k: z[k] for k in z.files}
        except (OSError, ValueError, zipfile.BadZipFile) as e:
            raise LabelError(f"{path}: not a readable label file ({e})") from e
        try:
            h, w = (int(x) for x in a["shape"])
            unpack = lambda bits: np.unpackbits(bits, count=h * w).reshape(h, w).astype(bool)  # noqa: E731
            return FrameLabels(
                frame=int(a["frame"]),
                timestamp=float(a["timestamp"]),
                traj_mask=unpack(a["traj_mask"]),
                mask=unpack(a["mask"]) if bool(a["has_mask"]) else None,
                traj_pos=a["traj_pos"],
                traj_neg=a["traj_neg"],
                mask_pos=a["mask_pos"],
                mask_neg=a["mask_neg"],
                mask_score=float(a["mask_score"]),
                mask_reason=str(a["mask_reason"]),
                trace_uv=a["trace_uv"],
                trace_state=a["trace_state"],
            )
        except KeyError as e:
            raise LabelError(f"{path}: label file lacks array {e}") from e


def allowed_pixels(
    ego_mask: BoolArray, depth: NDArray[np.floating], exclude_unknown_depth: bool
) -> BoolArray:
    """(H, W) pixels where samples may fall: not the ego vehicle, and (by default) of
    known depth."""
    allowed = ~np.asarray(ego_mask, dtype=bool)
    if exclude_unknown_depth:
        d = np.asarray(depth)
        allowed &= np.isfinite(d) & (d > 0)
    return allowed


def has_depth(depth: NDArray[np.floating], min_fraction: float = 0.01) -> bool:
    """Whether a depth map knows enough pixels to say where the ground is (a log without
    depth stores an all-unknown map)."""
    d = np.asarray(depth)
    with np.errstate(invalid="ignore"):
        return bool(np.mean(np.isfinite(d) & (d > 0)) >= min_fraction)


def _frame_footprint(
    log: Log, i: int, config: LabelConfig
) -> tuple[NDArray[np.float64], NDArray[np.floating], Footprint]:
    """The horizon poses (M, 4, 4), the depth (H, W) and the footprint of frame ``i``."""
    rec = log.records[i]
    try:
        times, T = horizon_poses(log.pose_times, log.poses, rec.timestamp, config.footprint)
    except HorizonError as e:
        raise HorizonError(f"frame {i} (t={rec.timestamp:.6f}): {e}") from None
    if len(times) < 2:
        raise SkipFrame(
            "short_horizon",
            f"frame {i}: no pose sample follows the frame time "
            "(end of the log), so there is no trajectory to project",
        )
    depth = log.load_depth(i)
    try:
        fp = footprint_labels(
            T,
            log.meta.T_vehicle_camera,
            log.meta.camera,
            log.meta.vehicle.track_width,
            depth,
            log.ego_mask,
            config.footprint,
            horizon_times=times,
        )
    except LabelError as e:
        raise type(e)(f"frame {i}: {e}") from None
    return T, depth, fp


def _check_positives(i: int, fp: Footprint, allowed: BoolArray, min_pixels: int) -> None:
    """SkipFrame("few_positives") when the trajectory mask has fewer than ``min_pixels``
    usable pixels, saying where the trace points went."""
    usable = int((fp.traj_mask & allowed).sum())
    if usable < min_pixels:
        st = fp.traces.state
        raise SkipFrame(
            "few_positives",
            f"frame {i}: trajectory mask has {usable} usable pixels (< "
            f"min_positive_pixels={min_pixels}); of {st.size} trace points "
            f"{(st == VISIBLE).sum()} visible, {(st == BEHIND).sum()} behind the camera, "
            f"{(st == OUTSIDE).sum()} outside the image, {(st == OCCLUDED).sum()} occluded",
        )


def _propose(
    log: Log,
    i: int,
    config: LabelConfig,
    proposer: Proposer,
    labels: FrameLabels,
    T: NDArray[np.float64],
    depth: NDArray[np.floating],
    image_embeddings: Any,
) -> tuple[BoolArray, NDArray[np.floating]]:
    """(K, H, W) mask proposals prompted by the trajectory positives, bounded by the
    driven ground where the frame has depth, without the ego vehicle; and (K,) scores."""
    pc = config.proposer
    image = log.load_image(i)
    prompt = labels.traj_pos[: pc.num_prompt_points]
    ground = (
        ground_context(
            depth, log.meta.camera, log.meta.T_vehicle_camera, T, footprint=labels.traj_mask
        )
        if pc.ground_bounded and has_depth(depth)
        else None
    )
    if image_embeddings is not None:
        masks, scores = proposer.propose(
            image,
            prompt,
            prior=labels.traj_mask,
            ground=ground,  # type: ignore[call-arg]
            image_embeddings=image_embeddings,
        )
    else:
        masks, scores = proposer.propose(image, prompt, prior=labels.traj_mask, ground=ground)
    if ground is not None:
        masks, scores = bound_by_ground(masks, scores, ground, pc)
    return masks & ~log.ego_mask[None], scores


def _sample_mask(
    labels: FrameLabels, allowed: BoolArray, config: LabelConfig, rng: np.random.Generator
) -> None:
    """Fill the mask samples of ``labels`` (whose mask is set); with a share of trajectory
    negatives outside the mask, redraw those too."""
    sc = config.sampling
    assert labels.mask is not None
    labels.mask_pos, labels.mask_neg = sample_inside_outside(
        labels.mask,
        allowed,
        sc.mask_positives,
        sc.mask_negatives,
        rng,
        outside=~(labels.mask | labels.traj_mask),
    )
    if sc.traj_negatives_outside_mask > 0:
        # Redrawn after the mask is known: a share outside the mask, the rest anywhere
        # outside the footprint as the paper does.
        n_out = round(sc.traj_negatives_outside_mask * sc.traj_negatives)
        out = sample_pixels(~(labels.mask | labels.traj_mask) & allowed, n_out, rng)
        anywhere = sample_pixels(~labels.traj_mask & allowed, sc.traj_negatives - n_out, rng)
        labels.traj_neg = np.concatenate([out, anywhere])


def compute_frame_labels(
    log: Log,
    i: int,
    config: LabelConfig,
    proposer: Proposer | None,
    image_embeddings: Any = None,
) -> FrameLabels:
    """Labels of frame position ``i`` of ``log``.

    Args:
        log: an open log.
        i: frame position (0-based).
        config: label settings.
        proposer: from :func:`create_proposer` (None or a ``none`` proposer: no mask).
        image_embeddings: passed to the SAM proposer to reuse an encoder output.

    Returns:
        :class:`FrameLabels`.

    Raises:
        SkipFrame: the frame yields no usable labels (``reason``: "short_horizon" when no
            future pose follows the frame, "few_positives" when the trajectory mask has
            fewer than ``min_positive_pixels`` usable pixels); the detail says why
            (how many trace points were behind / outside / occluded).
        HorizonError: the frame's pose is missing (time outside or in a gap of the pose
            table).
        DepthShapeError: the depth map does not match the camera.
    """
    T, depth, fp = _frame_footprint(log, i, config)
    sc = config.sampling
    allowed = allowed_pixels(log.ego_mask, depth, sc.exclude_unknown_depth)
    _check_positives(i, fp, allowed, sc.min_positive_pixels)
    rng = frame_rng(sc.seed, i)
    traj_pos, traj_neg = sample_inside_outside(
        fp.traj_mask, allowed, sc.traj_positives, sc.traj_negatives, rng
    )
    labels = FrameLabels(
        frame=i,
        timestamp=log.records[i].timestamp,
        traj_mask=fp.traj_mask,
        traj_pos=traj_pos,
        traj_neg=traj_neg,
        trace_uv=fp.traces.uv,
        trace_state=fp.traces.state,
        mask_reason="proposer_none",
    )
    if proposer is None or proposer.name == "none":
        return labels
    masks, scores = _propose(log, i, config, proposer, labels, T, depth, image_embeddings)
    pc = config.proposer
    n_px = log.meta.camera.width * log.meta.camera.height
    k, reason = select_mask(
        masks, scores, int(pc.min_area_fraction * n_px), int(pc.max_area_fraction * n_px)
    )
    labels.mask_reason = reason
    if k is None:
        return labels
    labels.mask = masks[k]
    labels.mask_score = float(scores[k])
    _sample_mask(labels, allowed, config, rng)
    return labels
