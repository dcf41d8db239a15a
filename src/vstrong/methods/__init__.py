"""Every traversability method by name: the registry (:class:`Method`, the
:class:`MethodModel` protocol), training any method (:func:`train_method`) and its one
checkpoint writer / reader (:func:`save_checkpoint`, :func:`load_checkpoint`).

Adding a method takes a module that defines its model, config and fit function and a
:class:`Method`, plus one :func:`register_method` line here.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

from vstrong.logs import Log
from vstrong.methods.builtin import SCHMID, SEO, VSTRONG
from vstrong.methods.checkpoint import load_checkpoint, method_of, save_checkpoint
from vstrong.methods.registry import (
    Method,
    MethodModel,
    UnknownMethodError,
    get_method,
    method_names,
    method_of_model,
    register_method,
    unregister_method,
)
from vstrong.training.config import TrainConfig, check_can_train
from vstrong.training.trainer import TrainResult

register_method(VSTRONG)
register_method(SCHMID)
register_method(SEO)

METHODS: tuple[str, ...] = method_names()
"""The built-in methods; :func:`method_names` also lists those registered later."""


def train_method(
    method: str,
    config: TrainConfig,
    logs: Sequence[str | Path | Log],
    out: Path,
    progress: bool = True,
    resume: bool = True,
    **settings: Any,
) -> TrainResult:
    """Train ``method`` on ``logs`` into the run folder ``out``.

    ``config`` is a V-STRONG ``TrainConfig``: ``"vstrong"`` trains it as it is; another
    method takes its shared parts (model input, labels, optimiser, seed, device, caches,
    max_frames) plus its own settings, passed by its name (``schmid=SchmidConfig(...)``;
    defaults when absent).

    Raises:
        UnknownMethodError: ``method`` is not registered.
        ConfigError: a setting that makes no sense, before any work.
    """
    spec = get_method(method)
    unknown = set(settings) - {spec.name}
    if unknown:
        raise TypeError(f"train_method({method!r}) takes no settings {sorted(unknown)}")
    check_can_train(config)
    run_config = spec.from_train_config(config, settings.get(spec.name))
    return spec.fit(run_config, logs, Path(out), resume=resume, progress=progress)


__all__ = [
    "METHODS",
    "Method",
    "MethodModel",
    "UnknownMethodError",
    "get_method",
    "load_checkpoint",
    "method_names",
    "method_of",
    "method_of_model",
    "register_method",
    "save_checkpoint",
    "train_method",
    "unregister_method",
]
