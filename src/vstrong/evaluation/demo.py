"""The main job (``vstrong demo`` / ``make demo``): synthesise train and validation logs,
label, train, evaluate and write the report."""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from vstrong.evaluation.evaluate import EvalConfig, evaluate
from vstrong.training import TrainConfig, train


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
    ``out/eval`` (metrics.json, report.html). Each stage reuses what an earlier,
    interrupted run already finished.
    """
    from vstrong.sim import SimConfig, synthesize
    from vstrong.sim.randomise import Randomisation

    config = config or DemoConfig()
    out = Path(out)
    t0 = time.perf_counter()
    logs = {}
    for name, frames, seed in (
        ("train", config.train_frames, config.seed),
        ("val", config.val_frames, config.seed + 1),
    ):
        path = out / "logs" / name
        if not (path / "log.yaml").is_file():
            _say(
                progress,
                f"[demo] synthesising {name} log: {config.biome}, {frames} frames, seed {seed}",
            )
            synthesize(
                SimConfig(
                    biome=config.biome,
                    frames=frames,
                    seed=seed,
                    width=config.width,
                    height=config.height,
                    ego_hood=config.ego_hood,
                    randomisation=Randomisation(enabled=config.randomise_train and name == "train"),
                ),
                path,
                overwrite=True,
                progress=progress,
            )
        logs[name] = path
    run = out / "run"
    if not (run / "train_summary.json").is_file():
        _say(progress, "[demo] labelling and training (labels and features are cached in the log)")
        train(config.train, [logs["train"]], run, progress=progress)
    _say(progress, "[demo] evaluating on the held-out log")
    metrics = evaluate(run, logs["val"], out / "eval", config.eval, progress=progress)
    metrics["demo_seconds"] = round(time.perf_counter() - t0, 1)
    (out / "eval" / "demo_summary.json").write_text(
        json.dumps(
            {
                k: metrics[k]
                for k in ("auroc", "ap", "f1", "collision_rate", "success_rate", "demo_seconds")
            },
            indent=2,
        )
    )
    return metrics


def _say(progress: bool, text: str) -> None:
    if progress:
        print(text, flush=True)
