"""Per-frame labels: the footprint, the mask proposal and the point samples together."""

from __future__ import annotations

import os
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from vstrong.geometry import se3_inverse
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
    past_poses,
)
from vstrong.labels.ground import MIN_PLANE_EXTENT_M, ground_context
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
    past_mask: BoolArray | None = None
    """(H, W) footprint of the track driven before the frame (ego vehicle removed), or
    None without a past track (``FootprintConfig.past_horizon_s`` = 0). With it,
    ``traj_mask`` is the union of the future and past footprints."""
    future_mask: BoolArray | None = None
    """(H, W) future footprint alone; None when there is no past track (then it is
    ``traj_mask``)."""
    past_trace_uv: NDArray[np.float32] = field(
        default_factory=lambda: np.zeros((2, 0, 2), np.float32)
    )
    """(2, P, 2) projected left / right past traces, newest first (empty without)."""
    past_trace_state: NDArray[np.uint8] = field(default_factory=lambda: np.zeros((2, 0), np.uint8))
    """(2, P) states of the past trace points, as ``trace_state``."""

    @property
    def has_mask(self) -> bool:
        return self.mask is not None

    @property
    def future_footprint(self) -> BoolArray:
        """(H, W) pixels the future wheel track covers (ego vehicle removed)."""
        return self.traj_mask if self.future_mask is None else self.future_mask

    @property
    def past_footprint(self) -> BoolArray:
        """(H, W) pixels the past wheel track covers (all False without a past track)."""
        return np.zeros_like(self.traj_mask) if self.past_mask is None else self.past_mask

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
        } | self._past_arrays()

    def _past_arrays(self) -> dict[str, np.ndarray]:
        """The past track's arrays; none without one, so such a file is byte for byte
        what it was before the past track existed."""
        if self.past_mask is None:
            return {}
        return {
            "past_mask": np.packbits(self.past_mask.ravel()),
            "future_mask": np.packbits(self.future_footprint.ravel()),
            "past_trace_uv": self.past_trace_uv.astype(np.float32),
            "past_trace_state": self.past_trace_state.astype(np.uint8),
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
                **_load_past(a, unpack),
            )
        except KeyError as e:
            raise LabelError(f"{path}: label file lacks array {e}") from e


def _load_past(a: dict[str, np.ndarray], unpack: Any) -> dict[str, Any]:
    """FrameLabels' past-track fields from a label file's arrays (none when it has none)."""
    if "past_mask" not in a:
        return {}
    return {
        "past_mask": unpack(a["past_mask"]),
        "future_mask": unpack(a["future_mask"]),
        "past_trace_uv": a["past_trace_uv"],
        "past_trace_state": a["past_trace_state"],
    }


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


@dataclass
class FrameFootprints:
    """The footprint stage of one frame: its depth, future and (optional) past tracks."""

    poses: NDArray[np.float64]
    """(M, 4, 4) horizon poses, the frame's first."""
    depth: NDArray[np.floating]
    """(H, W) depth map."""
    future: Footprint
    past_poses: NDArray[np.float64] | None = None
    """(P, 4, 4) past poses, the frame's first, newest first; None without a past track."""
    past: Footprint | None = None

    @property
    def ground_poses(self) -> NDArray[np.float64]:
        """(K, 4, 4) poses on the driven ground, the frame's first: the future ones, and
        the past too where the future is too short to fit a plane to (the log's end).

        Not the past always: it would move the ground plane of frames whose future
        suffices, and so change the labels of a camera that sees no past track at all.
        """
        if self.past_poses is None:
            return self.poses
        rel = se3_inverse(self.poses[0]) @ self.poses
        if np.ptp(rel[:, 0, 3]) >= MIN_PLANE_EXTENT_M:
            return self.poses
        return np.concatenate([self.poses, self.past_poses[1:]])


def frame_footprints(
    log: Log, i: int, config: LabelConfig, apply_ego_mask: bool = True
) -> FrameFootprints:
    """The horizon poses, the depth and the footprints of frame position ``i``.

    Args:
        log: an open log (one camera).
        i: frame position.
        config: label settings (``footprint.past_horizon_s`` > 0 adds the past track).
        apply_ego_mask: remove the log's ego mask from the footprint masks (False: the
            footprint as projected, for checking the ego mask).

    Raises:
        SkipFrame: "short_horizon", no pose follows the frame time (nor precedes it
            when the past track is on).
        HorizonError, DepthShapeError: as :func:`compute_frame_labels`.
    """
    rec = log.records[i]
    fc = config.footprint
    try:
        times, T = horizon_poses(log.pose_times, log.poses, rec.timestamp, fc)
        past_t, past_T = (
            past_poses(log.pose_times, log.poses, rec.timestamp, fc)
            if fc.past_horizon_s > 0
            else (None, None)
        )
    except HorizonError as e:
        raise HorizonError(f"frame {i} (t={rec.timestamp:.6f}): {e}") from None
    if len(times) < 2 and (past_t is None or len(past_t) < 2):
        raise SkipFrame(
            "short_horizon",
            f"frame {i}: no pose sample follows the frame time "
            "(end of the log)"
            + (" nor precedes it" if past_t is not None else "")
            + ", so there is no trajectory to project",
        )
    depth = log.load_depth(i)
    ego = log.ego_mask if apply_ego_mask else None

    def project(poses: NDArray[np.float64], pose_times: NDArray[np.float64]) -> Footprint:
        m = log.meta
        return footprint_labels(
            poses, m.T_vehicle_camera, m.camera, m.vehicle.track_width, depth, ego, fc, pose_times
        )

    try:
        future = project(T, times)
        past = None if past_T is None or past_t is None else project(past_T, past_t)
    except LabelError as e:
        raise type(e)(f"frame {i}: {e}") from None
    return FrameFootprints(T, depth, future, past_T, past)


def _check_positives(
    i: int, traj_mask: BoolArray, fps: FrameFootprints, allowed: BoolArray, min_pixels: int
) -> None:
    """SkipFrame("few_positives") when the trajectory mask has fewer than ``min_pixels``
    usable pixels, saying where the trace points went (future and past together)."""
    usable = int((traj_mask & allowed).sum())
    if usable < min_pixels:
        st = fps.future.traces.state
        if fps.past is not None:
            st = np.concatenate([st, fps.past.traces.state], axis=1)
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
    fps = frame_footprints(log, i, config)
    fp, past = fps.future, fps.past
    traj_mask = fp.traj_mask if past is None else fp.traj_mask | past.traj_mask
    sc = config.sampling
    allowed = allowed_pixels(log.ego_mask, fps.depth, sc.exclude_unknown_depth)
    _check_positives(i, traj_mask, fps, allowed, sc.min_positive_pixels)
    rng = frame_rng(sc.seed, i)
    traj_pos, traj_neg = sample_inside_outside(
        traj_mask, allowed, sc.traj_positives, sc.traj_negatives, rng
    )
    labels = FrameLabels(
        frame=i,
        timestamp=log.records[i].timestamp,
        traj_mask=traj_mask,
        traj_pos=traj_pos,
        traj_neg=traj_neg,
        trace_uv=fp.traces.uv,
        trace_state=fp.traces.state,
        mask_reason="proposer_none",
    )
    if past is not None:
        labels.past_mask, labels.future_mask = past.traj_mask, fp.traj_mask
        labels.past_trace_uv, labels.past_trace_state = past.traces.uv, past.traces.state
    if proposer is None or proposer.name == "none":
        return labels
    masks, scores = _propose(
        log, i, config, proposer, labels, fps.ground_poses, fps.depth, image_embeddings
    )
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
