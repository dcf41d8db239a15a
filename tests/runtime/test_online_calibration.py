"""The online learner keeps the served model's cost calibration current: it refits the
isotonic score -> P(not traversable) map on its held-back frames at every publish (their
footprints, masks and the ground / obstacles their measured depth shows), never from a
frame whose depth was made up, and never changes a model it has already served."""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch

from tests.runtime.test_online import SIZE, fresh_model, learner_for, replay_into
from vstrong.logs import Log
from vstrong.models.calibration import Calibration
from vstrong.models.checkpoint import UncalibratedModelWarning, load_model
from vstrong.models.encoders import DEFAULT_ENCODER, create_encoder
from vstrong.runtime.online import OnlineLearner
from vstrong.training.calibrate import (
    NOT_TRAVERSABLE_PIXEL,
    TRAVERSABLE_PIXEL,
    UNLABELLED_PIXEL,
)

START = Calibration((-1.0, 0.0, 1.0), (0.9, 0.4, 0.05), 0.0, "isotonic", {"frames": 3})
"""A made-up starting calibration, unlike anything a fit on the tiny log gives."""


@pytest.fixture(scope="module")
def encoder():
    return create_encoder(DEFAULT_ENCODER)


def calibrated_learner(path: Path, encoder, **kw: object) -> OnlineLearner:
    """From nothing on the 12-frame forest-trail log (it has depth and trees in view),
    every second labelled frame held back, a swap after every step."""
    log = Log.open(path)
    kw.setdefault("holdout_every", 2)
    kw.setdefault("publish_every", 1)
    learner = learner_for(log, fresh_model(encoder), **kw)
    replay_into(learner, path)
    return learner


@pytest.mark.slow
def test_the_published_model_carries_a_calibration_fitted_on_held_back_frames(
    tmp_path, tiny_forest_log, encoder
) -> None:
    learner = calibrated_learner(tiny_forest_log, encoder)
    s = learner.stats
    assert s.holdout > 0 and s.publishes > 0 and 0 < s.calibrations <= s.publishes
    held = list(learner.holdout)
    for it in held:  # the targets: at the model input size, three values, in the bytes
        assert it.targets is not None and it.targets.shape == (SIZE.input_height, SIZE.input_width)
        values = {TRAVERSABLE_PIXEL, NOT_TRAVERSABLE_PIXEL, UNLABELLED_PIXEL}
        assert set(np.unique(it.targets).tolist()) <= values
        assert (it.targets == NOT_TRAVERSABLE_PIXEL).any()  # the trees, from the depth
        features = sum(f.numel() * f.element_size() for f in it.features)
        smp = it.sample
        pts = sum(t.numel() * 4 for t in (smp.traj_pos, smp.traj_neg, smp.mask_pos, smp.mask_neg))
        assert it.nbytes == features + pts + it.targets.nbytes
    served = learner.snapshot()
    cal = served.calibration
    assert cal.source == "isotonic" and not cal.is_legacy
    assert cal.info["held_out"] is True and cal.info["frames"] == len(held)
    assert cal.info["online_step"] == s.steps  # fitted at the last publish
    assert s.calibration["source"] == "isotonic" and s.calibration["frames"] == len(held)
    assert "calibration fits (served: isotonic)" in " ".join(s.lines())
    # The served predictor's cost is that calibration of its score.
    img = Log.open(tiny_forest_log).load_image(3)
    pred = learner.predictor(img)
    assert np.allclose(pred.cost, cal.cost(pred.score), atol=1e-6)
    # Saved: model.yaml holds it (the checkpoint loads without the uncalibrated warning)
    # and online_stats.json says so.
    folder = learner.save(tmp_path / "adapted")
    with warnings.catch_warnings():
        warnings.simplefilter("error", UncalibratedModelWarning)
        loaded = load_model(folder)
    assert loaded.calibration.to_dict() == cal.to_dict()
    stats = json.loads((folder / "online_stats.json").read_text())
    assert stats["calibrations"] == s.calibrations and stats["calibration"]["source"] == "isotonic"


@pytest.mark.slow
def test_a_stream_without_depth_never_fits_a_calibration(tiny_forest_log, encoder) -> None:
    log = Log.open(tiny_forest_log)
    start = fresh_model(encoder)
    start.calibration = START
    learner = learner_for(log, start, holdout_every=2, publish_every=1)
    replay_into(learner, tiny_forest_log, use_depth=False)
    s = learner.stats
    # It learned and served models, with held-back frames, but flat made-up depth
    # vouches for no pixel: no targets, no fit, the starting calibration kept.
    assert s.labelled > 0 and s.holdout > 0 and s.publishes > 0
    assert all(it.targets is None for it in learner.holdout)
    assert s.calibrations == 0 and s.calibration == {}
    served = learner.snapshot()
    assert served is not learner.start_model and served.calibration == START


@pytest.mark.slow
def test_a_later_publish_never_changes_a_served_models_calibration(
    tiny_forest_log, encoder
) -> None:
    learner = calibrated_learner(tiny_forest_log, encoder)
    snap = learner.snapshot()
    cal = snap.calibration
    before = cal.to_dict()
    img = Log.open(tiny_forest_log).load_image(5)
    cost = learner.predictor(img).cost
    fits = learner.stats.calibrations
    learner.stats.steps_owed = 3
    assert learner.work() == 3
    assert learner.stats.calibrations == fits + 3  # three more swaps, each refitted ...
    newer = learner.snapshot()
    assert newer is not snap and newer.calibration.to_dict() != before  # ... to new knots
    # ... while the model served before keeps its own calibration object, unchanged.
    assert snap.calibration is cal and cal.to_dict() == before
    assert learner.model.calibration is not cal and newer.calibration is not cal
    from vstrong.runtime.online import OnlinePredictor

    assert np.array_equal(OnlinePredictor(snap)(img).cost, cost)


@pytest.mark.slow
def test_a_sync_replay_refits_the_same_calibration(tiny_forest_log, encoder) -> None:
    a = calibrated_learner(tiny_forest_log, encoder)
    b = calibrated_learner(tiny_forest_log, encoder)
    assert a.stats.calibrations == b.stats.calibrations > 0
    assert a.snapshot().calibration.to_dict() == b.snapshot().calibration.to_dict()


@pytest.mark.slow
def test_a_refused_candidate_serves_the_start_and_its_own_calibration(
    tiny_forest_log, encoder
) -> None:
    log = Log.open(tiny_forest_log)
    start = fresh_model(encoder, z=True)
    start.calibration = START
    learner = learner_for(log, start, holdout_every=2, publish_every=1000)
    replay_into(learner, tiny_forest_log)
    assert learner.snapshot() is learner.start_model and learner.stats.calibrations == 0
    for it in learner.holdout:  # far worse start: the candidate is served, refitted
        it.start_loss = 1e6
    assert learner.publish() is True
    assert learner.stats.calibrations == 1 and learner.snapshot().calibration.source == "isotonic"
    assert learner.stats.calibration["source"] == "isotonic"
    for it in learner.holdout:  # far better start: back to it, with its own calibration
        it.start_loss = -1e6
    assert learner.publish() is False
    assert learner.snapshot() is learner.start_model
    assert learner.snapshot().calibration == START and learner.stats.calibration == {}
    assert learner.stats.calibrations == 1


@pytest.mark.slow
def test_held_back_pixels_are_scored_as_the_dense_score_reads_them(
    tiny_forest_log, encoder
) -> None:
    # Naive reference: the decoder output upsampled to every input pixel, normalised and
    # dotted with z (the Predictor's score), then training.calibrate.frame_pixels.
    import torch.nn.functional as F  # noqa: N812 - the usual torch idiom

    from vstrong.training.calibrate import frame_pixels

    learner = calibrated_learner(tiny_forest_log, encoder)
    model = learner.model
    w, h = model.input_size
    for n in (50, 100000):  # a sample, and every labelled pixel
        for k, it in enumerate(learner.holdout):
            with torch.no_grad():
                raw = model.decoder([f[None].float() for f in it.features])
                raw = F.interpolate(raw, size=(h, w), mode="bilinear", align_corners=False)
                dense = model.score(F.normalize(raw, dim=1, eps=1e-6))[0].numpy()
            want_s, want_y = frame_pixels(dense, it.targets, n, np.random.default_rng(k))
            got_s, got_y = learner._held_pixels(it, n, np.random.default_rng(k))
            assert len(got_s) == min(n, int((it.targets != UNLABELLED_PIXEL).sum()))
            assert np.array_equal(got_y, want_y)
            assert np.allclose(got_s, want_s, atol=1e-5)
