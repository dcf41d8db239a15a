"""Atomic file and folder writes: temp file in the same folder, fsync, then rename.

An interrupted run leaves either the old file or the new one, never half a file, so
every stage can simply be rerun.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path


def atomic_write_bytes(path: str | os.PathLike[str], data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically (parent folders are created)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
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
        aside = Path(tempfile.mkdtemp(prefix=f".{final_dir.name}.old-", dir=final_dir.parent))
        aside.rmdir()
        os.replace(final_dir, aside)
        os.replace(tmp_dir, final_dir)
        shutil.rmtree(aside, ignore_errors=True)
    else:
        os.replace(tmp_dir, final_dir)
