"""The node's ``backend``: a flag, a params key, the learner's too; no ROS master needed."""

from __future__ import annotations

import pytest

from tests.cli.bad_input import assert_one_line_error, run_vstrong
from vstrong.ros1.command import flag_layer
from vstrong.ros1.config import Ros1Config, build_config, read_params_file
from vstrong.utils.config import ConfigFieldError


def test_backend_is_a_flag_and_a_params_key_default_auto(tmp_path):
    assert Ros1Config().backend == "auto"
    assert flag_layer(backend="openvino") == {"backend": "openvino"}
    assert flag_layer(backend=None) == {}
    p = tmp_path / "p.yaml"
    p.write_text("backend: torch\n")
    layers = [(str(p), read_params_file(p))]
    assert build_config(layers).backend == "torch"
    # the flag wins over the file, as every flag does
    assert build_config([*layers, ("flags", flag_layer(backend="openvino"))]).backend == "openvino"


def test_the_learner_runs_the_node_backend():
    cfg = build_config([("flags", {"learn": True, "backend": "torch", "online": {"lr": 0.01}})])
    online = cfg.online_config()
    assert (online.backend, online.lr, online.device) == ("torch", 0.01, "cpu")


def test_an_unknown_backend_names_the_key_and_the_source():
    with pytest.raises(ConfigFieldError, match=r"^flags: backend: .*tensorrt"):
        build_config([("flags", {"backend": "tensorrt"})])


def test_cli_refuses_an_unknown_backend_in_one_line(tmp_path):
    r = run_vstrong(["ros1", "--model", tmp_path, "--backend", "tensorrt"])
    assert_one_line_error(r, "--backend", "tensorrt")
