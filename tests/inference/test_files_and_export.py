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
    assert names == sorted(
        f"{s}_{k}" for s in ("a", "a-1", "c") for k in ("cost.png", "cost.npy", "overlay.png")
    )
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


@pytest.mark.slow
@pytest.mark.parametrize("calibrated", [False, True])
def test_onnx_export_matches_torch(model, tmp_path, calibrated, monkeypatch):
    pytest.importorskip("onnx", reason="ONNX export needs `pip install 'vstrong[onnx]'`")
    ort = pytest.importorskip(
        "onnxruntime", reason="parity check needs `pip install 'vstrong[onnx]'`"
    )
    if calibrated:
        from vstrong.models.calibration import fit_calibration

        # A fitted map of many knots: the graph must carry it, not (1 - s) / 2.
        s = np.linspace(-1, 1, 5000)
        y = (np.random.default_rng(0).random(5000) < 1 / (1 + np.exp(10 * s))).astype(float)
        monkeypatch.setattr(model, "calibration", fit_calibration(s, y))
    path = export_onnx(model, tmp_path / "model.onnx")
    x = torch.randn(2, 3, 64, 96)
    with torch.no_grad():
        ref = model.cost(model.dense_features(x)).numpy()
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    (out,) = sess.run(["cost"], {"image": x.numpy()})
    assert out.shape == (2, 64, 96)
    assert ref.std() > 1e-3  # a real map, not the constant 0.5 of an unset z
    np.testing.assert_allclose(out, ref, atol=1e-4)


def test_nan_cost_is_unknown_in_every_file_never_the_cheapest(rgb, tmp_path):
    from vstrong.inference import COST_PNG_UNKNOWN, Prediction, cost_from_png16, write_prediction
    from vstrong.inference.files import UNKNOWN_RGB

    h, w = rgb.shape[:2]
    cost = np.linspace(0, 1, h * w, dtype=np.float32).reshape(h, w)
    cost[0, 0], cost[-1, -1], cost[5, 7] = 1.0, 0.0, np.nan
    cost[10:20, 30:40] = np.nan
    pred = Prediction(score=1 - 2 * cost, cost=cost)
    write_prediction(pred, rgb, tmp_path, "f")
    png = cv2.imread(str(tmp_path / "f_cost.png"), cv2.IMREAD_UNCHANGED)
    unknown = np.isnan(cost)
    assert COST_PNG_UNKNOWN == 65535 and COST_PNG_SCALE == 65534
    assert (png[unknown] == COST_PNG_UNKNOWN).all()
    assert png[~unknown].max() == COST_PNG_SCALE and png[-1, -1] == 0  # cost 1 stays below
    back = cost_from_png16(png)
    assert np.isnan(back[unknown]).all()
    np.testing.assert_allclose(back[~unknown], cost[~unknown], atol=0.5 / COST_PNG_SCALE)
    npy = np.load(tmp_path / "f_cost.npy")
    assert np.isnan(npy[unknown]).all() and np.array_equal(npy[~unknown], cost[~unknown])
    overlay = cv2.imread(str(tmp_path / "f_overlay.png"))[..., ::-1].astype(int)
    expected = (0.5 * rgb[unknown] + 0.5 * np.array(UNKNOWN_RGB)).round()
    assert np.abs(overlay[unknown] - expected).max() <= 1


def test_export_refuses_a_broken_model_and_writes_nothing(model, tmp_path):
    from vstrong.models import CheckpointError

    path = tmp_path / "model.onnx"
    with torch.no_grad():
        model.z.fill_(float("nan"))
    with pytest.raises(CheckpointError, match=r"ONNX export .*'z' holds"):
        export_onnx(model, path)
    with torch.no_grad():
        model.z.zero_()
    with pytest.raises(CheckpointError, match="z is zero"):
        export_onnx(model, path)
    model.z_initialised.fill_(False)
    with pytest.raises(CheckpointError, match="never initialised"):
        export_onnx(model, path)
    assert not list(tmp_path.iterdir())


def test_uncertainty_files_are_written_beside_the_cost(rgb, tmp_path):
    from vstrong.inference import Prediction, write_prediction
    from vstrong.inference.files import UNKNOWN_RGB

    h, w = rgb.shape[:2]
    cost = np.full((h, w), 0.2, np.float32)
    unc = np.linspace(0, 1, h * w, dtype=np.float32).reshape(h, w)
    unc[3:6, 4:9] = np.nan
    written = write_prediction(Prediction(1 - 2 * cost, cost, unc), rgb, tmp_path, "f")
    assert [p.name for p in written][-2:] == ["f_uncertainty.npy", "f_uncertainty.png"]
    back = np.load(tmp_path / "f_uncertainty.npy")
    assert back.dtype == np.float32 and back.shape == (h, w)
    np.testing.assert_array_equal(np.isnan(back), np.isnan(unc))
    np.testing.assert_array_equal(back[~np.isnan(unc)], unc[~np.isnan(unc)])
    pic = cv2.imread(str(tmp_path / "f_uncertainty.png"))[..., ::-1].astype(int)
    assert pic.shape == (h, w, 3)
    grey = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY).astype(float)[3:6, 4:9, None]
    expected = (0.4 * grey + 0.6 * np.array(UNKNOWN_RGB)).round()
    assert np.abs(pic[3:6, 4:9] - expected).max() <= 1
    # familiar pixels dark, unfamiliar bright: the map's luminance follows the uncertainty
    lum = pic.sum(-1)
    assert lum[-1, -1] > lum[0, 0] + 200
    # a prediction without uncertainty writes the three cost files only
    names = [p.name for p in write_prediction(Prediction(1 - 2 * cost, cost), rgb, tmp_path, "g")]
    assert names == ["g_cost.png", "g_cost.npy", "g_overlay.png"]
