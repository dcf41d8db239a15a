"""The live ROS 1 node: camera + odometry (or tf) in, OccupancyGrid + cost image out (and
the uncertainty's OccupancyGrid for a model with a feature memory).

Subscriber callbacks only convert messages and hand them to an inbox; one worker thread
moves the inbox into the :class:`vstrong.runtime.Runtime` (so the runtime is only ever
touched by that thread), calls :meth:`Runtime.step` and publishes. Refused frames (no pose,
pose gap, out of order, wrong size), camera changes and non-finite costs are the runtime's
business: it counts them and the node keeps running.

With ``learn`` the worker also feeds every pose and frame to an
:class:`vstrong.runtime.online.OnlineLearner` (built as ``vstrong replay --learn`` builds
it, once the extrinsics are known) whose served model the runtime predicts with; the
learner's model is saved every ``checkpoint_every_s`` seconds of image stamps and at
shutdown.
"""

from __future__ import annotations

import contextlib
import threading
import time
from collections import deque
from collections.abc import Mapping
from pathlib import Path
from types import ModuleType
from typing import TYPE_CHECKING, Any

import numpy as np

from vstrong.ros1.config import CameraTopics, Ros1Config
from vstrong.ros1.convert import (
    camera_from_info,
    cost_image,
    frame_from_image,
    occupancy_grid,
    pose_from_odometry,
)
from vstrong.ros1.tf import TfTree
from vstrong.runtime import (
    CameraInfo,
    CostPredictor,
    ImageFrame,
    PoseSample,
    RateLimitedLog,
    Runtime,
    RuntimeOutput,
)
from vstrong.runtime.rig import CameraSpec, RigOutput, RigRuntime
from vstrong.utils.config import ConfigFieldError
from vstrong.utils.errors import UserError
from vstrong.utils.optional import MissingDependencyError

if TYPE_CHECKING:
    from vstrong.runtime.online import OnlineLearner

ROS1_APT = (
    "ros-core python3-rospy python3-rosgraph python3-roslaunch python3-std-msgs "
    "python3-nav-msgs python3-sensor-msgs python3-geometry-msgs python3-tf2-msgs"
)


class Ros1Error(UserError):
    """The node cannot run: no ROS master, no extrinsics from tf, ..."""


def require_rospy() -> ModuleType:
    """Import rospy (Debian's python3-rospy through the venv's .pth file, see ``make ros1``).

    Raises:
        MissingDependencyError: rospy or the message packages are not importable.
    """
    try:
        import nav_msgs.msg  # noqa: F401 - the node's message packages, checked up front
        import rospy
        import sensor_msgs.msg  # noqa: F401
        import tf2_msgs.msg  # noqa: F401
    except ImportError as e:
        raise MissingDependencyError(
            f"the ROS 1 node needs rospy and the ROS message packages, which are not "
            f"importable ({e}); run `make ros1` (as root it runs apt-get install {ROS1_APT} "
            f"and adds /usr/lib/python3/dist-packages to the venv)"
        ) from e
    return rospy


class Ros1Node:
    """Subscriptions, the worker thread and the publishers around one :class:`Runtime`.

    Args:
        config: topics, frames, extrinsics, the runtime and learning settings.
        predictor: the cost predictor (:class:`vstrong.inference.Predictor`); None with
            ``config.learn`` (the learner's served model is predicted with).
        rospy: the rospy module (after ``rospy.init_node``).
    """

    def __init__(
        self, config: Ros1Config, predictor: CostPredictor | None, rospy: ModuleType
    ) -> None:
        if predictor is None and not config.learn:
            raise ValueError("a predictor is needed unless the node learns")
        self.config = config
        self.predictor = predictor
        self.rospy = rospy
        self.runtime: Runtime | RigRuntime | None = None
        """The one-camera :class:`Runtime`, or with ``cameras`` the :class:`RigRuntime`."""
        self.learner: OnlineLearner | None = None
        """The online learner (``config.learn``), built with the runtime."""
        self.tf = TfTree()
        self.error: str | None = None
        """Why the node gave up (set before it shuts rospy down), else None."""
        self.counters: dict[str, int] = {
            "published": 0,
            "frames_dropped_queue": 0,
            "frames_before_camera_info": 0,
            "bad_messages": 0,
            "step_errors": 0,
            "learn_errors": 0,
        }
        self._last_checkpoint: float | None = None
        self._lock = threading.Lock()
        self._learn_out_lock = contextlib.ExitStack()
        """Holds ``learn_out``'s output lock from the learner's start until its last save,
        so a second node or a replay cannot write the same adapted model meanwhile."""
        self._wake = threading.Event()
        self._stop = threading.Event()
        # (camera name, frame); the name is None for the one camera of ``image_topic``
        self._frames: deque[tuple[str | None, ImageFrame]] = deque()
        self._poses: deque[PoseSample] = deque(maxlen=config.runtime.pose_buffer)
        self._camera: CameraInfo | None = None
        self._cams: dict[str, CameraInfo] = {}
        """Each camera's latest camera_info (``cameras``)."""
        self._pose_path: list[str] | None = None
        self._started = time.monotonic()
        self._worker: threading.Thread | None = None
        self._subs: list[Any] = []
        self._log = RateLimitedLog(config.log_every_s, sink=rospy.logwarn)
        self.pub_uncertainty: Any = None
        """The uncertainty grid's publisher (made by :meth:`start`)."""
        self.pub_images: dict[str, Any] = {}
        """Each camera's cost image publisher (``cameras``; made by :meth:`start`)."""
        self._window: list[RuntimeOutput] = []
        self._window_start = time.monotonic()

    # ---- wiring --------------------------------------------------------------------------

    def start(self) -> None:
        """Create the publishers and subscriptions and start the worker thread."""
        import nav_msgs.msg
        import sensor_msgs.msg
        import tf2_msgs.msg

        rospy, cfg = self.rospy, self.config
        self.pub_grid = rospy.Publisher(
            cfg.costmap_topic, nav_msgs.msg.OccupancyGrid, queue_size=2, tcp_nodelay=True
        )
        # With cameras each has its own cost image topic; the one camera's is not
        # advertised, so nothing waits on a topic that never carries a message.
        self.pub_image = (
            None
            if cfg.cameras
            else rospy.Publisher(
                cfg.cost_image_topic, sensor_msgs.msg.Image, queue_size=2, tcp_nodelay=True
            )
        )
        self.pub_images = {
            c.name: rospy.Publisher(
                c.resolved_cost_image_topic, sensor_msgs.msg.Image, queue_size=2, tcp_nodelay=True
            )
            for c in cfg.cameras
        }
        # Advertised up front, whatever the model: whether it predicts an uncertainty is
        # known only at its first frame, and a subscriber that connects then would miss
        # the first grids. A model without one publishes nothing on it.
        self.pub_uncertainty = rospy.Publisher(
            cfg.uncertainty_topic, nav_msgs.msg.OccupancyGrid, queue_size=2, tcp_nodelay=True
        )
        sub = rospy.Subscriber
        self._subs = self._camera_subscriptions()
        if cfg.pose_source == "odom":
            self._subs.append(
                sub(
                    cfg.odom_topic,
                    nav_msgs.msg.Odometry,
                    self.on_odometry,
                    queue_size=200,
                    tcp_nodelay=True,
                )
            )
        if cfg.pose_source == "tf" or cfg.T_base_camera is None:
            self._subs.append(
                sub("/tf", tf2_msgs.msg.TFMessage, self.on_tf, queue_size=200, tcp_nodelay=True)
            )
            self._subs.append(
                sub("/tf_static", tf2_msgs.msg.TFMessage, self.on_tf_static, queue_size=50)
            )
        self._worker = threading.Thread(target=self._run, name="vstrong-runtime", daemon=True)
        self._worker.start()
        inputs = [(c.image_topic, c.compressed) for c in cfg.cameras]
        images = [
            f"{t} ({_image_type(z)})" for t, z in inputs or [(cfg.image_topic, cfg.compressed)]
        ]
        costs = [c.resolved_cost_image_topic for c in cfg.cameras] or [cfg.cost_image_topic]
        rospy.loginfo(
            f"vstrong: {', '.join(images)} + "
            f"{cfg.odom_topic if cfg.pose_source == 'odom' else '/tf'} -> "
            f"{cfg.costmap_topic}, {', '.join(costs)}, {cfg.uncertainty_topic} in "
            f"{cfg.runtime.odom_frame}"
        )

    def _camera_subscriptions(self) -> list[Any]:
        """The image and camera_info subscriptions of the one camera or of each of
        ``cameras`` (their callbacks get the camera's name)."""
        import sensor_msgs.msg

        cfg = self.config
        one = CameraTopics("camera", cfg.image_topic, cfg.camera_info_topic)
        cams: list[tuple[CameraTopics, str | None]] = (
            [(c, c.name) for c in cfg.cameras] if cfg.cameras else [(one, None)]
        )
        subs = []
        for cam, name in cams:
            msg_type = sensor_msgs.msg.CompressedImage if cam.compressed else sensor_msgs.msg.Image
            # A large receive buffer: with the default 64 KiB rospy delivers a queue_size=1
            # image subscription's messages late, one chunk at a time.
            subs.append(
                self.rospy.Subscriber(
                    cam.image_topic,
                    msg_type,
                    self.on_image,
                    callback_args=name,
                    queue_size=2,
                    buff_size=1 << 25,
                    tcp_nodelay=True,
                )
            )
            subs.append(
                self.rospy.Subscriber(
                    cam.resolved_camera_info_topic,
                    sensor_msgs.msg.CameraInfo,
                    self.on_camera_info,
                    callback_args=name,
                )
            )
        return subs

    def stop(self) -> None:
        """Stop the worker and unsubscribe; when learning, save the adapted model."""
        self._stop.set()
        self._wake.set()
        for s in self._subs:
            s.unregister()
        if self._worker is not None:
            # A synchronous learner may be in the middle of its work: let it finish.
            self._worker.join(timeout=60.0 if self.learner is not None else 5.0)
        try:
            self._finish_learning()
        except Exception as e:  # run_node reports it as one line, the node has stopped
            self.error = f"cannot save the adapted model: {type(e).__name__}: {e}"
            self.rospy.logerr(f"vstrong: {self.error}")

    # ---- callbacks: convert and hand over, nothing else ----------------------------------

    def _bad(self, what: str, e: Exception) -> None:
        with self._lock:
            self.counters["bad_messages"] += 1
        self._log(f"bad_{what}", f"vstrong: ignoring a bad {what} message: {e}")

    def on_camera_info(self, msg: Any, camera: str | None = None) -> None:
        """A camera_info of the one camera, or of camera ``camera`` of ``cameras``."""
        try:
            info = camera_from_info(msg)
        except ValueError as e:
            self._bad("camera_info", e)
            return
        with self._lock:
            if camera is None:
                self._camera = info
            else:
                self._cams[camera] = info
        self._wake.set()

    def _compressed(self, camera: str | None) -> bool:
        if camera is None:
            return self.config.compressed
        return next(c.compressed for c in self.config.cameras if c.name == camera)

    def on_image(self, msg: Any, camera: str | None = None) -> None:
        """An image of the one camera, or of camera ``camera`` of ``cameras``."""
        with self._lock:
            info = self._camera if camera is None else self._cams.get(camera)
        if info is None:
            with self._lock:
                self.counters["frames_before_camera_info"] += 1
            what = "camera_info" if camera is None else f"camera {camera}'s camera_info"
            self._log(f"no_camera_info/{camera}", f"vstrong: dropping images until {what} arrives")
            return
        try:
            frame = frame_from_image(msg, self._compressed(camera), info)
        except ValueError as e:
            self._bad("image", e)
            return
        with self._lock:
            # newest wins in the runtime anyway: a few frames per camera are enough
            if len(self._frames) >= self.config.frame_queue * max(1, len(self.config.cameras)):
                self._frames.popleft()
                self.counters["frames_dropped_queue"] += 1
            self._frames.append((camera, frame))
        self._wake.set()

    def on_odometry(self, msg: Any) -> None:
        try:
            pose = pose_from_odometry(msg)
        except ValueError as e:
            self._bad("odometry", e)
            return
        with self._lock:
            self._poses.append(pose)
        self._wake.set()

    def on_tf_static(self, msg: Any) -> None:
        self.on_tf(msg, static=True)

    def on_tf(self, msg: Any, static: bool = False) -> None:
        rt = self.config.runtime
        try:
            with self._lock:
                changed = self.tf.add_message(msg, static=static)
                if self.config.pose_source != "tf" or not changed:
                    return
                if self._pose_path is None:
                    self._pose_path = self.tf.path(rt.odom_frame, rt.base_frame)
                path = self._pose_path
                moved = [s for c, s in changed if path is not None and c in path]
                if not moved:
                    return
                T = self.tf.lookup(rt.odom_frame, rt.base_frame)
                if T is None:
                    self._pose_path = None  # the tree was rebuilt differently: look again
                    return
                # The stamp of the moving edge(s) in this message is the pose's time.
                self._poses.append(PoseSample(max(moved), T))
        except ValueError as e:
            self._bad("tf", e)
            return
        self._wake.set()

    # ---- worker ------------------------------------------------------------------------------

    def _extrinsics(self) -> np.ndarray | None:
        T = self.config.extrinsics()
        if T is not None:
            return T
        with self._lock:
            camera = self._camera
            if camera is None:
                return None
            return self.tf.lookup(self.config.runtime.base_frame, camera.frame_id)

    def _make_runtime(self) -> bool:
        if self.config.cameras:
            return self._make_rig_runtime()
        T = self._extrinsics()
        if T is None:
            waited = time.monotonic() - self._started
            if waited > self.config.tf_wait_s:
                with self._lock:
                    frame = self._camera.frame_id if self._camera else "(no camera_info yet)"
                self.fail(
                    f"no tf from {self.config.runtime.base_frame} to the camera frame {frame} "
                    f"within {self.config.tf_wait_s:g} s; publish it (e.g. a "
                    "static_transform_publisher) or set T_base_camera"
                )
            else:
                self.rospy.loginfo_throttle(
                    self.config.log_every_s, "vstrong: waiting for camera_info and extrinsics"
                )
            return False
        try:
            ego = self.config.load_ego_mask()
        except ConfigFieldError as e:
            self.fail(f"cannot read the ego mask: {e}")
            return False
        if self.config.learn and not self._build_learner(T, ego):
            return False
        assert self.predictor is not None
        self.runtime = Runtime(self.predictor, T, self.config.runtime, log=self._log, ego_mask=ego)
        self.rospy.loginfo(f"vstrong: T_base_camera =\n{np.array2string(T, precision=4)}")
        self._start_learner()
        return True

    def _build_learner(
        self,
        T: np.ndarray,
        ego: np.ndarray | None,
        cameras: dict[str, tuple[np.ndarray, np.ndarray | None]] | None = None,
    ) -> bool:
        """The online learner (``learn``) under ``learn_out``'s lock, its served model the
        predictor; False (the node fails) when it cannot be built."""
        from vstrong.utils.atomic import output_lock

        try:
            self._learn_out_lock.enter_context(output_lock(self.config.resolved_learn_out()))
            self.learner = self._make_learner(T, ego, cameras)
        except Exception as e:  # e.g. an unreadable model: the node cannot go on
            self._learn_out_lock.close()
            self.fail(f"cannot start learning: {e}")
            return False
        self.predictor = self.learner.predictor
        _log_compiled(self.rospy, self.predictor)
        return True

    def _start_learner(self) -> None:
        if self.learner is not None:
            self.learner.start()
            self.rospy.loginfo(
                f"vstrong: learning online ({self.learner.config.mode} mode), checkpoints "
                f"to {self.config.resolved_learn_out()}"
            )

    def _rig_extrinsics(self) -> tuple[dict[str, np.ndarray], list[str]]:
        """Each camera's T_base_camera (its parameter, else tf from ``runtime.base_frame``
        to its camera_info's frame) and the cameras still missing one."""
        found, missing = {}, []
        with self._lock:
            for cam in self.config.cameras:
                T = cam.extrinsics()
                info = self._cams.get(cam.name)
                if T is None and info is not None:
                    T = self.tf.lookup(self.config.runtime.base_frame, info.frame_id)
                if T is None:
                    what = info.frame_id if info is not None else "no camera_info yet"
                    missing.append(f"{cam.name} ({what})")
                else:
                    found[cam.name] = T
        return found, missing

    def _make_rig_runtime(self) -> bool:
        """The :class:`RigRuntime` of ``cameras``, once every camera has its extrinsics."""
        found, missing = self._rig_extrinsics()
        if missing:
            if time.monotonic() - self._started > self.config.tf_wait_s:
                self.fail(
                    f"no tf from {self.config.runtime.base_frame} to the camera frame of "
                    f"{', '.join(missing)} within {self.config.tf_wait_s:g} s; publish it "
                    "(e.g. a static_transform_publisher) or set the camera's T_base_camera"
                )
            else:
                self.rospy.loginfo_throttle(
                    self.config.log_every_s,
                    f"vstrong: waiting for camera_info and extrinsics of {', '.join(missing)}",
                )
            return False
        try:
            specs = [
                CameraSpec(c.name, found[c.name], c.load_ego_mask()) for c in self.config.cameras
            ]
        except ConfigFieldError as e:
            self.fail(f"cannot read the ego mask: {e}")
            return False
        if self.config.learn:
            geometry = {s.name: (np.asarray(s.T_base_camera), s.ego_mask) for s in specs}
            if not self._build_learner(found[specs[0].name], specs[0].ego_mask, geometry):
                return False
        assert self.predictor is not None
        self.runtime = RigRuntime(self.predictor, specs, self.config.runtime, log=self._log)
        for name, T in found.items():
            self.rospy.loginfo(
                f"vstrong: {name} T_base_camera =\n{np.array2string(T, precision=4)}"
            )
        self._start_learner()
        return True

    def _make_learner(
        self,
        T_base_camera: np.ndarray,
        ego_mask: np.ndarray | None = None,
        cameras: dict[str, tuple[np.ndarray, np.ndarray | None]] | None = None,
    ) -> OnlineLearner:
        from vstrong.runtime.online import build_learner

        cfg = self.config
        return build_learner(
            cfg.model,
            T_base_camera,
            cfg.online_config(),
            from_nothing=cfg.learn_from_nothing,
            autocast=cfg.autocast,
            ego_mask=ego_mask,
            log=self._log,
            cameras=cameras,
        )

    def fail(self, message: str) -> None:
        """Give up: log, remember why, stop rospy (``run_node`` raises the error)."""
        self.error = message
        self.rospy.logerr(f"vstrong: {message}")
        self._stop.set()
        self.rospy.signal_shutdown(message)

    def _run(self) -> None:
        while not self._stop.is_set() and not self.rospy.is_shutdown():
            self._wake.wait(0.1)
            self._wake.clear()
            if self.runtime is None and not self._make_runtime():
                continue
            self.drain()
        self._log_stats(force=True)

    def drain(self) -> int:
        """Move the inbox into the runtime and process until it has nothing to do; returns
        the number of costmaps published."""
        rt = self.runtime
        assert rt is not None
        with self._lock:
            poses, frames = list(self._poses), list(self._frames)
            self._poses.clear()
            self._frames.clear()
        learner = self.learner
        for p in poses:
            rt.add_pose(p)
            if learner is not None:
                learner.add_pose(p)
        for name, f in frames:
            if isinstance(rt, RigRuntime):
                rt.add_frame(f, name)
            else:
                rt.add_frame(f)
            if learner is not None:
                learner.add_frame(f, camera=name)
        n = 0
        while not self._stop.is_set():
            try:
                out = rt.step()
            except Exception as e:  # a live node logs the frame's failure and goes on
                with self._lock:
                    self.counters["step_errors"] += 1
                self.rospy.logerr_throttle(
                    self.config.log_every_s, f"vstrong: frame failed ({type(e).__name__}: {e})"
                )
                rt.flush()  # the failing frame must not be retried forever
                break
            if out is None:
                break
            self.publish(out)
            n += 1
        if learner is not None:
            self._learn(frames[-1][1].stamp if frames else None)
        self._log_stats()
        return n

    def _learn(self, stamp: float | None) -> None:
        """After a drain: a synchronous learner works; a checkpoint is written every
        ``checkpoint_every_s`` seconds of image stamps (``stamp``: the newest frame's)."""
        learner = self.learner
        assert learner is not None
        try:
            if learner.config.mode == "sync" and not self._stop.is_set():
                learner.work()
            if stamp is None:
                return
            if self._last_checkpoint is None:
                self._last_checkpoint = stamp
            elif stamp - self._last_checkpoint >= self.config.checkpoint_every_s:
                self._last_checkpoint = stamp
                learner.save(self.config.resolved_learn_out())
        except Exception as e:  # learning must never take the costmaps down with it
            with self._lock:
                self.counters["learn_errors"] += 1
            self.rospy.logerr_throttle(
                self.config.log_every_s, f"vstrong: learning failed ({type(e).__name__}: {e})"
            )

    def _finish_learning(self) -> None:
        """At shutdown: the last synchronous work, stop the learner, save its model."""
        learner = self.learner
        if learner is None:
            return
        if learner.config.mode == "sync" and not (self._worker and self._worker.is_alive()):
            learner.work()  # the frames whose horizon the last poses completed
        learner.close()
        try:
            out = learner.save(self.config.resolved_learn_out())
        finally:
            self._learn_out_lock.close()
        for line in learner.stats.lines():
            self.rospy.loginfo(f"vstrong: {line}")
        self.rospy.loginfo(f"vstrong: adapted model saved to {out}")

    def publish(self, out: RuntimeOutput) -> None:
        import nav_msgs.msg
        import sensor_msgs.msg

        rospy = self.rospy
        self.pub_grid.publish(occupancy_grid(out, nav_msgs.msg.OccupancyGrid, rospy.Time))
        if isinstance(out, RigOutput):
            for name, cam in out.cameras.items():
                self.pub_images[name].publish(cost_image(cam, sensor_msgs.msg.Image, rospy.Time))  # type: ignore[arg-type]
        elif self.pub_image is not None:
            self.pub_image.publish(cost_image(out, sensor_msgs.msg.Image, rospy.Time))
        if out.uncertainty_occupancy is not None and self.pub_uncertainty is not None:
            grid = occupancy_grid(
                out, nav_msgs.msg.OccupancyGrid, rospy.Time, out.uncertainty_occupancy
            )
            self.pub_uncertainty.publish(grid)
        with self._lock:
            self.counters["published"] += 1
        self._window.append(out)

    def _log_stats(self, force: bool = False) -> None:
        now = time.monotonic()
        if not force and now - self._window_start < self.config.log_every_s:
            return
        rt = self.runtime
        outs, dt = self._window, max(now - self._window_start, 1e-9)
        self._window, self._window_start = [], now
        if rt is None:
            return
        stages = ("predict", "project", "fuse", "total")
        lat = (
            ", ".join(
                f"{k} {1e3 * float(np.median([o.latency_s[k] for o in outs])):.1f}" for k in stages
            )
            if outs
            else "-"
        )
        skipped = {k: v for k, v in rt.stats.as_dict().items() if k.startswith("skipped") and v}
        with self._lock:
            node = {k: v for k, v in self.counters.items() if v and k != "published"}
        self.rospy.loginfo(
            f"vstrong: {len(outs) / dt:.1f} costmaps/s, median ms: {lat}; processed "
            f"{rt.stats.processed}, replaced {rt.stats.replaced}, skipped {skipped or 0}, "
            f"nonfinite px {rt.stats.nonfinite_pixels}, node {node or 0}"
        )
        if isinstance(rt, RigRuntime):
            per = ", ".join(
                f"{n} {st.processed} processed / {st.replaced} replaced / {st.skipped} skipped"
                for n, st in rt.camera_stats.items()
            )
            self.rospy.loginfo(f"vstrong: cameras: {per}; fused maps {rt.steps}")
        if self.learner is not None:
            self.rospy.loginfo("vstrong: " + "; ".join(self.learner.stats.lines()))


def _private_params(rospy: ModuleType) -> Mapping[str, Any]:
    try:
        params = rospy.get_param("~")
    except KeyError:
        return {}
    return params if isinstance(params, Mapping) else {}


def _image_type(compressed: bool) -> str:
    return "sensor_msgs/CompressedImage" if compressed else "sensor_msgs/Image"


def _log_compiled(rospy: ModuleType, predictor: Any) -> None:
    """Log what the compiled encoder's first use cost, when one runs (``backend``)."""
    compiled = getattr(predictor, "encoder_backend", None)
    if compiled is not None:
        from vstrong.inference.files import compiled_line

        rospy.loginfo(f"vstrong: {compiled_line(compiled)}")


def run_node(
    layers: list[tuple[str, Mapping[str, Any]]],
    node_name: str = "vstrong",
    argv: list[str] | None = None,
) -> int:
    """Run the node until ROS shuts down (Ctrl-C, ``rosnode kill``, roslaunch exit).

    Args:
        layers: plain configuration layers, lowest precedence first; the node's private
            ROS parameters go in before the last layer (the explicit flags).
        node_name: the node's name (``__name:=`` in ``argv`` overrides it, as usual).
        argv: argv for rospy's remapping arguments (default ``sys.argv``).

    Raises:
        Ros1Error: no master, or no extrinsics; ConfigFieldError: a bad parameter.
    """
    from vstrong.ros1.config import build_config

    rospy = require_rospy()
    import rosgraph

    build_config(layers)  # bad flags / YAML are reported before connecting
    if not rosgraph.is_master_online():
        raise Ros1Error(
            f"no ROS master at {rosgraph.get_master_uri()} (start roscore or set ROS_MASTER_URI)"
        )
    rospy.init_node(node_name, argv=argv, disable_signals=False)
    config = build_config(
        [*layers[:-1], (f"ROS parameters {rospy.get_name()}/", _private_params(rospy)), layers[-1]]
    )
    if not config.model:
        raise Ros1Error("no model: pass --model or set the 'model' parameter")
    predictor: CostPredictor | None = None
    if config.learn:
        from vstrong.models.checkpoint import read_checkpoint

        # The learner is built once the extrinsics are known; a bad model fails now.
        read_checkpoint(Path(config.model))
    else:
        from vstrong.inference import Predictor

        predictor = Predictor.from_checkpoint(
            config.model, device=config.device, autocast=config.autocast, backend=config.backend
        )
        _log_compiled(rospy, predictor)
    node = Ros1Node(config, predictor, rospy)
    node.start()
    try:
        rospy.spin()
    finally:
        node.stop()
    if node.error:
        raise Ros1Error(node.error)
    return 0
