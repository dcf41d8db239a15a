"""A baseline run interrupted mid-way and resumed equals an uninterrupted one, bitwise
(the Trainer's resumable state holds the optimiser and the steps' random generators)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from vstrong.baselines import BaselineConfig, BaselineTrainer, SchmidConfig, SeoConfig
from vstrong.labels import LabelConfig, ProposerConfig
from vstrong.models import ModelConfig
from vstrong.training import StopTraining
from vstrong.training.trainer import stop_after


def _config(cache: Path) -> BaselineConfig:
    return BaselineConfig(
        model=ModelConfig(input_width=128, input_height=96),
        labels=LabelConfig(proposer=ProposerConfig(name="none")),
        cache_dir=cache,
        checkpoint_every=3,
        schmid=SchmidConfig(epochs=2),  # flips draw from the generator every step
        seo=SeoConfig(epochs=1, crop_size=(64, 48)),  # so do the augmented views
    )


@pytest.mark.parametrize("method", ["schmid", "seo"])
@pytest.mark.slow
def test_interrupted_baseline_resumes_to_the_uninterrupted_weights(
    method: str, tiny_forest_log: Path, tmp_path: Path
) -> None:
    torch.set_num_threads(2)
    cfg = _config(tmp_path / "cache")
    # Fill the label and feature caches first: every run below then reads the same cached
    # features (a run that computes them differs from later ones in the last bits).
    BaselineTrainer(method, cfg, [tiny_forest_log], tmp_path / "warm", progress=False).run()
    full = tmp_path / "full"
    done = BaselineTrainer(method, cfg, [tiny_forest_log], full, progress=False).run()
    part = tmp_path / "part"
    trainer = BaselineTrainer(method, cfg, [tiny_forest_log], part, progress=False)
    trainer.after_step = stop_after(4)  # between two checkpoints: the hook writes one
    with pytest.raises(StopTraining):
        trainer.run()
    assert not (part / "model.safetensors").exists()
    assert (part / "state" / "trainer.safetensors").is_file()
    resumed = BaselineTrainer(method, cfg, [tiny_forest_log], part, progress=False).run()
    assert resumed.resumed_from == 4 and resumed.steps == done.steps > 4
    assert resumed.final_loss == done.final_loss
    a, b = load_file(str(full / "model.safetensors")), load_file(str(part / "model.safetensors"))
    assert a.keys() == b.keys()
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=0, atol=0, msg=k)
    lines = (part / "metrics.jsonl").read_text().splitlines()
    assert lines == (full / "metrics.jsonl").read_text().splitlines()
    assert [json.loads(x)["step"] for x in lines] == list(range(1, done.steps + 1))
    summary = json.loads((part / "train_summary.json").read_text())
    assert summary["method"] == method and summary["resumed_from"] == 4
