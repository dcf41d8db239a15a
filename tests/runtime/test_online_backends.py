"""The encoder backend of the online learner: one compiled encoder for every served model
and the learner's own features, safe from two threads; the ``backend`` knob's errors."""

from __future__ import annotations

import json
import threading
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F  # noqa: N812 - the usual torch idiom

from tests.runtime._helpers import down_camera
from vstrong.inference import Predictor
from vstrong.inference import predictor as predictor_module
from vstrong.models.backends import available_backends, compile_encoder
from vstrong.models.encoders import DEFAULT_ENCODER, create_encoder
from vstrong.models.model import ModelConfig, TraversabilityModel
from vstrong.runtime.online import OnlineConfig, OnlineLearner, OnlinePredictor, frozen_copy
from vstrong.training.features import encode_images
from vstrong.utils.config import ConfigFieldError, from_plain

HAS_OPENVINO = dict((n, ok) for n, ok, _ in available_backends())["openvino"]
needs_openvino = pytest.mark.skipif(not HAS_OPENVINO, reason="openvino is not installed")

SIZE = ModelConfig(input_width=64, input_height=48)


@pytest.fixture(scope="module")
def encoder():
    return create_encoder(DEFAULT_ENCODER).eval()


@pytest.fixture(scope="module")
def ov_cache(tmp_path_factory, encoder) -> Path:
    """One conversion for the whole module (about 12 s); every test after it reads it."""
    if not HAS_OPENVINO:
        pytest.skip("openvino is not installed")
    folder = tmp_path_factory.mktemp("compiled")
    levels = TraversabilityModel(SIZE, encoder=encoder).decoder.used
    compile_encoder(encoder, (SIZE.input_width, SIZE.input_height), "openvino", levels, folder)
    return folder


def model_with_z(encoder, seed: int) -> TraversabilityModel:
    torch.manual_seed(seed)
    m = TraversabilityModel(SIZE, encoder=encoder)
    m.update_z(F.normalize(torch.randn(4, m.dim), dim=1))
    return m.eval()


def image(seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (48, 64, 3), dtype=np.uint8)


def test_online_config_refuses_an_unknown_backend() -> None:
    assert OnlineConfig().backend == "auto"
    for name in ("auto", "torch", "openvino"):
        assert OnlineConfig(backend=name).backend == name  # type: ignore[arg-type]
    with pytest.raises(ConfigFieldError, match=r"^backend: must be one of .*'tensorrt'"):
        OnlineConfig(backend="tensorrt")  # type: ignore[arg-type]
    # as the ROS 1 node's params reach it: the key is named
    with pytest.raises(ConfigFieldError, match="backend"):
        from_plain(OnlineConfig, {"backend": "onnx"})


def test_a_torch_learner_encodes_with_the_offline_encoder_pass(encoder) -> None:
    model = model_with_z(encoder, 0)
    pred = OnlinePredictor(model, backend="torch")
    assert pred.backend == "torch" and pred.encoder_backend is None
    learner = OnlineLearner(model, down_camera(), OnlineConfig(mode="sync"), predictor=pred)
    got = learner.encoder_features(image())
    ref = encode_images(encoder, [image()], (64, 48), levels=model.decoder.used)
    assert len(got) == len(ref) == model.decoder.used
    for a, b in zip(got, ref, strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=0)


@needs_openvino
def test_swapped_models_reuse_the_one_compiled_encoder(ov_cache, encoder, monkeypatch) -> None:
    a = model_with_z(encoder, 1)
    pred = OnlinePredictor(a, backend="openvino", cache_dir=ov_cache)
    enc = pred.encoder_backend
    assert pred.backend == "openvino" and enc is not None and enc.from_cache
    assert pred.current()[0].encoder_backend is enc

    def never(*args: object, **kwargs: object) -> None:
        raise AssertionError("a swap compiled the encoder again")

    monkeypatch.setattr(predictor_module, "compile_encoder", never)
    b = frozen_copy(a)
    with torch.no_grad():
        b.z.mul_(-1.0)  # another model on the same encoder: the costs must follow it
    for model in (b, a, b):
        pred.swap(model)
        served, _ = pred.current()
        assert served.model is model and served.encoder_backend is enc
    assert pred.version == 3
    ref = Predictor(b, backend="torch")(image())
    np.testing.assert_allclose(pred(image()).cost, ref.cost, atol=1e-4)


@needs_openvino
def test_the_learner_features_come_from_the_compiled_encoder(ov_cache, encoder) -> None:
    model = model_with_z(encoder, 2)
    pred = OnlinePredictor(model, backend="openvino", cache_dir=ov_cache)
    learner = OnlineLearner(model, down_camera(), OnlineConfig(mode="sync"), predictor=pred)
    enc = pred.encoder_backend
    assert enc is not None
    calls = []
    run = enc._run
    enc._run = lambda x: calls.append(tuple(x.shape)) or run(x)  # type: ignore[method-assign]
    img = image(3)
    got = learner.encoder_features(img)
    assert calls == [(1, 3, 48, 64)]  # the compiled encoder ran it, not torch
    ref = encode_images(encoder, [img], (64, 48), levels=model.decoder.used)
    assert [tuple(g.shape) for g in got] == [tuple(r.shape) for r in ref]
    for g, r in zip(got, ref, strict=True):
        assert g.dtype == torch.float32
        torch.testing.assert_close(g, r, rtol=0, atol=1e-4)  # measured: about 2e-5
    # A predictor compiled for another encoder is not used for this learner's features.
    other = OnlineLearner(
        model_with_z(create_encoder(DEFAULT_ENCODER).eval(), 4),
        down_camera(),
        OnlineConfig(mode="sync"),
        predictor=pred,
    )
    other.encoder_features(img)
    assert len(calls) == 1


@pytest.fixture
def ov_default_cache(ov_cache, monkeypatch) -> Path:
    """$XDG_CACHE_HOME whose default compiled cache (``vstrong/compiled``) is ``ov_cache``,
    so code that takes no cache folder reads the module's conversion instead of converting."""
    xdg = ov_cache.parent / "xdg"
    (xdg / "vstrong").mkdir(parents=True, exist_ok=True)
    link = xdg / "vstrong" / "compiled"
    if not link.exists():
        link.symlink_to(ov_cache, target_is_directory=True)
    monkeypatch.setenv("XDG_CACHE_HOME", str(xdg))
    return xdg


@needs_openvino
def test_the_learner_config_backend_reaches_its_default_predictor(
    ov_default_cache, encoder
) -> None:
    cfg = OnlineConfig(mode="sync", backend="openvino")
    learner = OnlineLearner(model_with_z(encoder, 5), down_camera(), cfg)
    enc = learner.predictor.encoder_backend
    assert learner.predictor.backend == "openvino" and enc is not None and enc.from_cache


@needs_openvino
def test_the_shared_compiled_encoder_is_right_from_two_threads(ov_cache, encoder) -> None:
    # Inference (the runtime's thread) and the learner's worker call one compiled encoder,
    # whose infer request reuses its buffers: each call must get its own input's features.
    pred = OnlinePredictor(model_with_z(encoder, 6), backend="openvino", cache_dir=ov_cache)
    enc = pred.encoder_backend
    assert enc is not None
    xs = [torch.randn(1, 3, 48, 64, generator=torch.Generator().manual_seed(i)) for i in (0, 1)]
    refs = [[f.clone() for f in enc(x)] for x in xs]
    bad: list[object] = []

    def hammer(i: int) -> None:
        for _ in range(15):
            try:  # unlocked, OpenVINO raises "Infer Request is busy" in one of them
                out = enc(xs[i])
            except RuntimeError as e:
                bad.append(e)
                return
            if not all(torch.equal(o, r) for o, r in zip(out, refs[i], strict=True)):
                bad.append(i)

    threads = [threading.Thread(target=hammer, args=(i,)) for i in (0, 1)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not bad


@needs_openvino
def test_replay_learn_with_openvino_says_what_the_compile_cost(
    ov_default_cache, encoder, tiny_forest_log, tmp_path, capsys
) -> None:
    pytest.importorskip("rosbags")
    from vstrong.cli.main import main
    from vstrong.models.checkpoint import save_model
    from vstrong.runtime.replay import log_source

    run = tmp_path / "run"
    save_model(model_with_z(encoder, 7), run)
    args = ["replay", "--source", str(tiny_forest_log), "--run", str(run), "--quiet"]
    assert main([*args, "--out", str(tmp_path / "bag"), "--backend", "openvino"]) == 0
    out = capsys.readouterr().out
    assert "openvino encoder read from the cache and compiled in" in out
    learn = ["--learn", "--learn-sync", "--backend", "openvino"]
    assert main([*args, "--out", str(tmp_path / "learnt"), *learn]) == 0
    out = capsys.readouterr().out
    assert out.count("openvino encoder read from the cache") == 1
    assert "learning:" in out
    stats = json.loads((tmp_path / "learnt-model" / "online_stats.json").read_text())
    assert stats["publishes"] >= 1 and stats["labelled"] >= 1
    # the adapted model predicts the torch costs through the same compiled graph
    adapted = Predictor.from_checkpoint(tmp_path / "learnt-model", backend="torch")
    img = next(iter(log_source(tiny_forest_log).frames())).image
    cost = adapted(img).cost
    assert cost.shape == img.shape[:2] and np.isfinite(cost).all()
