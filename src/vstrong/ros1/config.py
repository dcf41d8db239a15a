"""Configuration of the ROS 1 node: topics, frames, model, extrinsics and the runtime.

Values come, lowest precedence first, from the defaults, a parameters YAML (``--params``),
the node's private ROS parameters (``~``, e.g. loaded by ``<rosparam>`` in a launch file)
and explicit command-line flags. All of them go through the one strict reader
(:func:`vstrong.utils.config.from_plain`), so an unknown key or a wrongly typed value is an
error naming the key and where it came from.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import yaml
from numpy.typing import NDArray

from vstrong.runtime import RuntimeConfig
from vstrong.runtime.core import extrinsics_problem
from vstrong.utils.config import ConfigFieldError, from_plain
from vstrong.utils.errors import ConfigError


class _ImageTopics:
    """The image topic's kind and its camera_info topic (a camera's ``image_topic`` and
    ``camera_info_topic`` fields)."""

    image_topic: str
    camera_info_topic: str

    @property
    def compressed(self) -> bool:
        """Whether the image topic carries sensor_msgs/CompressedImage."""
        return _compressed(self.image_topic)

    @property
    def resolved_camera_info_topic(self) -> str:
        """``camera_info_topic``, or the ``camera_info`` beside the image topic."""
        return self.camera_info_topic or _info_beside(self.image_topic)


@dataclass(frozen=True)
class CameraTopics(_ImageTopics):
    """One camera of a several-camera node (``cameras:``), fused into the one costmap."""

    name: str = ""
    """The camera's name (lower-case letters, digits, ``_``): its cost image topic and
    its counters are named by it."""
    image_topic: str = ""
    """sensor_msgs/Image topic (a name ending in ``/compressed``: CompressedImage)."""
    camera_info_topic: str = ""
    """sensor_msgs/CameraInfo topic; empty: ``camera_info`` beside the image topic."""
    cost_image_topic: str = ""
    """Its 32FC1 per-pixel cost output; empty: ``/vstrong/<name>/cost_image``."""
    T_base_camera: list[list[float]] | None = None
    """4x4 camera optical frame -> base frame; None: looked up once from tf between
    ``runtime.base_frame`` and this camera's camera_info ``header.frame_id``."""
    ego_mask: str = ""
    """PNG of the own vehicle's pixels in this camera's image (non-zero = vehicle)."""

    def __post_init__(self) -> None:
        from vstrong.logs.format import check_camera_name

        try:
            check_camera_name(self.name)
        except ValueError as e:
            raise ConfigFieldError("name", str(e)) from None
        if not self.image_topic:
            raise ConfigFieldError("image_topic", "must be a topic name, got an empty string")
        _check_mask(self.ego_mask)
        if self.T_base_camera is not None:
            problem = extrinsics_problem(self.T_base_camera)
            if problem is not None:
                raise ConfigFieldError("T_base_camera", problem)

    @property
    def resolved_cost_image_topic(self) -> str:
        """``cost_image_topic``, or ``/vstrong/<name>/cost_image``."""
        return self.cost_image_topic or f"/vstrong/{self.name}/cost_image"

    def extrinsics(self) -> NDArray[np.float64] | None:
        """``T_base_camera`` as a (4, 4) float64 array, or None (look it up from tf)."""
        return None if self.T_base_camera is None else np.asarray(self.T_base_camera, np.float64)

    def load_ego_mask(self) -> NDArray[np.bool_] | None:
        """The ``ego_mask`` file as an (H, W) bool array; None when not set."""
        return _read_mask(self.ego_mask)


def _compressed(image_topic: str) -> bool:
    return image_topic.rstrip("/").endswith("/compressed")


def _info_beside(image_topic: str) -> str:
    """The ``camera_info`` topic beside an image topic
    (``/camera/image_raw[/compressed]`` -> ``/camera/camera_info``)."""
    topic = image_topic.rstrip("/")
    if _compressed(topic):
        topic = topic[: -len("/compressed")]
    parent = topic.rsplit("/", 1)[0] if "/" in topic else ""
    return f"{parent}/camera_info" if parent or topic.startswith("/") else "camera_info"


def _check_mask(path: str) -> None:
    """Refuse an ``ego_mask`` that is not a readable image now: the node reads it only
    once camera_info and tf have arrived, and would fail there."""
    if path and not Path(path).is_file():
        raise ConfigFieldError("ego_mask", f"{path} is not a file")
    _read_mask(path)


def _read_mask(path: str) -> NDArray[np.bool_] | None:
    """An ego mask PNG as an (H, W) bool array (None for ""); ConfigFieldError naming it."""
    if not path:
        return None
    from vstrong.logs.errors import LogError
    from vstrong.logs.imageio import read_mask

    try:
        return read_mask(Path(path))
    except LogError as e:
        raise ConfigFieldError("ego_mask", str(e)) from None


@dataclass(frozen=True)
class Ros1Config(_ImageTopics):
    """Everything the live node needs besides the ROS master."""

    model: str = ""
    """Checkpoint (run) folder of the trained model (V-STRONG or a baseline)."""
    image_topic: str = "/camera/image_raw"
    """sensor_msgs/Image (rgb8, bgr8, ...) topic; a name ending in ``/compressed`` is
    subscribed as sensor_msgs/CompressedImage (JPEG / PNG)."""
    camera_info_topic: str = ""
    """sensor_msgs/CameraInfo topic; empty: ``camera_info`` beside the image topic
    (``/camera/image_raw[/compressed]`` -> ``/camera/camera_info``)."""
    pose_source: Literal["odom", "tf"] = "odom"
    """Where the robot pose comes from: nav_msgs/Odometry on ``odom_topic``, or the
    ``odom_frame`` -> ``base_frame`` chain of ``/tf``."""
    odom_topic: str = "/odom"
    """nav_msgs/Odometry topic (``pose_source: odom``); its pose is T_odom_base."""
    costmap_topic: str = "/vstrong/costmap"
    """nav_msgs/OccupancyGrid output (0..100, -1 unknown) in ``runtime.odom_frame``."""
    cost_image_topic: str = "/vstrong/cost_image"
    """sensor_msgs/Image 32FC1 output: per-pixel cost in [0, 1], NaN unknown."""
    uncertainty_topic: str = "/vstrong/uncertainty"
    """nav_msgs/OccupancyGrid output of the fused uncertainty on the costmap's grid
    (``round(100 u)``, 1 = unfamiliar, -1 unknown), same frame and stamp; published only
    for a model with a feature memory (what an uncertain cell becomes in the costmap:
    ``runtime.costmap.uncertainty_policy``)."""
    T_base_camera: list[list[float]] | None = None
    """4x4 camera optical frame -> base frame (REP 103 optical: z forward, x right); None:
    looked up once from tf (``/tf_static`` and ``/tf``) between ``runtime.base_frame`` and
    camera_info's ``header.frame_id``."""
    ego_mask: str = ""
    """PNG of the own vehicle's pixels in the camera image (non-zero = vehicle, the log
    format's ego mask), left out of the costmap and of the online learner's labels; empty:
    none. A hood the depth sees lands just ahead of the robot, with its own cost."""
    tf_wait_s: float = 30.0
    """How long to wait for that tf lookup before giving up (error, node exits)."""
    device: str = "cpu"
    """torch device of the model."""
    autocast: bool = False
    """bf16 autocast (faster on GPUs and CPUs with AVX-512 / AMX)."""
    backend: Literal["auto", "torch", "openvino"] = "auto"
    """Who runs the frozen encoder: ``auto`` (openvino for a V-STRONG model on the CPU when
    it is installed, else torch; ``VSTRONG_ENCODER_BACKEND`` pins it), ``torch``, or
    ``openvino`` (compiled once for this CPU and cached). Learning reuses the one compiled
    encoder for every published model and for its own features."""
    log_every_s: float = 5.0
    """Latency and skip counters are logged at most this often."""
    frame_queue: int = 4
    """Decoded frames waiting for the worker (oldest dropped first, counted); the runtime
    keeps only the newest of them anyway."""
    runtime: RuntimeConfig = field(default_factory=RuntimeConfig)
    """Frames, grid size / resolution, decay, pose gap, rate limit (see RuntimeConfig)."""
    learn: bool = False
    """Learn online from the drive (docs/online.md): the received frames and poses label
    the model's own training data once the footprint horizon has been driven, and the
    served model is swapped atomically."""
    learn_from_nothing: bool = False
    """Start learning from a fresh decoder (``model`` gives only the model settings)."""
    learn_out: str = ""
    """Folder of the adapted model's checkpoints (normal checkpoint format); empty:
    ``MODEL-online`` beside the model folder."""
    checkpoint_every_s: float = 30.0
    """Seconds of image stamps between two checkpoints while learning (and one at
    shutdown)."""
    online: dict[str, Any] = field(default_factory=dict)
    """The learner's knobs, keys of OnlineConfig (``lr``, ``steps_per_frame``, ``mode``:
    thread or sync, ``labels``, ...); its ``device`` and ``backend`` are the node's."""
    cameras: list[CameraTopics] = field(default_factory=list)
    """Several cameras fused into the one costmap (``[{name, image_topic,
    camera_info_topic, cost_image_topic, T_base_camera, ego_mask}, ...]``); empty: the one
    camera of ``image_topic``. With cameras, the one-camera keys ``image_topic``,
    ``camera_info_topic``, ``cost_image_topic``, ``T_base_camera`` and ``ego_mask`` are
    not used; ``learn`` learns from every camera, each frame labelled with its camera's
    extrinsics and ego mask."""

    def __post_init__(self) -> None:
        for name in ("image_topic", "costmap_topic", "cost_image_topic", "uncertainty_topic"):
            if not getattr(self, name):
                raise ConfigFieldError(name, "must be a topic name, got an empty string")
        if self.pose_source == "odom" and not self.odom_topic:
            raise ConfigFieldError("odom_topic", "must be a topic name with pose_source odom")
        for name in ("tf_wait_s", "log_every_s", "checkpoint_every_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ConfigFieldError(name, f"must be a positive number, got {value}")
        _check_mask(self.ego_mask)
        if self.frame_queue < 1:
            raise ConfigFieldError("frame_queue", f"must be at least 1, got {self.frame_queue}")
        if self.T_base_camera is not None:
            # The runtime's one check (a mirror, det -1, would project the map mirrored).
            problem = extrinsics_problem(self.T_base_camera)
            if problem is not None:
                raise ConfigFieldError("T_base_camera", problem)
        if self.learn or self.online:
            self.online_config()  # a bad learner key fails with the rest of the config
        self._check_cameras()

    def _check_cameras(self) -> None:
        names = [c.name for c in self.cameras]
        if len(set(names)) != len(names):
            raise ConfigFieldError("cameras", f"camera names must differ, got {names}")
        topics = [c.image_topic for c in self.cameras]
        if len(set(topics)) != len(topics):
            raise ConfigFieldError("cameras", f"image topics must differ, got {topics}")

    def online_config(self) -> Any:
        """The learner's :class:`vstrong.runtime.online.OnlineConfig` (on ``device``, with
        the node's ``backend``).

        Raises:
            ConfigFieldError: a bad ``online`` key, named ``online.KEY``.
        """
        import dataclasses

        from vstrong.runtime.online import OnlineConfig  # torch: only when learning

        try:
            cfg = from_plain(OnlineConfig, self.online)
        except ConfigFieldError as e:
            raise e.with_prefix("online") from None
        return dataclasses.replace(cfg, device=self.device, backend=self.backend)

    def load_ego_mask(self) -> NDArray[np.bool_] | None:
        """The ``ego_mask`` file as an (H, W) bool array; None when not set.

        Raises:
            ConfigFieldError: the file is not a readable image (the message names it).
        """
        return _read_mask(self.ego_mask)

    def resolved_learn_out(self) -> Path:
        """``learn_out``, or ``MODEL-online`` beside the model folder."""
        if self.learn_out:
            return Path(self.learn_out)
        model = Path(self.model)
        if model.suffix == ".safetensors":
            model = model.parent
        return model.with_name(model.name + "-online")

    def extrinsics(self) -> NDArray[np.float64] | None:
        """``T_base_camera`` as a (4, 4) float64 array, or None (look it up from tf)."""
        if self.T_base_camera is None:
            return None
        return np.asarray(self.T_base_camera, dtype=np.float64)


def _merge(base: dict[str, Any], over: Mapping[str, Any]) -> dict[str, Any]:
    """Deep merge of plain mappings: ``over`` wins; nested mappings merge key by key."""
    out = dict(base)
    for k, v in over.items():
        if isinstance(v, Mapping) and isinstance(out.get(k), Mapping):
            out[k] = _merge(dict(out[k]), v)
        else:
            out[k] = v
    return out


def read_params_file(path: Path) -> dict[str, Any]:
    """The mapping of a parameters YAML; a missing or malformed file is a ConfigError."""
    try:
        doc = yaml.safe_load(Path(path).read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ConfigError(f"{path}: parameters file not found") from None
    except UnicodeDecodeError as e:
        raise ConfigError(
            f"{path}: cannot read parameters YAML: not UTF-8 text "
            f"(byte 0x{e.object[e.start]:02x} at offset {e.start})"
        ) from None
    except (OSError, yaml.YAMLError) as e:
        raise ConfigError(f"{path}: cannot read parameters YAML: {e}") from None
    if doc is None:
        return {}
    if not isinstance(doc, Mapping):
        raise ConfigError(f"{path}: parameters YAML must be a mapping, got {type(doc).__name__}")
    return dict(doc)


def build_config(
    layers: list[tuple[str, Mapping[str, Any]]],
) -> Ros1Config:
    """Merge plain layers (lowest precedence first) and read them as a :class:`Ros1Config`.

    Args:
        layers: ``(source name, mapping)`` pairs, e.g. the params YAML, the private ROS
            parameters, the explicit flags. A bad value is reported with the source of the
            layer that last set the top-level key.

    Raises:
        ConfigFieldError: an unknown key, a wrong type or an impossible value.
    """
    merged: dict[str, Any] = {}
    origin: dict[str, str] = {}
    for source, layer in layers:
        merged = _merge(merged, layer)
        origin.update({k: source for k in layer})
    try:
        return from_plain(Ros1Config, merged)
    except ConfigFieldError as e:
        top = e.key.split(".")[0].split("[")[0]
        source = origin.get(top) or (layers[-1][0] if layers else "defaults")
        raise e.with_source(source) from e.__cause__
