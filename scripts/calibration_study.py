"""Calibrated costs on unseen synthetic worlds: the figures of the cost-calibration table.

For every biome: a 400-frame training log (world seed ``--seed``), V-STRONG trained on it
with ``vstrong train`` defaults (``--form`` picks the loss form), evaluated (pixel and
calibration metrics, no planning) on an unseen 60-frame world of the same biome (world
seed ``--seed + 1``, as the demo's validation log), once with the model's fitted
calibration and once with it removed (the old ``(1 - score) / 2``). Every stage is
content-keyed in ``--out``, so a rerun only redoes what changed.

    python scripts/calibration_study.py --out cal-study
    python scripts/calibration_study.py --out cal-study --form paper

Prints one row per biome and mapping and writes ``<out>/<tag>.json``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import shutil
from pathlib import Path
from typing import Any

import yaml

from vstrong.evaluation.evaluate import EvalConfig, PlanningEvalConfig, evaluate
from vstrong.evaluation.stages import eval_stage, log_stage, train_stage
from vstrong.methods import train_method
from vstrong.sim import SimConfig, synthesize
from vstrong.training import TrainConfig
from vstrong.utils.atomic import atomic_write_text
from vstrong.utils.stages import Stage

EVAL = EvalConfig(report_frames=2, planning=PlanningEvalConfig(runs=0))


def _log(out: Path, biome: str, frames: int, seed: int) -> Stage:
    sim = SimConfig(biome=biome, frames=frames, seed=seed)
    stage = log_stage(out / "logs" / f"{biome}-{frames}f-s{seed}", sim)
    if not stage.done():
        print(f"synthesising {biome} {frames} frames seed {seed}", flush=True)
        stage.begin()
        synthesize(sim, stage.folder, overwrite=True, progress=False)
        stage.finish()
    return stage


def _uncalibrated(run: Path, out: Path) -> Path:
    """A copy of the run's model files without its calibration (the old mapping)."""
    if out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True)
    shutil.copy2(run / "model.safetensors", out / "model.safetensors")
    doc = yaml.safe_load((run / "model.yaml").read_text())
    doc.pop("calibration", None)
    (out / "model.yaml").write_text(yaml.safe_dump(doc, sort_keys=False))
    return out


def _evaluate(model: Path, test: Stage, folder: Path, reuse: bool = True) -> dict[str, Any]:
    metrics = folder / "metrics.json"
    if not (reuse and metrics.is_file()):
        evaluate(model, test.folder, folder, EVAL, progress=False)
    return json.loads(metrics.read_text())


def _row(m: dict[str, Any]) -> dict[str, float | None]:
    classes = {c["name"]: c for c in m.get("class_costs", [])}
    trail = classes.get("trail")
    return {
        "auroc": m["auroc"],
        "ece": m["ece"],
        "obstacle_ge_0p5": m["nontraversable_cost_ge_0p5"],
        "drivable_ge_0p5": m["traversable_cost_ge_0p5"],
        "drivable_le_0p2": m["traversable_cost_le_0p2"],
        "trail_le_0p2": None if trail is None else trail["low_share"],
        "lethal_recall": m["lethal_recall"],
        "false_lethal": m["false_lethal_rate"],
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--biomes", nargs="+", default=["forest-trail", "desert", "grass-hills"])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--train-frames", type=int, default=400)
    ap.add_argument("--test-frames", type=int, default=60)
    ap.add_argument("--form", choices=["infonce", "paper"], default=None, help="loss.form")
    ap.add_argument("--holdout-every", type=int, default=None, help="calibration.holdout_every")
    ap.add_argument("--holdout-block", type=int, default=None, help="calibration.holdout_block")
    ap.add_argument(
        "--test-offsets",
        type=int,
        nargs="+",
        default=[1],
        help="test worlds: world seed --seed + each (1: the demo's validation world, 100: "
        "the paper experiment's)",
    )
    a = ap.parse_args()
    tc = TrainConfig()
    if a.form is not None:
        tc.loss = dataclasses.replace(tc.loss, form=a.form)
    if a.holdout_every is not None:
        tc.calibration.holdout_every = a.holdout_every
    if a.holdout_block is not None:
        tc.calibration.holdout_block = a.holdout_block
    cal = tc.calibration
    block = f"b{cal.holdout_block}" if cal.holdout_block != 1 else ""
    tag = f"{tc.loss.form}-h{cal.holdout_every}{block}-s{a.seed}"
    results: dict[str, Any] = {}
    for biome in a.biomes:
        train = _log(a.out, biome, a.train_frames, a.seed)
        name = f"{train.folder.name}-{tag}"
        run = train_stage(a.out / "runs" / name, "vstrong", tc, [train])
        if not run.done():
            print(f"training {name}", flush=True)
            run.begin()
            train_method("vstrong", tc, [train.folder], run.folder, progress=False)
            run.finish()
        fit = json.loads((run.folder / "train_summary.json").read_text()).get("calibration")
        for off in a.test_offsets:
            test = _log(a.out, biome, a.test_frames, a.seed + off)
            where = name if off == 1 else f"{name}-t{off}"
            ev = eval_stage(a.out / "eval" / where, run, test, EVAL)
            if not ev.done():
                ev.begin()
                evaluate(run.folder, test.folder, ev.folder, EVAL, progress=False)
                ev.finish()
            cal = _row(json.loads((ev.folder / "metrics.json").read_text()))
            raw_model = _uncalibrated(run.folder, a.out / "uncalibrated" / name)
            # Not reused: the copy follows the run, which a changed setting retrains.
            out = a.out / "eval-uncalibrated" / where
            raw = _row(_evaluate(raw_model, test, out, reuse=False))
            key = biome if off == 1 else f"{biome} (test world +{off})"
            results[key] = {"calibrated": cal, "uncalibrated": raw, "fit": fit}
    keys = list(next(iter(results.values()))["calibrated"])
    print(f"\n{tag}\n| biome | costs | " + " | ".join(keys) + " |")
    print("|---|---|" + "---|" * len(keys))
    for biome, r in results.items():
        for kind in ("uncalibrated", "calibrated"):
            vals = " | ".join("-" if r[kind][k] is None else f"{r[kind][k]:.3f}" for k in keys)
            print(f"| {biome} | {kind} | {vals} |")
    atomic_write_text(a.out / f"{tag}.json", json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
