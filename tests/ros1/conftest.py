"""A real ROS 1 master for the node's tests: ``roscore`` on a free localhost port with its
own ROS_HOME / ROS_LOG_DIR, shut down by PID at the end, with a check that none of the
processes it started (rosmaster, rosout, the node) is left behind.

Skipped, with the reason, where Debian's rospy (``make ros1``) or ``roscore`` is missing.
"""

from __future__ import annotations

import contextlib
import logging
import os
import shutil
import signal
import socket
import subprocess
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest


def ros1_missing() -> str | None:
    """Why the ROS 1 tests cannot run here, or None."""
    try:
        import nav_msgs.msg  # noqa: F401
        import rospy  # noqa: F401
        import sensor_msgs.msg  # noqa: F401
    except ImportError as e:
        return f"rospy is not importable ({e}); run `make ros1`"
    if shutil.which("roscore") is None:
        return "roscore is not on PATH; run `make ros1`"
    return None


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def processes_with_env(entry: str) -> list[int]:
    """PIDs (other than this one) whose environment contains ``entry`` (``KEY=value``)."""
    needle = entry.encode() + b"\0"
    found = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit() or int(d.name) == os.getpid():
            continue
        try:
            env = (d / "environ").read_bytes() + b"\0"
        except OSError:
            continue
        if needle in env or env.startswith(needle):
            found.append(int(d.name))
    return found


def stop_group(proc: subprocess.Popen[bytes], timeout: float = 20.0) -> None:
    """SIGINT the process group of ``proc`` (its own session), then SIGKILL it."""
    if proc.poll() is None:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGINT)
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(10)


@dataclass
class RosMaster:
    uri: str
    port: int
    env: dict[str, str]
    home: Path
    process: subprocess.Popen[bytes]

    @property
    def marker(self) -> str:
        """The environment entry every process started against this master carries."""
        return f"ROS_MASTER_URI={self.uri}"


# Package scope: the master (and rospy in this process) live while tests/ros1 runs and
# are gone, checked, before the rest of the suite goes on.
@pytest.fixture(scope="package")
def ros_master(tmp_path_factory) -> Iterator[RosMaster]:
    reason = ros1_missing()
    if reason:
        pytest.skip(reason)
    import rosgraph

    home = tmp_path_factory.mktemp("ros_home")
    port = free_port()
    uri = f"http://127.0.0.1:{port}"
    ros_env = {
        "ROS_MASTER_URI": uri,
        "ROS_IP": "127.0.0.1",
        "ROS_HOSTNAME": "127.0.0.1",
        "ROS_HOME": str(home),
        "ROS_LOG_DIR": str(home / "log"),
    }
    saved = {k: os.environ.get(k) for k in ros_env}
    os.environ.update(ros_env)  # for rospy in this (the test) process
    env = dict(os.environ)
    log = open(home / "roscore.out", "wb")  # noqa: SIM115 - closed at teardown
    proc = subprocess.Popen(
        ["roscore", "-p", str(port)],
        env=env,
        stdout=log,
        stderr=subprocess.STDOUT,
        start_new_session=True,
    )
    master = RosMaster(uri, port, env, home, proc)
    try:
        deadline = time.monotonic() + 60
        while not rosgraph.is_master_online(master_uri=uri):
            if proc.poll() is not None or time.monotonic() > deadline:
                pytest.fail(f"roscore did not come up: {(home / 'roscore.out').read_text()}")
            time.sleep(0.2)
        yield master
    finally:
        stop_group(proc)
        log.close()
        # roslaunch starts rosmaster and rosout in sessions of their own; they must have
        # exited with roscore. Anything left is killed by PID and fails the test.
        time.sleep(0.5)
        left = processes_with_env(master.marker)
        for pid in left:
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
        assert not left, f"processes left running after roscore shut down: {left}"


@pytest.fixture(scope="package")
def rospy_here(ros_master):
    """rospy initialised in the test process (once: rospy allows one node per process)."""
    import rospy

    # init_node configures logging from ROS's python_logging.conf, which replaces the root
    # logger's handlers and level; the rest of the suite must not see that.
    root = logging.getLogger()
    handlers, level = root.handlers[:], root.level
    rospy.init_node("vstrong_test", anonymous=True, disable_signals=True)
    root.handlers[:] = handlers
    root.setLevel(level)
    yield rospy
    rospy.signal_shutdown("tests done")
