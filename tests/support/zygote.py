"""A fork server for the CLI tests: ``vstrong`` commands in their own processes without
paying the interpreter start and the torch / OpenCV imports (about 2 s) for each one.

The server process imports the CLI and its heavy dependencies once, then forks one child
per command. The child is a real process of its own, as under ``subprocess.run``: its
file descriptors 0 / 1 / 2 are ``/dev/null`` and two files (so C-library lines on stderr
and Python tracebacks are seen exactly as a user sees them), its environment, working
directory and ``sys.argv`` are the request's, its locks, signals and exit status are its
own, and it runs what ``python -m vstrong.cli.main`` runs, ending with normal
interpreter shutdown (atexit handlers, non-daemon threads joined).

What a child inherits that a fresh interpreter would not: modules imported in the
server (nothing in the CLI reads the environment at import time) and the server's random
state (the CLI seeds what it draws). Nothing in the server starts a thread or an OpenMP
pool before forking, so the children are fork-safe.

Protocol (one request at a time): the parent writes a JSON line ``{"args", "cwd", "env",
"stdout", "stderr"}`` to the server's stdin; the server answers ``{"pid": N}`` at once and
``{"rc": N}`` when the child has exited (a child killed by signal S gives ``-S``, as
:class:`subprocess.Popen` does).
"""

from __future__ import annotations

import atexit
import contextlib
import importlib
import json
import os
import signal
import subprocess
import sys
import tempfile
import threading
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import IO, Any

# Modules every command needs; importing them here is the time each child saves.
PRELOAD = ("numpy", "torch", "cv2", "yaml", "tyro", "vstrong.cli.main")


def _preload() -> None:
    for name in PRELOAD:
        importlib.import_module(name)
    from vstrong.cli.main import COMMANDS

    # The command modules too (they import lazily in the CLI so that --help is fast);
    # a module that fails to import here fails in the child again, with its real message.
    for target, _ in COMMANDS.values():
        with contextlib.suppress(Exception):
            importlib.import_module(target.split(":")[0])


def _reply(obj: dict[str, Any]) -> None:
    sys.stdout.write(json.dumps(obj) + "\n")
    sys.stdout.flush()


def _become_command(request: dict[str, Any]) -> None:
    """In the forked child: take the request's files, environment and arguments, then run
    the CLI as ``python -m vstrong.cli.main`` would. Never returns to the server loop."""
    sys.stdout.flush()
    sys.stderr.flush()
    devnull = os.open(os.devnull, os.O_RDONLY)
    out = os.open(request["stdout"], os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
    err = os.open(request["stderr"], os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
    for src, dst in ((devnull, 0), (out, 1), (err, 2)):
        os.dup2(src, dst)
        os.close(src)
    os.environ.clear()
    os.environ.update(request["env"])
    if request.get("cwd"):
        os.chdir(request["cwd"])
    sys.argv = ["vstrong", *request["args"]]
    # What `python -m vstrong.cli.main` runs as __main__ (re-running the module through
    # runpy would warn that it is imported already).
    from vstrong.cli.main import main

    sys.exit(main())


def serve() -> None:
    _preload()
    for line in sys.stdin:
        request = json.loads(line)
        pid = os.fork()
        if pid == 0:
            _become_command(request)  # exits through SystemExit or an uncaught exception
        _reply({"pid": pid})
        _, status = os.waitpid(pid, 0)
        _reply({"rc": os.waitstatus_to_exitcode(status)})


class ForkServer:
    """The test process's end: starts the server on first use, one command at a time."""

    def __init__(self) -> None:
        self._proc: subprocess.Popen[str] | None = None
        self._lock = threading.Lock()

    def _server(self) -> subprocess.Popen[str]:
        if self._proc is None or self._proc.poll() is not None:
            env = dict(os.environ, OMP_WAIT_POLICY="PASSIVE", OMP_NUM_THREADS="1")
            root = str(Path(__file__).resolve().parents[2])
            self._proc = subprocess.Popen(
                [sys.executable, "-m", "tests.support.zygote"],
                stdin=subprocess.PIPE,
                stdout=subprocess.PIPE,
                text=True,
                cwd=root,
                env=env,
            )
            atexit.register(self.close)
        return self._proc

    def start(self) -> None:
        """Start the server now (it imports in the background while other tests run)."""
        self._server()

    def run(
        self,
        args: Sequence[str],
        cwd: str | os.PathLike[str] | None,
        env: Mapping[str, str],
        timeout: float,
    ) -> tuple[int, str, str]:
        """Run ``vstrong ARGS``; returns (exit status, stdout, stderr). A command still
        running after ``timeout`` seconds is killed and raises ``subprocess.TimeoutExpired``."""
        with self._lock, tempfile.TemporaryDirectory(prefix="vstrong-cli-") as tmp:
            out, err = Path(tmp, "stdout"), Path(tmp, "stderr")
            request = {
                "args": list(args),
                "cwd": None if cwd is None else str(cwd),
                "env": dict(env),
                "stdout": str(out),
                "stderr": str(err),
            }
            proc = self._server()
            assert proc.stdin is not None and proc.stdout is not None
            proc.stdin.write(json.dumps(request) + "\n")
            proc.stdin.flush()
            pid = json.loads(proc.stdout.readline())["pid"]
            rc = _read_with_timeout(proc.stdout, timeout, pid, args)
            return rc, out.read_text(errors="replace"), err.read_text(errors="replace")

    def close(self) -> None:
        if self._proc is not None and self._proc.poll() is None:
            assert self._proc.stdin is not None
            self._proc.stdin.close()
            try:
                self._proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self._proc.kill()
        self._proc = None


def _read_with_timeout(stream: IO[str], timeout: float, pid: int, args: Sequence[str]) -> int:
    answer: list[str] = []
    reader = threading.Thread(target=lambda: answer.append(stream.readline()), daemon=True)
    reader.start()
    reader.join(timeout)
    if reader.is_alive():
        os.kill(pid, signal.SIGKILL)  # the server then reaps it and answers
        reader.join()
        raise subprocess.TimeoutExpired(["vstrong", *args], timeout)
    return int(json.loads(answer[0])["rc"])


_SERVER = ForkServer()


def fork_server() -> ForkServer:
    """The test session's one fork server."""
    return _SERVER


if __name__ == "__main__":
    serve()
