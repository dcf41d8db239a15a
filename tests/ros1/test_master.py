"""The roscore fixture itself: a real master that answers, on the port it was given."""

from __future__ import annotations

import os

import pytest

from tests.ros1.conftest import processes_with_env


@pytest.mark.slow
def test_master_is_real_and_local(ros_master):
    import rosgraph

    master = rosgraph.Master("/vstrong_fixture_check", master_uri=ros_master.uri)
    pid = master.getPid()
    assert pid != os.getpid()
    # rosmaster is one of the processes started against this master, and so is rosout
    # (it registers its topic as soon as it is up).
    assert pid in processes_with_env(ros_master.marker)
    assert rosgraph.network.parse_http_host_and_port(master.getUri()) == (
        "127.0.0.1",
        ros_master.port,
    )


@pytest.mark.slow
def test_param_server_round_trip(ros_master):
    import rosgraph

    master = rosgraph.Master("/vstrong_fixture_check", master_uri=ros_master.uri)
    master.setParam("/vstrong_check/values", [1, 2.5, "x"])
    assert master.getParam("/vstrong_check/values") == [1, 2.5, "x"]
