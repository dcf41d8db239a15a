"""Content hashes of (large) files and folders, computed once and remembered.

Caches keyed on a weights file's *content* (not its path) must not re-read gigabytes on
every run, so :func:`file_digest` remembers each result under the file's identity (resolved
path, size, modification and change time, inode): an unchanged file is hashed once per
machine; a file rewritten in place (same name, same size) gets a new change time and is
hashed again. The memo lives in ``$XDG_CACHE_HOME/vstrong/hashes`` (default
``~/.cache/vstrong/hashes``), one small file per entry, written atomically; where it cannot
be written (a read-only home) the hash is simply recomputed next time.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
from pathlib import Path

from vstrong.utils.atomic import atomic_write_text

_CHUNK = 1 << 20
_memo: dict[tuple[str, int, int, int, int], str] = {}


def hash_cache_dir() -> Path:
    """Where remembered file digests are kept."""
    base = os.environ.get("XDG_CACHE_HOME")
    root = Path(base).expanduser() if base else Path.home() / ".cache"
    return root / "vstrong" / "hashes"


def file_digest(path: str | os.PathLike[str]) -> str:
    """SHA-256 (hex) of a file's bytes, remembered under the file's identity."""
    p = Path(path).resolve()
    st = p.stat()
    ident = (str(p), st.st_size, st.st_mtime_ns, st.st_ctime_ns, st.st_ino)
    hit = _memo.get(ident)
    if hit is not None:
        return hit
    memo_file = hash_cache_dir() / (hashlib.sha256(repr(ident).encode()).hexdigest() + ".sha256")
    try:
        stored = memo_file.read_text(encoding="ascii").strip()
    except (OSError, UnicodeDecodeError):
        stored = ""
    if len(stored) == 64 and all(c in "0123456789abcdef" for c in stored):
        _memo[ident] = stored
        return stored
    h = hashlib.sha256()
    with open(p, "rb") as f:
        while chunk := f.read(_CHUNK):
            h.update(chunk)
    digest = h.hexdigest()
    _memo[ident] = digest
    # Not remembered on disk (read-only home): recomputed next run, still correct.
    with contextlib.suppress(OSError):
        atomic_write_text(memo_file, digest + "\n")
    return digest


def tree_digest(path: str | os.PathLike[str]) -> str:
    """SHA-256 (hex) of a file's content, or of a folder's: every regular file below it
    (hidden ones excluded), by relative path and content."""
    p = Path(path)
    if p.is_file():
        return file_digest(p)
    if not p.is_dir():
        raise FileNotFoundError(f"{p} does not exist")
    h = hashlib.sha256(b"vstrong-tree-1\n")
    for f in sorted(q for q in p.rglob("*") if q.is_file()):
        rel = f.relative_to(p)
        if any(part.startswith(".") for part in rel.parts):
            continue
        h.update(f"{rel.as_posix()}\0{file_digest(f)}\n".encode())
    return h.hexdigest()
