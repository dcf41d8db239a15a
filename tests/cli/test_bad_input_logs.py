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
from tests.support.models import with_calibration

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


def emptied(path: Path) -> Path:
    """Make the file zero bytes long (a copy that never got its data)."""
    path.write_bytes(b"")
    return path


def latin1(path: Path, after: bytes) -> Path:
    """Replace the first ``after`` of the file with ``after`` plus a Latin-1 byte (0xE9, an
    e acute), which is no UTF-8."""
    data = path.read_bytes()
    assert after in data, (after, data[:200])
    path.write_bytes(data.replace(after, after + b"\xe9", 1))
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


def rewritten_bag(tmp: Path, kind: str, topic: str, index: int, edit: Callable) -> Path:
    """A test bag of ``kind`` (ros1, ros2-sqlite3, ros2-mcap) whose message ``index`` of
    ``topic`` has its serialised bytes replaced by ``edit(bytes)``: the bag's container is
    sound, that one message is not."""
    pytest.importorskip("rosbags")
    from rosbags.highlevel import AnyReader

    from tests.support.rosbag import typestore, write_bag

    good = write_bag(tmp / f"good-{kind}" if kind != "ros1" else tmp / "good.bag", kind)
    ros1 = kind == "ros1"
    ts = typestore(ros1)
    with AnyReader([good], default_typestore=ts) as reader:
        msgs = [(c.topic, c.msgtype, t, bytes(raw)) for c, t, raw in reader.messages()]
    out = tmp / ("drive.bag" if ros1 else f"drive-{kind}")
    if ros1:
        from rosbags.rosbag1 import Writer

        writer = Writer(out)
    else:
        from rosbags.rosbag2 import StoragePlugin, Writer

        plugin = StoragePlugin.MCAP if kind == "ros2-mcap" else StoragePlugin.SQLITE3
        writer = Writer(out, version=9, storage_plugin=plugin)
    seen: dict[str, int] = {}
    with writer:
        conns = {}
        for name, msgtype, t, raw in msgs:
            if name not in conns:
                conns[name] = writer.add_connection(name, msgtype, typestore=ts)
            n = seen.get(name, 0)
            seen[name] = n + 1
            writer.write(conns[name], t, edit(raw) if (name, n) == (topic, index) else raw)
    return out


def cut_short(raw: bytes) -> bytes:
    """A message cut off a third of the way in (its data array runs past the end)."""
    return raw[: len(raw) // 3]


def huge_length(raw: bytes) -> bytes:
    """The image data array's length field set to 0x7FFFFFF0 (2 GiB), the bytes unchanged."""
    import struct

    from tests.support.rosbag import H, W

    at = raw.find(struct.pack("<I", W * H * 3))
    assert at > 0
    return raw[:at] + struct.pack("<I", 0x7FFFFFF0) + raw[at + 4 :]


def huge_record_length(tmp: Path) -> Path:
    """A ROS 1 bag whose fifth image record's data length field is 0x7FFFFFF0: the bag's
    own framing is broken there, not just one message."""
    import struct

    bag = make_bag(tmp)
    from tests.support.rosbag import Messages, image_at

    m = Messages(True)
    _, _, mt, msg = m.image(100.0, "x", "camera_optical", image_at(0), "rgb8")
    size = len(m.ts.serialize_ros1(msg, mt))
    data = bytearray(bag.read_bytes())
    hits = [k for k in range(len(data) - 4) if data[k : k + 4] == struct.pack("<I", size)]
    assert len(hits) == 9, hits  # one data-length field per image record
    data[hits[4] : hits[4] + 4] = struct.pack("<I", 0x7FFFFFF0)
    bag.write_bytes(bytes(data))
    return bag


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
    # Zero-byte files (OpenCV asserts on an empty buffer: a cv2.error traceback).
    "check-deep-empty-png": Case(
        lambda tmp, fx: (
            ["logs", "check", "--deep", str(fx["empty"](png_log(tmp), "images/000001.png"))],
            ("frames.csv", "line 3", "000001.png", "empty file (0 bytes)"),
        ),
        fixtures=("empty",),
    ),
    "check-deep-empty-depth-png": Case(
        lambda tmp, fx: (
            ["logs", "check", "--deep", str(fx["empty"](png_log(tmp), "depth/000002.png"))],
            ("frames.csv", "line 4", "000002.png", "empty file (0 bytes)"),
        ),
        fixtures=("empty",),
    ),
    "check-empty-bev-map": Case(
        lambda tmp, fx: (
            ["logs", "check", "--deep", str(fx["empty"](png_log(tmp), "bev_map.npz"))],
            ("bev_map.npz", "empty or truncated"),
        ),
        fixtures=("empty",),
    ),
    "train-empty-jpeg": Case(
        lambda tmp, fx: (
            [
                "train",
                "--log",
                str(fx["empty"](fx["sim_jpeg_log"](tmp), "images/000001.jpg")),
                "--out",
                str(tmp / "run"),
                "--quiet",
            ],
            ("000001.jpg", "empty file (0 bytes)"),
        ),
        fixtures=("empty", "sim_jpeg_log"),
    ),
    "predict-empty-image": Case(
        lambda tmp, fx: (
            [
                "predict",
                "--checkpoint",
                str(fx["checkpoint"]),
                "--images",
                str(emptied(jpeg_log(tmp) / "images" / "000001.jpg")),
                "--out",
                str(tmp / "p"),
            ],
            ("000001.jpg", "empty file (0 bytes)"),
        ),
        fixtures=("checkpoint",),
    ),
    # Text files that are not UTF-8 (a UnicodeDecodeError traceback before).
    "check-log-yaml-not-utf8": Case(
        lambda tmp, fx: (
            ["logs", "check", str(latin1(png_log(tmp) / "log.yaml", b"name: tiny").parent)],
            ("log.yaml", "line", "not UTF-8", "0xe9"),
        ),
    ),
    "check-frames-csv-not-utf8": Case(
        lambda tmp, fx: (
            ["logs", "check", str(latin1(png_log(tmp) / "frames.csv", b"images/000001").parent)],
            ("frames.csv", "line 3", "not UTF-8", "0xe9"),
        ),
    ),
    "check-poses-csv-not-utf8": Case(
        lambda tmp, fx: (
            ["logs", "check", str(latin1(png_log(tmp) / "poses.csv", b"timestamp").parent)],
            ("poses.csv", "line 1", "not UTF-8"),
        ),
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
    # A message that does not deserialise on a topic that is not per frame: refused, naming
    # the bag, the topic, the message and its time (an AnyReaderError traceback before).
    **{
        f"rosbag-{kind}-undecodable-odometry": Case(
            lambda tmp, fx, kind=kind: (
                rosbag_args(
                    rewritten_bag(tmp, kind, "/odometry/filtered", 4, cut_short), tmp / "out"
                ),
                ("drive", "/odometry/filtered message 4", "received at 100.200 s", "Odometry"),
            ),
        )
        for kind in ("ros1", "ros2-sqlite3", "ros2-mcap")
    },
    # The bag's own framing broken (a record length past the end of the file).
    "rosbag-ros1-record-length-0x7ffffff0": Case(
        lambda tmp, fx: (
            rosbag_args(huge_record_length(tmp), tmp / "out"),
            ("drive.bag", "cannot read the bag", "2147483632"),
        ),
    ),
    # Topics of the wrong type name the flag, the topic and its type.
    "rosbag-image-topic-is-odometry": Case(
        lambda tmp, fx: (
            [
                *rosbag_args(make_bag(tmp), tmp / "out"),
                "--image-topic",
                "/odometry/filtered",
            ],
            ("--image-topic", "'/odometry/filtered'", "nav_msgs/msg/Odometry"),
        ),
    ),
    "rosbag-camera-info-topic-is-image": Case(
        lambda tmp, fx: (
            [
                *rosbag_args(make_bag(tmp), tmp / "out"),
                "--camera-info-topic",
                "/pylon_camera_node/image_raw",
            ],
            ("--camera-info-topic", "'/pylon_camera_node/image_raw'", "sensor_msgs/msg/Image"),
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
    save_model(with_calibration(model), run)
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
    "empty": _edit(emptied),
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


@pytest.mark.parametrize("kind", ["ros1", "ros2-sqlite3", "ros2-mcap"])
@pytest.mark.parametrize("edit", [cut_short, huge_length], ids=["cut-short", "length-0x7ffffff0"])
@pytest.mark.slow
def test_undecodable_image_message_is_skipped_and_counted(
    kind: str, edit: Callable[[bytes], bytes], tmp_path: Path
) -> None:
    """One image message whose bytes do not deserialise loses that frame only: the import
    goes on, says which message it skipped (bag, topic, index, time) and counts it in the
    summary and in log.yaml's source.dropped."""
    from tests.support.rosbag import IMAGE, IMAGE_T
    from vstrong.logs import Log

    bag = rewritten_bag(tmp_path, kind, IMAGE, 4, edit)
    out = tmp_path / "out"
    args = [a for a in rosbag_args(bag, out) if a != "--quiet"]
    result = run_vstrong(args)
    assert result.returncode == 0, result.stderr
    assert "Traceback" not in result.stderr
    warned = [line for line in result.stderr.splitlines() if line.startswith("warning:")]
    skipped = [line for line in warned if "undecodable" in line and "skipped" in line]
    assert len(skipped) == 1, result.stderr
    assert bag.name in skipped[0] and f"{IMAGE} message 4" in skipped[0], skipped
    assert "received at 101.000 s" in skipped[0], skipped
    summary = [line for line in result.stderr.splitlines() if "wrote" in line]
    assert summary and "dropped 1; 1 undecodable message" in summary[0], result.stderr
    log = Log.open(out)
    assert len(log) == len(IMAGE_T) - 1
    assert log.meta.source["dropped"]["undecodable message"] == 1
