"""label_quality.json numbers and the overlay pictures."""

from __future__ import annotations

import numpy as np
import pytest
from labels_scenes import BOX, GRASS, PATH, SKY

from vstrong.labels import FrameLabels, compute_frame_labels, label_quality, overlay_panels
from vstrong.labels.config import LabelConfig, ProposerConfig
from vstrong.labels.quality import mask_counts


def test_mask_counts_by_hand():
    pred = np.array([[1, 1, 0], [1, 0, 0]], dtype=bool)
    trav = np.array([[1, 0, 1], [1, 1, 0]], dtype=bool)
    valid = np.array([[1, 1, 1], [0, 1, 1]], dtype=bool)
    # On valid pixels: pred = {(0,0), (0,1)}, trav = {(0,0), (0,2), (1,1)}.
    assert mask_counts(pred, trav, valid) == {"tp": 1, "pred": 2, "gt": 3, "union": 4}


def test_label_quality_known_answer(flat_log):
    label = flat_log.load_label(0)
    trav = label == PATH
    valid = np.isin(label, [PATH, GRASS, BOX]) & ~flat_log.ego_mask
    assert (label == SKY).any()
    fl = compute_frame_labels(flat_log, 0, LabelConfig(proposer=ProposerConfig(name="none")), None)
    half = np.zeros_like(trav)
    half[:, :80] = True
    fl.mask = half  # a proposal covering the left half
    q = label_quality(flat_log, [fl])
    tm, pm = q["trajectory_mask"], q["proposer_mask"]
    assert tm["precision"] == pytest.approx(
        round((fl.traj_mask & trav & valid).sum() / (fl.traj_mask & valid).sum(), 4)
    )
    assert pm["precision"] == pytest.approx(
        round((half & trav & valid).sum() / (half & valid).sum(), 4)
    )
    assert pm["coverage"] == pytest.approx(
        round((half & trav & valid).sum() / (trav & valid).sum(), 4)
    )
    assert pm["iou"] == pytest.approx(
        round((half & trav & valid).sum() / ((half | trav) & valid).sum(), 4)
    )
    assert q["frames"] == 1 and q["frames_with_mask"] == 1


def test_overlay_has_three_panels_with_the_label_colours(flat_log):
    fl = compute_frame_labels(flat_log, 0, LabelConfig(), None)
    img = flat_log.load_image(0)
    pic = overlay_panels(img, fl)
    assert pic.shape == (img.shape[0], 3 * img.shape[1], 3) and pic.dtype == np.uint8
    assert not np.array_equal(pic[:, : img.shape[1]], img)  # traces drawn
    p = fl.traj_pos[0].astype(int)
    assert tuple(pic[p[1], img.shape[1] + p[0]]) == (40, 220, 40)  # a positive, green
    empty = FrameLabels(
        frame=0,
        timestamp=0.0,
        traj_mask=np.zeros(img.shape[:2], bool),
        traj_pos=np.zeros((0, 2), np.float32),
        traj_neg=np.zeros((0, 2), np.float32),
        mask_reason="no_proposal",
    )
    assert overlay_panels(img, empty).shape == pic.shape
