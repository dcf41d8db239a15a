"""The online learner's served predictions and the uncertainty: before the first learned
model the uncertainty is all unknown for a model with a feature memory (None for one
without), and the runtime publishes an all-unknown uncertainty grid, never a made-up one."""

from __future__ import annotations

import numpy as np
import pytest

from tests.runtime._helpers import camera, down_camera, small_config
from tests.runtime._memory import model_with_memory
from tests.runtime.test_online import learner_for, replay_into
from vstrong.runtime import ImageFrame, PoseSample, Runtime
from vstrong.runtime.online import OnlinePredictor


@pytest.fixture(scope="module")
def encoder():
    from vstrong.models.encoders import DEFAULT_ENCODER, create_encoder

    return create_encoder(DEFAULT_ENCODER)


def _process(pred: OnlinePredictor, img: np.ndarray, t: float, rt: Runtime | None = None):
    rt = rt or Runtime(pred, down_camera(), small_config(), backend="numpy")
    rt.add_pose(PoseSample(t, np.eye(4)))
    out = rt.process(ImageFrame(t, img, camera()))
    assert out is not None
    return rt, out


def test_served_predictions_carry_the_uncertainty_of_the_served_model(encoder) -> None:
    img = np.random.default_rng(0).integers(0, 255, (48, 64, 3), dtype=np.uint8)
    pred = OnlinePredictor(model_with_memory(z=False, encoder=encoder))
    p = pred(img)
    assert p.no_model and p.uncertainty.shape == (48, 64) and np.isnan(p.uncertainty).all()
    rt, out = _process(pred, img, 0.0)
    assert (out.occupancy == -1).all() and (out.uncertainty_occupancy == -1).all()
    # A learned model (z set, the same memory) predicts a real uncertainty.
    pred.swap(model_with_memory(z=True, encoder=encoder))
    u = pred(img).uncertainty
    assert u is not None and np.isfinite(u).all() and 0 <= u.min() <= u.max() <= 1
    _, out = _process(pred, img, 0.1, rt)
    known = out.uncertainty_occupancy[out.uncertainty_occupancy >= 0]
    assert known.size and (known <= 100).all()
    # Without a memory there is no uncertainty at all, before and after a model.
    bare = model_with_memory(z=False, encoder=encoder)
    bare.memory = None
    pred = OnlinePredictor(bare)
    assert pred(img).uncertainty is None
    _, out = _process(pred, img, 0.0)
    assert out.uncertainty_occupancy is None and (out.occupancy == -1).all()


def test_driving_over_terrain_makes_it_familiar(tiny_forest_log, encoder) -> None:
    import torch

    from vstrong.labels import compute_frame_labels, create_proposer
    from vstrong.logs import Log

    log = Log.open(tiny_forest_log)
    start = model_with_memory(z=True, encoder=encoder)
    trained = start.memory.size
    learner = learner_for(
        log, start, holdout_every=0, publish_every=1, memory_per_frame=8, memory_entries=40
    )
    replay_into(learner, tiny_forest_log)
    served = learner.snapshot()
    s = learner.stats
    assert s.memory_added > 0 and served.memory.size == trained + min(s.memory_added, 40)
    assert learner.start_model.memory.size == trained  # the reference model is untouched
    assert start.memory.size == trained  # and so is the caller's
    # On the ground the robot drove over (a frame's trajectory positives) the served
    # model's feature distance is lower than the starting model's.
    labels = learner.config.labels
    fl = compute_frame_labels(log, 2, labels, create_proposer(labels.proposer))
    with torch.no_grad():
        feats = learner.encoder_features(log.load_image(2))
    d_start = learner.start_model.memory.distance(feats)[0]
    d_served = served.memory.distance(feats)[0]
    h0, w0 = d_start.shape
    uv = torch.as_tensor(np.asarray(fl.traj_pos, dtype=np.float32).reshape(-1, 2))
    src_w, src_h = log.meta.camera.width, log.meta.camera.height
    col = (uv[:, 0] * w0 / src_w).long().clamp(0, w0 - 1)
    row = (uv[:, 1] * h0 / src_h).long().clamp(0, h0 - 1)
    assert float(d_served[row, col].mean()) < 0.9 * float(d_start[row, col].mean())
    assert bool((d_served <= d_start + 1e-5).all())  # entries are only ever added here


def test_no_memory_growth_when_turned_off(tiny_forest_log, encoder) -> None:
    from vstrong.logs import Log

    log = Log.open(tiny_forest_log)
    model = model_with_memory(z=True, encoder=encoder)
    learner = learner_for(log, model, holdout_every=0, publish_every=1, memory_per_frame=0)
    replay_into(learner, tiny_forest_log)
    assert learner.stats.memory_added == 0
    assert learner.snapshot().memory.size == learner.start_model.memory.size
