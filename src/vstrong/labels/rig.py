"""Labels in every camera of a rig: per-camera footprint statistics and the ego-mask check.

A rig log opens as one :class:`~vstrong.logs.Log` per camera, and labels are computed and
cached per camera view exactly as for a one-camera log (each view's frame table differs,
so each has its own cache folder). What a rig adds is the comparison between cameras:
a camera that looks forward gets the future wheel track, one that looks back gets only
the past track (``FootprintConfig.past_horizon_s``), a side camera a little of both, and
a camera whose footprint lands on the robot's own body has a missing or wrong ego mask.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from vstrong.labels.cache import LabelSet
from vstrong.labels.config import LabelConfig
from vstrong.labels.errors import HorizonError, LabelError, SkipFrame
from vstrong.labels.footprint import Footprint, fill_trace_segments
from vstrong.labels.frame import frame_footprints
from vstrong.labels.quality import mask_counts
from vstrong.logs import Log

BoolArray = NDArray[np.bool_]

#: A camera warns when more than this share of its footprint pixels lie on its ego mask.
EGO_MAX_SHARE = 0.05
#: Frames the ego-mask check projects at most (evenly spread): a few dozen tell the share.
EGO_CHECK_FRAMES = 30
EGO_ADVICE = (
    "the footprint lands on the robot's body: draw or fix this camera's ego mask, unless "
    "the body really hides that ground (then these pixels are rightly left out)"
)


def _precision(tp: int, pred: int) -> float | None:
    return round(tp / pred, 4) if pred else None


def camera_label_stats(log: Log, result: LabelSet) -> dict[str, object]:
    """What one camera's labels hold, future and past apart.

    Shares are of the requested frames: ``frames_with_future`` / ``frames_with_past``
    count labelled frames with at least one future / past footprint pixel; pixels per
    frame are means over the labelled frames. When the log has ground-truth labels, the
    precision of each footprint (share of its pixels on traversable classes, off the ego
    mask and ignored classes) is given too.

    Args:
        log: the camera's log.
        result: its labels (:func:`~vstrong.labels.ensure_labels`).

    Returns:
        A plain dict for JSON.
    """
    n = len(result.frames)
    with_future = with_past = 0
    px_future = px_past = 0
    counts = {"future": [0, 0], "past": [0, 0]}  # tp, pred
    for fl in result:
        fut, past = fl.future_footprint, fl.past_footprint
        f_px, p_px = int(fut.sum()), int(past.sum())
        with_future += f_px > 0
        with_past += p_px > 0
        px_future += f_px
        px_past += p_px
        if log.has_labels:
            trav = log.meta.ontology.traversability(log.load_label(fl.frame))
            valid = (trav >= 0) & ~log.ego_mask
            for key, mask in (("future", fut), ("past", past)):
                c = mask_counts(mask, trav == 1, valid)
                counts[key][0] += c["tp"]
                counts[key][1] += c["pred"]
    labelled = len(result)

    def share(k: int) -> float | None:
        return round(k / n, 4) if n else None

    def per_frame(k: int) -> float | None:
        return round(k / labelled, 1) if labelled else None

    return {
        "camera": log.camera_name,
        "frames": n,
        "labelled": labelled,
        "frames_with_future": share(with_future),
        "frames_with_past": share(with_past),
        "future_pixels_per_frame": per_frame(px_future),
        "past_pixels_per_frame": per_frame(px_past),
        "future_precision": _precision(*counts["future"]) if log.has_labels else None,
        "past_precision": _precision(*counts["past"]) if log.has_labels else None,
    }


@dataclass(frozen=True)
class EgoFootprintCheck:
    """Where one camera's footprint falls, before its ego mask is removed.

    Pixel counts are summed over the checked frames; the footprint is after occlusion
    (what the labels would use were there no ego mask).
    """

    camera: str
    frames: int
    """Frames whose footprint was projected."""
    ego_mask_share: float
    """Share of the image the camera's ego mask covers (0 without one)."""
    future_pixels: int
    future_on_ego: int
    past_pixels: int
    past_on_ego: int
    body_pixels: int
    """Footprint pixels of the track under the vehicle's body at the frame time (its
    outline from ``VehicleGeometry``): ground the robot itself stands over, which the
    camera can only see through the robot's body."""

    @property
    def pixels(self) -> int:
        return self.future_pixels + self.past_pixels

    @property
    def on_ego_share(self) -> float | None:
        """Share of the footprint pixels (future and past) on the ego mask."""
        return (self.future_on_ego + self.past_on_ego) / self.pixels if self.pixels else None

    @property
    def body_share(self) -> float | None:
        """Share of the footprint pixels from under the vehicle's body."""
        return self.body_pixels / self.pixels if self.pixels else None


def body_track_mask(fp: Footprint, poses: NDArray[np.float64], log: Log) -> BoolArray:
    """(H, W) the part of a footprint whose segments lie under the vehicle's body outline
    at the frame time (both ends of a segment inside it).

    Args:
        fp: a footprint (occlusion applied).
        poses: (M, 4, 4) its poses, the frame's first.
        log: the camera's log (vehicle geometry, image size).
    """
    v = log.meta.vehicle
    rel = np.linalg.inv(poses[0]) @ poses
    x, y = rel[:, 0, 3], rel[:, 1, 3]
    under = (x >= -v.rear_overhang) & (x <= v.length - v.rear_overhang)
    under &= np.abs(y) <= 0.5 * v.width
    seg = fp.seg_valid & under[:-1] & under[1:]
    W, H = log.meta.camera.size
    return fill_trace_segments(fp.traces.uv, seg, H, W)


def ego_footprint_check(
    log: Log,
    config: LabelConfig | None = None,
    frames: Iterable[int] | None = None,
    max_frames: int = EGO_CHECK_FRAMES,
) -> EgoFootprintCheck:
    """Project one camera's footprints without its ego mask and count what lands on it.

    Args:
        log: one camera's log.
        config: label settings (the past track is checked when it is on).
        frames: frame positions to consider (default all); at most ``max_frames`` of
            them, evenly spread, are projected. Frames without a footprint (no pose,
            end of the log) are left out.
        max_frames: the most frames projected.

    Returns:
        :class:`EgoFootprintCheck`.
    """
    config = config or LabelConfig()
    pool = list(range(len(log))) if frames is None else sorted(set(frames))
    if len(pool) > max_frames:
        pool = [pool[k] for k in np.linspace(0, len(pool) - 1, max_frames).round().astype(int)]
    ego = log.ego_mask
    sums = np.zeros(5, np.int64)  # future, future on ego, past, past on ego, under body
    used = 0
    for i in pool:
        try:
            fps = frame_footprints(log, i, config, apply_ego_mask=False)
        except (SkipFrame, HorizonError, LabelError):
            continue
        used += 1
        body = body_track_mask(fps.future, fps.poses, log)
        f = fps.future.traj_mask
        sums[:2] += (int(f.sum()), int((f & ego).sum()))
        if fps.past is not None and fps.past_poses is not None:
            p = fps.past.traj_mask
            sums[2:4] += (int(p.sum()), int((p & ego).sum()))
            body |= body_track_mask(fps.past, fps.past_poses, log)
        sums[4] += int(body.sum())
    return EgoFootprintCheck(
        camera=log.camera_name,
        frames=used,
        ego_mask_share=float(ego.mean()) if log.meta.ego_mask is not None else 0.0,
        future_pixels=int(sums[0]),
        future_on_ego=int(sums[1]),
        past_pixels=int(sums[2]),
        past_on_ego=int(sums[3]),
        body_pixels=int(sums[4]),
    )


def ego_mask_warning(check: EgoFootprintCheck, max_share: float = EGO_MAX_SHARE) -> str | None:
    """One line naming the camera when its footprint lands on the robot's body, else None.

    It warns when more than ``max_share`` of the footprint pixels lie on the camera's ego
    mask (the mask is what keeps them out of the labels: a mask drawn too large, or the
    body seen where the depth does not stop the projection), or when the camera has no
    ego mask and more than ``max_share`` of its footprint comes from the ground under
    the vehicle's body (the body is in view and nothing removes it).
    """
    on_ego, body = check.on_ego_share, check.body_share
    if check.ego_mask_share > 0 and on_ego is not None and on_ego > max_share:
        return (
            f"camera {check.camera}: {on_ego:.0%} of its footprint pixels lie on its ego mask "
            f"(which covers {check.ego_mask_share:.0%} of the image); {EGO_ADVICE}"
        )
    if check.ego_mask_share == 0 and body is not None and body > max_share:
        return (
            f"camera {check.camera}: no ego mask, and {body:.0%} of its footprint pixels are "
            f"the ground under the vehicle's body; {EGO_ADVICE}"
        )
    return None


def ego_check_plain(
    check: EgoFootprintCheck, max_share: float = EGO_MAX_SHARE
) -> dict[str, object]:
    """The check as a plain dict for JSON, with its warning (None when there is none)."""

    def r(x: float | None) -> float | None:
        return None if x is None else round(x, 4)

    return {
        "frames": check.frames,
        "ego_mask_share": r(check.ego_mask_share),
        "future_pixels": check.future_pixels,
        "future_on_ego": check.future_on_ego,
        "past_pixels": check.past_pixels,
        "past_on_ego": check.past_on_ego,
        "on_ego_share": r(check.on_ego_share),
        "body_share": r(check.body_share),
        "warning": ego_mask_warning(check, max_share),
    }
