"""LogWriter's promises about the output folder: what --overwrite may replace, file
permissions from the umask, and one writer per output at a time."""

from __future__ import annotations

import os
import stat
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from tests.support.logs import small_meta, write_small_log
from vstrong.logs import Log, LogWriter
from vstrong.utils.errors import UserError

THESIS = "chapter 1\n"


def user_folder(tmp: Path) -> Path:
    d = tmp / "thesis"
    d.mkdir()
    (d / "thesis.txt").write_text(THESIS)
    return d


def test_overwrite_refuses_a_folder_that_is_not_a_log(tmp_path: Path) -> None:
    d = user_folder(tmp_path)
    with pytest.raises(FileExistsError) as e:
        write_small_log(d)  # no overwrite
    assert isinstance(e.value, UserError) and "overwrite" in str(e.value)
    with pytest.raises(FileExistsError) as e, LogWriter(d, small_meta(), overwrite=True):
        pytest.fail("the writer must refuse before its block runs")
    assert isinstance(e.value, UserError)
    assert str(d) in str(e.value) and "not a vstrong log" in str(e.value)
    assert "\n" not in str(e.value)
    assert (d / "thesis.txt").read_text() == THESIS
    assert sorted(p.name for p in tmp_path.iterdir()) == ["thesis"]  # no temp folder left


def test_overwrite_refuses_a_file_and_a_foreign_log_yaml(tmp_path: Path) -> None:
    f = tmp_path / "notes.txt"
    f.write_text(THESIS)
    with pytest.raises(FileExistsError, match="not a folder"), LogWriter(f, small_meta(), True):
        pass
    assert f.read_text() == THESIS
    d = user_folder(tmp_path)
    (d / "log.yaml").write_text("level: debug\nfile: app.log\n")  # some other tool's log.yaml
    meta = small_meta()
    with pytest.raises(FileExistsError, match="not a vstrong log"), LogWriter(d, meta, True):
        pass
    assert (d / "thesis.txt").read_text() == THESIS


def test_overwrite_replaces_a_log_or_an_empty_folder(tmp_path: Path) -> None:
    log = write_small_log(tmp_path / "log", frames=4)
    (log / "cache").mkdir()
    with pytest.raises(FileExistsError, match="--overwrite"):
        write_small_log(log)
    # A vstrong log whose log.yaml no longer validates is still recognisably one.
    (log / "log.yaml").write_text((log / "log.yaml").read_text().replace("fx: 20.0", "fx: x"))
    with LogWriter(log, small_meta(), overwrite=True) as w:
        w.add_frame(0.0, np.zeros((24, 32, 3), np.uint8), np.ones((24, 32)))
        w.set_poses([0.0, 1.0], np.stack([np.eye(4)] * 2))
    assert len(Log.open(log)) == 1 and not (log / "cache").exists()
    empty = tmp_path / "empty"
    empty.mkdir()
    with LogWriter(empty, small_meta(), overwrite=True) as w:
        w.add_frame(0.0, np.zeros((24, 32, 3), np.uint8), np.ones((24, 32)))
        w.set_poses([0.0, 1.0], np.stack([np.eye(4)] * 2))
    assert len(Log.open(empty)) == 1


@pytest.mark.parametrize("umask", [0o022, 0o002, 0o077])
def test_log_permissions_follow_the_umask(tmp_path: Path, umask: int) -> None:
    old = os.umask(umask)
    try:
        log = write_small_log(tmp_path / "log")
    finally:
        os.umask(old)
    assert stat.S_IMODE(log.stat().st_mode) == 0o777 & ~umask
    for p in log.rglob("*"):
        want = (0o777 if p.is_dir() else 0o666) & ~umask
        assert stat.S_IMODE(p.stat().st_mode) == want, p


HOLDER = """
import sys, time
from vstrong.utils.atomic import output_lock
with output_lock(sys.argv[1]):
    print("held", flush=True)
    time.sleep(60)
"""


def test_second_writer_fails_at_once_naming_the_holder(tmp_path: Path) -> None:
    out = tmp_path / "log"
    holder = subprocess.Popen(
        [sys.executable, "-c", HOLDER, str(out)], stdout=subprocess.PIPE, text=True
    )
    try:
        assert holder.stdout is not None and holder.stdout.readline() == "held\n"
        t0 = time.monotonic()
        with pytest.raises(UserError) as e:
            write_small_log(out)
        assert time.monotonic() - t0 < 5
        assert f"PID {holder.pid}" in str(e.value) and str(out) in str(e.value)
    finally:
        holder.kill()
        holder.wait()
    write_small_log(out)  # the lock dies with its holder
    assert not (tmp_path / ".log.lock").exists()


def test_a_running_writer_keeps_its_temp_folder(tmp_path: Path) -> None:
    """A second writer used to delete the first one's temp folder as 'stale'."""
    out = tmp_path / "log"
    with LogWriter(out, small_meta()) as first:
        with pytest.raises(UserError, match="PID"), LogWriter(out, small_meta()):
            pass
        errors: list[BaseException] = []

        def second() -> None:
            try:
                with LogWriter(out, small_meta()):
                    pass
            except BaseException as e:
                errors.append(e)

        t = threading.Thread(target=second)
        t.start()
        t.join()
        assert errors and isinstance(errors[0], UserError)
        assert first.folder.is_dir()
        first.add_frame(0.0, np.zeros((24, 32, 3), np.uint8), np.ones((24, 32)))
        first.set_poses([0.0, 1.0], np.stack([np.eye(4)] * 2))
    assert len(Log.open(out)) == 1
