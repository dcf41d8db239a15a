"""Held-out AUROC against training-log length: how short a drive the defaults learn from.

For every biome, length and seed: a synthetic training log of that many frames (world
seed = seed), V-STRONG trained on it with the given training settings (training seed =
seed), evaluated (pixel metrics, no planning) on an unseen 60-frame world of the same
biome (world seed = seed + 100). Every stage is content-keyed in ``--out``, so a rerun
with other settings only retrains and re-evaluates.

    python scripts/log_length_study.py --out study --lengths 60 120 200 400
    python scripts/log_length_study.py --out study --tag min200 --min-steps 200

Prints a table (mean / min AUROC over seeds per biome and length) and writes
``<out>/<tag>.json``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import statistics
import time
from pathlib import Path

from vstrong.evaluation.evaluate import EvalConfig, PlanningEvalConfig, evaluate
from vstrong.evaluation.stages import eval_stage, log_stage, train_stage
from vstrong.methods import train_method
from vstrong.sim import SimConfig, synthesize
from vstrong.training import TrainConfig
from vstrong.utils.atomic import atomic_write_text
from vstrong.utils.stages import Stage

EVAL = EvalConfig(report_frames=2, planning=PlanningEvalConfig(runs=0))


def _log(out: Path, biome: str, frames: int, seed: int, size: tuple[int, int]) -> Stage:
    sim = SimConfig(biome=biome, frames=frames, seed=seed, width=size[0], height=size[1])
    stage = log_stage(out / "logs" / f"{biome}-{frames}f-s{seed}", sim)
    if not stage.done():
        print(f"synthesising {biome} {frames} frames seed {seed}", flush=True)
        stage.begin()
        synthesize(sim, stage.folder, overwrite=True, progress=False)
        stage.finish()
    return stage


def _auroc(out: Path, tag: str, train: Stage, test: Stage, tc: TrainConfig) -> float:
    name = f"{train.folder.name}-{tag}"
    run = train_stage(out / "runs" / name, "vstrong", tc, [train])
    if not run.done():
        run.begin()
        train_method("vstrong", tc, [train.folder], run.folder, progress=False)
        run.finish()
    ev = eval_stage(out / "eval" / name, run, test, EVAL)
    if not ev.done():
        ev.begin()
        evaluate(run.folder, test.folder, ev.folder, EVAL, progress=False)
        ev.finish()
    return float(json.loads((ev.folder / "metrics.json").read_text())["auroc"])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--tag", default="defaults", help="name of this training setting")
    ap.add_argument("--biomes", nargs="+", default=["forest-trail", "desert", "grass-hills"])
    ap.add_argument("--lengths", nargs="+", type=int, default=[60, 120, 200, 400])
    ap.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    ap.add_argument("--test-frames", type=int, default=60)
    ap.add_argument("--size", nargs=2, type=int, default=[320, 240])
    ap.add_argument("--min-steps", type=int, default=None, help="optim.min_steps")
    ap.add_argument("--epochs", type=int, default=None, help="optim.epochs")
    ap.add_argument("--ema-warmup-steps", type=int, default=None)
    a = ap.parse_args()
    base = TrainConfig()
    optim = base.optim
    if a.min_steps is not None:
        optim = dataclasses.replace(optim, min_steps=a.min_steps)
    if a.epochs is not None:
        optim = dataclasses.replace(optim, epochs=a.epochs)
    base = dataclasses.replace(base, optim=optim)
    if a.ema_warmup_steps is not None:
        base = dataclasses.replace(base, ema_warmup_steps=a.ema_warmup_steps)
    size = (a.size[0], a.size[1])
    t0 = time.perf_counter()
    table: dict[str, dict[str, dict[str, float]]] = {}
    for biome in a.biomes:
        for seed in a.seeds:
            test = _log(a.out, biome, a.test_frames, seed + 100, size)
            for n in a.lengths:
                train = _log(a.out, biome, n, seed, size)
                tc = dataclasses.replace(base, seed=seed)
                auroc = _auroc(a.out, a.tag, train, test, tc)
                table.setdefault(biome, {}).setdefault(str(n), {})[str(seed)] = auroc
                print(f"{a.tag} {biome} {n} frames seed {seed}: AUROC {auroc:.3f}", flush=True)
    lines = [f"## {a.tag}: held-out AUROC, mean / min over seeds {a.seeds}", ""]
    lines.append("| biome | " + " | ".join(f"{n} frames" for n in a.lengths) + " |")
    lines.append("|---|" + "---|" * len(a.lengths))
    for biome, per in table.items():
        cells = []
        for n in a.lengths:
            vals = list(per[str(n)].values())
            cells.append(f"{statistics.mean(vals):.3f} / {min(vals):.3f}")
        lines.append(f"| {biome} | " + " | ".join(cells) + " |")
    md = "\n".join(lines)
    print(md)
    print(f"{time.perf_counter() - t0:.0f} s")
    record = {"tag": a.tag, "train": dataclasses.asdict(base), "auroc": table}
    atomic_write_text(a.out / f"{a.tag}.json", json.dumps(record, indent=2, default=str))
    atomic_write_text(a.out / f"{a.tag}.md", md + "\n")


if __name__ == "__main__":
    main()
