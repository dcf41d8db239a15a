"""Atomic writes keep the user's umask; output locks name their holder."""

from __future__ import annotations

import os
import stat
from pathlib import Path

import pytest

from vstrong.utils.atomic import atomic_write_bytes, atomic_write_text, replace_dir


@pytest.mark.parametrize("umask", [0o022, 0o002, 0o077])
def test_atomic_writes_follow_the_umask(tmp_path: Path, umask: int) -> None:
    old = os.umask(umask)
    try:
        a = atomic_write_bytes(tmp_path / "sub" / "a.bin", b"x")
        b = atomic_write_text(tmp_path / "b.txt", "y")
        atomic_write_text(b, "replaced")
    finally:
        os.umask(old)
    for p in (a, b):
        assert stat.S_IMODE(p.stat().st_mode) == 0o666 & ~umask, p
    assert b.read_text() == "replaced"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["b.txt", "sub"]  # no temp left


def test_temp_folders_follow_the_umask(tmp_path: Path) -> None:
    from vstrong.utils.atomic import make_temp_dir

    old = os.umask(0o027)
    try:
        d = make_temp_dir(tmp_path, ".x.tmp-")
    finally:
        os.umask(old)
    assert d.parent == tmp_path and d.name.startswith(".x.tmp-")
    assert stat.S_IMODE(d.stat().st_mode) == 0o750
    (d / "f").write_text("new")
    final = tmp_path / "final"
    final.mkdir()
    (final / "f").write_text("old")
    replace_dir(d, final)
    assert (final / "f").read_text() == "new"


def test_output_lock_is_exclusive_and_cleaned_up(tmp_path: Path) -> None:
    import threading

    from vstrong.utils.atomic import OutputBusyError, output_lock

    out = tmp_path / "deep" / "out"
    with output_lock(out) as lock:
        assert lock == tmp_path / "deep" / ".out.lock"
        assert lock.read_text().strip() == str(os.getpid())
        with output_lock(out):  # the same thread may nest (synthesize, then LogWriter)
            pass
        assert lock.exists()
        seen: list[BaseException] = []

        def other() -> None:
            try:
                with output_lock(out):
                    pass
            except OutputBusyError as e:
                seen.append(e)

        t = threading.Thread(target=other)
        t.start()
        t.join()
        assert seen and f"PID {os.getpid()}" in str(seen[0]) and str(out) in str(seen[0])
    assert not lock.exists()
    with output_lock(out):
        pass
