"""``vstrong train [METHOD]`` and ``vstrong adapt``.

Every method of the registry (:mod:`vstrong.methods`) is trained the same way: ``vstrong
train METHOD --log L --out R`` (METHOD defaults to ``vstrong``), its flags are the fields
of the method's own config (``--config.*``), and a few short flags (``--lr``,
``--epochs`` ...) stand for the config keys the method's registry entry names, so a flag
either sets something the method uses or is refused; none is ignored.
"""

import dataclasses
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any

import tyro

from vstrong.logs.rig import open_cameras, parse_camera_list
from vstrong.methods import Method, get_method, method_names
from vstrong.training import adapt as adapt_run
from vstrong.utils.errors import ConfigError
from vstrong.utils.plain import to_plain

Logs = Annotated[list[Path], tyro.conf.arg(help="log folder(s) to train on, together")]


def _shortcut_flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def _config_flag(key: str) -> str:
    return "--config." + key.replace("_", "-")


def _expand(method: Method, args: list[str]) -> list[str]:
    """``--lr 0.01`` -> ``--config.optim.lr 0.01`` for the method's short flags."""
    table = {
        _shortcut_flag(k): _config_flag(v) for k, v in method.flags.items() if k not in _CHECKED
    }
    out = []
    for a in args:
        name, eq, value = a.partition("=")
        if name in table:
            out.append(table[name] + eq + value)
        else:
            out.append(a)
    return out


_CHECKED = ("proposer",)
"""Short flags kept as plain strings and set after parsing, so that a wrong value is the
one-line error of ``check_can_train`` (naming the flag and the known proposers) rather
than tyro's usage box for a Literal."""


def _with_key(config: Any, key: str, value: object) -> Any:
    """A copy of ``config`` with the dotted ``key`` set (nested configs may be frozen)."""
    head, _, rest = key.partition(".")
    new = _with_key(getattr(config, head), rest, value) if rest else value
    return dataclasses.replace(config, **{head: new})


def _refuse_ignored(method: Method, config: Any) -> None:
    """A value other than the default for a config key the method does not use."""
    now = to_plain(dataclasses.asdict(config))
    default = to_plain(dataclasses.asdict(method.config_class()))
    for key in method.ignored:
        a, b = now, default
        for part in key.split("."):
            a, b = a[part], b[part]
        if a != b:
            own = (
                f"; its epochs are --epochs ({_config_flag(method.flags['epochs'])})"
                if (key == "optim.epochs" and "epochs" in method.flags)
                else ""
            )
            raise ConfigError(f"{_config_flag(key)} is not used by method {method.name!r}{own}")


def _report(result: Any, out: Path) -> None:
    if getattr(result, "already_complete", False):
        # Nothing was trained: say so, with the finished run's loss (a rerun has none).
        print(
            f"{out}: the run is already complete ({result.steps} steps on {result.frames} "
            f"frames; final loss {result.final_loss:.4f}); nothing to train (--no-resume "
            "starts over)"
        )
        print(f"model: {out / 'model.safetensors'}")
        return
    print(
        f"trained {result.steps} steps on {result.frames} frames "
        f"(skipped {sum(result.skipped.values())}: {result.skipped or 'none'}) "
        f"in {result.seconds:.1f} s; final loss {result.final_loss:.4f}"
    )
    print(_calibration_line(out))
    print(f"model: {out / 'model.safetensors'}")


def _calibration_line(out: Path) -> str:
    """What the run's cost calibration rests on, from its ``train_summary.json``."""
    import json

    try:
        cal = json.loads((out / "train_summary.json").read_text())["calibration"]
    except (OSError, ValueError, KeyError):
        return "costs: no calibration recorded"
    if cal.get("source") != "isotonic":
        return f"costs: uncalibrated (1 - score) / 2 ({cal.get('reason', 'not fitted')})"
    where = "held-back frames" if cal.get("held_out") else "the training frames"
    return (
        f"costs: calibrated on {cal['frames']} {where} ({cal['traversable_pixels']} "
        f"traversable / {cal['not_traversable_pixels']} not-traversable pixels; ECE there "
        f"{cal['legacy_ece']:.3f} -> {cal['fit_ece']:.3f})"
    )


def _help(method: Method) -> str:
    shortcuts = ", ".join(
        f"{_shortcut_flag(k)} = {_config_flag(v)}" for k, v in method.flags.items()
    )
    return (
        f"Train {method.label} ({method.name}) on driving logs.\n\n"
        "Labels (footprints, mask proposals, samples) and encoder features are computed on "
        "demand and cached in each log folder (or --config.cache-dir), then reused by later "
        "runs. The run folder gets model.safetensors + model.yaml, config.yaml, "
        "metrics.jsonl and a resumable state/; rerunning the same command after an "
        "interruption resumes it. For several GPUs or nodes launch with torchrun (see "
        f"docs/training.md). Other methods: vstrong train METHOD --help, METHOD one of "
        f"{', '.join(method_names())} (docs/baselines.md).\n\n"
        f"Short flags: {shortcuts}.\n\n"
        "Args:\n"
        "    log: log folder(s) to train on, together.\n"
        "    out: run folder to write.\n"
        "    config: the method's full configuration (its defaults are the paper's).\n"
        "    proposer: mask proposer: classical, sam or none (--config.labels.proposer.name).\n"
        "    cameras: a rig log's cameras to train on, separated by commas (default all of "
        "them; one decoder and z for the rig, batches mixing cameras).\n"
        "    no_resume: start over instead of continuing an interrupted run in --out: its "
        "state/ is deleted, but only if vstrong wrote it.\n"
        "    quiet: no progress bars.\n"
    )


def _command(method: Method) -> Callable[..., int]:
    """The ``vstrong train METHOD`` function: its flags are ``method.config_class``'s."""
    cls = method.config_class

    def command(
        log: Logs,
        out: Path,
        config: cls = cls(),  # type: ignore[valid-type]  # noqa: B008 - tyro reads the default as flags
        proposer: str | None = None,
        cameras: str | None = None,
        no_resume: bool = False,
        quiet: bool = False,
    ) -> int:
        _refuse_ignored(method, config)
        if proposer is not None:
            if "proposer" not in method.flags:
                raise ConfigError(f"--proposer is not used by method {method.name!r}")
            config = _with_key(config, method.flags["proposer"], proposer)
        # A rig log trains on every camera (or --cameras): one decoder and one z for the
        # rig, its cameras' frames shuffled into the same batches.
        logs = open_cameras(log, parse_camera_list(cameras))
        # Starting over (deleting out/state, and only a state vstrong wrote) happens inside
        # the run, under the run folder's lock.
        result = method.fit(config, logs, out, resume=not no_resume, progress=not quiet)
        _report(result, out)
        return 0

    command.__doc__ = _help(method)
    command.__name__ = f"train_{method.name}"
    return command


def _select(args: list[str]) -> tuple[Callable[..., int], list[str]]:
    """The method's command and the remaining arguments: ``vstrong train METHOD ...`` or
    (the older spelling) ``vstrong train ... --method METHOD``; V-STRONG by default."""
    name = "vstrong"
    if args and not args[0].startswith("-"):
        name, args = args[0], args[1:]
    elif "--method" in args:
        i = args.index("--method")
        if i + 1 < len(args):
            name, args = args[i + 1], args[:i] + args[i + 2 :]
    elif any(a.startswith("--method=") for a in args):
        i = next(i for i, a in enumerate(args) if a.startswith("--method="))
        name, args = args[i].partition("=")[2], args[:i] + args[i + 1 :]
    method = get_method(name)  # UnknownMethodError (a user error) names the known ones
    return _command(method), _expand(method, args)


train = _command(get_method("vstrong"))
train.select = _select  # type: ignore[attr-defined]


def adapt(
    checkpoint: Path,
    log: Path,
    out: Path,
    frames: int = 10,
    epochs: int = 2,
    lr: float | None = None,
    keep_z: bool = False,
    quiet: bool = False,
) -> int:
    """Few-shot adaptation: continue training a model on a few frames of a new log.

    The paper adapts with 10 frames for 2 epochs. Frames are evenly spaced over the log's
    labelled frames. The decoder continues from the checkpoint; the traversability vector
    z is re-initialised from the new log's first batch (with the paper's EMA alpha 0.999 a
    few adaptation steps cannot move the old environment's z while the decoder moves)
    unless --keep-z continues the checkpoint's z.

    Args:
        checkpoint: run folder of the trained model.
        log: log folder of the new environment (a rig adapts on every camera).
        out: run folder to write the adapted model to.
        frames: number of labelled frames to adapt on (per camera of a rig).
        epochs: passes over those frames.
        lr: learning rate (default: the checkpoint's).
        keep_z: continue the checkpoint's traversability vector (with the constant EMA
            alpha, no warm-up) instead of re-initialising it (the default).
        quiet: no progress bars.
    """
    result = adapt_run(
        checkpoint,
        log,
        out,
        frames=frames,
        epochs=epochs,
        lr=lr,
        progress=not quiet,
        reset_z=not keep_z,
    )
    print(
        f"adapted on {result.frames} frames, {result.steps} steps, "
        f"final loss {result.final_loss:.4f}; model: {out / 'model.safetensors'}"
    )
    return 0
