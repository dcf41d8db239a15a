"""Shared harness for the table-driven bad-input CLI tests (``test_bad_input_*.py``).

Every case runs the real ``vstrong`` command in a process of its own, forked from a
server that has the CLI imported (so stray C-library lines on stderr and tracebacks are
seen exactly as a user sees them, without an interpreter start per case), and asserts the
CLI's promise for an input mistake: exit code 1, exactly one line on stderr that names the
file or flag, no traceback.
"""

from __future__ import annotations

import os
import subprocess
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from tests.support.zygote import fork_server


@dataclass
class CliResult:
    returncode: int
    stdout: str
    stderr: str


def run_vstrong(args: Sequence[str], cwd: Path | None = None, timeout: float = 300) -> CliResult:
    """Run ``vstrong ARGS`` in a process of its own, progress bars off.

    The process is forked from a server that has the CLI imported already
    (:mod:`tests.support.zygote`), which saves about 2 s per command; with
    ``VSTRONG_TEST_FRESH_PROCESS=1`` every command starts a fresh interpreter instead."""
    env = dict(os.environ, OMP_WAIT_POLICY="PASSIVE", OMP_NUM_THREADS="1")
    argv = [str(a) for a in args]
    if os.environ.get("VSTRONG_TEST_FRESH_PROCESS") == "1":
        proc = subprocess.run(
            [sys.executable, "-m", "vstrong.cli.main", *argv],
            capture_output=True,
            text=True,
            cwd=cwd,
            env=env,
            timeout=timeout,
        )
        return CliResult(proc.returncode, proc.stdout, proc.stderr)
    rc, out, err = fork_server().run(argv, cwd=cwd, env=env, timeout=timeout)
    return CliResult(rc, out, err)


def assert_one_line_error(result: CliResult, *names: str) -> str:
    """Exit 1, one stderr line, no traceback, and every string of ``names`` in that line
    (a file name, a flag, a dotted key). Returns the line."""
    err_lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert "Traceback" not in result.stderr, result.stderr
    assert result.returncode == 1, (result.returncode, result.stderr)
    assert len(err_lines) == 1, result.stderr
    line = err_lines[0]
    for name in names:
        assert name in line, (name, line)
    return line
