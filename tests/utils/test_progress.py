"""Progress: a tqdm bar on a terminal, a few whole lines in a file or a pipe."""

import fcntl
import io
import os
import pty
import struct
import subprocess
import sys
import termios

import pytest

from vstrong.utils import progress as progress_module
from vstrong.utils.progress import progress

SCRIPT = (
    "from vstrong.utils.progress import progress\n"
    "for _ in progress(range(1000), desc='work', unit='frame'): pass\n"
    "bar = progress(desc='manual', unit='step', total=500)\n"
    "for _ in range(500):\n"
    "    bar.update(1)\n"
    "    bar.set_postfix(loss='0.1234')\n"
    "bar.close()\n"
)


def _run(stderr: int) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-c", SCRIPT], stdout=subprocess.DEVNULL, stderr=stderr, timeout=60
    )


def test_redirected_to_a_file_prints_a_few_lines(tmp_path):
    path = tmp_path / "stderr.txt"
    with open(path, "w") as f:
        assert _run(f.fileno()).returncode == 0
    text = path.read_text()
    assert "\r" not in text
    lines = text.splitlines()
    work = [line for line in lines if line.startswith("work: ")]
    manual = [line for line in lines if line.startswith("manual: ")]
    assert len(lines) == len(work) + len(manual)
    # start, 10% .. 90%, done: 11 lines for 1000 items (tqdm would redraw hundreds of times)
    assert len(work) == 11 and len(manual) == 11
    assert work[0] == "work: start, 0/1000 frame"
    assert work[1].startswith("work: 100/1000 frame (10%), ")
    assert work[-1].startswith("work: done, 1000/1000 frame in ")
    assert manual[-1].endswith(", loss=0.1234")


def test_a_pipe_gets_plain_lines_too():
    out = _run(subprocess.PIPE)
    assert out.returncode == 0
    assert b"\r" not in out.stderr and len(out.stderr.splitlines()) == 22


def test_a_terminal_gets_a_tqdm_bar():
    master, slave = pty.openpty()
    # A real terminal has a size; tqdm draws nothing on a 0-column one.
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 24, 120, 0, 0))
    try:
        proc = subprocess.Popen(
            [sys.executable, "-c", SCRIPT], stdout=subprocess.DEVNULL, stderr=slave
        )
        os.close(slave)
        chunks = []
        while True:
            try:
                data = os.read(master, 65536)
            except OSError:  # the child closed the terminal (EIO on Linux)
                break
            if not data:
                break
            chunks.append(data)
        assert proc.wait(timeout=60) == 0
    finally:
        os.close(master)
    text = b"".join(chunks).decode()
    # tqdm redraws in place with carriage returns; its bar shows "1000/1000".
    assert "\r" in text and "1000/1000" in text and "work: start" not in text


def test_disabled_is_silent_and_passes_items_through(capsys):
    items = list(progress(iter([3, 1, 2]), desc="x", enabled=False))
    bar = progress(total=5, enabled=False)
    bar.update(5)
    bar.set_postfix(a=1)
    bar.close()
    assert items == [3, 1, 2]
    assert capsys.readouterr().err == ""


def test_lines_every_30_seconds_without_a_total(monkeypatch):
    now = [100.0]
    monkeypatch.setattr(progress_module.time, "monotonic", lambda: now[0])
    stream = io.StringIO()
    bar = progress(desc="scan", unit="file", stream=stream)
    for _ in range(5):
        now[0] += 10.0  # a line after 30 s and after 60 s, none in between
        bar.update(2)
    bar.close()
    assert stream.getvalue().splitlines() == [
        "scan: start, 0 file",
        "scan: 6 file, 30.0 s",
        "scan: done, 10 file in 50.0 s",
    ]


def test_resumed_bar_and_early_close():
    stream = io.StringIO()
    bar = progress(desc="train", unit="step", total=10, initial=4, stream=stream)
    bar.update(1)  # 50%: a new tenth
    bar.update(1)  # 60%
    bar.close()
    bar.close()  # closing twice prints once
    assert stream.getvalue().splitlines()[0] == "train: start, 4/10 step"
    assert stream.getvalue().splitlines()[1].startswith("train: 5/10 step (50%)")
    assert stream.getvalue().splitlines()[-1].startswith("train: stopped at 6/10 step in ")
    assert len(stream.getvalue().splitlines()) == 4


def test_a_stream_that_is_a_terminal_gets_tqdm():
    class Tty(io.StringIO):
        def isatty(self) -> bool:
            return True

    stream = Tty()
    bar = progress(range(3), desc="t", stream=stream)
    assert type(bar).__name__ == "tqdm"
    assert list(bar) == [0, 1, 2]
    assert "3/3" in stream.getvalue()


def test_without_an_iterable_it_cannot_be_iterated():
    with pytest.raises(TypeError):
        list(progress(total=3, stream=io.StringIO()))
    with pytest.raises(TypeError):
        list(progress(total=3, enabled=False))
