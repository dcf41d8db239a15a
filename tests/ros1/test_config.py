"""Node configuration: layers, precedence, strict keys and where an error came from; the
CLI's one-line errors. None of this needs a ROS master."""

from __future__ import annotations

import builtins
from pathlib import Path

import numpy as np
import pytest

from tests.cli.bad_input import assert_one_line_error, run_vstrong
from tests.ros1.conftest import free_port, ros1_missing
from vstrong.ros1.command import flag_layer
from vstrong.ros1.config import Ros1Config, build_config, read_params_file
from vstrong.utils.config import ConfigFieldError
from vstrong.utils.errors import ConfigError


def test_layers_merge_deeply_with_later_layers_winning(tmp_path):
    p = tmp_path / "p.yaml"
    p.write_text(
        "model: /m\nimage_topic: /cam/image_raw/compressed\n"
        "runtime:\n  base_frame: base_footprint\n  costmap: {resolution: 0.5, extent_x: 10.0}\n"
    )
    ros = {"runtime": {"costmap": {"extent_y": 12.0}}, "log_every_s": 2.0}
    flags = flag_layer(resolution=0.1, max_rate_hz=5.0)
    cfg = build_config([(str(p), read_params_file(p)), ("ros", ros), ("flags", flags)])
    assert cfg.model == "/m" and cfg.compressed and cfg.log_every_s == 2.0
    assert cfg.resolved_camera_info_topic == "/cam/camera_info"
    rt = cfg.runtime
    assert (rt.base_frame, rt.odom_frame, rt.max_rate_hz) == ("base_footprint", "odom", 5.0)
    c = rt.costmap
    assert (c.resolution, c.extent_x, c.extent_y) == (0.1, 10.0, 12.0)
    assert build_config([]) == Ros1Config()


def test_extent_flag_sets_a_square_grid():
    assert flag_layer(extent=30.0) == {"runtime": {"costmap": {"extent_x": 30.0, "extent_y": 30.0}}}
    assert flag_layer() == {}


@pytest.mark.parametrize(
    ("layer", "match"),
    [
        ({"imgae_topic": "/x"}, "imgae_topic"),
        ({"runtime": {"costmap": {"resolution": -1.0}}}, r"runtime\.costmap\.resolution"),
        ({"pose_source": "gps"}, "pose_source"),
        ({"T_base_camera": [[1, 0, 0], [0, 1, 0], [0, 0, 1]]}, "T_base_camera.*4x4"),
        ({"T_base_camera": (2 * np.eye(4)).tolist()}, "T_base_camera.*rigid"),
        # A reflection: orthonormal rows, but it would project the costmap mirrored.
        ({"T_base_camera": np.diag([-1.0, 1, 1, 1]).tolist()}, "T_base_camera.*determinant -1"),
        ({"runtime": {"odom_frame": ""}}, r"runtime\.odom_frame.*frame id"),
        ({"runtime": {"decay": 0.0}}, r"runtime\.decay"),
        ({"checkpoint_every_s": 0.0}, "checkpoint_every_s.*positive"),
        ({"learn": True, "online": {"lr": 0.0}}, r"online\.lr.*positive"),
        ({"online": {"moed": "sync"}}, r"online\.moed"),
        ({"learn": True, "online": {"mode": "async"}}, r"online\.mode"),
    ],
)
def test_bad_values_name_the_key_and_the_layer(layer, match):
    with pytest.raises(ConfigFieldError, match=match) as e:
        build_config([("defaults file", {"model": "/m"}), ("ROS parameters /vstrong/", layer)])
    assert str(e.value).startswith("ROS parameters /vstrong/: ")


def test_learning_keys_and_flags(tmp_path):
    p = tmp_path / "p.yaml"
    p.write_text("model: /runs/forest\nlearn: true\nonline: {lr: 0.01, label_stride: 1}\n")
    flags = flag_layer(steps_per_frame=3, learn_sync=True, checkpoint_every_s=5.0)
    assert flags == {"checkpoint_every_s": 5.0, "online": {"steps_per_frame": 3, "mode": "sync"}}
    cfg = build_config([(str(p), read_params_file(p)), ("flags", flags)])
    assert cfg.learn and not cfg.learn_from_nothing and cfg.checkpoint_every_s == 5.0
    online = cfg.online_config()
    # The YAML's and the flags' learner keys merge; the rest keep OnlineConfig's defaults.
    assert (online.lr, online.steps_per_frame, online.mode) == (0.01, 3, "sync")
    assert (online.label_stride, online.holdout_every, online.device) == (1, 5, "cpu")
    assert cfg.resolved_learn_out() == Path("/runs/forest-online")
    assert Ros1Config().learn is False and Ros1Config().online == {}

    given = flag_layer(learn=True, learn_from_nothing=True, learn_out=Path("/o"), lr=0.5)
    assert given == {
        "learn": True,
        "learn_from_nothing": True,
        "learn_out": "/o",
        "online": {"lr": 0.5},
    }
    cfg = build_config([("p", {"model": "/m/model.safetensors", "device": "cuda"}), ("f", given)])
    assert cfg.resolved_learn_out() == Path("/o") and cfg.learn_from_nothing
    assert (cfg.online_config().lr, cfg.online_config().device) == (0.5, "cuda")
    cfg = build_config([("p", {"model": "/m/model.safetensors"})])
    assert cfg.resolved_learn_out() == Path("/m-online")


def test_extrinsics_from_config():
    T = np.eye(4)
    T[:3, 3] = [1.0, 0.0, 1.5]
    cfg = build_config([("p", {"T_base_camera": T.tolist()})])
    np.testing.assert_array_equal(cfg.extrinsics(), T)
    assert Ros1Config().extrinsics() is None


def test_params_file_errors(tmp_path):
    with pytest.raises(ConfigError, match="not found"):
        read_params_file(tmp_path / "missing.yaml")
    bad = tmp_path / "list.yaml"
    bad.write_text("- 1\n- 2\n")
    with pytest.raises(ValueError, match="must be a mapping"):
        read_params_file(bad)


def test_params_file_that_is_not_utf8_is_a_config_error(tmp_path):
    bad = tmp_path / "latin1.yaml"
    bad.write_bytes(b"image_topic: /kam\xe9ra/image_raw\n")
    with pytest.raises(ConfigError, match=r"latin1\.yaml.*not UTF-8"):
        read_params_file(bad)


def test_params_and_flags_are_checked_before_ros_is_imported(tmp_path, monkeypatch):
    """A bad parameters file is the same error with or without ROS installed: the node's
    command reads and checks it before it imports rospy."""
    from vstrong.ros1.command import ros1

    real_import = builtins.__import__
    imported: list[str] = []

    def no_ros(name, *args, **kwargs):
        if name.split(".")[0] in ("rospy", "rosgraph", "nav_msgs"):
            imported.append(name)
            raise ImportError(f"No module named {name!r}")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_ros)
    p = tmp_path / "p.yaml"
    p.write_text("runtime: {costmap: {resolution: zero}}\n")
    with pytest.raises(ConfigFieldError, match=r"runtime\.costmap\.resolution"):
        ros1(params=p)
    with pytest.raises(ConfigFieldError, match=r"runtime\.odom_frame"):
        ros1(model=Path("/m"), odom_frame="")
    assert imported == []


def test_a_learn_out_vstrong_did_not_write_is_refused_before_ros(tmp_path, monkeypatch):
    """A user's folder as ``learn_out`` would only be refused at the first save, after the
    drive's learning is lost: the command refuses it before ROS is imported."""
    from vstrong.logs.errors import OutputExistsError
    from vstrong.ros1.command import ros1

    real_import = builtins.__import__

    def no_ros(name, *args, **kwargs):
        if name.split(".")[0] in ("rospy", "rosgraph", "nav_msgs"):
            raise AssertionError(f"{name} imported before learn_out was checked")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_ros)
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("mine\n")
    with pytest.raises(OutputExistsError, match="learn_out"):
        ros1(model=Path("/m"), learn=True, learn_out=mine)
    assert (mine / "notes.txt").read_text() == "mine\n"


@pytest.mark.slow
def test_cli_bad_params_is_one_line(tmp_path):
    p = tmp_path / "p.yaml"
    p.write_text("runtime: {costmap: {resolution: zero}}\n")
    assert_one_line_error(
        run_vstrong(["ros1", "--params", p]), str(p), "runtime.costmap.resolution"
    )
    assert_one_line_error(
        run_vstrong(["ros1", "--params", tmp_path / "nope.yaml"]), "nope.yaml", "not found"
    )
    assert_one_line_error(
        run_vstrong(["ros1", "--model", "/m", "--learn", "--lr", "0"]),
        "command-line flags",
        "online.lr",
    )


@pytest.mark.skipif(ros1_missing() is not None, reason=str(ros1_missing()))
def test_cli_without_a_master_is_one_line(monkeypatch):
    monkeypatch.setenv("ROS_MASTER_URI", f"http://127.0.0.1:{free_port()}")
    line = assert_one_line_error(run_vstrong(["ros1", "--model", "/m"]), "no ROS master")
    assert "ROS_MASTER_URI" in line


def test_missing_rospy_is_a_user_error(monkeypatch):
    """Without Debian's rospy the node refuses with how to install it."""
    from vstrong.ros1.node import require_rospy
    from vstrong.utils.errors import UserError

    real_import = builtins.__import__

    def no_ros(name, *args, **kwargs):
        if name.split(".")[0] in ("rospy", "nav_msgs"):
            raise ImportError(f"No module named {name!r}")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_ros)
    with pytest.raises(UserError, match="make ros1"):
        require_rospy()


def test_ego_mask_file_is_checked_and_read(tmp_path):
    import cv2

    with pytest.raises(ConfigFieldError, match=r"ego_mask.*not a file"):
        Ros1Config(ego_mask=str(tmp_path / "missing.png"))
    mask = np.zeros((6, 8), np.uint8)
    mask[4:] = 255
    cv2.imwrite(str(tmp_path / "hood.png"), mask)
    got = Ros1Config(ego_mask=str(tmp_path / "hood.png")).load_ego_mask()
    assert got is not None and got.dtype == np.bool_ and (got == (mask > 0)).all()
    assert Ros1Config().load_ego_mask() is None
    (tmp_path / "broken.png").write_bytes(b"not a png")
    # refused with the config, not when the node reads it once tf has arrived
    with pytest.raises(ConfigFieldError, match=r"ego_mask.*broken\.png"):
        Ros1Config(ego_mask=str(tmp_path / "broken.png"))
