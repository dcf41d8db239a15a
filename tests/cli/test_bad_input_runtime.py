"""Bad input to the runtime's commands on the INPUT side: ``vstrong replay`` (its
extrinsics, its bag's topics and messages, its flags) and ``vstrong ros1 --params``.

Refusals are one line on stderr naming the file or flag, exit 1, no traceback. A bag
message that cannot be decoded is skipped, counted and reported in the summary (one
corrupt message loses that message, not the drive); a topic none of whose messages
decodes is refused. Frames whose camera info disagrees with the image are skipped by the
runtime and by the online learner alike, in both learner modes; ``--realtime`` does not
sleep through a jump of the stamps.
"""

from __future__ import annotations

import shutil
import struct
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("rosbags", reason="rosbags (the 'ros' extra) is not installed")

from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore

from tests.runtime import _bags
from tests.support.models import save_tiny_checkpoint
from tests.support.rosbag import Messages

from .bad_input import assert_one_line_error, run_vstrong

BT = [
    "--image-topic", _bags.IMAGE,
    "--camera-info-topic", _bags.INFO,
    "--pose-source", f"odom:{_bags.ODOM}",
]  # fmt: skip
MIRROR = np.diag([-1.0, 1.0, 1.0, 1.0])
"""A reflection: orthonormal rows, determinant -1 (projects the costmap mirrored)."""
NOT_UTF8 = b"T_base_camera: \xff\xfe [1, 0]\n"


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return save_tiny_checkpoint(tmp_path_factory.mktemp("model") / "run", 64, 48)


@pytest.fixture(scope="module")
def bag(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return _bags.write_bag(tmp_path_factory.mktemp("bag") / "in", "ros2-sqlite3")


def rewrite_bag(
    src: Path, dst: Path, kind: str, mutate: Callable[[str, int, bytes], bytes]
) -> Path:
    """Copy bag ``src`` to ``dst`` (``kind``: ros1, ros2-sqlite3, ros2-mcap) with each
    message's raw bytes passed through ``mutate(topic, index on its topic, raw)``."""
    ts = get_typestore(Stores.LATEST)
    with AnyReader([src], default_typestore=ts) as reader:
        conns = {c.topic: c for c in reader.connections}
        items = [(c.topic, t, bytes(raw)) for c, t, raw in reader.messages()]
    if kind == "ros1":
        from rosbags.rosbag1 import Writer

        writer = Writer(dst)
    else:
        from rosbags.rosbag2 import StoragePlugin, Writer

        plugin = StoragePlugin.MCAP if kind == "ros2-mcap" else StoragePlugin.SQLITE3
        writer = Writer(dst, version=9, storage_plugin=plugin)
    with writer:
        out = {}
        for topic, c in conns.items():
            if kind == "ros1":
                out[topic] = writer.add_connection(
                    topic, c.msgtype, msgdef=c.msgdef.data, md5sum=c.digest
                )
            else:
                out[topic] = writer.add_connection(topic, c.msgtype, typestore=ts)
        seen: dict[str, int] = {}
        for topic, t, raw in items:
            k = seen.get(topic, 0)
            seen[topic] = k + 1
            writer.write(out[topic], t, mutate(topic, k, raw))
    return dst


def truncated(raw: bytes) -> bytes:
    """The first 20 bytes only: the header's frame_id string runs past the end."""
    return raw[:20]


def huge_length(raw: bytes) -> bytes:
    """The image data's sequence length field set to 0x7FFFFFF0 (the data itself kept):
    a decoder trusting it would allocate 2 GiB or read past the message."""
    n = 32 * 24 * 3  # the bag's images are 32 x 24 rgb8, the data its last field
    return raw[: -(n + 4)] + struct.pack("<I", 0x7FFFFFF0) + raw[-n:]


def broken_bag(tmp: Path, kind: str, corrupt: Callable[[bytes], bytes], which: str) -> Path:
    """The fixture drive with image message 2 (``which="one"``) or every image message
    (``"all"``) corrupted."""
    (tmp / "clean").mkdir()
    clean = _bags.write_bag(tmp / "clean" / ("in.bag" if kind == "ros1" else "in"), kind)

    def mutate(topic: str, k: int, raw: bytes) -> bytes:
        hit = topic == _bags.IMAGE and (which == "all" or k == 2)
        return corrupt(raw) if hit else raw

    return rewrite_bag(clean, tmp / ("broken.bag" if kind == "ros1" else "broken"), kind, mutate)


def write_drive(
    path: Path,
    kind: str = "ros2-sqlite3",
    info_size: tuple[int, int] = (32, 24),
    image_dt: float = 0.0,
    empty_at: int | None = None,
    pose_times: np.ndarray = _bags.POSE_T,
) -> Path:
    """The fixture drive (32 x 24 images, odometry at ``pose_times``, /tf_static) with its
    camera_info saying ``info_size``, the images stamped ``image_dt`` s later than usual,
    and image ``empty_at`` a 0 x 0 one."""
    b = Messages(kind == "ros1")
    static = [b.transform(_bags.POSE_T[0], "base_link", _bags.CAMERA_FRAME, _bags.T_BASE_CAMERA)]
    msgs = [b.tf(_bags.POSE_T[0], "/tf_static", static)]
    w, h = info_size
    for i, t in enumerate(_bags.IMAGE_T):
        intrinsics = (0.8 * w, 0.8 * w, (w - 1) / 2, (h - 1) / 2)
        msgs.append(
            b.camera_info(
                t - 0.001, _bags.INFO, _bags.CAMERA_FRAME, (w, h), intrinsics, np.zeros(5)
            )
        )
        st = float(t) + image_dt
        if i == empty_at:
            mt = "sensor_msgs/msg/Image"
            empty = b.T[mt](
                header=b.header(st, _bags.CAMERA_FRAME),
                height=0,
                width=0,
                encoding="rgb8",
                is_bigendian=0,
                step=0,
                data=np.zeros(0, np.uint8),
            )
            msgs.append((st, _bags.IMAGE, mt, empty))
        else:
            rgb = _bags.image_at(i, 32, 24)
            msgs.append(b.image(st, _bags.IMAGE, _bags.CAMERA_FRAME, rgb, "rgb8"))
    msgs += [b.odometry(t, _bags.ODOM, _bags.odom_pose(float(t))) for t in pose_times]
    return b.write(path, kind, msgs)


# ---- one-line refusals -------------------------------------------------------------------


@dataclass
class Case:
    make: Callable[[Path, Path, Path], list[object]]
    """(tmp, bag, run) -> the command's arguments."""
    names: tuple[str, ...]


def _replay(tmp: Path, bag: Path, run: Path, *extra: object, topics: list[str] = BT) -> list:
    return [
        "replay",
        "--source",
        bag,
        "--run",
        run,
        "--out",
        tmp / "out",
        "--quiet",
        *topics,
        *extra,
    ]


def _file(tmp: Path, name: str, data: bytes | str) -> Path:
    p = tmp / name
    p.write_bytes(data if isinstance(data, bytes) else data.encode())
    return p


def _with_topics(image: str, info: str, pose: str) -> list[str]:
    return ["--image-topic", image, "--camera-info-topic", info, "--pose-source", pose]


def _all_images_broken(tmp: Path, bag: Path, run: Path) -> list:
    return _replay(tmp, broken_bag(tmp, "ros2-mcap", truncated, "all"), run)


REPLAY_CASES = {
    "mirrored extrinsics": Case(
        lambda t, b, r: _replay(
            t, b, r, "--extrinsics", _file(t, "mirror.yaml", f"T_base_camera: {MIRROR.tolist()}\n")
        ),
        ("mirror.yaml", "T_base_camera", "determinant -1"),
    ),
    "extrinsics not UTF-8": Case(
        lambda t, b, r: _replay(t, b, r, "--extrinsics", _file(t, "latin1.yaml", NOT_UTF8)),
        ("latin1.yaml", "not UTF-8"),
    ),
    "image topic is the odometry": Case(
        lambda t, b, r: _replay(
            t, b, r, topics=_with_topics(_bags.ODOM, _bags.INFO, f"odom:{_bags.ODOM}")
        ),
        ("--image-topic", _bags.ODOM, "nav_msgs/msg/Odometry"),
    ),
    "camera_info topic is the image": Case(
        lambda t, b, r: _replay(
            t, b, r, topics=_with_topics(_bags.IMAGE, _bags.IMAGE, f"odom:{_bags.ODOM}")
        ),
        ("--camera-info-topic", _bags.IMAGE, "sensor_msgs/msg/Image"),
    ),
    "odometry topic is the camera_info": Case(
        lambda t, b, r: _replay(
            t, b, r, topics=_with_topics(_bags.IMAGE, _bags.INFO, f"odom:{_bags.INFO}")
        ),
        ("--pose-source", _bags.INFO, "sensor_msgs/msg/CameraInfo"),
    ),
    "extent of 10000 km": Case(
        lambda t, b, r: _replay(t, b, r, "--extent", "1e7"), ("--extent", "cells")
    ),
    "lethal probability 0": Case(
        lambda t, b, r: _replay(t, b, r, "--lethal-probability", "0"),
        ("--lethal-probability", "(0, 1]"),
    ),
    "lethal probability above 1": Case(
        lambda t, b, r: _replay(t, b, r, "--lethal-probability", "1.5"),
        ("--lethal-probability", "(0, 1]"),
    ),
    "ros1 params lethal probability 0": Case(
        lambda t, b, r: [
            "ros1",
            "--params",
            _file(t, "lp.yaml", "model: /m\nruntime:\n  costmap:\n    lethal_probability: 0\n"),
        ],
        ("lp.yaml", "runtime.costmap.lethal_probability", "(0, 1]"),
    ),
    "negative sync tolerance": Case(
        lambda t, b, r: _replay(t, b, r, "--sync-tolerance", "-1"), ("--sync-tolerance",)
    ),
    "NaN sync tolerance": Case(
        lambda t, b, r: _replay(t, b, r, "--sync-tolerance", "nan"), ("--sync-tolerance",)
    ),
    "empty odom frame": Case(
        lambda t, b, r: _replay(t, b, r, "--odom-frame", ""), ("--odom-frame", "frame id")
    ),
    "every image message broken": Case(
        _all_images_broken, ("broken", _bags.IMAGE, "could be decoded")
    ),
    "ros1 params not UTF-8": Case(
        lambda t, b, r: ["ros1", "--params", _file(t, "params.yaml", NOT_UTF8)],
        ("params.yaml", "not UTF-8"),
    ),
    "ros1 params with a mirrored T_base_camera": Case(
        lambda t, b, r: [
            "ros1",
            "--params",
            _file(t, "mirror.yaml", f"model: /m\nT_base_camera: {MIRROR.tolist()}\n"),
        ],
        ("mirror.yaml", "T_base_camera", "determinant -1"),
    ),
    "ros1 empty odom frame": Case(
        lambda t, b, r: ["ros1", "--model", "/m", "--odom-frame", ""],
        ("command-line flags", "runtime.odom_frame"),
    ),
}


@pytest.mark.slow
@pytest.mark.parametrize("case", REPLAY_CASES.values(), ids=list(REPLAY_CASES))
def test_bad_runtime_input_is_one_line(tmp_path: Path, bag: Path, run_dir: Path, case: Case):
    args = case.make(tmp_path, bag, run_dir)
    assert_one_line_error(run_vstrong(args), *case.names)
    assert not (tmp_path / "out").exists()


@pytest.mark.slow
@pytest.mark.parametrize("name", ["images/000002.png", "depth/000002.png"])
def test_replay_of_a_log_with_a_zero_byte_file_is_one_line(
    tmp_path: Path, tiny_forest_log: Path, run_dir: Path, name: str
) -> None:
    log = tmp_path / "log"
    shutil.copytree(tiny_forest_log, log)
    (log / name).write_bytes(b"")
    out = tmp_path / "out"
    r = run_vstrong(["replay", "--source", log, "--run", run_dir, "--out", out, "--quiet"])
    assert_one_line_error(r, name, "empty file (0 bytes)")
    assert not out.exists()


# ---- broken messages: skipped and counted --------------------------------------------------


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["ros1", "ros2-sqlite3", "ros2-mcap"])
@pytest.mark.parametrize("corrupt", [truncated, huge_length], ids=["undecodable", "huge-length"])
def test_a_broken_image_message_is_skipped_and_reported(
    tmp_path: Path, run_dir: Path, kind: str, corrupt: Callable[[bytes], bytes]
) -> None:
    src = broken_bag(tmp_path, kind, corrupt, "one")
    out = tmp_path / "out"
    r = run_vstrong(["replay", "--source", src, "--run", run_dir, "--out", out, "--quiet", *BT])
    assert r.returncode == 0, r.stderr
    assert "Traceback" not in r.stderr
    n = len(_bags.IMAGE_T)
    assert f"frames: {n - 1} in, {n - 1} processed" in r.stdout
    line = next(x for x in r.stdout.splitlines() if x.startswith("broken messages"))
    assert f"1 on {_bags.IMAGE}" in line and "does not decode" in line
    assert (out / "metadata.yaml").is_file()


# ---- frames the runtime skips, the learner skips too ----------------------------------------


@pytest.mark.slow
@pytest.mark.parametrize("mode", [[], ["--learn-sync"]], ids=["thread", "sync"])
def test_frames_not_matching_their_camera_info_do_not_break_learning(
    tmp_path: Path, run_dir: Path, mode: list[str]
) -> None:
    # camera_info says 48 x 36 for 32 x 24 images, and one image is 0 x 0. Poses at 50 Hz
    # for 8 s: every frame has the 300 samples of its label horizon, so the learner
    # labels them (where a stored bad frame would fail).
    poses = 50.0 + 0.02 * np.arange(400)
    src = write_drive(tmp_path / "in", info_size=(48, 36), empty_at=3, pose_times=poses)
    out = tmp_path / "out"
    args = ["replay", "--source", src, "--run", run_dir, "--out", out, "--quiet", *BT, "--learn"]
    r = run_vstrong([*args, *mode, "--learn-out", tmp_path / "model"])
    assert "Traceback" not in r.stderr, r.stderr
    assert r.returncode == 0, r.stderr
    n = len(_bags.IMAGE_T)
    assert f"{n} skipped ({n} bad_frame)" in r.stdout
    assert f"{n} not matching their camera info" in r.stdout
    assert "learning stopped" not in r.stdout + r.stderr


# ---- --realtime and a jump of the stamps ------------------------------------------------------


@pytest.mark.slow
def test_realtime_does_not_sleep_through_a_jump_of_the_stamps(tmp_path: Path, run_dir: Path):
    # The camera stamped by another clock: 2.1e9 s after the odometry.
    src = write_drive(tmp_path / "in", image_dt=2.1e9)
    out = tmp_path / "out"
    t0 = time.monotonic()
    r = run_vstrong(
        ["replay", "--source", src, "--run", run_dir, "--out", out, "--quiet", *BT, "--realtime"],
        timeout=120,
    )
    assert time.monotonic() - t0 < 60
    assert r.returncode == 0, r.stderr
    assert "Traceback" not in r.stderr
    jumps = [x for x in r.stderr.splitlines() if "--realtime" in x and "jump" in x]
    assert len(jumps) == 1, r.stderr
