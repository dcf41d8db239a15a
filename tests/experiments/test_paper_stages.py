"""`vstrong experiment paper` reuses a stage only when its settings are the same: a small
run followed by a larger one into the same --out recomputes what the sizes change."""

import dataclasses
import json

import pytest

from tests.support.training import small_config
from vstrong.experiments import PaperConfig, run_paper
from vstrong.experiments.paper import QUICK_SIZES
from vstrong.logs import Log


def _mtimes(root):
    names = ("log.yaml", "model.safetensors", "metrics.json")
    return {
        str(p.relative_to(root)): p.stat().st_mtime_ns
        for name in names
        for p in root.rglob(name)
        if "cache" not in p.parts and "state" not in p.parts
    }


@pytest.mark.slow
def test_other_sizes_recompute_and_an_identical_rerun_reuses(tmp_path):
    train = small_config()
    small = PaperConfig(
        biomes=("forest-trail",),
        methods=("vstrong",),
        train_frames=8,
        test_frames=6,
        width=96,
        height=72,
        ablation_weights=(train.loss.mask_weight,),
        planning_runs=0,
        seeds=(0,),
        novel_biomes=(),
        train=train,
    )
    run_paper(tmp_path, small, progress=False)
    first = _mtimes(tmp_path)
    assert set(first) == {
        "logs/forest-trail-train/log.yaml",
        "logs/forest-trail-test/log.yaml",
        "runs/vstrong-forest-trail/model.safetensors",
        "eval/vstrong-forest-trail/metrics.json",
    }
    assert len(Log.open(tmp_path / "logs" / "forest-trail-train")) == 8

    larger = dataclasses.replace(small, train_frames=10)
    run_paper(tmp_path, larger, progress=False)
    second = _mtimes(tmp_path)
    # The training log, the model trained on it and its evaluation are new; the test log
    # (same size, same seed) is reused.
    assert len(Log.open(tmp_path / "logs" / "forest-trail-train")) == 10
    for name in (
        "logs/forest-trail-train/log.yaml",
        "runs/vstrong-forest-trail/model.safetensors",
        "eval/vstrong-forest-trail/metrics.json",
    ):
        assert second[name] != first[name], name
    assert second["logs/forest-trail-test/log.yaml"] == first["logs/forest-trail-test/log.yaml"]
    summary = json.loads(
        (tmp_path / "runs" / "vstrong-forest-trail" / "train_summary.json").read_text()
    )
    assert summary, "the retrained run finished"

    # The same settings again: every stage is reused.
    run_paper(tmp_path, larger, progress=False)
    assert _mtimes(tmp_path) == second

    # Back to the small sizes: recomputed again, never the larger run's stages.
    run_paper(tmp_path, small, progress=False)
    assert len(Log.open(tmp_path / "logs" / "forest-trail-train")) == 8
    third = _mtimes(tmp_path)
    assert (
        third["runs/vstrong-forest-trail/model.safetensors"]
        != second["runs/vstrong-forest-trail/model.safetensors"]
    )


def test_each_uncertainty_policy_is_an_evaluation_of_its_own(tmp_path):
    from vstrong.evaluation.stages import eval_stage
    from vstrong.experiments.paper import _novel_eval_config
    from vstrong.utils.stages import Stage

    run, log = Stage(tmp_path / "run", {"run": 1}), Stage(tmp_path / "log", {"log": 1})
    cfg = PaperConfig()
    keys = {
        p: eval_stage(tmp_path / "e", run, log, _novel_eval_config(cfg, p)).key
        for p in ("ignore", "cost", "lethal", "unknown")
    }
    assert len(set(keys.values())) == 4
    assert _novel_eval_config(cfg, "cost").planning.runs == cfg.novel_planning_runs == 16
    fewer = dataclasses.replace(cfg, novel_planning_runs=4)
    assert (
        eval_stage(tmp_path / "e", run, log, _novel_eval_config(fewer, "cost")).key != keys["cost"]
    )


def test_quick_keeps_every_field_it_does_not_set():
    base = PaperConfig(biomes=("desert",), width=128, height=96, train_frames=999, seed=7)
    quick = PaperConfig.quick(base)
    assert quick.biomes == ("desert",) and (quick.width, quick.height, quick.seed) == (128, 96, 7)
    for name, value in QUICK_SIZES.items():
        assert getattr(quick, name) == value
    assert PaperConfig.quick() == dataclasses.replace(PaperConfig(), **QUICK_SIZES)


def test_quick_flag_honours_the_other_config_flags(tmp_path, monkeypatch, capsys):
    import vstrong.cli.experiment as cli_experiment
    from vstrong.cli.main import main

    seen = []

    def fake_run_paper(out, cfg, progress=True):
        seen.append(cfg)
        (out / "tables.md").parent.mkdir(parents=True, exist_ok=True)
        (out / "tables.md").write_text("# tables\n")
        return {"seconds": 0.0}

    monkeypatch.setattr(cli_experiment, "run_paper", fake_run_paper)
    args = ["experiment", "paper", "--out", str(tmp_path), "--quiet", "--quick"]
    assert main([*args, "--config.width", "64", "--config.train-frames", "500"]) == 0
    (cfg,) = seen
    assert cfg.width == 64  # honoured
    assert cfg.train_frames == QUICK_SIZES["train_frames"]  # --quick sets this one
    assert "# tables" in capsys.readouterr().out
