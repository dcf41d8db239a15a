"""Atomic file and folder writes: temp file in the same folder, fsync, then rename; and
an exclusive lock per output so two writers of one output never mix.

An interrupted run leaves either the old file or the new one, never half a file, so
every stage can simply be rerun. Files and folders get the permissions any other tool
would give them (0666 / 0777 less the umask), not the private 0600 / 0700 of
``tempfile``'s defaults.
"""

from __future__ import annotations

import os
import secrets
import shutil
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from vstrong.utils.errors import UserError

try:
    import fcntl
except ImportError:  # not POSIX: writers are not locked against each other
    fcntl = None  # type: ignore[assignment]


class OutputBusyError(UserError):
    """Another writer (process or thread) holds the lock of the same output."""


def _create_exclusive(parent: Path, prefix: str, suffix: str) -> tuple[int, Path]:
    # os.open with mode 0o666 lets the kernel apply the umask (and default ACLs), which
    # mkstemp's fixed 0o600 would not.
    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_CLOEXEC", 0)
    for _ in range(100):
        path = parent / f"{prefix}{secrets.token_hex(6)}{suffix}"
        try:
            return os.open(path, flags, 0o666), path
        except FileExistsError:
            continue
    raise FileExistsError(f"cannot create a temporary file in {parent}")


def make_temp_dir(parent: str | os.PathLike[str], prefix: str) -> Path:
    """Create a new uniquely named folder in ``parent``, mode 0777 less the umask."""
    parent = Path(parent)
    for _ in range(100):
        path = parent / f"{prefix}{secrets.token_hex(6)}"
        try:
            os.mkdir(path, 0o777)
            return path
        except FileExistsError:
            continue
    raise FileExistsError(f"cannot create a temporary folder in {parent}")


def atomic_write_bytes(path: str | os.PathLike[str], data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically (parent folders are created)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = _create_exclusive(path.parent, f".{path.name}.", ".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def atomic_write_text(path: str | os.PathLike[str], text: str) -> Path:
    """Write UTF-8 ``text`` to ``path`` atomically."""
    return atomic_write_bytes(path, text.encode("utf-8"))


def replace_dir(tmp_dir: Path, final_dir: Path) -> None:
    """Move a fully written folder into place, replacing an existing one.

    The old folder is first renamed aside, so at every instant ``final_dir`` is either
    the complete old folder or the complete new one (a crash between the two renames
    leaves the old one under ``.<name>.old-*``, which the next write removes).
    """
    final_dir = Path(final_dir)
    for stale in final_dir.parent.glob(f".{final_dir.name}.old-*"):
        shutil.rmtree(stale, ignore_errors=True)
    if final_dir.exists():
        aside = make_temp_dir(final_dir.parent, f".{final_dir.name}.old-")
        aside.rmdir()
        os.replace(final_dir, aside)
        os.replace(tmp_dir, final_dir)
        shutil.rmtree(aside, ignore_errors=True)
    else:
        os.replace(tmp_dir, final_dir)


def lock_file(target: str | os.PathLike[str]) -> Path:
    """The lock file of an output: ``.<name>.lock`` beside it."""
    target = Path(target)
    return target.parent / f".{target.name}.lock"


# Lock files held by this process: absolute path -> (thread id, nesting depth). flock
# conflicts between two opens of one file even in one process, so a thread that already
# holds an output (synthesize, then its LogWriter) must not lock it again.
_held: dict[str, tuple[int, int]] = {}
_held_guard = threading.Lock()


@contextmanager
def output_lock(target: str | os.PathLike[str]) -> Iterator[Path]:
    """Hold the exclusive lock of output ``target`` (a file or folder) for the block.

    The lock is an ``flock`` on ``.<name>.lock`` beside the output, which holds the
    holder's PID and is removed on release; the kernel drops the lock when its holder dies,
    so a crashed writer never blocks the next one. Raises :class:`OutputBusyError` at once,
    naming the holder's PID, when another process or thread holds it. The same thread may
    nest. The parent folder is created. Yields the lock file's path.
    """
    target = Path(target)
    lock = lock_file(target)
    lock.parent.mkdir(parents=True, exist_ok=True)
    key = os.path.abspath(lock)
    me = threading.get_ident()
    with _held_guard:
        holder = _held.get(key)
        if holder is not None and holder[0] != me:
            raise OutputBusyError(
                f"{target} is being written by another thread of this process "
                f"(PID {os.getpid()}); lock file {lock}"
            )
        if holder is not None:
            _held[key] = (me, holder[1] + 1)
    if holder is not None:
        try:
            yield lock
        finally:
            with _held_guard:
                _held[key] = (me, _held[key][1] - 1)
        return
    fd = _acquire(lock, target)
    with _held_guard:
        _held[key] = (me, 1)
    try:
        yield lock
    finally:
        with _held_guard:
            del _held[key]
        if fd is not None:
            # Unlink while still locked: a waiter that opened the old file sees it is gone.
            Path(lock).unlink(missing_ok=True)
            os.close(fd)


def _acquire(lock: Path, target: Path) -> int | None:
    if fcntl is None:
        return None
    for _ in range(20):
        fd = os.open(lock, os.O_RDWR | os.O_CREAT | getattr(os, "O_CLOEXEC", 0), 0o666)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            pid = _read_pid(fd)
            os.close(fd)
            raise OutputBusyError(
                f"{target} is being written by another process (PID {pid}); wait for it "
                f"to finish or stop it (lock file {lock})"
            ) from None
        # The previous holder may have unlinked the file between our open and flock;
        # then this lock guards nothing and the open is retried.
        try:
            same = os.stat(lock).st_ino == os.fstat(fd).st_ino
        except FileNotFoundError:
            same = False
        if same:
            os.ftruncate(fd, 0)
            os.write(fd, f"{os.getpid()}\n".encode())
            return fd
        os.close(fd)
    raise OutputBusyError(f"{target}: cannot take the lock file {lock} (it keeps changing)")


def _read_pid(fd: int) -> str:
    try:
        text = os.pread(fd, 32, 0).decode("ascii", "replace").strip()
    except OSError:
        text = ""
    return text if text.isdigit() else "unknown"
