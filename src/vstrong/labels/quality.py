"""Label quality against ground-truth traversability (for logs that have GT labels)."""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np
from numpy.typing import NDArray

from vstrong.labels.frame import FrameLabels
from vstrong.logs import Log

BoolArray = NDArray[np.bool_]


def mask_counts(pred: BoolArray, traversable: BoolArray, valid: BoolArray) -> dict[str, int]:
    """Pixel counts of a predicted traversable region against the GT.

    Args:
        pred: (H, W) predicted region.
        traversable: (H, W) GT traversable pixels.
        valid: (H, W) pixels with a GT decision (not ignored, not the ego vehicle).

    Returns:
        tp (pred and traversable), pred (pred on valid pixels), gt (traversable),
        union (pred or traversable, on valid pixels).
    """
    p, t = pred & valid, traversable & valid
    return {
        "tp": int((p & t).sum()),
        "pred": int(p.sum()),
        "gt": int(t.sum()),
        "union": int((p | t).sum()),
    }


def _ratios(c: dict[str, int]) -> dict[str, float | None]:
    def div(a: int, b: int) -> float | None:
        return round(a / b, 4) if b else None

    return {
        "precision": div(c["tp"], c["pred"]),
        "iou": div(c["tp"], c["union"]),
        "coverage": div(c["tp"], c["gt"]),
    }


def frame_quality(
    labels: FrameLabels, label: NDArray[np.integer], log: Log
) -> dict[str, dict[str, int]]:
    """Counts for the trajectory mask and the selected mask of one frame."""
    trav = log.meta.ontology.traversability(label)
    valid = (trav >= 0) & ~log.ego_mask
    traversable = trav == 1
    out = {"traj": mask_counts(labels.traj_mask, traversable, valid)}
    if labels.mask is not None:
        out["mask"] = mask_counts(labels.mask, traversable, valid)
    return out


def label_quality(log: Log, labels: Iterable[FrameLabels]) -> dict[str, object]:
    """``label_quality.json``: precision, IoU and coverage of the traversable region.

    Pixel counts are summed over frames (micro-average); ``mask_over_traj_area`` is the
    traversable area inside the selected masks over that inside the trajectory masks,
    on frames that have a mask.

    Raises:
        ValueError: the log has no ground-truth labels.
    """
    if not log.has_labels:
        raise ValueError(f"{log.root} has no ground-truth labels")
    keys = ("tp", "pred", "gt", "union")
    tot = {
        "traj": dict.fromkeys(keys, 0),
        "mask": dict.fromkeys(keys, 0),
        "traj_on_mask_frames": dict.fromkeys(keys, 0),
    }
    per_frame = []
    n = n_mask = 0
    for fl in labels:
        label = log.load_label(fl.frame)
        assert label is not None
        q = frame_quality(fl, label, log)
        n += 1
        for k in keys:
            tot["traj"][k] += q["traj"][k]
        row: dict[str, object] = {"frame": fl.frame, "traj": _ratios(q["traj"])}
        if "mask" in q:
            n_mask += 1
            for k in keys:
                tot["mask"][k] += q["mask"][k]
                tot["traj_on_mask_frames"][k] += q["traj"][k]
            row["mask"] = _ratios(q["mask"])
        per_frame.append(row)
    traj_tp = tot["traj_on_mask_frames"]["tp"]
    return {
        "frames": n,
        "frames_with_mask": n_mask,
        "trajectory_mask": _ratios(tot["traj"]),
        "proposer_mask": _ratios(tot["mask"]) if n_mask else None,
        "mask_over_traj_area": round(tot["mask"]["tp"] / traj_tp, 3) if traj_tp else None,
        "pixel_counts": tot,
        "per_frame": per_frame,
    }
