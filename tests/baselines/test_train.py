"""End to end on a tiny synthetic log: each baseline trains from the footprint labels,
separates traversable from non-traversable terrain better than chance, and its
checkpoint round-trips through ``load_checkpoint`` (also behind the Predictor)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml
from sklearn.metrics import roc_auc_score

from vstrong.baselines import SchmidConfig, SchmidModel, SeoConfig, SeoModel
from vstrong.baselines.config import BaselineConfig
from vstrong.inference.predictor import Predictor
from vstrong.labels import LabelConfig, ProposerConfig
from vstrong.logs import Log
from vstrong.methods import (
    METHODS,
    UnknownMethodError,
    load_checkpoint,
    method_names,
    method_of,
    train_method,
)
from vstrong.models import CheckpointError, ModelConfig, TraversabilityModel, save_model
from vstrong.training import TrainConfig

SMALL = ModelConfig(input_width=128, input_height=96)


def _config(cache: Path) -> TrainConfig:
    # the baselines use no mask proposals: skip them to keep the test fast
    labels = LabelConfig(proposer=ProposerConfig(name="none"))
    return TrainConfig(model=SMALL, labels=labels, cache_dir=cache)


SCHMID = SchmidConfig(epochs=20)
SEO = SeoConfig(epochs=6, crop_size=(64, 48))


@pytest.fixture(scope="module")
def runs(tiny_forest_log, tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("baselines")
    torch.set_num_threads(2)
    out = {}
    cfg = _config(root / "cache")
    for method, kw in (("schmid", {"schmid": SCHMID}), ("seo", {"seo": SEO})):
        out[method] = root / method
        result = train_method(method, cfg, [tiny_forest_log], out[method], progress=False, **kw)
        assert result.frames > 0 and result.steps > 0
    return out


def _auroc(model: torch.nn.Module, log_path: Path) -> float:
    log = Log.open(log_path)
    pred = Predictor(model)
    scores, labels = [], []
    for i in range(len(log)):
        trav = log.meta.ontology.traversability(log.load_label(i))
        s = pred(log.load_image(i)).score
        keep = trav >= 0
        scores.append(s[keep])
        labels.append(trav[keep] == 1)
    y = np.concatenate(labels)
    assert 0 < y.mean() < 1
    return float(roc_auc_score(y, np.concatenate(scores)))


@pytest.mark.parametrize("method", ["schmid", "seo"])
@pytest.mark.slow
def test_baseline_separates_the_toy_scene(runs, tiny_forest_log, method):
    model = load_checkpoint(runs[method])
    auroc = _auroc(model, tiny_forest_log)
    print(f"{method} tiny-log AUROC {auroc:.3f}")
    assert auroc > 0.65


@pytest.mark.parametrize("method", ["schmid", "seo"])
@pytest.mark.slow
def test_run_folder_layout_and_recorded_method(runs, method):
    run = runs[method]
    for name in (
        "model.safetensors",
        "model.yaml",
        "config.yaml",
        "metrics.jsonl",
        "train_summary.json",
    ):
        assert (run / name).is_file(), name
    assert method_of(run) == method
    doc = yaml.safe_load((run / "model.yaml").read_text())
    assert doc["method"] == method and doc["model"]["input_width"] == 128
    from safetensors import safe_open

    with safe_open(str(run / "model.safetensors"), framework="pt") as f:
        assert f.metadata()["method"] == method
    cfg = BaselineConfig.from_dict(yaml.safe_load((run / "config.yaml").read_text()))
    assert cfg.model.input_height == 96 and cfg.labels.proposer.name == "none"
    lines = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    summary = json.loads((run / "train_summary.json").read_text())
    assert len(lines) == summary["steps"] and summary["method"] == method
    # training made progress on its own objective
    first, last = np.mean([x["loss"] for x in lines[:3]]), np.mean([x["loss"] for x in lines[-3:]])
    assert last < first


@pytest.mark.parametrize("method", ["schmid", "seo"])
@pytest.mark.slow
def test_checkpoint_round_trip_gives_identical_outputs(runs, tmp_path, method):
    model = load_checkpoint(runs[method])
    assert isinstance(model, SchmidModel if method == "schmid" else SeoModel)
    assert not model.training and model.input_size == (128, 96)
    torch.manual_seed(0)
    x = torch.randn(2, 3, 96, 128)
    with torch.no_grad():
        a = model(x)
    assert a.shape == (2, 96, 128)
    assert float(a.min()) >= -1 and float(a.max()) <= 1
    from vstrong.baselines import save_baseline

    save_baseline(model, tmp_path / "copy")
    again = load_checkpoint(tmp_path / "copy" / "model.safetensors")
    with torch.no_grad():
        assert torch.equal(again(x), a)
        # channels-last input, as the Predictor gives it, changes nothing
        cl = again(x.contiguous(memory_format=torch.channels_last))
    assert torch.allclose(cl, a, atol=1e-5)


@pytest.mark.slow
def test_schmid_calibration_puts_training_trajectory_at_low_cost(runs):
    model = load_checkpoint(runs["schmid"])
    summary = json.loads((runs["schmid"] / "train_summary.json").read_text())
    assert float(model.error_scale) == pytest.approx(summary["error_scale"], rel=1e-6)
    e = torch.tensor([0.0, summary["error_scale"], 1e9])
    s = model.score_from_error(e)
    assert torch.allclose(s, torch.tensor([1.0, 0.0, -1.0]), atol=1e-6)


@pytest.mark.slow
def test_schmid_feature_variant_trains_and_loads(tiny_forest_log, tmp_path):
    cfg = _config(tmp_path / "cache")
    out = tmp_path / "feat"
    train_method(
        "schmid",
        cfg,
        [tiny_forest_log],
        out,
        progress=False,
        schmid=SchmidConfig(input="features", epochs=10),
    )
    model = load_checkpoint(out)
    assert isinstance(model, SchmidModel) and model.config.input == "features"
    assert float(model.feat_std.min()) > 0
    assert _auroc(model, tiny_forest_log) > 0.5


@pytest.mark.slow
def test_load_checkpoint_dispatches_vstrong_and_rejects_bad_folders(runs, tmp_path, effnet):
    v = TraversabilityModel(SMALL, encoder=effnet)
    # a model whose z was never set is refused on load: give it one
    v.update_z(torch.nn.functional.normalize(torch.randn(4, v.dim), dim=1))
    save_model(v, tmp_path / "v")
    assert method_of(tmp_path / "v") == "vstrong"
    assert isinstance(load_checkpoint(tmp_path / "v"), TraversabilityModel)
    assert METHODS == ("vstrong", "schmid", "seo") == method_names()[:3]

    with pytest.raises(CheckpointError, match="missing"):
        load_checkpoint(tmp_path / "nothing-here")
    bad = tmp_path / "bad"
    shutil.copytree(runs["seo"], bad)
    (bad / "model.safetensors").write_bytes(b"\x00garbage")
    with pytest.raises(CheckpointError, match="corrupt"):
        load_checkpoint(bad)
    (bad / "model.safetensors").unlink()
    with pytest.raises(CheckpointError, match="missing"):
        load_checkpoint(bad)
    mixed = tmp_path / "mixed"
    shutil.copytree(runs["seo"], mixed)
    shutil.copy(runs["schmid"] / "model.safetensors", mixed / "model.safetensors")
    with pytest.raises(CheckpointError, match="mixes two checkpoints"):
        load_checkpoint(mixed)
    unknown = tmp_path / "unknown"
    shutil.copytree(runs["seo"], unknown)
    doc = yaml.safe_load((unknown / "model.yaml").read_text())
    doc["method"] = "magic"
    (unknown / "model.yaml").write_text(yaml.safe_dump(doc))
    with pytest.raises(UnknownMethodError, match="magic"):
        load_checkpoint(unknown)
    (unknown / "model.yaml").write_text("model: [unclosed")
    with pytest.raises(CheckpointError, match="corrupt"):
        method_of(unknown)
    with pytest.raises(UnknownMethodError):
        train_method("magic", _config(tmp_path), [], tmp_path / "x")


@pytest.mark.slow
def test_seo_flow_stays_float32_under_autocast(runs):
    model = load_checkpoint(runs["seo"])
    x = torch.randn(1, 3, 96, 128)
    with torch.no_grad():
        ref = model(x)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            low = model(x)
    assert low.dtype == torch.float32
    # only the encoder/projection run in bf16; the score stays close
    assert float((low - ref).abs().mean()) < 0.1


@pytest.mark.slow
def test_load_checkpoint_refuses_non_finite_baseline_tensors(runs, tmp_path):
    from safetensors import safe_open
    from safetensors.torch import load_file, save_file

    for method in ("schmid", "seo"):
        bad = tmp_path / method
        shutil.copytree(runs[method], bad)
        with safe_open(str(bad / "model.safetensors"), framework="pt") as f:
            meta = f.metadata()
        w = load_file(str(bad / "model.safetensors"))
        name = next(k for k, v in w.items() if v.is_floating_point())
        w[name] = w[name].clone()
        w[name].view(-1)[0] = float("nan")
        save_file(w, str(bad / "model.safetensors"), metadata=meta)
        with pytest.raises(CheckpointError, match=rf"{bad.name}/model\.safetensors.*NaN") as err:
            load_checkpoint(bad)
        assert "\n" not in str(err.value)
