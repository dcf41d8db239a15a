from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

from vstrong.inference import COST_PNG_SCALE, Predictor, export_onnx, predict_images


def test_predict_images_writes_png16_npy_and_overlays(checkpoint, rgb, tmp_path):
    imgs = tmp_path / "imgs"
    imgs.mkdir()
    (imgs / "b").mkdir()
    paths = [imgs / "a.png", imgs / "b" / "a.png", imgs / "c.jpg"]
    for p in paths:
        cv2.imwrite(str(p), rgb[..., ::-1])
    out = tmp_path / "out"
    written = predict_images(checkpoint, paths, out)
    names = sorted(p.name for p in written)
    assert names == sorted(f"{s}_{k}" for s in ("a", "a-1", "c")
                           for k in ("cost.png", "cost.npy", "overlay.png"))
    assert all(p.is_file() for p in written)
    cost = np.load(out / "a_cost.npy")
    png = cv2.imread(str(out / "a_cost.png"), cv2.IMREAD_UNCHANGED)
    assert png.dtype == np.uint16 and png.shape == (120, 180) == cost.shape
    np.testing.assert_allclose(png / COST_PNG_SCALE, cost, atol=1 / COST_PNG_SCALE)
    ref = Predictor.from_checkpoint(checkpoint)(cv2.imread(str(paths[0]))[..., ::-1].copy())
    np.testing.assert_allclose(cost, ref.cost, atol=1e-6)
    overlay = cv2.imread(str(out / "a_overlay.png"))
    assert overlay.shape == (120, 180, 3)
    assert not list(out.glob(".*"))  # no temp files left behind


def test_onnx_export_matches_torch(model, tmp_path):
    pytest.importorskip("onnx", reason="ONNX export needs `pip install 'vstrong[onnx]'`")
    ort = pytest.importorskip("onnxruntime",
                              reason="parity check needs `pip install 'vstrong[onnx]'`")
    path = export_onnx(model, tmp_path / "model.onnx")
    x = torch.randn(2, 3, 64, 96)
    with torch.no_grad():
        ref = model.cost(model.dense_features(x)).numpy()
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    (out,) = sess.run(["cost"], {"image": x.numpy()})
    assert out.shape == (2, 64, 96)
    assert ref.std() > 1e-3  # a real map, not the constant 0.5 of an unset z
    np.testing.assert_allclose(out, ref, atol=1e-4)
