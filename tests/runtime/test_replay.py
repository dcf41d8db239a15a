"""``vstrong replay`` over a synthetic log, a ROS 1 bag and ROS 2 bags (sqlite3, MCAP),
read back with an independent MCAP reader (``mcap`` + ``mcap-ros2-support``)."""

from __future__ import annotations

import re
from collections import defaultdict
from pathlib import Path

import cv2
import numpy as np
import pytest

pytest.importorskip("rosbags", reason="rosbags (the 'ros' extra) is not installed")
pytest.importorskip("mcap.reader", reason="mcap is not installed")
pytest.importorskip("mcap_ros2.decoder", reason="mcap-ros2-support is not installed")

import mcap.reader as mcap_reader
import mcap_ros2.decoder as mcap_ros2

from tests.cli.bad_input import assert_one_line_error, run_vstrong
from tests.runtime import _bags
from tests.support.models import save_tiny_checkpoint
from tests.support.sim import make_sim_log
from vstrong.cli.main import main
from vstrong.inference import Predictor
from vstrong.logs import Log
from vstrong.runtime import Runtime, RuntimeConfig
from vstrong.runtime.replay import (
    BagTopics,
    check_bag_output,
    check_replay_outputs,
    merged_events,
    open_source,
    run_loop,
)
from vstrong.utils.errors import UserError


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory) -> Path:
    return save_tiny_checkpoint(tmp_path_factory.mktemp("model") / "run", 64, 48)


def read_bag(folder: Path) -> dict[str, list[tuple[int, object]]]:
    """topic -> [(log_time ns, decoded message)] through the mcap package alone."""
    files = list(folder.glob("*.mcap"))
    assert len(files) == 1, files
    got: dict[str, list[tuple[int, object]]] = defaultdict(list)
    with files[0].open("rb") as fh:
        reader = mcap_reader.make_reader(fh, decoder_factories=[mcap_ros2.DecoderFactory()])
        for schema, channel, message, ros in reader.iter_decoded_messages():
            assert schema.encoding == "ros2msg"
            got[channel.topic].append((message.log_time, ros))
    return got


def library_outputs(source: Path, run_dir: Path, topics: BagTopics | None = None) -> list:
    """What the library computes for the same drive (runtime + loop, no bag)."""
    src = open_source(source, topics, need_extrinsics=True)
    outs: list = []
    rt = Runtime(
        Predictor.from_checkpoint(run_dir),
        src.T_base_camera,
        RuntimeConfig(),
        ego_mask=src.ego_mask,
    )
    run_loop(rt, merged_events(src, 0.25), on_output=outs.append)
    src.close()
    return outs


def check_bag(bag: dict, outs: list, stamps: np.ndarray, image_topic: str, cam_frame: str) -> None:
    ns = [round(t * 1e9) for t in stamps]
    grids = bag["/vstrong/costmap"]
    images = bag["/vstrong/cost_image"]
    assert len(grids) == len(images) == len(outs) == len(stamps)
    assert [t for t, _ in grids] == ns and [t for t, _ in images] == ns
    assert len(bag[image_topic]) == len(stamps)
    assert len(bag["/tf"]) == len(stamps) and len(bag["/tf_static"]) == 1
    for (_, g), (_, im), out, t in zip(grids, images, outs, ns, strict=True):
        assert g.header.frame_id == "odom"
        assert g.header.stamp.sec * 10**9 + g.header.stamp.nanosec == t
        data = np.asarray(g.data, dtype=np.int8)
        assert data.size == g.info.width * g.info.height
        assert data.min() >= -1 and data.max() <= 100 and (data >= 0).any()
        # The very grid the library computed, in the message's own layout.
        np.testing.assert_array_equal(data, out.occupancy)
        assert (g.info.width, g.info.height) == (out.width, out.height)
        assert g.info.resolution == pytest.approx(out.resolution)
        assert (g.info.origin.position.x, g.info.origin.position.y) == pytest.approx(out.origin_xy)
        assert g.info.origin.orientation.w == 1.0
        # The robot sits at the centre of the rolling window (REP 105 local costmap).
        robot = out.T_odom_base[:2, 3]
        centre = np.array(out.origin_xy) + 0.5 * out.resolution * np.array([out.width, out.height])
        assert np.abs(robot - centre).max() <= out.resolution
        assert im.header.frame_id == cam_frame and im.encoding == "32FC1"
        c = np.frombuffer(bytes(im.data), "<f4").reshape(im.height, im.width)
        np.testing.assert_array_equal(c, out.cost_image)
        finite = c[np.isfinite(c)]
        assert finite.size and finite.min() >= 0 and finite.max() <= 1


@pytest.mark.slow
def test_replay_of_a_vstrong_log(tmp_path, sim_root, run_dir) -> None:
    log = make_sim_log(sim_root, "forest-trail", frames=5, seed=3, width=64, height=48)
    out = tmp_path / "out"
    rc = main(["replay", "--source", str(log), "--run", str(run_dir), "--out", str(out), "--quiet"])
    assert rc == 0
    bag = read_bag(out)
    stamps = Log.open(log).timestamps
    check_bag(bag, library_outputs(log, run_dir), stamps, "/camera/image_raw", "camera")
    assert not list(tmp_path.glob(".out.*"))  # no temporary folder or lock left behind
    # The picture of the drive: 4 evenly spaced rows of camera | cost | costmap.
    sheet = cv2.imread(str(out / "preview.png"))
    assert sheet is not None and sheet.shape[0] == 4 * 240
    # An existing bag is replaced only with --overwrite.
    args = ["replay", "--source", str(log), "--run", str(run_dir), "--out", str(out), "--quiet"]
    before = sorted(p.name for p in out.iterdir())
    assert main(args) == 1
    assert sorted(p.name for p in out.iterdir()) == before
    assert main([*args, "--overwrite", "--flat-ground"]) == 0
    assert len(read_bag(out)["/vstrong/costmap"]) == len(stamps)


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["ros1", "ros2-sqlite3", "ros2-mcap"])
def test_replay_of_ros_bags(tmp_path, run_dir, kind) -> None:
    # The MCAP input also changes its camera size mid-stream.
    change = 3 if kind == "ros2-mcap" else None
    src = _bags.write_bag(tmp_path / ("in.bag" if kind == "ros1" else "in"), kind, change)
    out = tmp_path / "out"
    topics = ["--image-topic", _bags.IMAGE, "--camera-info-topic", _bags.INFO]
    rc = main(
        ["replay", "--source", str(src), "--run", str(run_dir), "--out", str(out), "--quiet",
         *topics, "--pose-source", f"odom:{_bags.ODOM}"]
    )  # fmt: skip
    assert rc == 0
    bag = read_bag(out)
    bt = BagTopics(_bags.IMAGE, _bags.INFO, f"odom:{_bags.ODOM}")
    outs = library_outputs(src, run_dir, bt)
    check_bag(bag, outs, _bags.IMAGE_T, _bags.IMAGE, _bags.CAMERA_FRAME)
    sizes = [(m.width, m.height) for _, m in bag["/vstrong/cost_image"]]
    expect = [_bags.image_size(i, change) for i in range(len(_bags.IMAGE_T))]
    assert sizes == expect
    # The extrinsics came from /tf_static and the pose from the odometry, interpolated.
    _, tf = bag["/tf_static"][0]
    t = tf.transforms[0].transform.translation
    assert (t.x, t.y, t.z) == pytest.approx(tuple(_bags.T_BASE_CAMERA[:3, 3]))
    np.testing.assert_allclose(
        outs[2].T_odom_base, _bags.odom_pose(float(_bags.IMAGE_T[2])), atol=1e-9
    )


@pytest.mark.slow
def test_replay_with_a_depth_topic_uses_it_and_drops_frames_without(tmp_path, run_dir) -> None:
    src = _bags.write_bag(tmp_path / "in", "ros2-mcap", depth_skip=2)
    out = tmp_path / "out"
    flags = ["--image-topic", _bags.IMAGE, "--camera-info-topic", _bags.INFO]
    flags += ["--pose-source", f"odom:{_bags.ODOM}", "--depth-topic", _bags.DEPTH]
    rc = main(["replay", "--source", str(src), "--run", str(run_dir), "--out", str(out), *flags])
    assert rc == 0
    bt = BagTopics(_bags.IMAGE, _bags.INFO, f"odom:{_bags.ODOM}", depth_topic=_bags.DEPTH)
    outs = library_outputs(src, run_dir, bt)
    stamps = np.delete(_bags.IMAGE_T, 2)  # image 2 has no depth: dropped, not flat ground
    check_bag(read_bag(out), outs, stamps, _bags.IMAGE, _bags.CAMERA_FRAME)
    # 4 m of depth along a camera pitched 30 degrees down from 1.4 m: the points are
    # 1.4 - 4 sin(30) = -0.6 m, inside the height band, so the map is not the flat one.
    flat = library_outputs(src, run_dir, BagTopics(_bags.IMAGE, _bags.INFO, f"odom:{_bags.ODOM}"))
    assert not np.array_equal(outs[-1].occupancy, flat[-1].occupancy)


def test_replay_extrinsics_yaml_overrides_the_source(tmp_path, run_dir) -> None:
    src = _bags.write_bag(tmp_path / "in", "ros2-sqlite3")
    T = _bags.T_BASE_CAMERA.copy()
    T[2, 3] = 2.0  # a higher camera sees the ground farther away
    (tmp_path / "ext.yaml").write_text(f"T_base_camera: {T.tolist()}\n")
    out = tmp_path / "out"
    rc = main(
        ["replay", "--source", str(src), "--run", str(run_dir), "--out", str(out), "--quiet",
         "--image-topic", _bags.IMAGE, "--camera-info-topic", _bags.INFO,
         "--pose-source", f"odom:{_bags.ODOM}", "--extrinsics", str(tmp_path / "ext.yaml")]
    )  # fmt: skip
    assert rc == 0
    _, tf = read_bag(out)["/tf_static"][0]
    assert tf.transforms[0].transform.translation.z == pytest.approx(2.0)


def test_check_bag_output_refuses_other_folders(tmp_path) -> None:
    other = tmp_path / "notes"
    other.mkdir()
    (other / "keep.txt").write_text("mine")
    with pytest.raises(FileExistsError, match="not a ROS 2 bag"):
        check_bag_output(other, overwrite=True)
    (tmp_path / "empty").mkdir()
    check_bag_output(tmp_path / "empty", overwrite=True)
    with pytest.raises(FileExistsError):
        check_bag_output(tmp_path / "empty", overwrite=False)


@pytest.mark.slow
def test_replay_bad_input_is_one_line(tmp_path, sim_root, run_dir) -> None:
    log = make_sim_log(sim_root, "forest-trail", frames=5, seed=3, width=64, height=48)
    other = tmp_path / "notes"
    other.mkdir()
    (other / "keep.txt").write_text("mine")
    r = run_vstrong(
        ["replay", "--source", log, "--run", run_dir, "--out", other, "--overwrite", "--quiet"]
    )
    assert_one_line_error(r, "notes", "not a ROS 2 bag")
    assert (other / "keep.txt").read_text() == "mine"
    bag = _bags.write_bag(tmp_path / "in", "ros2-sqlite3")
    r = run_vstrong(["replay", "--source", bag, "--run", run_dir, "--out", tmp_path / "o"])
    assert_one_line_error(r, "--image-topic", "--pose-source")
    r = run_vstrong(
        ["replay", "--source", bag, "--run", run_dir, "--out", tmp_path / "o",
         "--image-topic", "/nope", "--camera-info-topic", _bags.INFO, "--pose-source", "odom:/odom"]
    )  # fmt: skip
    assert_one_line_error(r, "/nope", _bags.IMAGE)
    (tmp_path / "bad.yaml").write_text("T_base_camera: [[1, 0], [0, 1]]\n")
    r = run_vstrong(
        ["replay", "--source", log, "--run", run_dir, "--out", tmp_path / "o",
         "--extrinsics", tmp_path / "bad.yaml"]
    )  # fmt: skip
    assert_one_line_error(r, "bad.yaml", "4x4")
    # A YAML syntax error (the parser's message spans several lines) is still one line.
    (tmp_path / "broken.yaml").write_text("T_base_camera: [\n")
    r = run_vstrong(
        ["replay", "--source", log, "--run", run_dir, "--out", tmp_path / "o",
         "--extrinsics", tmp_path / "broken.yaml"]
    )  # fmt: skip
    assert_one_line_error(r, "broken.yaml", "cannot read extrinsics YAML")
    r = run_vstrong(
        ["replay", "--source", log, "--run", run_dir, "--out", tmp_path / "o",
         "--ego-mask", tmp_path / "hood.png"]
    )  # fmt: skip
    assert_one_line_error(r, "hood.png", "--ego-mask")


# ---- what replay may write over (its own outputs only) -----------------------------------

REPLAY_MARK = '{"format": "vstrong-replay-bag", "version": 1}\n'
ADAPTED_MARK = '{"format": "vstrong-adapted-model", "version": 1}\n'
LEGACY = {
    "model.yaml": "config:\n  online: {lr: 0.001}\n",
    "model.safetensors": "w",
    "online_stats.json": "{}\n",
}


def _recorded(tmp: Path) -> Path:
    return _bags.write_bag(tmp / "bag", "ros2-mcap")


def _replay_written(tmp: Path) -> Path:
    bag = _recorded(tmp)
    (bag / "vstrong_replay.json").write_text(REPLAY_MARK)
    return bag


def _replay_written_with_notes(tmp: Path) -> Path:
    bag = _replay_written(tmp)
    (bag / "notes.txt").write_text("mine")
    return bag


def _foreign_marker(tmp: Path) -> Path:
    bag = _recorded(tmp)
    (bag / "vstrong_replay.json").write_text('{"format": "someone-else"}\n')
    return bag


@pytest.mark.parametrize(
    ("make", "allowed"),
    [
        (_recorded, False),  # a recording: a ROS 2 bag, but not one replay wrote
        (_foreign_marker, False),
        (_replay_written_with_notes, False),  # the user added a file to replay's bag
        (_replay_written, True),
    ],
)
def test_overwrite_replaces_only_a_bag_replay_wrote(tmp_path, make, allowed) -> None:
    bag = make(tmp_path)
    before = {p.name: p.read_bytes() for p in bag.iterdir()}
    if allowed:
        check_bag_output(bag, overwrite=True)
        return
    with pytest.raises(FileExistsError, match="not a ROS 2 bag written by vstrong replay"):
        check_bag_output(bag, overwrite=True)
    assert {p.name: p.read_bytes() for p in bag.iterdir()} == before


def _adapted(folder: Path, extra: dict[str, str] | None = None) -> Path:
    folder.mkdir()
    files = {"adapted_model.json": ADAPTED_MARK, "model.yaml": "x: 1\n", **(extra or {})}
    for name, text in files.items():
        (folder / name).write_text(text)
    return folder


@pytest.mark.parametrize(
    ("layout", "kwargs", "match"),
    [
        # (out, learn_out, inputs) relative to tmp_path; match None: allowed.
        (("src", None, [("--source", "src")]), {}, "--out is the --source"),
        (("src/o", None, [("--source", "src")]), {}, "--out is inside the --source"),
        (("o", None, [("--source", "o/x/src")]), {}, "--out contains the --source"),
        (("run/o", None, [("--run", "run")]), {}, "--out is inside the --run"),
        (("o", None, [("--run", "run/model.safetensors")]), {}, None),
        (("o", "run", [("--run", "run/model.yaml")]), {}, "--learn-out is the --run"),
        (("o", "run/adapted", [("--run", "run")]), {}, "--learn-out is inside the --run"),
        (("o", "o", []), {}, "--learn-out is the --out"),
        (("o", "o/m", []), {}, "--learn-out is inside the --out"),
        (("o/b", "o", []), {}, "--learn-out contains the --out"),
        (("o", "src", [("--source", "src")]), {}, "--learn-out is the --source"),
        (("/", None, []), {}, "--out is the file-system root"),
        (("o", "/", []), {}, "--learn-out is the file-system root"),
        (("o", "mine", []), {"mine": {"model.yaml": "x: 1\n"}}, "not an adapted model"),
        (("o", "ad", []), {"ad": "adapted"}, "--overwrite replaces it"),
        (("o", "ad", []), {"ad": "adapted+notes"}, "not an adapted model"),
        (("o", "m", []), {"m": {}}, None),  # an empty folder
        # Saved before the marker: the learner's settings in model.yaml, its three files.
        (("o", "old", []), {"old": LEGACY}, "--overwrite replaces it"),
        (("o", "old", []), {"old": {**LEGACY, "model.yaml": "x: 1\n"}}, "not an adapted model"),
        (("o", "m-new", []), {}, None),
    ],
)
def test_check_replay_outputs(tmp_path, layout, kwargs, match) -> None:
    out, learn_out, inputs = layout
    for name, content in kwargs.items():
        if content == "adapted":
            _adapted(tmp_path / name)
        elif content == "adapted+notes":
            _adapted(tmp_path / name, {"notes.txt": "mine"})
        else:
            (tmp_path / name).mkdir()
            for n, text in content.items():
                (tmp_path / name / n).write_text(text)
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "model.yaml").write_text("x: 1\n")
    (tmp_path / "run" / "model.safetensors").write_bytes(b"w")
    (tmp_path / "src").mkdir()
    before = sorted(str(p) for p in tmp_path.rglob("*"))

    def at(p: str) -> Path:
        return tmp_path / p

    ins = [(flag, at(p)) for flag, p in inputs]
    lo = None if learn_out is None else at(learn_out)
    if match is None:
        check_replay_outputs(at(out), False, lo, ins)
    else:
        with pytest.raises(UserError, match=re.escape(match)):
            check_replay_outputs(at(out), False, lo, ins)
    assert sorted(str(p) for p in tmp_path.rglob("*")) == before  # a check writes nothing


def test_check_replay_outputs_lets_overwrite_replace_an_adapted_model(tmp_path) -> None:
    ad = _adapted(tmp_path / "ad")
    check_replay_outputs(tmp_path / "o", True, ad)


@pytest.mark.slow
def test_learner_saves_only_into_its_own_folder(tmp_path, run_dir) -> None:
    from vstrong.runtime.online import OnlineConfig, build_learner

    learner = build_learner(run_dir, _bags.T_BASE_CAMERA, OnlineConfig(mode="sync"))
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "model.yaml").write_text("mine: 1\n")
    with pytest.raises(UserError, match="not an adapted model"):
        learner.save(mine)
    assert [p.name for p in mine.iterdir()] == ["model.yaml"]
    assert (mine / "model.yaml").read_text() == "mine: 1\n"
    weights = (run_dir / "model.safetensors").read_bytes()
    with pytest.raises(UserError, match="not an adapted model"):
        learner.save(run_dir)  # a trained run folder
    assert (run_dir / "model.safetensors").read_bytes() == weights
    # Into a new folder, and again into it (its own): one unit, loadable.
    out = tmp_path / "adapted"
    assert learner.save(out) == out
    learner.save(out)
    names = sorted(p.name for p in out.iterdir())
    assert names == ["adapted_model.json", "model.safetensors", "model.yaml", "online_stats.json"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["adapted", "mine"]  # no temp left
    cost = Predictor.from_checkpoint(out)(np.zeros((48, 64, 3), np.uint8)).cost
    assert np.isfinite(cost).all()
