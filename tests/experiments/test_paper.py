"""`vstrong experiment paper` on a tiny configuration: every table is filled and written."""

import json

import pytest

from tests.support.training import small_config
from vstrong.experiments import PaperConfig, run_paper
from vstrong.experiments.paper import render_markdown


@pytest.mark.slow
def test_tiny_paper_run(tmp_path):
    cfg = PaperConfig(
        biomes=("forest-trail", "desert"),
        methods=("vstrong",),
        train_frames=8,
        test_frames=6,
        width=96,
        height=72,
        fewshot_frames=4,
        fewshot_epochs=1,
        ablation_weights=(0.0, 0.05),
        planning_runs=0,
        seeds=(0, 1),
        train=small_config(),
    )
    result = run_paper(tmp_path, cfg, progress=False)
    t1 = result["table1"]["vstrong"]
    assert set(t1) == {"forest-trail", "desert"} and all(0 <= m["auroc"] <= 1 for m in t1.values())
    assert set(result["table3"]["desert"]) == {"in-domain", "zero-shot", "few-shot"}
    assert set(result["table4"]) == {"w=0", "w=0.05"}
    # The default weight is not trained twice: Table IV reuses Table I's run.
    assert result["table4"]["w=0.05"]["forest-trail"] is t1["forest-trail"]
    # Seed spread: seed 0 is Table I's run, seed 1 a run of its own (other weights).
    spread = result["seed_spread"]
    assert spread["desert"]["0"] == t1["desert"]["auroc"]
    assert (tmp_path / "runs" / "vstrong-desert-s1" / "model.safetensors").is_file()
    w0 = (tmp_path / "runs" / "vstrong-desert" / "model.safetensors").read_bytes()
    w1 = (tmp_path / "runs" / "vstrong-desert-s1" / "model.safetensors").read_bytes()
    assert w0 != w1
    on_disk = json.loads((tmp_path / "tables.json").read_text())
    assert on_disk["seed_spread"]["desert"]["1"] == spread["desert"]["1"]
    assert on_disk["table1"]["vstrong"]["desert"]["auroc"] == t1["desert"]["auroc"]
    md = (tmp_path / "tables.md").read_text()
    assert "Table I" in md and "Table III" in md and "w/o mask (w=0)" in md
    assert "| seed 0 | seed 1 | mean | min |" in md
    assert md == render_markdown(result, cfg)
    page = (tmp_path / "index.html").read_text()
    assert "eval/vstrong-desert/report.html" in page
    # A rerun reuses every cached stage.
    before = sorted(p.stat().st_mtime for p in (tmp_path / "runs").rglob("model.safetensors"))
    run_paper(tmp_path, cfg, progress=False)
    after = sorted(p.stat().st_mtime for p in (tmp_path / "runs").rglob("model.safetensors"))
    assert before == after


def test_tables_say_which_loss_form_made_them():
    import dataclasses

    from vstrong.training import LossConfig

    empty = {"table1": {}, "table3": {}, "table4": {}, "seed_spread": {}, "seconds": 1.0}
    titles = {}
    for form in ("infonce", "paper"):
        cfg = PaperConfig()
        cfg = dataclasses.replace(
            cfg, train=dataclasses.replace(cfg.train, loss=LossConfig(form=form))
        )
        md = render_markdown(empty, cfg)
        titles[form] = md.splitlines()[0]
        assert titles[form].startswith("# vstrong paper experiments") and f"{form} loss" in md
        assert f"`--config.train.loss.form {form}`" in md
    assert "negatives alone" in render_markdown(empty, cfg) and titles["infonce"] != titles["paper"]
