"""Bad input to ``vstrong replay`` about its outputs: ``--out`` (the bag) and
``--learn-out`` (the adapted model). An output that is, lies inside or contains the
source, the run or the other output, a folder vstrong did not write (a recorded bag, a
user's checkpoint), the file-system root, an output another process is writing: each is
one line on stderr naming the flag and the file, exit 1, no traceback, and every file of
the user's (the run's ``model.safetensors``, the recording, ``notes.txt``) is byte for
byte what it was. Also: replay's own outputs are replaced with ``--overwrite``, and what
a killed or terminated replay left is removed by the next one."""

from __future__ import annotations

import os
import re
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import pytest

pytest.importorskip("rosbags", reason="rosbags (the 'ros' extra) is not installed")

import torch
import torch.nn.functional as F  # noqa: N812

from tests.runtime import _bags
from tests.support.models import with_calibration
from vstrong.models import ModelConfig, TraversabilityModel, save_model
from vstrong.models.encoders import DEFAULT_ENCODER, create_encoder

from .bad_input import assert_one_line_error, run_vstrong

NOTES = "drive 3: the robot hesitated at the puddle\n"
BT = [
    "--image-topic", _bags.IMAGE,
    "--camera-info-topic", _bags.INFO,
    "--pose-source", f"odom:{_bags.ODOM}",
]  # fmt: skip


@dataclass
class Base:
    run: Path
    """A checkpoint folder (``model.yaml`` + ``model.safetensors``), as ``--run`` takes it."""
    rec: Path
    """A recorded ROS 2 bag (MCAP) with the user's ``notes.txt`` in it."""


@pytest.fixture(scope="module")
def base(tmp_path_factory: pytest.TempPathFactory) -> Base:
    root = tmp_path_factory.mktemp("replay-base")
    torch.manual_seed(0)
    m = TraversabilityModel(
        ModelConfig(input_width=64, input_height=48), encoder=create_encoder(DEFAULT_ENCODER)
    )
    m.update_z(F.normalize(torch.randn(4, 64), dim=1))
    save_model(with_calibration(m).eval(), root / "run")
    rec = _bags.write_bag(root / "rec", "ros2-mcap")
    (rec / "notes.txt").write_text(NOTES)
    return Base(root / "run", rec)


@dataclass
class Case:
    args: list[object]
    names: tuple[str, ...]
    """Strings the error line must hold (the flag, the file)."""
    keep: list[Path] = field(default_factory=list)
    """Folders whose every file must be unchanged afterwards (none added or removed)."""
    absent: list[Path] = field(default_factory=list)
    """Paths that must still not exist afterwards."""
    cwd: Path | None = None


@dataclass
class Setup:
    """One test's copies of the base files, in its own tmp folder."""

    tmp: Path
    run: Path
    rec: Path

    def replay(self, *args: object, source: Path | None = None) -> list[object]:
        return ["replay", "--source", source or self.rec, "--run", self.run, *BT, "--quiet", *args]


def setup(tmp: Path, b: Base) -> Setup:
    shutil.copytree(b.run, tmp / "run")
    shutil.copytree(b.rec, tmp / "rec")
    return Setup(tmp, tmp / "run", tmp / "rec")


def snapshot(folders: list[Path]) -> dict[Path, bytes]:
    return {p: p.read_bytes() for f in folders for p in sorted(f.rglob("*")) if p.is_file()}


def user_folder(s: Setup, name: str, files: dict[str, bytes]) -> Path:
    folder = s.tmp / name
    folder.mkdir()
    for n, data in files.items():
        (folder / n).write_bytes(data)
    return folder


# ---- the rows ----------------------------------------------------------------------------


def learn_out_is_the_run(s: Setup) -> Case:
    args = s.replay("--out", s.tmp / "o", "--learn", "--learn-out", s.run)
    return Case(args, ("--learn-out", "--run", str(s.run)), keep=[s.run], absent=[s.tmp / "o"])


def learn_out_inside_the_run(s: Setup) -> Case:
    inside = s.run / "adapted"
    args = s.replay("--out", s.tmp / "o", "--learn", "--learn-out", inside)
    return Case(args, ("--learn-out", "inside", "--run"), keep=[s.run], absent=[inside])


def learn_out_is_the_source(s: Setup) -> Case:
    args = s.replay("--out", s.tmp / "o", "--learn", "--learn-out", s.rec)
    return Case(args, ("--learn-out", "--source"), keep=[s.rec])


def learn_out_is_the_out(s: Setup) -> Case:
    # The bag's rename would replace the adapted model while stdout names it.
    o = s.tmp / "o"
    return Case(
        s.replay("--out", o, "--learn", "--learn-out", o), ("--learn-out", "--out"), absent=[o]
    )


def learn_out_inside_the_out(s: Setup) -> Case:
    o = s.tmp / "o"
    args = s.replay("--out", o, "--learn", "--learn-out", o / "model")
    return Case(args, ("--learn-out", "inside", "--out"), absent=[o])


def learn_out_holds_a_users_model_yaml(s: Setup) -> Case:
    mine = user_folder(s, "mine", {"model.yaml": b"encoder: my-own\n"})
    args = s.replay("--out", s.tmp / "o", "--learn", "--learn-out", mine)
    return Case(args, ("mine", "--learn-out", "adapted_model.json"), keep=[mine])


def learn_out_is_a_users_checkpoint(s: Setup) -> Case:
    # The files a saved checkpoint has, but not written by the online learner.
    files = {n: (s.run / n).read_bytes() for n in ("model.yaml", "model.safetensors")}
    mine = user_folder(s, "exported", files)
    args = s.replay("--out", s.tmp / "o", "--learn", "--learn-out", mine)
    return Case(args, ("exported", "--learn-out", "not an adapted model"), keep=[mine])


def learn_out_is_the_working_folder(s: Setup) -> Case:
    work = user_folder(s, "work", {"model.yaml": b"mine: 1\n", "notes.txt": NOTES.encode()})
    args = s.replay("--out", s.tmp / "o", "--learn", "--learn-out", ".")
    return Case(args, ("--learn-out", "not an adapted model"), keep=[work], cwd=work)


def learn_out_is_an_adapted_model_without_overwrite(s: Setup) -> Case:
    files = {n: (s.run / n).read_bytes() for n in ("model.yaml", "model.safetensors")}
    files["adapted_model.json"] = b'{"format": "vstrong-adapted-model", "version": 1}\n'
    earlier = user_folder(s, "earlier-model", files)
    args = s.replay("--out", s.tmp / "o", "--learn", "--learn-out", earlier)
    return Case(args, ("earlier-model", "--learn-out", "--overwrite"), keep=[earlier])


def out_is_the_source(s: Setup) -> Case:
    return Case(s.replay("--out", s.rec, "--overwrite"), ("--out", "--source"), keep=[s.rec])


def out_inside_the_source(s: Setup) -> Case:
    inside = s.rec / "costmaps"
    return Case(s.replay("--out", inside), ("--out", "inside", "--source"), keep=[s.rec])


def out_inside_the_run(s: Setup) -> Case:
    inside = s.run / "bag"
    return Case(s.replay("--out", inside), ("--out", "inside", "--run"), keep=[s.run])


def overwrite_a_recorded_bag(s: Setup) -> Case:
    # Another recording (with the user's notes in it): a ROS 2 bag, but not replay's.
    other = s.tmp / "rec2"
    shutil.copytree(s.rec, other)
    args = s.replay("--out", other, "--overwrite")
    return Case(args, ("rec2", "--out", "not a ROS 2 bag written by vstrong replay"), keep=[other])


def overwrite_a_replay_bag_with_a_users_file(s: Setup) -> Case:
    bag = s.tmp / "bag"
    shutil.copytree(s.rec, bag)  # a bag with the marker, and the user's notes.txt
    (bag / "vstrong_replay.json").write_text('{"format": "vstrong-replay-bag", "version": 1}\n')
    args = s.replay("--out", bag, "--overwrite")
    return Case(args, ("bag", "--out", "other files"), keep=[bag])


def out_is_the_working_folder(s: Setup) -> Case:
    work = user_folder(s, "work", {"notes.txt": NOTES.encode()})
    return Case(s.replay("--out", "."), ("--out", "already exists"), keep=[work], cwd=work)


def out_is_the_working_folder_learning(s: Setup) -> Case:
    work = user_folder(s, "work", {"notes.txt": NOTES.encode()})
    args = s.replay("--out", ".", "--overwrite", "--learn")
    return Case(args, ("--out", "not a ROS 2 bag"), keep=[work], cwd=work)


def out_is_the_root(s: Setup) -> Case:
    return Case(s.replay("--out", "/"), ("--out", "/", "root"))


CASES: dict[str, Callable[[Setup], Case]] = {
    f.__name__: f
    for f in (
        learn_out_is_the_run,
        learn_out_inside_the_run,
        learn_out_is_the_source,
        learn_out_is_the_out,
        learn_out_inside_the_out,
        learn_out_holds_a_users_model_yaml,
        learn_out_is_a_users_checkpoint,
        learn_out_is_the_working_folder,
        learn_out_is_an_adapted_model_without_overwrite,
        out_is_the_source,
        out_inside_the_source,
        out_inside_the_run,
        overwrite_a_recorded_bag,
        overwrite_a_replay_bag_with_a_users_file,
        out_is_the_working_folder,
        out_is_the_working_folder_learning,
        out_is_the_root,
    )
}


@pytest.mark.parametrize("name", list(CASES))
@pytest.mark.slow
def test_bad_replay_output_is_one_line(name: str, base: Base, tmp_path: Path) -> None:
    s = setup(tmp_path, base)
    case = CASES[name](s)
    keep = [s.run, s.rec, *case.keep]
    before = snapshot(keep)
    result = run_vstrong(case.args, cwd=case.cwd)
    assert_one_line_error(result, *case.names)
    assert snapshot(keep) == before
    for p in case.absent:
        assert not os.path.lexists(p), p
    # Refused before any work: nothing was written beside the outputs either.
    leftovers = [p.name for p in tmp_path.iterdir() if p.name.startswith(".")]
    assert leftovers == [], leftovers


HOLD = (
    "import sys, time\n"
    "from vstrong.utils.atomic import output_lock\n"
    "with output_lock(sys.argv[1]):\n"
    "    print('held', flush=True)\n"
    "    time.sleep(120)\n"
)


@pytest.mark.slow
def test_learn_out_in_use_by_another_replay_fails_naming_the_holder(
    base: Base, tmp_path: Path
) -> None:
    s = setup(tmp_path, base)
    model = tmp_path / "model"
    holder = subprocess.Popen(
        [sys.executable, "-c", HOLD, str(model)], stdout=subprocess.PIPE, text=True
    )
    try:
        assert holder.stdout is not None and holder.stdout.readline().strip() == "held"
        out = tmp_path / "o"
        result = run_vstrong(
            s.replay("--out", out, "--learn", "--learn-sync", "--learn-out", model)
        )
        assert_one_line_error(result, str(model), f"PID {holder.pid}")
        assert not model.exists() and not out.exists()
        assert not list(tmp_path.glob(".o.*"))  # its own lock released, no temporary bag
    finally:
        holder.kill()
        holder.wait()


@pytest.mark.slow
def test_overwrite_replaces_replays_own_outputs_and_removes_what_a_kill_left(
    base: Base, tmp_path: Path
) -> None:
    s = setup(tmp_path, base)
    out, model = tmp_path / "o", tmp_path / "o-model"
    args = s.replay("--out", out, "--learn", "--learn-sync")
    first = run_vstrong(args)
    assert first.returncode == 0, first.stderr
    assert (out / "vstrong_replay.json").is_file() and (model / "adapted_model.json").is_file()
    assert f"adapted model: {model}" in first.stdout
    # What SIGKILLed writers leave: temporary folders and lock files nobody holds.
    for tmp in (".o.replay-0123456789ab/o", ".o-model.save-0123456789ab"):
        (tmp_path / tmp).mkdir(parents=True)
        (tmp_path / tmp / "partial").write_bytes(b"half")
    for lock in (".o.lock", ".o-model.lock"):
        (tmp_path / lock).write_text("999999\n")
    again = run_vstrong([*args, "--overwrite"])
    assert again.returncode == 0, again.stderr
    assert sorted(p.name for p in tmp_path.iterdir() if p.name.startswith(".")) == []
    assert sorted(p.name for p in model.iterdir()) == [
        "adapted_model.json", "model.safetensors", "model.yaml", "online_stats.json"
    ]  # fmt: skip
    # The adapted model is replay's own, so a later run may start from it and replace it.
    third = run_vstrong(
        ["replay", "--source", s.rec, "--run", model, *BT, "--quiet", "--out", out, "--overwrite"]
    )
    assert third.returncode == 0, third.stderr


@pytest.mark.slow
def test_sigterm_removes_the_temporary_bag_and_releases_the_locks(
    tiny_forest_log: Path, base: Base, tmp_path: Path
) -> None:
    out = tmp_path / "o"
    env = dict(os.environ, OMP_WAIT_POLICY="PASSIVE", OMP_NUM_THREADS="1")
    cmd = [sys.executable, "-m", "vstrong.cli.main", "replay", "--source", str(tiny_forest_log)]
    cmd += ["--run", str(base.run), "--out", str(out), "--learn", "--realtime", "--quiet"]
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    tmp = re.compile(r"\.o\.replay-[0-9a-f]{12}")
    deadline = time.monotonic() + 120
    while not any(tmp.fullmatch(p.name) for p in tmp_path.iterdir()):
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() < deadline
        time.sleep(0.01)
    # The 12 frames are fed at their 10 Hz stamps: still running.
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    assert "interrupted" in err and "Traceback" not in err
    assert list(tmp_path.iterdir()) == []  # no bag, no temporary folder, no lock file
