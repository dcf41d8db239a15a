"""Image-publish to costmap-receive latency of the ROS 1 node through a real roscore.

    .venv/bin/python benchmarks/ros1_latency.py [--threads 2] [--frames 40]

Starts ``roscore`` on a free localhost port and the node (``python -m vstrong.ros1``) as
a subprocess with the same model, camera, extrinsics and drive as
``benchmarks/runtime_latency.py`` (640x480, default model, 40 m map at 0.2 m, flat-ground
depth); this process publishes camera_info, odometry and rgb8 images through rospy and
receives ``/vstrong/costmap``. Rows:

- ``ROS 1 lockstep``: publish one image, wait for its costmap, then the next; the
  latency is publish to receive (serialisation, TCP through the master's peers, decode,
  the runtime, OccupancyGrid + cost image out, deserialisation).
- ``ROS 1 streamed``: images published at the camera rate (10 Hz) without waiting;
  frames/s is costmaps received over the wall time, latency per received costmap
  (the node processes the newest image, so under load it drops, never queues).

Needs ROS 1 (``make ros1``); without it the script says so and exits 0. Target on
2 cores: median <= 120 ms and >= 8 frames/s.
"""

from __future__ import annotations

import os

# Passive OpenMP waiting, as the CLI and `make bench` set it: spinning idle threads of
# this process would take the cores from the node while it works. Before torch loads.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import argparse
import contextlib
import dataclasses
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import torch
import yaml

import runtime_latency as rl


def _missing() -> str | None:
    try:
        import nav_msgs.msg  # noqa: F401
        import rospy  # noqa: F401
        import sensor_msgs.msg  # noqa: F401
    except ImportError as e:
        return f"rospy is not importable ({e}); run `make ros1`"
    return None if shutil.which("roscore") else "roscore is not on PATH; run `make ros1`"


def _stop(proc: subprocess.Popen[bytes]) -> None:
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGINT)
        try:
            proc.wait(20)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(10)


class _Received:
    def __init__(self) -> None:
        self.at: dict[int, float] = {}
        self.cond = threading.Condition()

    def __call__(self, msg: object) -> None:
        t = time.perf_counter()
        with self.cond:
            self.at[msg.header.stamp.to_nsec()] = t  # type: ignore[attr-defined]
            self.cond.notify_all()

    def wait(self, key: int, timeout: float) -> float | None:
        with self.cond:
            self.cond.wait_for(lambda: key in self.at, timeout)
            return self.at.get(key)


@dataclasses.dataclass
class Session:
    """A running roscore + node with this process's publishers, camera_info and the
    drive's odometry already sent."""

    publish: Callable[[rl.ImageFrame], int]
    """Publish a frame's image; returns its stamp key (ns)."""
    received: _Received

    def lockstep(self, frame: rl.ImageFrame) -> bool:
        """Publish one image and wait for its costmap (a ``runtime_latency`` Process)."""
        return self.received.wait(self.publish(frame), 30.0) is not None

    def streamed(self, frames: list[rl.ImageFrame], rate_hz: float) -> rl.Row:
        """Publish at ``rate_hz`` without waiting; rate = costmaps received / wall time."""
        sent: dict[int, float] = {}
        t_start = time.perf_counter()
        for i, f in enumerate(frames):
            time.sleep(max(0.0, t_start + i / rate_hz - time.perf_counter()))
            t = time.perf_counter()
            sent[self.publish(f)] = t
        self.received.wait(max(sent), 5.0)
        got = {k: self.received.at[k] for k in sent if k in self.received.at}
        lat = [got[k] - sent[k] for k in got]
        wall = (max(got.values()) - t_start) if got else float("nan")
        return rl.latency_row(f"ROS 1 streamed at {rate_hz:g} Hz", lat, wall)


@contextlib.contextmanager
def ros1_session(ctx: rl.Context) -> Iterator[Session | None]:
    """roscore on a free localhost port and the node with ``ctx``'s model, camera,
    extrinsics and runtime settings; None when ROS 1 is not installed."""
    if _missing() is not None:
        yield None
        return
    import rosgraph

    from vstrong.models import save_model

    with tempfile.TemporaryDirectory(prefix="vstrong-ros1-bench-") as tmp_s:
        tmp = Path(tmp_s)
        save_model(ctx.predictor.model, tmp / "run")
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        env = {
            **os.environ,
            "ROS_MASTER_URI": f"http://127.0.0.1:{port}",
            "ROS_IP": "127.0.0.1",
            "ROS_HOSTNAME": "127.0.0.1",
            "ROS_HOME": str(tmp / "ros"),
            "ROS_LOG_DIR": str(tmp / "ros" / "log"),
            "OMP_WAIT_POLICY": "PASSIVE",
        }
        os.environ.update({k: env[k] for k in env if k.startswith("ROS_")})
        core = subprocess.Popen(
            ["roscore", "-p", str(port)],
            env=env,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            start_new_session=True,
        )
        node = None
        try:
            while not rosgraph.is_master_online():
                time.sleep(0.2)
            params = {
                "model": str(tmp / "run"),
                "image_topic": "/bench/image_raw",
                "odom_topic": "/bench/odom",
                "T_base_camera": ctx.T_base_camera.tolist(),
                "log_every_s": 5.0,
                "runtime": dataclasses.asdict(ctx.config),
            }
            (tmp / "params.yaml").write_text(yaml.safe_dump(params))
            node = subprocess.Popen(
                [sys.executable, "-m", "vstrong.ros1", "--params", str(tmp / "params.yaml")],
                env={**env, "OMP_NUM_THREADS": str(torch.get_num_threads())},
                stdout=open(tmp / "node.out", "wb"),  # noqa: SIM115 - the child's
                stderr=subprocess.STDOUT,
                start_new_session=True,
            )
            yield _connect(ctx, node, tmp / "node.out")
        finally:
            if node is not None:
                _stop(node)
            _stop(core)


def _connect(ctx: rl.Context, node: subprocess.Popen[bytes], node_log: Path) -> Session:
    import nav_msgs.msg
    import rospy
    import sensor_msgs.msg

    from vstrong.ros1.convert import (
        camera_info_message,
        image_message,
        odometry_message,
        sec_to_stamp,
    )

    rospy.init_node("vstrong_bench", anonymous=True, disable_signals=True)
    got = _Received()
    sub = rospy.Subscriber("/vstrong/costmap", nav_msgs.msg.OccupancyGrid, got, tcp_nodelay=True)
    pub_img = rospy.Publisher("/bench/image_raw", sensor_msgs.msg.Image, queue_size=2)
    pub_info = rospy.Publisher(
        "/bench/camera_info", sensor_msgs.msg.CameraInfo, queue_size=1, latch=True
    )
    pub_odom = rospy.Publisher("/bench/odom", nav_msgs.msg.Odometry, queue_size=1000)
    deadline = time.monotonic() + 300
    while not all(p.get_num_connections() for p in (sub, pub_img, pub_info, pub_odom)):
        if node.poll() is not None or time.monotonic() > deadline:
            raise SystemExit(f"the node did not come up:\n{node_log.read_text()}")
        time.sleep(0.05)
    pub_info.publish(camera_info_message(ctx.camera, 0.0, sensor_msgs.msg.CameraInfo, rospy.Time))
    # Odometry is there before each frame, as in the Runtime row (ROS times are >= 0).
    for p in (p for p in ctx.poses if p.stamp >= 0):
        pub_odom.publish(
            odometry_message(p, "odom", "base_link", nav_msgs.msg.Odometry, rospy.Time)
        )
    time.sleep(1.0)

    def publish(f: rl.ImageFrame) -> int:
        m = image_message(f.image, ctx.camera.frame_id, f.stamp, sensor_msgs.msg.Image, rospy.Time)
        pub_img.publish(m)
        return int(sec_to_stamp(f.stamp, rospy.Time).to_nsec())

    return Session(publish, got)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--frames", type=int, default=40, help="frames per row")
    args = ap.parse_args()
    reason = _missing()
    if reason:
        print(f"ros1_latency: skipped: {reason}")
        return
    torch.set_num_threads(args.threads)
    ctx = rl.make_context(2 * args.frames)
    print(
        f"image {rl.W}x{rl.H} rgb8 through roscore -> {ctx.config.costmap.extent_x:.0f} m "
        f"costmap at {ctx.config.costmap.resolution} m, model input "
        f"{ctx.predictor.input_size[0]}x{ctx.predictor.input_size[1]} {rl.DEFAULT_ENCODER}, "
        f"node threads={torch.get_num_threads()}"
    )
    with ros1_session(ctx) as session:
        assert session is not None
        lock_frames = ctx.frames[: args.frames]
        for f in lock_frames[:3]:  # warm-up: the projector's rays, first-call allocations
            session.lockstep(f)
        lat: list[float] = []
        t_lock = time.perf_counter()
        for f in lock_frames[3:]:
            t0 = time.perf_counter()
            if session.lockstep(f):
                lat.append(time.perf_counter() - t0)
        rows = [
            rl.latency_row("ROS 1 lockstep (publish->costmap)", lat, time.perf_counter() - t_lock)
        ]
        rows.append(session.streamed(ctx.frames[args.frames :], rl.RATE_HZ))
    rl.print_table(rows)
    ok = rows[0].median_ms <= 120 and rows[1].fps >= 8
    print(
        f"target (lockstep median <= 120 ms, streamed >= 8 frames/s): {'met' if ok else 'NOT met'}"
    )


if __name__ == "__main__":
    main()
