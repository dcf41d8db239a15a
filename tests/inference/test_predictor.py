from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F  # noqa: N812

from vstrong.inference import Prediction, Predictor


def test_single_image_at_its_own_size(model, rgb):
    pred = Predictor(model)(rgb)
    assert isinstance(pred, Prediction)
    assert pred.score.shape == (120, 180) and pred.cost.shape == (120, 180)
    assert pred.score.dtype == np.float32 and pred.cost.dtype == np.float32
    assert pred.score.min() >= -1 and pred.score.max() <= 1
    np.testing.assert_allclose(pred.cost, (1 - pred.score) / 2, atol=1e-6)
    assert pred.score.std() > 0


def test_matches_the_model_on_an_image_at_input_size(model):
    img = np.random.default_rng(1).integers(0, 256, (64, 96, 3), dtype=np.uint8)
    x = model.encoder.normalise(img)
    with torch.no_grad():
        ref = model(x)[0].numpy()
    for channels_last in (False, True):
        pred = Predictor(model, channels_last=channels_last)(img)
        np.testing.assert_allclose(pred.score, ref, atol=1e-4)


def test_batches_and_lists(model, rgb):
    p = Predictor(model, batch_size=2)
    other = np.ascontiguousarray(rgb[:90, :100])
    preds = p([rgb, other, rgb])
    assert [q.score.shape for q in preds] == [(120, 180), (90, 100), (120, 180)]
    np.testing.assert_allclose(preds[0].score, preds[2].score, atol=1e-5)
    single = p(other)
    np.testing.assert_allclose(preds[1].score, single.score, atol=1e-5)
    stacked = p(np.stack([rgb, rgb]))
    assert isinstance(stacked, list) and len(stacked) == 2
    with pytest.raises(ValueError, match="uint8"):
        p(rgb.astype(np.float32))


def test_upsampling_is_bilinear_of_the_input_size_score(model):
    img = np.random.default_rng(2).integers(0, 256, (64, 96, 3), dtype=np.uint8)
    big = np.repeat(np.repeat(img, 2, axis=0), 2, axis=1)  # 128x192, area-resizes back to img
    p = Predictor(model)
    small, large = p(img), p(big)
    ref = F.interpolate(
        torch.from_numpy(small.score)[None, None],
        size=(128, 192),
        mode="bilinear",
        align_corners=False,
    )[0, 0].numpy()
    np.testing.assert_allclose(large.score, ref, atol=1e-4)


def test_bf16_autocast_is_close_to_fp32(model, rgb):
    fp32 = Predictor(model)(rgb)
    bf16 = Predictor(model, autocast=True)(rgb)
    assert bf16.cost.dtype == np.float32
    assert np.abs(bf16.score - fp32.score).mean() < 0.05


def test_from_checkpoint(checkpoint, model, rgb):
    p = Predictor.from_checkpoint(checkpoint)
    np.testing.assert_allclose(p(rgb).score, Predictor(model)(rgb).score, atol=1e-5)
    assert p.input_size == (96, 64)
