"""Encoder backends: the OpenVINO-compiled encoder against torch on a small random model,
the content-keyed compiled cache, and the errors."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F  # noqa: N812

from tests.support.models import SMALL
from vstrong.inference import Predictor
from vstrong.models import ModelConfig, TraversabilityModel, backends
from vstrong.models.backends import (
    BackendError,
    UnknownBackendError,
    available_backends,
    compile_encoder,
    encoder_digest,
)
from vstrong.models.calibration import fit_calibration
from vstrong.utils.optional import MissingDependencyError

HAS_OPENVINO = dict((n, ok) for n, ok, _ in available_backends())["openvino"]
needs_openvino = pytest.mark.skipif(not HAS_OPENVINO, reason="openvino is not installed")


def naive_auroc(cost: np.ndarray, positive: np.ndarray) -> float:
    """P(cost of a random positive > cost of a random negative), ties count half: the
    definition, over every (positive, negative) pair."""
    p, n = cost[positive], cost[~positive]
    greater = (p[:, None] > n[None, :]).sum()
    ties = (p[:, None] == n[None, :]).sum()
    return float((greater + 0.5 * ties) / (len(p) * len(n)))


@pytest.fixture(scope="module")
def ov_cache(tmp_path_factory, effnet_inf) -> tuple[Path, backends.CompiledEncoder]:
    """One conversion for the whole module: the cache folder and the first compile."""
    folder = tmp_path_factory.mktemp("compiled")
    if not HAS_OPENVINO:
        pytest.skip("openvino is not installed")
    size = (SMALL["input_width"], SMALL["input_height"])
    first = compile_encoder(effnet_inf, size, "openvino", levels=3, cache_dir=folder)
    return folder, first


@pytest.fixture
def vmodel(effnet_inf) -> TraversabilityModel:
    torch.manual_seed(0)
    m = TraversabilityModel(ModelConfig(**SMALL), encoder=effnet_inf)
    m.update_z(F.normalize(torch.randn(4, 64), dim=1))
    return m.eval()


def test_torch_backend_is_the_encoder(effnet_inf):
    x = torch.randn(2, 3, 64, 96)
    enc = compile_encoder(effnet_inf, (96, 64), "torch", levels=2)
    with torch.no_grad():
        ref = effnet_inf(x, levels=2)
    out = enc(x)
    assert enc.backend == "torch" and len(out) == 2
    for a, b in zip(out, ref, strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=0)


@needs_openvino
def test_openvino_encoder_matches_torch_at_every_level(ov_cache, effnet_inf):
    _, enc = ov_cache
    assert enc.backend == "openvino" and not enc.from_cache and enc.compile_seconds > 0
    x = torch.randn(3, 3, 64, 96)  # the graph's batch is dynamic
    with torch.no_grad():
        ref = effnet_inf(x)
    out = enc(x)
    assert [tuple(o.shape) for o in out] == [tuple(r.shape) for r in ref]
    for a, b in zip(out, ref, strict=True):
        assert a.dtype == torch.float32
        assert (a - b).abs().max().item() < 1e-3 * max(1.0, b.abs().max().item())
    with pytest.raises(ValueError, match="compiled for"):
        enc(torch.randn(1, 3, 128, 96))


@needs_openvino
def test_the_cache_is_reused_without_converting_again(ov_cache, effnet_inf, monkeypatch):
    folder, first = ov_cache
    assert first.path is not None and first.path.parent == folder
    xml = first.path / "encoder.xml"
    before = (xml.stat().st_mtime_ns, xml.stat().st_ino)

    def no_conversion(*args: object, **kwargs: object) -> None:
        raise AssertionError("the encoder was converted again")

    monkeypatch.setattr(backends, "_convert", no_conversion)
    again = compile_encoder(effnet_inf, (96, 64), "openvino", levels=3, cache_dir=folder)
    assert again.from_cache and again.path == first.path
    assert (xml.stat().st_mtime_ns, xml.stat().st_ino) == before
    assert sorted(p.name for p in folder.iterdir()) == [first.path.name]  # no temp left
    x = torch.randn(1, 3, 64, 96)
    for a, b in zip(again(x), first(x), strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=0)


@needs_openvino
def test_predictor_parity_score_cost_and_auroc(ov_cache, vmodel):
    folder, _ = ov_cache
    rng = np.random.default_rng(0)
    # smooth-ish images (random blocks upsampled) so the scores spread like real ones
    imgs = [
        np.kron(rng.integers(0, 256, (15, 20, 3)), np.ones((8, 8, 1))).astype(np.uint8)
        for _ in range(4)
    ]
    ref = Predictor(vmodel)
    s_ref = np.stack([p.score for p in ref(imgs)])
    # a fitted (non-linear) calibration, so the cost path is really exercised
    truth = s_ref < np.quantile(s_ref, 0.4)
    flip = rng.random(truth.shape) < 0.15
    labels = truth ^ flip
    vmodel.calibration = fit_calibration(s_ref.ravel(), labels.ravel().astype(np.float64))
    ov = Predictor(vmodel, backend="openvino", cache_dir=folder, batch_size=3)
    assert ov.encoder_backend is not None and ov.encoder_backend.from_cache
    torch_preds, ov_preds = ref(imgs), ov(imgs)
    s_t = np.stack([p.score for p in torch_preds])
    s_o = np.stack([p.score for p in ov_preds])
    c_t = np.stack([p.cost for p in torch_preds])
    c_o = np.stack([p.cost for p in ov_preds])
    assert s_o.shape == (4, 120, 160) and c_o.dtype == np.float32
    assert np.abs(s_o - s_t).max() <= 0.01
    assert np.abs(c_o - c_t).max() <= 0.01
    np.testing.assert_allclose(c_t, vmodel.calibration.cost(s_t), atol=1e-6)
    # subsample the pixels for the quadratic reference AUROC
    idx = rng.choice(labels.size, 3000, replace=False)
    lab = labels.ravel()[idx]
    a_t = naive_auroc(c_t.ravel()[idx], lab)
    a_o = naive_auroc(c_o.ravel()[idx], lab)
    assert 0.7 < a_t < 1.0  # the labels are informative: the check is not vacuous
    assert abs(a_o - a_t) <= 0.002


@needs_openvino
def test_predictor_follows_a_swapped_z_and_calibration(ov_cache, vmodel):
    folder, _ = ov_cache
    img = np.random.default_rng(3).integers(0, 256, (64, 96, 3), dtype=np.uint8)
    ov = Predictor(vmodel, backend="openvino", cache_dir=folder)
    before = ov(img).score
    vmodel.update_z(F.normalize(torch.randn(4, 64), dim=1), alpha=0.0)
    after = ov(img).score
    assert np.abs(after - before).max() > 0.05
    np.testing.assert_allclose(after, Predictor(vmodel)(img).score, atol=0.01)


@needs_openvino
def test_predictor_refusals(ov_cache, vmodel):
    folder, _ = ov_cache
    with pytest.raises(BackendError, match=r"torch\.compile"):
        Predictor(vmodel, backend="openvino", compile=True, cache_dir=folder)

    class Other(torch.nn.Module):
        encoder = vmodel.encoder
        input_size = (96, 64)

        def forward(self, x: torch.Tensor) -> torch.Tensor:
            return x[:, 0]

    with pytest.raises(BackendError, match="V-STRONG models only"):
        Predictor(Other(), backend="openvino", cache_dir=folder)


def test_unknown_backend(vmodel):
    with pytest.raises(UnknownBackendError, match="known backends: auto, torch, openvino"):
        Predictor(vmodel, backend="tensorrt")


def test_auto_resolves_by_what_can_run(vmodel, monkeypatch):
    monkeypatch.delenv(backends.ENV_BACKEND, raising=False)
    fast = "openvino" if HAS_OPENVINO else "torch"
    assert backends.resolve_backend("auto", vmodel) == fast
    assert backends.resolve_backend("auto") == fast
    # only the CPU, only a model whose forward splits at the encoder
    assert backends.resolve_backend("auto", vmodel, device="cuda:0") == "torch"
    assert backends.resolve_backend("auto", torch.nn.Conv2d(3, 1, 1)) == "torch"
    # an explicit name is kept as it is
    assert backends.resolve_backend("torch", vmodel) == "torch"
    # torch.compile wraps the whole module: auto then keeps the encoder in torch
    assert Predictor(vmodel, compile=True).backend == "torch"
    monkeypatch.setitem(sys.modules, "openvino", None)
    monkeypatch.setattr(backends, "package_version", lambda name: None)
    assert backends.resolve_backend("auto", vmodel) == "torch"
    assert Predictor(vmodel).backend == "torch"


def test_the_environment_pins_what_auto_means(vmodel, monkeypatch):
    monkeypatch.setenv(backends.ENV_BACKEND, "torch")
    assert backends.resolve_backend("auto", vmodel) == "torch"
    assert Predictor(vmodel).encoder_backend is None
    rows = {name: why for name, _, why in available_backends()}
    assert rows["auto"] == f"-> torch (pinned by {backends.ENV_BACKEND})"
    monkeypatch.setenv(backends.ENV_BACKEND, "tensorrt")
    with pytest.raises(UnknownBackendError, match=f"{backends.ENV_BACKEND}='tensorrt'"):
        Predictor(vmodel)
    monkeypatch.setenv(backends.ENV_BACKEND, "auto")
    with pytest.raises(UnknownBackendError, match="use 'torch' or 'openvino'"):
        backends.resolve_backend("auto")


@needs_openvino
def test_auto_runs_openvino_when_installed(ov_cache, vmodel, monkeypatch):
    folder, _ = ov_cache
    monkeypatch.delenv(backends.ENV_BACKEND, raising=False)
    pred = Predictor(vmodel, cache_dir=folder)
    assert pred.backend == "openvino" and pred.encoder_backend is not None
    assert pred.encoder_backend.from_cache


def test_missing_openvino_names_the_extra(effnet_inf, monkeypatch, tmp_path):
    monkeypatch.setitem(sys.modules, "openvino", None)  # import openvino -> ImportError
    with pytest.raises(MissingDependencyError, match=r"pip install 'vstrong\[openvino\]'"):
        compile_encoder(effnet_inf, (96, 64), "openvino", cache_dir=tmp_path)
    assert not any(tmp_path.iterdir())


def test_digest_follows_the_weights_content():
    torch.manual_seed(0)
    a = torch.nn.Conv2d(3, 4, 3)
    b = torch.nn.Conv2d(3, 4, 3)
    assert encoder_digest(a) == encoder_digest(a)
    assert encoder_digest(a) != encoder_digest(b)
    b.load_state_dict(a.state_dict())
    assert encoder_digest(a) == encoder_digest(b)
    with torch.no_grad():
        b.weight[0, 0, 0, 0] += 1e-3
    assert encoder_digest(a) != encoder_digest(b)


@needs_openvino
def test_cli_predict_with_openvino_writes_the_torch_costs(
    checkpoint, tmp_path, monkeypatch, capsys
):
    from vstrong.cli.main import main

    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    img = np.random.default_rng(5).integers(0, 256, (64, 96, 3), dtype=np.uint8)
    path = tmp_path / "frame.png"
    cv2 = pytest.importorskip("cv2")
    cv2.imwrite(str(path), img[:, :, ::-1])
    base = ["predict", "--checkpoint", str(checkpoint), "--images", str(path)]
    assert main([*base, "--out", str(tmp_path / "t")]) == 0
    assert main([*base, "--out", str(tmp_path / "o"), "--backend", "openvino"]) == 0
    assert "openvino encoder converted (first use)" in capsys.readouterr().out
    assert main([*base, "--out", str(tmp_path / "o2"), "--backend", "openvino"]) == 0
    assert "read from the cache" in capsys.readouterr().out
    names = sorted(p.name for p in (tmp_path / "t").iterdir())
    assert names == sorted(p.name for p in (tmp_path / "o").iterdir())
    c_t = np.load(tmp_path / "t" / "frame_cost.npy")
    c_o = np.load(tmp_path / "o" / "frame_cost.npy")
    assert c_t.shape == (64, 96) and np.abs(c_o - c_t).max() <= 0.01
    assert len(list((tmp_path / "xdg" / "vstrong" / "compiled").iterdir())) == 1


def test_cli_info_lists_the_backends():
    from vstrong.cli.info import gather

    rows = gather()["encoder backends"]
    assert rows["torch"] == "available"
    want = "available" if HAS_OPENVINO else "unavailable: pip install 'vstrong[openvino]'"
    assert rows["openvino"] == want
    # the suite pins torch (tests/conftest.py), which info says
    assert rows["auto"] == f"available -> torch (pinned by {backends.ENV_BACKEND})"


def test_eval_config_refuses_an_unknown_backend():
    from vstrong.evaluation.evaluate import EvalConfig
    from vstrong.utils.errors import ConfigError

    EvalConfig(backend="openvino").validate()
    with pytest.raises(ConfigError, match=r"--config\.backend"):
        EvalConfig(backend="tensorrt").validate()  # type: ignore[arg-type]


@needs_openvino
@pytest.mark.filterwarnings("ignore:.*costs are uncalibrated")
def test_evaluate_with_openvino_gives_the_torch_metrics(tiny_forest_log, tmp_path):
    from tests.support.models import save_tiny_checkpoint
    from vstrong.evaluation.evaluate import EvalConfig, PlanningEvalConfig, evaluate

    run = save_tiny_checkpoint(tmp_path / "run", width=96, height=64)
    metrics = {}
    for backend in ("torch", "openvino"):
        cfg = EvalConfig(report_frames=1, planning=PlanningEvalConfig(runs=0), backend=backend)
        metrics[backend] = evaluate(run, tiny_forest_log, tmp_path / backend, cfg, progress=False)
    a_t, a_o = metrics["torch"]["auroc"], metrics["openvino"]["auroc"]
    assert a_t is not None and 0.0 < a_t < 1.0
    assert abs(a_o - a_t) <= 0.002
    assert abs(metrics["openvino"]["ece"] - metrics["torch"]["ece"]) <= 0.002


@needs_openvino
def test_predictors_share_one_compiled_encoder(ov_cache, vmodel, effnet_inf):
    folder, _ = ov_cache
    first = Predictor(vmodel, backend="openvino", cache_dir=folder)
    enc = first.encoder_backend
    assert enc is not None
    other = TraversabilityModel(ModelConfig(**SMALL), encoder=effnet_inf).eval()
    other.update_z(F.normalize(torch.randn(2, 64), dim=1))
    second = Predictor(other, compiled=enc)
    assert second.encoder_backend is enc and second.backend == "openvino"
    img = np.random.default_rng(0).integers(0, 256, (64, 96, 3), dtype=np.uint8)
    ref = Predictor(other, backend="torch")(img)
    np.testing.assert_allclose(second(img).cost, ref.cost, atol=1e-4)
    wrong = TraversabilityModel(ModelConfig(**{**SMALL, "input_width": 128}), encoder=effnet_inf)
    with pytest.raises(BackendError, match="compiled encoder is for input"):
        Predictor(wrong, compiled=enc)
