"""The online learner's served predictions and the uncertainty: before the first learned
model the uncertainty is all unknown for a model with a feature memory (None for one
without), and the runtime publishes an all-unknown uncertainty grid, never a made-up one."""

from __future__ import annotations

import numpy as np
import pytest

from tests.runtime._helpers import camera, down_camera, small_config
from tests.runtime._memory import model_with_memory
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
