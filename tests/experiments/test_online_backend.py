"""``vstrong experiment online``'s encoder backend: the scoring predictors compile the
frozen encoder once per weights and reuse it (a fake compile stands in for OpenVINO)."""

from __future__ import annotations

import copy

import torch
import torch.nn.functional as F  # noqa: N812 - the usual torch idiom

from vstrong.experiments.online import OnlineExperimentConfig, _Experiment
from vstrong.inference import predictor as predictor_module
from vstrong.models.backends import CompiledEncoder
from vstrong.models.encoders import DEFAULT_ENCODER, create_encoder
from vstrong.models.model import ModelConfig, TraversabilityModel
from vstrong.runtime.online import OnlineConfig

SIZE = ModelConfig(input_width=64, input_height=48)


def model_on(encoder: torch.nn.Module) -> TraversabilityModel:
    torch.manual_seed(0)
    m = TraversabilityModel(SIZE, encoder=encoder)
    m.update_z(F.normalize(torch.randn(2, m.dim), dim=1))
    return m.eval()


def test_scoring_compiles_each_encoder_once(tmp_path, monkeypatch) -> None:
    compiled: list[tuple[int, int]] = []

    def fake_compile(encoder, size, backend, levels=None, cache_dir=None) -> CompiledEncoder:
        # the torch encoder behind a CompiledEncoder that says "openvino"
        compiled.append(tuple(size))

        def run(x: torch.Tensor) -> list[torch.Tensor]:
            with torch.no_grad():
                return encoder(x, levels=levels)

        return CompiledEncoder("openvino", run, levels, tuple(size), 1.0)

    monkeypatch.setattr(predictor_module, "compile_encoder", fake_compile)
    cfg = OnlineExperimentConfig(online=OnlineConfig(backend="openvino"))
    ex = _Experiment(tmp_path, cfg, progress=False)
    encoder = create_encoder(DEFAULT_ENCODER).eval()
    a = model_on(encoder)
    b = model_on(copy.deepcopy(encoder))  # another object, the same weights
    pa, pb = ex.predictor(a), ex.predictor(b)
    assert compiled == [(64, 48)]
    assert pa.backend == pb.backend == "openvino"
    assert pb.encoder_backend is pa.encoder_backend
    other = copy.deepcopy(encoder)
    with torch.no_grad():
        next(other.parameters()).add_(1e-3)  # other weights: its own compile
    assert ex.predictor(model_on(other)).encoder_backend is not pa.encoder_backend
    assert len(compiled) == 2
    # torch (the suite pins what auto means): nothing is compiled
    torch_ex = _Experiment(tmp_path, OnlineExperimentConfig(), progress=False)
    p = torch_ex.predictor(a)
    assert p.backend == "torch" and p.encoder_backend is None and len(compiled) == 2
