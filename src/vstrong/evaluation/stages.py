"""What each stage of ``vstrong demo`` and ``vstrong experiment paper`` is keyed on.

A stage is reused only when its key is the same (:class:`vstrong.utils.stages.Stage`):
the key covers the stage's own settings and the keys of the stages it reads, so a
changed log size retrains every model trained on that log and re-evaluates every model
evaluated on it, and nothing else.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING, Any

from vstrong.utils.config import to_plain
from vstrong.utils.stages import Stage

if TYPE_CHECKING:
    from vstrong.evaluation.evaluate import EvalConfig
    from vstrong.sim import SimConfig
    from vstrong.training import TrainConfig

__all__ = ["adapt_stage", "eval_stage", "log_stage", "train_stage"]

# Object spec keys newer than the first cached logs, with the default that changes nothing.
_LATER_OBJECT_KEYS: dict[str, Any] = {"close_side": 0.0, "on_path": 0.0}

# Settings that cannot change a synthetic log's bytes (the simulator leaves them out of
# the log's own record for the same reason).
_SIM_EXECUTION = ("backend", "workers")


def log_stage(folder: str | os.PathLike[str], sim: SimConfig) -> Stage:
    """A synthetic log: the simulator config and the biome spec's content (an edited
    biome YAML is a different log), not where the spec was read from."""
    from vstrong.sim.biome import load_biome

    spec = dataclasses.asdict(load_biome(sim.biome))
    spec.pop("source", None)
    for obj in spec["objects"]:
        # Keys added to the spec later are left out at their default (a world without
        # them is unchanged), so logs cached before them keep their keys.
        for key, default in _LATER_OBJECT_KEYS.items():
            if obj.get(key) == default:
                del obj[key]
    settings = {k: v for k, v in dataclasses.asdict(sim).items() if k not in _SIM_EXECUTION}
    inputs = {"stage": "synthetic-log", "sim": to_plain(settings), "biome": to_plain(spec)}
    return Stage(folder, inputs, outputs=("log.yaml",))


def _versions() -> dict[str, int]:
    # Algorithm versions that change a model trained from the same config and logs.
    from vstrong.labels.config import LABELS_ALGORITHM_VERSION
    from vstrong.models.uncertainty import MEMORY_VERSION
    from vstrong.training.features import FEATURES_VERSION

    return {
        "labels": LABELS_ALGORITHM_VERSION,
        "features": FEATURES_VERSION,
        "memory": MEMORY_VERSION,
    }


_RUN_OUTPUTS = ("train_summary.json",)
# What an unfinished training run already holds (an interrupted run from before stage
# records existed is still recognised as a run and replaced).
_RUN_MARKERS = ("train_summary.json", "config.yaml", "state", "metrics.jsonl")


def train_stage(
    folder: str | os.PathLike[str],
    method: str,
    config: TrainConfig,
    logs: Sequence[Stage],
    extra: Mapping[str, Any] | None = None,
) -> Stage:
    """A training run of ``method`` with ``config`` on ``logs`` (their stages), plus any
    ``extra`` settings the method reads besides ``config``."""
    # the encoder backend computes the same features: a run is the same whichever ran it
    train = {k: v for k, v in to_plain(config).items() if k != "backend"}
    inputs = {
        "stage": "train",
        "method": method,
        "train": train,
        "logs": [s.key for s in logs],
        "versions": _versions(),
        "extra": to_plain(dict(extra or {})),
    }
    return Stage(folder, inputs, outputs=_RUN_OUTPUTS, markers=_RUN_MARKERS)


def adapt_stage(
    folder: str | os.PathLike[str], source: Stage, log: Stage, frames: int, epochs: int
) -> Stage:
    """A few-shot adaptation of the run of ``source`` on ``log``."""
    inputs = {
        "stage": "adapt",
        "source": source.key,
        "log": log.key,
        "frames": frames,
        "epochs": epochs,
        "versions": _versions(),
    }
    return Stage(folder, inputs, outputs=_RUN_OUTPUTS, markers=_RUN_MARKERS)


def eval_stage(
    folder: str | os.PathLike[str],
    run: Stage,
    log: Stage,
    config: EvalConfig,
    cameras: Sequence[str] | None = None,
) -> Stage:
    """An evaluation of the run of ``run`` on ``log`` with ``config`` (on a rig, of the
    ``cameras`` named; None: every camera)."""
    inputs: dict[str, Any] = {
        "stage": "evaluate",
        "run": run.key,
        "log": log.key,
        "eval": to_plain(config),
    }
    if cameras is not None:  # absent otherwise, so one-camera evaluations keep their keys
        inputs["cameras"] = list(cameras)
    return Stage(folder, inputs, outputs=("metrics.json",), markers=("metrics.json", "report.html"))
