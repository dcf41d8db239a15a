"""The node's command-line flags (``vstrong ros1`` and ``python -m vstrong.ros1``)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any, Literal

import tyro

# A switch that only turns learning on: "not given" must leave the params YAML's value.
OnFlag = Annotated[bool, tyro.conf.FlagCreatePairsOff]


# Where each flag lands in the node's configuration: (section path, key). Flags not
# listed here are top-level keys of the same name.
_FLAG_PLACES: dict[str, tuple[tuple[str, ...], str]] = {
    "lr": (("online",), "lr"),
    "steps_per_frame": (("online",), "steps_per_frame"),
    "learn_sync": (("online",), "mode"),
    "odom_frame": (("runtime",), "odom_frame"),
    "base_frame": (("runtime",), "base_frame"),
    "max_rate_hz": (("runtime",), "max_rate_hz"),
    "resolution": (("runtime", "costmap"), "resolution"),
}


def flag_layer(**flags: Any) -> dict[str, Any]:
    """The explicitly given flags (the keyword arguments of :func:`ros1` but ``params``
    and ``name``) as a plain configuration layer; None and False mean "not given"."""
    layer: dict[str, Any] = {}

    def put(path: tuple[str, ...], key: str, value: Any) -> None:
        section = layer
        for name in path:
            section = section.setdefault(name, {})
        section[key] = value

    for flag, value in flags.items():
        if value is None or value is False:
            continue
        if isinstance(value, Path):
            value = str(value)
        if flag == "learn_sync":
            value = "sync"
        if flag == "extent":  # the costmap is square
            put(("runtime", "costmap"), "extent_x", value)
            put(("runtime", "costmap"), "extent_y", value)
        else:
            put(*_FLAG_PLACES.get(flag, ((), flag)), value)
    return layer


def ros1(
    params: Path | None = None,
    model: Path | None = None,
    image_topic: str | None = None,
    camera_info_topic: str | None = None,
    pose_source: Literal["odom", "tf"] | None = None,
    odom_topic: str | None = None,
    odom_frame: str | None = None,
    base_frame: str | None = None,
    extent: float | None = None,
    resolution: float | None = None,
    max_rate_hz: float | None = None,
    device: str | None = None,
    backend: Literal["auto", "torch", "openvino"] | None = None,
    learn: OnFlag = False,
    learn_from_nothing: OnFlag = False,
    learn_out: Path | None = None,
    checkpoint_every_s: float | None = None,
    lr: float | None = None,
    steps_per_frame: int | None = None,
    learn_sync: OnFlag = False,
    name: str = "vstrong",
) -> int:
    """Run the live ROS 1 node: camera + odometry in, nav_msgs/OccupancyGrid out.

    Subscribes to a sensor_msgs/Image (or .../compressed CompressedImage) topic, its
    camera_info and nav_msgs/Odometry (or the odom -> base_link chain of /tf); publishes
    /vstrong/costmap (OccupancyGrid in the odom frame), /vstrong/cost_image (32FC1) and,
    for a model with a feature memory, /vstrong/uncertainty (OccupancyGrid, 0..100).
    Settings come from --params (YAML, docs/ros1/vstrong_params.yaml), the node's private
    ROS parameters, then these flags. ROS remappings (name:=value) are accepted by
    `python -m vstrong.ros1`. Needs ROS 1 (`make ros1`) and a running master. With
    --learn the model learns online (docs/online.md), checkpoints to --learn-out.

    Args:
        params: parameters YAML (keys of the node configuration, see docs/deploy.md).
        model: checkpoint (run) folder of the trained model.
        image_topic: image topic; a name ending in /compressed is a CompressedImage.
        camera_info_topic: camera_info topic (default: beside the image topic).
        pose_source: odom (nav_msgs/Odometry on --odom-topic) or tf (/tf odom -> base).
        odom_topic: nav_msgs/Odometry topic.
        odom_frame: frame of the costmap (REP 105 odom).
        base_frame: the robot body frame.
        extent: costmap side, metres (square, robot at the centre).
        resolution: cell side, metres.
        max_rate_hz: process at most this many frames per second.
        device: torch device of the model (cpu, cuda).
        backend: who runs the frozen encoder (the params key `backend`, default auto:
            openvino for a V-STRONG model on the CPU when it is installed, else torch;
            VSTRONG_ENCODER_BACKEND pins it), torch, or openvino (compiled once for this
            CPU and cached; pip install 'vstrong[openvino]').
        learn: learn online from the drive (the params key `learn`).
        learn_from_nothing: start from a fresh decoder (the model gives only its settings).
        learn_out: folder of the adapted model's checkpoints (empty: MODEL-online).
        checkpoint_every_s: seconds of image stamps between two checkpoints (30).
        lr: online learning rate (Adam; the params key `online.lr`).
        steps_per_frame: decoder steps each labelled frame buys (`online.steps_per_frame`).
        learn_sync: learn in the node's worker, not a thread (`online.mode: sync`).
        name: ROS node name.
    """
    # Every parameter but --params and --name is a flag of the configuration layer.
    flags = flag_layer(**{k: v for k, v in locals().items() if k not in ("params", "name")})
    from vstrong.ros1.config import build_config, read_params_file

    layers: list[tuple[str, dict[str, Any]]] = []
    if params is not None:
        layers.append((str(params), read_params_file(params)))
    layers.append(("command-line flags", flags))
    # The file and the flags are checked before ROS is imported: a bad file is the same
    # one-line error on a machine without ROS (where the node cannot run anyway).
    config = build_config(layers)
    if config.learn:
        from vstrong.runtime.online import check_adapted_output

        # A folder that is not an adapted model would only be refused at the first save,
        # after the drive's learning is lost.
        check_adapted_output(config.resolved_learn_out(), flag="learn_out")
    from vstrong.ros1.node import run_node

    return run_node(layers, node_name=name)
