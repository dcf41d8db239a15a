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
        novel_biomes=("forest-novel",),
        novel_planning_runs=2,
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
    # The uncertainty: in-domain figures per biome, and the source model on the novel
    # world with each costmap policy (pixel figures the same, planning its own).
    for m in t1.values():
        assert 0 <= m["uncertainty_error_auroc"] <= 1 and 0 <= m["uncertainty_mean"] <= 1
        assert 0 <= m["uncertainty_high_traversable_share"] <= 1
    novel = result["novel"]["forest-novel"]
    assert list(novel) == ["ignore", "cost", "lethal", "unknown"]
    assert novel["ignore"]["novel_pixels"] > 0
    assert 0 <= novel["ignore"]["uncertainty_novel_auroc"] <= 1
    for policy, m in novel.items():
        assert m["planning_runs"] == 2, policy
        assert m["uncertainty_novel_auroc"] == novel["ignore"]["uncertainty_novel_auroc"]
        assert 0 <= m["success_rate"] <= 1
        assert m["collision_rate"] is None or 0 <= m["collision_rate"] <= 1
        assert m["config"]["costmap"]["uncertainty_policy"] == policy
    assert len({m["report"] for m in novel.values()}) == 4  # an evaluation each
    slim = on_disk["novel"]["forest-novel"]
    assert (
        set(slim) == set(novel)
        and slim["lethal"]["success_rate"] == novel["lethal"]["success_rate"]
    )
    assert "planning_blocked" in slim["lethal"] and "config" not in slim["lethal"]
    assert (
        on_disk["table1"]["vstrong"]["desert"]["uncertainty_mean"]
        == t1["desert"]["uncertainty_mean"]
    )
    md = (tmp_path / "tables.md").read_text()
    assert "Table I" in md and "Table III" in md and "w/o mask (w=0)" in md
    assert "## Uncertainty (V-STRONG, in-domain)" in md and "## Novel obstacles" in md
    assert "| world | novel-object AUROC | errors AUROC | ignore | cost | lethal | unknown |" in md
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


def _metrics(**kw):
    base = {"auroc": 0.9, "ap": 0.9, "f1": 0.9, "collision_rate": 0.0, "success_rate": 1.0}
    return {**base, **kw}


def test_uncertainty_tables_render_their_figures():
    cfg = PaperConfig(biomes=("forest-trail",), novel_biomes=("forest-novel",))
    t1 = {
        "vstrong": {
            "forest-trail": _metrics(
                uncertainty_error_auroc=0.876,
                uncertainty_mean=0.107,
                uncertainty_high_traversable_share=0.0003,
            )
        }
    }
    novel = {
        "forest-novel": {
            "ignore": _metrics(uncertainty_novel_auroc=0.929, uncertainty_error_auroc=0.923),
            "cost": _metrics(collision_rate=0.25),
            "lethal": _metrics(success_rate=0.125, planning_blocked=14),
            "unknown": _metrics(collision_rate=None, success_rate=0.0),
        }
    }
    result = {"table1": t1, "table3": {}, "table4": {}, "seed_spread": {}, "novel": novel}
    md = render_markdown({**result, "seconds": 1.0}, cfg)
    assert "| forest-trail | 0.876 | 0.107 | 0.000 |" in md
    row = "| forest-novel | 0.929 | 0.923 | 0.000 (1.000) | 0.250 (1.000) | "
    assert row + "0.000 (0.125), 14 blocked | n/a (0.000) |" in md
    # Without a novel world (or without V-STRONG) those tables are left out.
    plain = render_markdown({**result, "novel": {}, "seconds": 1.0}, cfg)
    assert "## Novel obstacles" not in plain and "## Uncertainty" in plain
