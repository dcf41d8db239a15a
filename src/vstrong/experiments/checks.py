"""Checks the experiments run on their configuration before any work, so that a value
that cannot work (a zero horizon, a negative rate) is one line naming its ``--config.*``
flag at once, not a failure minutes into a run."""

from __future__ import annotations

import math
import re

from vstrong.training import TrainConfig
from vstrong.utils.errors import ConfigError

_FLAG = re.compile(r"--[A-Za-z][\w.-]*")


def config_flag(prefix: str, key: str) -> str:
    """``("--config.train", "labels.footprint.horizon")`` ->
    ``--config.train.labels.footprint.horizon`` (tyro spells fields with hyphens)."""
    return f"{prefix}.{key.replace('_', '-')}"


def check_positive(value: object, flag: str, what: str = "a positive finite number") -> None:
    """Raise :class:`ConfigError` naming ``flag`` unless ``value`` is a finite number > 0."""
    ok = isinstance(value, int | float) and not isinstance(value, bool)
    if not (ok and math.isfinite(value) and value > 0):  # type: ignore[arg-type]
        raise ConfigError(f"{flag} must be {what}, got {value!r}")


def check_train(train: TrainConfig, prefix: str) -> None:
    """``train.validate()`` (its footprint labels too), with the flags its messages name (``--lr``,
    ``--config.loss.tau``: the ``vstrong train`` spellings) rewritten to the experiment's
    (``--config.train.optim.lr``, ``--config.train.loss.tau``)."""
    from vstrong.methods import get_method

    short = {
        "--" + name.replace("_", "-"): config_flag(prefix, key)
        for name, key in get_method("vstrong").flags.items()
    }

    def spelled(match: re.Match[str]) -> str:
        flag = match.group(0)
        if flag in short:
            return short[flag]
        if flag.startswith("--config."):
            return prefix + flag[len("--config") :]
        return flag

    try:
        train.validate()
    except ConfigError as e:
        # "(config key optim.lr)": the key inside the experiment's config is under train.
        key = prefix.removeprefix("--config.")
        text = re.sub(r"config key (?=\w)", f"config key {key}.", str(e))
        raise ConfigError(_FLAG.sub(spelled, text)) from None
