"""The main job (``vstrong demo`` / ``make demo``): synthesise train and validation logs,
label, train, evaluate and write the report."""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from vstrong.evaluation.evaluate import EvalConfig, evaluate
from vstrong.evaluation.stages import log_stage, train_stage
from vstrong.training import TrainConfig, train
from vstrong.utils.atomic import atomic_write_text
from vstrong.utils.stages import Stage


@dataclass
class DemoConfig:
    """Sizes of the demo (defaults finish in a few minutes on 2 cores)."""

    biome: str = "forest-trail"
    train_frames: int = 400
    """400 frames at 10 Hz: a 120 m drive, 200 training steps (see PaperConfig.train_frames)."""
    val_frames: int = 60
    width: int = 320
    height: int = 240
    seed: int = 0
    """Train log seed; the validation log uses seed + 1 (a different world)."""
    ego_hood: bool = False
    """Render the own bonnet in the synthetic logs. Off: most real cameras see no bonnet,
    and a model that never saw the ground at the bottom of the image transferred worse
    (real-frame AUROC 0.70 with the hood, 0.81 without; docs/training.md)."""
    randomise_train: bool = True
    """Domain-randomise the training log's look (``SimConfig.randomisation``; the held-out
    log is the biome as written): the demo model is what a user starts from before the
    first real drive, and without it the forest-trail model ranked a real RELLIS-3D frame
    worse than chance (AUROC 0.35; docs/real-images.md)."""
    train: TrainConfig = field(default_factory=TrainConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)


def run_demo(
    out: str | Path, config: DemoConfig | None = None, progress: bool = True
) -> dict[str, Any]:
    """Run the whole pipeline into ``out``; returns the evaluation metrics.

    Layout: ``out/logs/{train,val}`` (synthetic logs), ``out/run`` (the model),
    ``out/eval`` (metrics.json, report.html). The logs and the model are reused from an
    earlier run into the same ``out`` only when they were made with the same settings
    (``<stage>.stage.json`` beside each records its key, see
    :mod:`vstrong.evaluation.stages`); an interrupted training run resumes. The evaluation
    always runs.
    """
    from vstrong.sim import SimConfig, synthesize
    from vstrong.sim.randomise import Randomisation

    config = config or DemoConfig()
    out = Path(out)
    t0 = time.perf_counter()
    logs: dict[str, Stage] = {}
    for name, frames, seed in (
        ("train", config.train_frames, config.seed),
        ("val", config.val_frames, config.seed + 1),
    ):
        sim = SimConfig(
            biome=config.biome,
            frames=frames,
            seed=seed,
            width=config.width,
            height=config.height,
            ego_hood=config.ego_hood,
            randomisation=Randomisation(enabled=config.randomise_train and name == "train"),
        )
        stage = log_stage(out / "logs" / name, sim)
        if not stage.done():
            _say(
                progress,
                f"[demo] synthesising {name} log: {config.biome}, {frames} frames, seed {seed}",
            )
            stage.begin()
            synthesize(sim, stage.folder, overwrite=True, progress=progress)
            stage.finish()
        logs[name] = stage
    run_stage = train_stage(out / "run", "vstrong", config.train, [logs["train"]])
    run = run_stage.folder
    if not run_stage.done():
        _say(progress, "[demo] labelling and training (labels and features are cached in the log)")
        run_stage.begin()
        train(config.train, [logs["train"].folder], run, progress=progress)
        run_stage.finish()
    _say(progress, "[demo] evaluating on the held-out log")
    metrics = evaluate(run, logs["val"].folder, out / "eval", config.eval, progress=progress)
    metrics["demo_seconds"] = round(time.perf_counter() - t0, 1)
    atomic_write_text(
        out / "eval" / "demo_summary.json",
        json.dumps(
            {
                k: metrics[k]
                for k in (
                    "auroc",
                    "ap",
                    "f1",
                    "ece",
                    "lethal_recall",
                    "collision_rate",
                    "success_rate",
                    "demo_seconds",
                )
            },
            indent=2,
        ),
    )
    return metrics


def _say(progress: bool, text: str) -> None:
    if progress:
        print(text, flush=True)
