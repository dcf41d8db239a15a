"""Shared pieces of the ROS 1 node tests and the latency benchmark: a tiny checkpoint, the
node as a subprocess, and messages made from a vstrong log."""

from __future__ import annotations

import os
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import yaml


def write_params(path: Path, params: dict[str, Any]) -> Path:
    path.write_text(yaml.safe_dump(params, sort_keys=False))
    return path


def start_node(params: Path, env: dict[str, str], log: Path, name: str) -> subprocess.Popen[bytes]:
    """``python -m vstrong.ros1 --params PARAMS __name:=NAME`` in a session of its own."""
    out = open(log, "wb")  # noqa: SIM115 - the child keeps it; closed when we exit
    return subprocess.Popen(
        [sys.executable, "-m", "vstrong.ros1", "--params", str(params), f"__name:={name}"],
        env={**env, "OMP_WAIT_POLICY": "PASSIVE", "PYTHONUNBUFFERED": "1"},
        stdout=out,
        stderr=subprocess.STDOUT,
        start_new_session=True,
        cwd=os.getcwd(),
    )


class Inbox:
    """Messages of one topic by stamp (nanoseconds), with a wait."""

    def __init__(self) -> None:
        self.by_stamp: dict[int, Any] = {}
        self.received: dict[int, float] = {}
        self._cond = threading.Condition()

    def __call__(self, msg: Any) -> None:
        key = msg.header.stamp.to_nsec()
        with self._cond:
            self.by_stamp[key] = msg
            self.received[key] = time.perf_counter()
            self._cond.notify_all()

    def wait(self, key: int, timeout: float) -> Any | None:
        with self._cond:
            self._cond.wait_for(lambda: key in self.by_stamp, timeout)
            return self.by_stamp.get(key)


def wait_until(
    pred: Any, timeout: float, what: str, proc: subprocess.Popen[bytes], log: Path
) -> None:
    deadline = time.monotonic() + timeout
    while not pred():
        if proc.poll() is not None:
            raise AssertionError(f"the node exited ({proc.returncode}) {what}:\n{log.read_text()}")
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out {what}:\n{log.read_text()}")
        time.sleep(0.05)


def wait_connected(parties: Any, proc: subprocess.Popen[bytes], log: Path) -> None:
    """Until every publisher / subscriber of ``parties`` has a connection (the node's)."""
    wait_until(
        lambda: all(p.get_num_connections() > 0 for p in parties),
        180,
        "waiting for the node's topics",
        proc,
        log,
    )


def tf_message(parent: str, child: str, T: Any, t: float) -> Any:
    """tf2_msgs/TFMessage with one transform T_parent_child (4, 4) at ``t`` seconds."""
    import geometry_msgs.msg
    import rospy
    import tf2_msgs.msg

    from vstrong.geometry import rotation_to_quat
    from vstrong.ros1.convert import sec_to_stamp

    tr = geometry_msgs.msg.TransformStamped()
    tr.header.stamp = sec_to_stamp(t, rospy.Time)
    tr.header.frame_id, tr.child_frame_id = parent, child
    tr.transform.translation.x, tr.transform.translation.y, tr.transform.translation.z = (
        float(v) for v in T[:3, 3]
    )
    w, x, y, z = (float(v) for v in rotation_to_quat(T[:3, :3]))
    r = tr.transform.rotation
    r.w, r.x, r.y, r.z = w, x, y, z
    return tf2_msgs.msg.TFMessage(transforms=[tr])
