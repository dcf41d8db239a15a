"""Bad input to the log commands (synth, import, logs check, labels, train, predict, plan),
run as a user runs them: one line on stderr naming the file or flag, exit 1, no traceback,
no C-library chatter, and no user file deleted."""

from __future__ import annotations

import fcntl
import os
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import pytest

from tests.support.logs import write_small_log

from .bad_input import assert_one_line_error, run_vstrong

THESIS = "chapter 1: why my robot drives into trees\n"


@dataclass
class Case:
    """One bad input: ``build(tmp, fixtures)`` returns the vstrong arguments and the strings
    the error line must name; ``kept`` lists user files that must survive, with content."""

    build: Callable[[Path, dict], tuple[list[str], tuple[str, ...]]]
    fixtures: tuple[str, ...] = ()
    kept: Callable[[Path], dict[Path, str]] = field(default=lambda tmp: {})


def user_folder(tmp: Path) -> Path:
    d = tmp / "thesis"
    d.mkdir(exist_ok=True)
    (d / "thesis.txt").write_text(THESIS)
    return d


def thesis_kept(tmp: Path) -> dict[Path, str]:
    return {tmp / "thesis" / "thesis.txt": THESIS}


SYNTH = ["synth", "--frames", "2", "--width", "32", "--height", "24", "--quiet"]


def truncated(path: Path) -> Path:
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    return path


def corrupted(path: Path) -> Path:
    """Flip bytes in the middle of the file; the markers at both ends stay intact."""
    data = bytearray(path.read_bytes())
    mid = len(data) // 2
    for k in range(mid - 40, mid + 40):
        data[k] ^= 0x5A
    path.write_bytes(bytes(data))
    return path


def jpeg_log(tmp: Path) -> Path:
    return write_small_log(tmp / "log", image_format="jpg")


def png_log(tmp: Path) -> Path:
    return write_small_log(tmp / "log")


def ns_table(path: Path, column: int) -> None:
    """Rewrite a table's timestamp column in nanoseconds of a 2020 epoch."""
    lines = path.read_text().splitlines()
    out = [lines[0]]
    for line in lines[1:]:
        cells = line.split(",")
        cells[column] = str(round((1581624663.149 + float(cells[column])) * 1e9))
        out.append(",".join(cells))
    path.write_text("\n".join(out) + "\n")


def rosbag_args(bag: Path, out: Path) -> list[str]:
    from tests.support.rosbag import IMAGE, INFO, ODOM

    return [
        "import",
        "rosbag",
        str(bag),
        "--image-topic",
        IMAGE,
        "--camera-info-topic",
        INFO,
        "--pose-source",
        f"odom:{ODOM}",
        "--out",
        str(out),
        "--quiet",
    ]


def make_bag(tmp: Path, **kw: object) -> Path:
    pytest.importorskip("rosbags")
    from tests.support.rosbag import write_bag

    return write_bag(tmp / "drive.bag", "ros1", **kw)


def rellis_root(tmp: Path) -> Path:
    from tests.support.rellis3d import make_synthetic

    return make_synthetic(tmp / "r3d", label_missing=())


def hold_lock(out: Path) -> int:
    """Hold the output lock of ``out`` the way a running writer does; returns the fd."""
    out.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(out.parent / f".{out.name}.lock", os.O_RDWR | os.O_CREAT, 0o666)
    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    os.ftruncate(fd, 0)
    os.write(fd, f"{os.getpid()}\n".encode())
    return fd


CASES: dict[str, Case] = {
    # --overwrite replaces only a vstrong log or an empty folder.
    "synth-overwrite-user-folder": Case(
        lambda tmp, fx: (
            [*SYNTH, "--overwrite", "--out", str(user_folder(tmp))],
            ("thesis", "not a vstrong log"),
        ),
        kept=thesis_kept,
    ),
    "synth-overwrite-user-file": Case(
        lambda tmp, fx: (
            [*SYNTH, "--overwrite", "--out", str(user_folder(tmp) / "thesis.txt")],
            ("thesis.txt", "not a folder"),
        ),
        kept=thesis_kept,
    ),
    "synth-out-exists": Case(
        lambda tmp, fx: ([*SYNTH, "--out", str(png_log(tmp))], ("log", "--overwrite")),
    ),
    "rosbag-overwrite-user-folder": Case(
        lambda tmp, fx: (
            [*rosbag_args(make_bag(tmp), user_folder(tmp)), "--overwrite"],
            ("thesis", "not a vstrong log"),
        ),
        kept=thesis_kept,
    ),
    "rellis3d-overwrite-user-folder": Case(
        lambda tmp, fx: (
            [
                "import",
                "rellis3d",
                "--root",
                str(rellis_root(tmp)),
                "--out",
                str(user_folder(tmp)),
                "--overwrite",
                "--quiet",
            ],
            ("thesis", "not a vstrong log"),
        ),
        kept=thesis_kept,
    ),
    # Two writers of one output: the second stops at once, naming the first.
    "synth-output-locked": Case(
        lambda tmp, fx: (
            [*SYNTH, "--out", str(tmp / "busy")],
            ("busy", f"PID {fx['lock_pid']}"),
        ),
        fixtures=("held_lock",),
    ),
    # Incomplete or corrupt images, in every command that decodes them.
    "check-deep-truncated-jpeg": Case(
        lambda tmp, fx: (
            ["logs", "check", "--deep", str(fx["truncate"](jpeg_log(tmp), "images/000001.jpg"))],
            ("000001.jpg", "truncated JPEG"),
        ),
        fixtures=("truncate",),
    ),
    "check-deep-corrupt-jpeg": Case(
        lambda tmp, fx: (
            ["logs", "check", "--deep", str(fx["corrupt"](jpeg_log(tmp), "images/000001.jpg"))],
            ("000001.jpg", "corrupt JPEG"),
        ),
        fixtures=("corrupt",),
    ),
    "check-deep-truncated-png": Case(
        lambda tmp, fx: (
            ["logs", "check", "--deep", str(fx["truncate"](png_log(tmp), "images/000001.png"))],
            ("000001.png", "truncated PNG"),
        ),
        fixtures=("truncate",),
    ),
    "check-deep-corrupt-png": Case(
        lambda tmp, fx: (
            ["logs", "check", "--deep", str(fx["corrupt"](png_log(tmp), "images/000001.png"))],
            ("000001.png", "corrupt PNG"),
        ),
        fixtures=("corrupt",),
    ),
    "check-deep-truncated-depth-png": Case(
        lambda tmp, fx: (
            ["logs", "check", "--deep", str(fx["truncate"](png_log(tmp), "depth/000002.png"))],
            ("000002.png", "truncated PNG"),
        ),
        fixtures=("truncate",),
    ),
    "labels-truncated-jpeg": Case(
        lambda tmp, fx: (
            [
                "labels",
                "--log",
                str(fx["truncate"](fx["sim_jpeg_log"](tmp), "images/000001.jpg")),
                "--out",
                str(tmp / "labels"),
                "--quiet",
            ],
            ("000001.jpg", "truncated JPEG"),
        ),
        fixtures=("truncate", "sim_jpeg_log"),
    ),
    "train-truncated-jpeg": Case(
        lambda tmp, fx: (
            [
                "train",
                "--log",
                str(fx["truncate"](fx["sim_jpeg_log"](tmp), "images/000001.jpg")),
                "--out",
                str(tmp / "run"),
                "--quiet",
            ],
            ("000001.jpg", "truncated JPEG"),
        ),
        fixtures=("truncate", "sim_jpeg_log"),
    ),
    "predict-truncated-jpeg": Case(
        lambda tmp, fx: (
            [
                "predict",
                "--checkpoint",
                str(fx["checkpoint"]),
                "--images",
                str(truncated(jpeg_log(tmp) / "images" / "000001.jpg")),
                "--out",
                str(tmp / "p"),
            ],
            ("000001.jpg", "truncated JPEG"),
        ),
        fixtures=("checkpoint",),
    ),
    # Already one line before: they must stay so.
    "predict-missing-image": Case(
        lambda tmp, fx: (
            [
                "predict",
                "--checkpoint",
                str(fx["checkpoint"]),
                "--images",
                str(tmp / "nope.jpg"),
                "--out",
                str(tmp / "p"),
            ],
            ("nope.jpg", "missing"),
        ),
        fixtures=("checkpoint",),
    ),
    "check-missing-image": Case(
        lambda tmp, fx: (
            ["logs", "check", str(fx["delete"](png_log(tmp), "images/000002.png"))],
            ("frames.csv", "line 4", "images/000002.png"),
        ),
        fixtures=("delete",),
    ),
    "labels-missing-log-yaml": Case(
        lambda tmp, fx: (
            [
                "labels",
                "--log",
                str(fx["delete"](png_log(tmp), "log.yaml")),
                "--out",
                str(tmp / "labels"),
                "--quiet",
            ],
            ("log.yaml", "missing"),
        ),
        fixtures=("delete",),
    ),
    # Tables.
    "check-nanosecond-frame-timestamps": Case(
        lambda tmp, fx: (
            ["logs", "check", str(fx["ns"](png_log(tmp), "frames.csv", 1))],
            ("frames.csv", "line 2", "column 2", "nanoseconds"),
        ),
        fixtures=("ns",),
    ),
    "check-nanosecond-pose-timestamps": Case(
        lambda tmp, fx: (
            ["logs", "check", str(fx["ns"](png_log(tmp), "poses.csv", 0))],
            ("poses.csv", "line 2", "column 1", "nanoseconds"),
        ),
        fixtures=("ns",),
    ),
    "check-empty-pose-table": Case(
        lambda tmp, fx: (
            ["logs", "check", str(fx["header_only"](png_log(tmp), "poses.csv"))],
            ("poses.csv", "no poses"),
        ),
        fixtures=("header_only",),
    ),
    # Bags.
    "rosbag-zero-quaternion": Case(
        lambda tmp, fx: (
            rosbag_args(make_bag(tmp, zero_quat_at=3), tmp / "out"),
            ("drive.bag", "/odometry/filtered", "message 3", "quaternion"),
        ),
    ),
    # plan.
    "plan-frame-out-of-range": Case(
        lambda tmp, fx: (
            [
                "plan",
                "--checkpoint",
                str(fx["checkpoint"]),
                "--log",
                str(png_log(tmp)),
                "--frame",
                "999",
            ],
            ("--frame", "999", "0..3"),
        ),
        fixtures=("checkpoint",),
    ),
}


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """An untrained model's run folder (enough for the commands to load it)."""
    import torch
    import torch.nn.functional as F  # noqa: N812

    from vstrong.models import ModelConfig, TraversabilityModel, save_model

    torch.manual_seed(0)
    model = TraversabilityModel(ModelConfig(input_width=96, input_height=64))
    model.update_z(F.normalize(torch.randn(4, 64), dim=1))
    run = tmp_path_factory.mktemp("ckpt") / "run"
    save_model(model, run)
    return run


@pytest.fixture(scope="module")
def sim_jpeg_log(tmp_path_factory: pytest.TempPathFactory) -> Callable[[Path], Path]:
    """A copy of a small simulated JPEG log per call: its footprints land in the image, so
    labels and training really decode the frames (the random small log's do not)."""
    import shutil

    from vstrong.sim import SimConfig, synthesize

    src = tmp_path_factory.mktemp("simjpg") / "log"
    synthesize(SimConfig(frames=8, width=96, height=72, image_format="jpg"), src, progress=False)

    def copy(tmp: Path) -> Path:
        return Path(shutil.copytree(src, tmp / "simlog"))

    return copy


@pytest.fixture
def held_lock(tmp_path: Path) -> object:
    fd = hold_lock(tmp_path / "busy")
    yield os.getpid()
    os.close(fd)


def _edit(func: Callable[[Path], None]) -> Callable[[Path, str], Path]:
    def apply(log: Path, rel: str) -> Path:
        func(log / rel)
        return log

    return apply


FILE_EDITS: dict[str, Callable[..., Path]] = {
    "truncate": _edit(truncated),
    "corrupt": _edit(corrupted),
    "delete": _edit(lambda p: p.unlink()),
    "header_only": _edit(lambda p: p.write_text(p.read_text().splitlines()[0] + "\n")),
    "ns": lambda log, rel, column: (ns_table(log / rel, column), log)[1],
}


def _fixtures(request: pytest.FixtureRequest, names: tuple[str, ...]) -> dict:
    fx: dict = {}
    for name in names:
        if name == "held_lock":
            fx["lock_pid"] = request.getfixturevalue("held_lock")
        elif name in FILE_EDITS:
            fx[name] = FILE_EDITS[name]
        else:
            fx[name] = request.getfixturevalue(name)
    return fx


@pytest.mark.parametrize("name", list(CASES))
@pytest.mark.slow
def test_bad_input_is_one_line(name: str, tmp_path: Path, request: pytest.FixtureRequest) -> None:
    case = CASES[name]
    fx = _fixtures(request, case.fixtures)
    args, names = case.build(tmp_path, fx)
    result = run_vstrong(args)
    line = assert_one_line_error(result, *names)
    assert "Premature end" not in line and "libpng" not in line and "Corrupt JPEG" not in line
    for path, text in case.kept(tmp_path).items():
        assert path.read_text() == text, f"{path} was changed or deleted"


@pytest.mark.slow
def test_overwrite_replaces_a_vstrong_log_and_an_empty_folder(tmp_path: Path) -> None:
    log = png_log(tmp_path)
    (log / "cache").mkdir()
    result = run_vstrong([*SYNTH, "--overwrite", "--out", str(log)])
    assert result.returncode == 0, result.stderr
    assert not (log / "cache").exists() and (log / "preview.png").is_file()
    empty = tmp_path / "empty"
    empty.mkdir()
    result = run_vstrong([*SYNTH, "--overwrite", "--out", str(empty)])
    assert result.returncode == 0, result.stderr
    assert (empty / "log.yaml").is_file()


def test_bom_in_frame_table_is_accepted(tmp_path: Path) -> None:
    log = png_log(tmp_path)
    for table in ("frames.csv", "poses.csv"):
        path = log / table
        path.write_bytes(b"\xef\xbb\xbf" + path.read_bytes())
    result = run_vstrong(["logs", "check", "--deep", str(log)])
    assert result.returncode == 0, result.stdout + result.stderr
    assert result.stderr == ""
