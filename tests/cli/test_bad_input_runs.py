"""Bad input to ``vstrong train`` about the run folder (``--out``): a folder that is not a
run, a ``state/`` vstrong did not write, resuming with other data or another config, a
damaged checkpoint, a run folder in use. Each is one line on stderr naming the file, flag
or key, exit 1, no traceback, and no user file deleted."""

from __future__ import annotations

import pickle
import shutil
import subprocess
import sys
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import pytest

from .bad_input import assert_one_line_error, run_vstrong

THESIS = "chapter 1: why my robot drives into trees\n"
TINY = [
    "--quiet",
    "--max-frames", "4",
    "--config.model.input-width", "128",
    "--config.model.input-height", "96",
    "--config.model.decoder.dim", "16",
    "--config.model.decoder.hidden", "32",
    "--config.checkpoint-every", "1",
    "--config.optim.min-steps", "0",
]  # fmt: skip


@dataclass
class Base:
    log: Path
    run: Path
    """A finished run (its final resumable state included) on ``log`` with ``TINY``."""


@pytest.fixture(scope="module")
def base(tiny_forest_log: Path, tmp_path_factory: pytest.TempPathFactory) -> Base:
    root = tmp_path_factory.mktemp("runs")
    log = root / "log"
    shutil.copytree(tiny_forest_log, log)
    run = root / "run"
    result = run_vstrong(["train", "--log", log, "--out", run, *TINY])
    assert result.returncode == 0, result.stderr
    assert (run / "state" / "trainer.safetensors").is_file()
    return Base(log, run)


def run_copy(tmp: Path, b: Base) -> Path:
    out = tmp / "run"
    shutil.copytree(b.run, out)
    return out


def user_state(tmp: Path, b: Base) -> tuple[list[str], tuple[str, ...]]:
    out = tmp / "run"
    (out / "state").mkdir(parents=True)
    (out / "state" / "thesis.txt").write_text(THESIS)
    return ["--log", b.log, "--out", out, "--no-resume"], (str(out / "state"),)


def user_folder(tmp: Path, b: Base) -> tuple[list[str], tuple[str, ...]]:
    out = tmp / "thesis"
    out.mkdir()
    (out / "thesis.txt").write_text(THESIS)
    return ["--log", b.log, "--out", out], (str(out), "thesis.txt")


def baseline_into_user_folder(tmp: Path, b: Base) -> tuple[list[str], tuple[str, ...]]:
    args, names = user_folder(tmp, b)
    return [*args, "--method", "schmid"], names


def other_log(tmp: Path, b: Base) -> tuple[list[str], tuple[str, ...]]:
    out = run_copy(tmp, b)
    log = tmp / "other-log"
    shutil.copytree(b.log, log)
    meta = log / "log.yaml"
    meta.write_text(meta.read_text().replace("name:", "name: other-", 1))
    return ["--log", log, "--out", out], (str(log.resolve()), "--no-resume")


def other_config(tmp: Path, b: Base) -> tuple[list[str], tuple[str, ...]]:
    out = run_copy(tmp, b)
    return ["--log", b.log, "--out", out, "--lr", "0.01"], ("optim.lr", "--no-resume")


def damaged_trainer(damage: Callable[[Path], None]) -> Callable[[Path, Base], tuple]:
    def build(tmp: Path, b: Base) -> tuple[list[str], tuple[str, ...]]:
        out = run_copy(tmp, b)
        damage(out / "state" / "trainer.safetensors")
        return ["--log", b.log, "--out", out], (
            str(out / "state" / "trainer.safetensors"),
            "--no-resume",
        )

    return build


def truncate(path: Path) -> None:
    path.write_bytes(path.read_bytes()[:200])


def pickled(path: Path) -> None:
    path.write_bytes(pickle.dumps({"step": 2, "state": {}}))


@dataclass
class Case:
    build: Callable[[Path, Base], tuple[list[str], tuple[str, ...]]]
    kept: Callable[[Path], dict[Path, str]] = field(default=lambda tmp: {})
    flags: list[str] = field(default_factory=lambda: TINY)


CASES = {
    "no-resume-with-a-user-state-folder": Case(
        user_state, kept=lambda tmp: {tmp / "run" / "state" / "thesis.txt": THESIS}
    ),
    "out-is-a-user-folder": Case(
        user_folder, kept=lambda tmp: {tmp / "thesis" / "thesis.txt": THESIS}
    ),
    "baseline-out-is-a-user-folder": Case(
        baseline_into_user_folder,
        kept=lambda tmp: {tmp / "thesis" / "thesis.txt": THESIS},
        # a baseline has no V-STRONG decoder: its --config.model.decoder.* are refused
        flags=[*TINY[:7], *TINY[-2:]],
    ),
    "resume-with-another-log": Case(other_log),
    "resume-with-another-config": Case(other_config),
    "truncated-trainer-state": Case(damaged_trainer(truncate)),
    "pickled-trainer-state": Case(damaged_trainer(pickled)),
}


@pytest.mark.parametrize("name", list(CASES))
@pytest.mark.slow
def test_bad_run_folder_is_one_line(name: str, base: Base, tmp_path: Path) -> None:
    case = CASES[name]
    args, names = case.build(tmp_path, base)
    kept = case.kept(tmp_path)
    before = {p: sorted(x.name for x in p.parent.iterdir()) for p in kept}
    assert_one_line_error(run_vstrong(["train", *case.flags, *args]), *names)
    for path, text in kept.items():
        assert path.read_text() == text, path
        # nothing was added beside the user's files either (no .lock, no config.yaml)
        assert sorted(x.name for x in path.parent.iterdir()) == before[path]


HOLD = """
import fcntl, os, sys, time
fd = os.open(sys.argv[1], os.O_RDWR | os.O_CREAT, 0o644)
fcntl.flock(fd, fcntl.LOCK_EX)
os.write(fd, f"{os.getpid()}\\n".encode())
print("locked", flush=True)
time.sleep(120)
"""


@pytest.mark.slow
def test_second_run_into_one_out_fails_naming_the_holder(base: Base, tmp_path: Path) -> None:
    out = run_copy(tmp_path, base)
    config = (out / "config.yaml").read_text()
    holder = subprocess.Popen(
        [sys.executable, "-c", HOLD, str(out / ".lock")], stdout=subprocess.PIPE, text=True
    )
    try:
        assert holder.stdout is not None and holder.stdout.readline().strip() == "locked"
        result = run_vstrong(["train", "--log", base.log, "--out", out, *TINY, "--lr", "0.01"])
        assert_one_line_error(result, f"PID {holder.pid}", str(out))
    finally:
        holder.kill()
        holder.wait()
    assert (out / "config.yaml").read_text() == config  # the holder's run is left alone


@pytest.mark.slow
def test_no_resume_starts_over_from_a_vstrong_state(base: Base, tmp_path: Path) -> None:
    out = run_copy(tmp_path, base)
    result = run_vstrong(
        ["train", "--log", base.log, "--out", out, *TINY, "--lr", "0.01", "--no-resume"]
    )
    assert result.returncode == 0, result.stderr
    assert "lr: 0.01" in (out / "state" / "config.yaml").read_text()


@pytest.mark.slow
def test_rerun_of_a_finished_run_says_so_and_keeps_its_summary(base: Base, tmp_path: Path) -> None:
    """Rerunning the command of a finished run trains nothing: it used to print "final loss
    nan" and write NaN into train_summary.json over the real final loss."""
    import json
    import math

    out = run_copy(tmp_path, base)
    before = (out / "train_summary.json").read_text()
    loss = json.loads(before)["final_loss"]
    assert math.isfinite(loss)
    result = run_vstrong(["train", "--log", base.log, "--out", out, *TINY])
    assert result.returncode == 0, result.stderr
    assert "already complete" in result.stdout and f"final loss {loss:.4f}" in result.stdout
    assert "nan" not in result.stdout.lower() + result.stderr.lower()
    assert (out / "train_summary.json").read_text() == before
    # Without its summary (deleted), the rerun writes one with the last logged loss.
    (out / "train_summary.json").unlink()
    result = run_vstrong(["train", "--log", base.log, "--out", out, *TINY])
    assert result.returncode == 0, result.stderr
    summary = json.loads((out / "train_summary.json").read_text())
    assert summary["final_loss"] == pytest.approx(loss, abs=1e-5)
