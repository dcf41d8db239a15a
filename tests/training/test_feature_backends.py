"""The feature cache filled by a compiled encoder: OpenVINO's features equal torch's (so the
cache key leaves the backend out), one compile per build, and the ``backend`` config key's
checks and old configs without it."""

from __future__ import annotations

import dataclasses
import re
import shutil

import pytest
import torch

from tests.support.models import SMALL
from tests.support.training import small_config
from vstrong.logs import Log
from vstrong.models.backends import (
    BackendError,
    CompiledEncoder,
    UnknownBackendError,
    available_backends,
)
from vstrong.models.encoders import DEFAULT_ENCODER, Encoder, create_encoder
from vstrong.training import config_from_dict, features, train
from vstrong.training.calibrate import CalibrationConfig
from vstrong.training.config import check_can_train
from vstrong.training.features import FeatureCache, FeatureEncoder, encode_images, feature_key
from vstrong.utils.errors import ConfigError

HAS_OPENVINO = dict((n, ok) for n, ok, _ in available_backends())["openvino"]
needs_openvino = pytest.mark.skipif(not HAS_OPENVINO, reason="openvino is not installed")

SIZE = (SMALL["input_width"], SMALL["input_height"])


@pytest.fixture(scope="module")
def encoder() -> Encoder:
    return create_encoder(DEFAULT_ENCODER)


def fake_compiler(calls: list[dict[str, object]]):
    """A ``compile_encoder`` stand-in that records its arguments and runs torch under the
    name ``openvino``: the wiring is tested without OpenVINO installed."""

    def compile_encoder(encoder, input_size, backend="torch", levels=None, cache_dir=None):
        calls.append({"size": tuple(input_size), "backend": backend, "levels": levels})
        n = len(encoder.meta.strides) if levels is None else int(levels)

        def run(x: torch.Tensor) -> list[torch.Tensor]:
            with torch.no_grad():
                return encoder(x.contiguous(), levels=n)

        return CompiledEncoder("openvino", run, n, tuple(input_size))

    return compile_encoder


@needs_openvino
def test_openvino_filled_cache_equals_the_torch_filled_cache(tiny_forest_log, encoder, tmp_path):
    log = Log.open(tiny_forest_log)
    positions = [0, 1, 2, 3, 4]
    key = feature_key(DEFAULT_ENCODER, None, *SIZE)
    by_torch = FeatureCache(log, key, tmp_path / "torch", backend="torch")
    by_torch.ensure(encoder, positions, *SIZE, progress=False)
    runner = FeatureEncoder(encoder, SIZE, "openvino", cache_dir=tmp_path / "compiled")
    by_ov = FeatureCache(log, key, tmp_path / "ov", backend="openvino")
    by_ov.ensure(runner, positions, *SIZE, progress=False)
    # the backend is not in the key: both caches are the same folder name
    assert by_ov.key == by_torch.key and by_ov.folder.name == by_torch.folder.name
    assert runner.compiled is not None and runner.compiled.backend == "openvino"
    every = len(encoder.meta.strides)
    assert runner.compiled.levels == every  # the cache stores every level
    for p in positions:
        a, b = by_torch.load(p), by_ov.load(p)
        assert len(a) == len(b) == every
        for fa, fb in zip(a, b, strict=True):
            assert fa.shape == fb.shape
            # float16 storage: equal up to one float16 step of the feature's size
            tol = 1e-3 * max(1.0, float(fa.abs().max()))
            assert float((fa - fb).abs().max()) <= tol
    # and the float32 features themselves, before storage, agree to float rounding
    images = [log.load_image(p) for p in positions[:2]]
    want = encode_images(encoder, images, SIZE)
    got = runner(images)
    for fa, fb in zip(want, got, strict=True):
        assert float((fa - fb).abs().max()) <= 1e-4 * max(1.0, float(fa.abs().max()))


def test_one_compile_per_build_with_every_level_and_none_when_all_cached(
    tiny_forest_log, encoder, tmp_path, monkeypatch
):
    calls: list[dict[str, object]] = []
    monkeypatch.setattr(features, "compile_encoder", fake_compiler(calls))
    log = Log.open(tiny_forest_log)
    key = feature_key(DEFAULT_ENCODER, None, *SIZE)
    cache = FeatureCache(log, key, tmp_path, backend="openvino")
    cache.ensure(encoder, [0, 1], *SIZE, progress=False)
    assert calls == [{"size": SIZE, "backend": "openvino", "levels": None}]
    # a later call on the same encoder (the calibration's held-out frames) reuses it
    cache.ensure(encoder, [0, 1, 2], *SIZE, progress=False)
    assert len(calls) == 1 and cache.has(2)
    # a build with every frame cached compiles nothing
    again = FeatureCache(log, key, tmp_path, backend="openvino")
    again.ensure(encoder, [0, 1, 2], *SIZE, progress=False)
    assert len(calls) == 1
    assert len(again.load(2)) == len(encoder.meta.strides)


def test_a_run_compiles_once_for_all_logs_and_the_calibration(
    tiny_forest_log, tmp_path, monkeypatch
):
    calls: list[dict[str, object]] = []
    monkeypatch.setattr(features, "compile_encoder", fake_compiler(calls))
    logs = []
    for name in ("a", "b"):  # two logs, so two caches
        shutil.copytree(tiny_forest_log, tmp_path / name)
        logs.append(tmp_path / name)
    # frames held back for the calibration: its fit fills their features later
    cfg = small_config(backend="openvino", cache_dir=tmp_path / "cache")
    cfg.calibration = CalibrationConfig(holdout_every=4)
    train(cfg, logs, tmp_path / "run", progress=False)
    assert calls == [{"size": (128, 96), "backend": "openvino", "levels": None}]
    folders = list((tmp_path / "cache").glob("*/features/*"))
    assert len(folders) == 2
    assert all(len(list(f.glob("*.safetensors"))) == 12 for f in folders)


def test_feature_encoder_resolves_auto_and_refuses_openvino_off_the_cpu(encoder, monkeypatch):
    # the suite pins "auto" to torch (tests/conftest.py)
    assert FeatureEncoder(encoder, SIZE, "auto").backend == "torch"
    monkeypatch.setenv("VSTRONG_ENCODER_BACKEND", "openvino")
    assert FeatureEncoder(encoder, SIZE, "auto").backend == "openvino"
    # off the CPU auto is torch, whatever the pin: the graph runs on the CPU only
    assert FeatureEncoder(encoder, SIZE, "auto", device="cuda").backend == "torch"
    with pytest.raises(BackendError, match="runs the encoder on the CPU, not cuda"):
        FeatureEncoder(encoder, SIZE, "openvino", device="cuda")
    with pytest.raises(UnknownBackendError, match="unknown backend 'onnx'"):
        FeatureEncoder(encoder, SIZE, "onnx")


def test_backend_config_key_checks_and_old_configs_read_as_auto(monkeypatch):
    cfg = small_config()
    assert cfg.backend == "auto"
    assert config_from_dict(cfg.to_dict()) == cfg
    assert config_from_dict(small_config(backend="torch").to_dict()).backend == "torch"
    old = cfg.to_dict()
    del old["backend"]  # a config.yaml written before the key existed
    assert config_from_dict(old) == cfg
    with pytest.raises(ConfigError, match="backend: expected a string, got 3"):
        config_from_dict({**old, "backend": 3})

    bad = small_config(backend="tensorrt")
    with pytest.raises(ConfigError) as err:
        bad.validate()
    assert str(err.value) == (
        "--config.backend must be one of auto, torch, openvino, got 'tensorrt' (config key backend)"
    )
    with pytest.raises(ConfigError, match=re.escape("openvino runs the encoder on the CPU")):
        small_config(backend="openvino", device="cuda").validate()
    small_config(backend="auto", device="cuda").validate()  # auto is torch there

    # asked for but not installed: refused before any work, naming the flag or the pin
    from vstrong.utils import optional

    real = optional.package_version
    monkeypatch.setattr(optional, "package_version", lambda n: None if n == "openvino" else real(n))
    with pytest.raises(ConfigError, match=r"--config.backend openvino needs .*openvino"):
        check_can_train(small_config(backend="openvino"))
    monkeypatch.setenv("VSTRONG_ENCODER_BACKEND", "openvino")
    with pytest.raises(ConfigError, match="VSTRONG_ENCODER_BACKEND=openvino needs"):
        check_can_train(small_config())
    monkeypatch.setenv("VSTRONG_ENCODER_BACKEND", "tensorrt")
    with pytest.raises(UnknownBackendError, match="VSTRONG_ENCODER_BACKEND='tensorrt'"):
        check_can_train(small_config())
    monkeypatch.setenv("VSTRONG_ENCODER_BACKEND", "torch")
    check_can_train(small_config(backend="torch"))
    check_can_train(dataclasses.replace(small_config(), backend="auto"))


def test_encode_images_refuses_more_levels_than_compiled(tiny_forest_log, encoder):
    calls: list[dict[str, object]] = []
    compiled = fake_compiler(calls)(encoder, SIZE, "openvino", levels=1)
    image = Log.open(tiny_forest_log).load_image(0)
    (finest,) = encode_images(encoder, [image], SIZE, levels=1, compiled=compiled)
    assert finest.shape[1] == encoder.meta.channels[0]
    with pytest.raises(ValueError, match="compiled encoder has 1 levels, 3 asked for"):
        encode_images(encoder, [image], SIZE, compiled=compiled)
