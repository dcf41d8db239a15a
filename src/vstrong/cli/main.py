"""``vstrong`` command: dispatches ``vstrong NAME [SUB] ...`` to one function per command.

Each command is a plain function whose typed parameters (and config dataclasses) tyro
turns into flags; its docstring is the ``--help`` text. Modules are imported only when
their command runs, so ``vstrong --help`` stays fast.
"""

from __future__ import annotations

import functools
import importlib
import io
import os
import re
import sys
import warnings

# Idle OpenMP threads spin by default and steal the other core on a shared 2-core machine:
# a decoder training step measured 1.75 s spinning vs 0.12 s passive under load. Must be
# set before torch initialises OpenMP, i.e. before any command module is imported.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
from collections.abc import Callable, Sequence
from typing import Any

import vstrong

# name -> ("module:function", one-line help). Multi-word names are nested commands.
COMMANDS: dict[str, tuple[str, str]] = {
    "info": ("vstrong.cli.info:info", "versions, available encoders / proposers, weight locations"),
    "logs check": ("vstrong.cli.logs:check", "validate a driving log folder and print a summary"),
    "logs ego-mask": ("vstrong.cli.logs:ego_mask", "ego masks of a log's cameras, with overlays"),
    "synth": ("vstrong.cli.synth:synth", "generate a synthetic off-road driving log"),
    "import rellis3d": ("vstrong.cli.importers:rellis3d", "import a RELLIS-3D sequence as a log"),
    "import rosbag": ("vstrong.cli.importers:rosbag", "import a ROS 1 / ROS 2 bag as a log"),
    "import folder": ("vstrong.cli.importers:folder", "import an image folder with poses as a log"),
    "labels": ("vstrong.cli.labels:labels", "compute footprint labels, mask proposals and samples"),
    "train": ("vstrong.cli.train:train", "train a traversability model on driving logs"),
    "adapt": ("vstrong.cli.train:adapt", "few-shot adapt a trained model to a new log"),
    "evaluate": (
        "vstrong.cli.evaluate:evaluate",
        "pixel metrics, costmaps, MPPI collision rate, report",
    ),
    "plan": ("vstrong.cli.evaluate:plan", "one frame's BEV costmap and MPPI plan, as a picture"),
    "predict": (
        "vstrong.cli.predict:predict",
        "cost images (16-bit PNG, NPY, overlays) for image files",
    ),
    "export": ("vstrong.cli.predict:export", "export a model as ONNX (image to cost)"),
    "replay": (
        "vstrong.cli.replay:replay",
        "run the live runtime over a log / bag into a ROS 2 MCAP bag of costmaps",
    ),
    "experiment paper": (
        "vstrong.cli.experiment:paper",
        "the paper's Tables I-IV on the synthetic biomes",
    ),
    "experiment online": (
        "vstrong.cli.experiment:online",
        "held-out AUROC against seconds of driving while learning online",
    ),
    "experiment real": (
        "vstrong.cli.experiment:real",
        "label quality and AUROC on real labelled frames (RELLIS-3D example layout)",
    ),
    "experiment rig": (
        "vstrong.cli.experiment:rig",
        "a camera rig against the front camera: per-camera AUROC, BEV coverage, MPPI",
    ),
    "ros1": ("vstrong.cli.ros1:ros1", "live ROS 1 node: camera + odometry in, costmap out"),
    "demo": (
        "vstrong.cli.evaluate:demo",
        "the main job: synthesise, label, train, evaluate, report",
    ),
}


def _usage() -> str:
    width = max(len(n) for n in COMMANDS) + 2
    lines = [
        f"vstrong {vstrong.__version__}: visual self-supervised traversability learning (V-STRONG)",
        "",
        "usage: vstrong COMMAND [options]     (vstrong COMMAND --help for its options)",
        "",
        "commands:",
    ]
    lines += [f"  {name:<{width}}{help_}" for name, (_, help_) in COMMANDS.items()]
    lines += [
        "",
        "options:",
        "  -h, --help     show this message",
        "  --version      print the version",
    ]
    return "\n".join(lines)


def _group_usage(group: str) -> str:
    """``vstrong GROUP --help``: the group's sub-commands."""
    subs = {n.split()[1]: help_ for n, (_, help_) in COMMANDS.items() if n.split()[0] == group}
    width = max(len(n) for n in subs) + 2
    lines = [
        f"usage: vstrong {group} COMMAND [options]     "
        f"(vstrong {group} COMMAND --help for its options)",
        "",
        "commands:",
    ]
    lines += [f"  {name:<{width}}{help_}" for name, help_ in subs.items()]
    return "\n".join(lines)


def _resolve(target: str) -> Callable[..., object]:
    module, func = target.split(":")
    return getattr(importlib.import_module(module), func)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``vstrong`` console script."""
    args = list(sys.argv[1:] if argv is None else argv)
    if not args or args[0] in ("-h", "--help", "help"):
        print(_usage())
        return 0
    if args[0] == "--version":
        print(f"vstrong {vstrong.__version__}")
        return 0
    # Longest matching command name first ("logs check" before "logs").
    for n_words in (2, 1):
        name = " ".join(args[:n_words])
        if len(args) >= n_words and name in COMMANDS:
            return run(name, args[n_words:])
    group = [n for n in COMMANDS if n.split()[0] == args[0]]
    if group and len(args) > 1 and args[1] in ("-h", "--help"):
        print(_group_usage(args[0]))
        return 0
    if group:
        print(
            f"vstrong {args[0]}: choose one of: {', '.join(n.split()[1] for n in group)}",
            file=sys.stderr,
        )
        return 2
    print(f"vstrong: unknown command {args[0]!r}\n\n{_usage()}", file=sys.stderr)
    return 2


def run(name: str, args: Sequence[str]) -> int:
    """Parse ``args`` for command ``name`` and run it; library errors become one line."""
    from vstrong.utils.errors import UserError

    func = _resolve(COMMANDS[name][0])
    try:
        # A command may pick its function from its arguments (`vstrong train schmid ...`
        # trains the method its first word names).
        select = getattr(func, "select", None)
        if select is not None:
            func, args = select(list(args))
        with warnings.catch_warnings():
            # A library warning is one line naming the command, like its errors, not
            # Python's "file:line: Category" with the source line under it.
            warnings.showwarning = _one_line_warning(name)
            result = _parse_and_call(func, list(args), f"vstrong {name}")
    except UsageError as e:
        print(f"vstrong {name}: error: {e} (vstrong {name} --help)", file=sys.stderr)
        return 1
    except (UserError, FileExistsError, FileNotFoundError) as e:
        # One line whatever the message holds (a YAML parser's error spans several, with
        # a caret picture), so a log keeps one line per mistake.
        print(f"vstrong {name}: error: {' '.join(str(e).split())}", file=sys.stderr)
        return 1
    except BrokenPipeError:
        # Output piped into `head` and the like: stop quietly, as Unix tools do.
        sys.stdout = open(os.devnull, "w")  # noqa: SIM115 - replaces the closed stream
        return 0
    except KeyboardInterrupt:
        print(
            f"vstrong {name}: interrupted; outputs are written atomically, rerun to resume",
            file=sys.stderr,
        )
        return 130
    return int(result) if isinstance(result, int) else 0


def _one_line_warning(name: str) -> Callable[..., None]:
    def show(message: Warning | str, *args: object, **kwargs: object) -> None:
        print(f"vstrong {name}: warning: {' '.join(str(message).split())}", file=sys.stderr)

    return show


class UsageError(Exception):
    """tyro refused the command line (a missing, unknown or mistyped flag); the message is
    its error box condensed to one line."""


def _parse_and_call(func: Callable[..., Any], args: list[str], prog: str) -> Any:
    """``tyro.cli(func, args)``, with tyro's multi-line error box (and exit 2) turned into
    a :class:`UsageError` of one line.

    tyro prints the box on ``sys.stderr`` and raises ``SystemExit(2)``; it has no stable
    hook for the message, so ``sys.stderr`` is captured until ``func`` starts (the
    command's own output is never captured) and the box is condensed. ``--help`` still
    prints and exits 0.
    """
    import tyro

    real = sys.stderr
    captured = io.StringIO()
    started = False

    @functools.wraps(func)
    def call(*a: Any, **kw: Any) -> Any:
        nonlocal started
        started = True
        sys.stderr = real
        real.write(captured.getvalue())  # anything tyro printed that was no error
        return func(*a, **kw)

    sys.stderr = captured
    try:
        return tyro.cli(call, args=args, prog=prog)
    except SystemExit as e:
        if started or e.code in (0, None):
            if not started:
                real.write(captured.getvalue())
            raise
        raise UsageError(condense_usage(captured.getvalue(), prog)) from None
    finally:
        sys.stderr = real


_CORNERS_TOP = "╭┏┌"
_CORNERS_BOTTOM = "╰┗└"
_SIDES = "│┃"
_RULES = set("─━ ")
_MARKUP = re.compile(r"\[/?[a-z_ ]+\]")


def _box_sections(text: str) -> tuple[str, list[list[str]]]:
    """(title, sections) of a rich box: the title of its top border, and the lines between
    its horizontal rules (inner indentation kept). Text outside a box is one section."""
    title = ""
    sections: list[list[str]] = [[]]
    for raw in text.splitlines():
        line = raw.rstrip()
        head = line.lstrip()[:1]
        if not head:
            continue
        if head in _CORNERS_TOP:
            title = line.strip().strip(_CORNERS_TOP + "╮┓┐─━ ")
            continue
        if head in _CORNERS_BOTTOM:
            continue
        if head in _SIDES:
            inner = line.lstrip()[1:]
            if inner and inner[-1] in _SIDES:
                inner = inner[:-1]
            inner = inner.rstrip()
            if inner and set(inner) <= _RULES:
                sections.append([])
                continue
            line = inner[1:] if inner.startswith(" ") else inner
        if line.strip():
            sections[-1].append(_MARKUP.sub("", line))
    return title, [s for s in sections if s]


def _flag(path: str) -> str:
    """``vehicle.track_width`` -> ``--vehicle.track-width`` (tyro's spelling of a field)."""
    return "--" + path.replace("_", "-")


def condense_usage(text: str, prog: str = "") -> str:
    """One line from tyro's error box ``text``: what is wrong, naming the flag (a value
    error of a nested config's field names that field's flag)."""
    title, sections = _box_sections(text)
    kept = [
        s
        for s in sections
        if not s[0].lstrip().startswith(("For full helptext", "Argument helptext"))
        and not (len(s) == 1 and prog and s[0].strip() == f"{prog} --help")
    ]
    parts: list[str] = []
    for section in kept:
        first = section[0].strip()
        if first.startswith("Missing from"):
            # Argument lines are indented once, their help twice.
            indent = min(len(x) - len(x.lstrip()) for x in section[1:]) if section[1:] else 0
            names = [x.strip() for x in section[1:] if len(x) - len(x.lstrip()) == indent]
            parts.append("missing required " + ", ".join(names))
            continue
        joined = " ".join(x.strip() for x in section)
        m = re.match(r"Error parsing (\S+?): (\w+): (.*)$", joined)
        if m and not m.group(1).startswith("-"):
            # A nested config's own check (its __post_init__) names the field, not the flag.
            parts.append(f"{_flag(m.group(1) + '.' + m.group(2))}: {m.group(3)}")
            continue
        m = re.match(r"Error parsing (\S+?): (.*)$", joined)
        if m:
            name = m.group(1)
            parts.append(f"{name if name.startswith('-') else _flag(name)}: {m.group(2)}")
            continue
        parts.append(joined)
    message = "; ".join(parts) or title or "the command line could not be parsed"
    return " ".join(message.split())


if __name__ == "__main__":
    sys.exit(main())
