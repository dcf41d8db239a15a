"""``vstrong replay``: run the live runtime over a recorded drive into a ROS 2 MCAP bag."""

from __future__ import annotations

import os
import signal
import sys
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from types import FrameType
from typing import TYPE_CHECKING, Annotated, Any, Literal, cast

import tyro

if TYPE_CHECKING:
    from vstrong.runtime.online import OnlineLearner


@dataclass(frozen=True)
class BagFlags:
    """What to read from a ROS bag source (a vstrong log needs none of these)."""

    image_topic: str | None = None
    """sensor_msgs Image / CompressedImage topic."""
    camera_info_topic: str | None = None
    """sensor_msgs/CameraInfo topic."""
    pose_source: str | None = None
    """odom:TOPIC (nav_msgs/Odometry) or tf:PARENT:CHILD."""
    depth_topic: str | None = None
    """Registered depth (16UC1 mm / 32FC1 m); default: none, i.e. flat-ground depth from
    the extrinsics."""
    base_frame: str | None = None
    """Robot frame of the poses (default: the pose's child frame)."""
    camera_frame: str | None = None
    """tf frame of the camera (default: camera_info's frame)."""
    camera_frame_convention: Literal["optical", "body"] = "optical"
    """optical (z forward) or body (x forward) camera frame."""
    sync_tolerance: float = 0.05
    """Largest image-to-depth stamp difference (s) with --depth-topic."""


@dataclass(frozen=True)
class MapFlags:
    """The rolling costmap and when a frame is projected."""

    odom_frame: str = "odom"
    """Frame id of the costmap (REP 105)."""
    extent: float = 40.0
    """Side of the square rolling costmap, metres."""
    resolution: float = 0.2
    """Cell side, metres."""
    decay: float = 1.0
    """Recency weighting of the fusion in (0, 1]; 1 = running mean."""
    max_pose_gap: float = 0.25
    """Largest gap (s) between the pose samples around a frame."""
    max_rate: float | None = None
    """Process at most this many frames per second of stamp time (default: every frame)."""
    lethal_probability: float | None = None
    """Cost at or above which a cell is lethal, in (0, 1]: 100 in the OccupancyGrid (below
    it the cost stays graded, 0..99). Default: CostmapConfig's (0.5 for now, to be
    re-chosen by measurement once costs are calibrated probabilities)."""
    uncertainty_policy: Literal["ignore", "cost", "lethal", "unknown"] | None = None
    """What a cell the model is uncertain about becomes in /vstrong/costmap (a model with
    a feature memory): ignore (its cost as it is), cost (raised toward lethal by the
    uncertainty), lethal or unknown (-1) once the uncertainty reaches
    --uncertainty-threshold. Default: CostmapConfig's (cost)."""
    uncertainty_threshold: float | None = None
    """Uncertainty at or above which the lethal and unknown policies act, in (0, 1].
    Default: CostmapConfig's (0.5)."""


@dataclass(frozen=True)
class LearnFlags:
    """Online learning from the drive (docs/online.md)."""

    learn: bool = False
    """Learn online: self-supervised labels once the footprint horizon has been driven,
    decoder steps in a background thread, the served model swapped atomically."""
    learn_out: Path | None = None
    """Folder of the adapted model's checkpoints (normal checkpoint format, loadable by
    predict / evaluate / replay); default: OUT-model beside the bag. Only a new or empty
    folder or an adapted model replay wrote (that one with --overwrite); never the source,
    the run or the bag, nor inside or around them."""
    learn_from_nothing: bool = False
    """Start from a fresh decoder (RUN gives only the model settings), not RUN's weights."""
    learn_sync: bool = False
    """Learn in the loop instead of a background thread: every ready frame is labelled and
    every step taken before the next frame (results independent of the machine)."""
    checkpoint_every: float = 30.0
    """Seconds of stream time between two checkpoints while learning."""
    lr: float = 1e-3
    """Online learning rate (Adam)."""
    steps_per_frame: int = 2
    """Decoder steps each labelled frame buys."""


def replay(
    source: Path,
    run: Path,
    out: Path,
    bag: Annotated[BagFlags, tyro.conf.arg(name="")] = BagFlags(),
    extrinsics: Path | None = None,
    ego_mask: Path | None = None,
    flat_ground: bool = False,
    costmap: Annotated[MapFlags, tyro.conf.arg(name="")] = MapFlags(),
    autocast: bool = False,
    backend: Literal["auto", "torch", "openvino"] = "auto",
    realtime: bool = False,
    learning: Annotated[LearnFlags, tyro.conf.arg(name="")] = LearnFlags(),
    cameras: str | None = None,
    overwrite: bool = False,
    quiet: bool = False,
) -> int:
    """Replay a recorded drive through the runtime and write a ROS 2 bag (MCAP storage).

    The output bag holds /vstrong/costmap (nav_msgs/msg/OccupancyGrid in the odom frame:
    100 lethal (cost >= --lethal-probability), 0..99 graded below, -1 unknown, origin =
    bottom-left corner of cell (0, 0), the robot at the centre), /vstrong/cost_image
    (sensor_msgs/msg/Image 32FC1, NaN unknown), for a model with a feature memory
    /vstrong/uncertainty (OccupancyGrid on the costmap's grid: round(100 u), 1 =
    unfamiliar, -1 unknown), the input camera topic (rgb8) with its camera_info, and /tf
    + /tf_static; `ros2 bag play` it
    into Nav2 or open it in Foxglove (docs/deploy.md). Every frame is processed with the
    source's own stamps (frames without a pose within --max-pose-gap are skipped and
    counted). The bag is written into a temporary folder and renamed into place. With
    --learn the model learns from the drive and its checkpoints go to --learn-out. OUT
    and --learn-out are locked while replay runs; neither may be, lie inside or contain
    the source, the run or each other.

    Args:
        source: a vstrong log folder, a ROS 1 .bag, or a ROS 2 bag folder (sqlite3 / MCAP).
        run: run folder (checkpoint) of the trained model, as `vstrong predict` takes it.
        out: output ROS 2 bag folder (replaced only with --overwrite, and only a bag
            vstrong replay wrote, or an empty folder; never a recording).
        bag: ROS bag sources: topics and frames.
        extrinsics: YAML with a 4x4 T_base_camera (overrides the source's tf / log.yaml).
        ego_mask: PNG of the own vehicle's pixels in the camera image (non-zero =
            vehicle), left out of the costmap and of --learn's labels; default: a vstrong
            log's own ego mask (a bag has none). A hood seen with depth otherwise lands
            just ahead of the robot with its own cost.
        flat_ground: ignore the source's depth and intersect camera rays with the ground
            plane of the base frame (the assumption used whenever there is no depth).
        costmap: the rolling costmap.
        autocast: bf16 autocast for the model.
        backend: who runs the frozen encoder: auto (openvino for a V-STRONG model on the
            CPU when it is installed, else torch; VSTRONG_ENCODER_BACKEND pins it), torch,
            or openvino (compiled once for this CPU and cached; pip install
            'vstrong[openvino]'). With --learn every published model and the learner's
            features reuse the one compiled encoder.
        realtime: feed the drive at its own stamps (wall clock), so inference and learning
            get the compute budget a robot would; frames that arrive while the runtime is
            busy replace the pending one. Without it every frame is processed.
        learning: online learning.
        cameras: a rig log's cameras, separated by commas (default all). Two or more are
            fused into the one /vstrong/costmap, with /vstrong/<camera>/cost_image,
            /<camera>/image_raw and /<camera>/camera_info per camera, each camera's
            extrinsics and ego mask from the log (--extrinsics and --ego-mask then do not
            apply; --learn learns from every camera, each labelled with its own
            geometry); one camera replays with a one-camera log's topics.
        overwrite: replace an existing output bag (and adapted model) replay wrote.
        quiet: no progress bar.
    """
    with _sigterm_as_interrupt():
        return _replay(
            source, run, out, bag, extrinsics, ego_mask, flat_ground, costmap, autocast,
            backend, realtime, learning, cameras, overwrite, quiet,
        )  # fmt: skip


def _read_ego_mask(path: Path) -> Any:
    """``--ego-mask``'s PNG as an (H, W) bool array; a one-line error naming the file."""
    from vstrong.logs.errors import LogError
    from vstrong.logs.imageio import read_mask
    from vstrong.utils.errors import UserError

    try:
        return read_mask(Path(path))
    except LogError as e:
        raise UserError(f"--ego-mask: {e}") from None


@contextmanager
def _sigterm_as_interrupt() -> Iterator[None]:
    """SIGTERM (``kill``, a supervisor stopping the job) raises KeyboardInterrupt, as
    Ctrl-C does, so the temporary bag folder is removed and the locks released on the way
    out. Only in the main thread, where Python runs signal handlers."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def interrupt(signum: int, frame: FrameType | None) -> None:
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, interrupt)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def _replay(
    source: Path,
    run: Path,
    out: Path,
    bag: BagFlags,
    extrinsics: Path | None,
    ego_mask: Path | None,
    flat_ground: bool,
    costmap: MapFlags,
    autocast: bool,
    backend: str,
    realtime: bool,
    learning: LearnFlags,
    cameras: str | None,
    overwrite: bool,
    quiet: bool,
) -> int:
    """The body of :func:`replay` (same arguments)."""
    from vstrong.runtime.replay import (
        RealTimePacer,
        check_replay_outputs,
        load_extrinsics,
        open_source,
    )
    from vstrong.runtime.replay import replay as run_replay

    T_bc = load_extrinsics(extrinsics) if extrinsics is not None else None
    topics = _topics(source, bag)
    config = _runtime_config(costmap, learning)
    # Absolute, so that OUT-model of "--out ." is the folder's sibling ("/" has no name:
    # check_replay_outputs refuses it).
    out_abs = Path(os.path.abspath(out))
    default = out_abs.with_name(out_abs.name + "-model") if out_abs.name else out_abs
    learn_out = learning.learn_out or default
    inputs = [("--source", source), ("--run", run)]
    # Refused before the source is read or the model loaded.
    check_replay_outputs(out, overwrite, learn_out if learning.learn else None, inputs)
    names = _chosen_cameras(source, cameras)
    if names is not None and len(names) > 1:
        _refuse_rig_flags(extrinsics, ego_mask)
        rig_summary, rig_learner = _replay_rig(
            source, names, run, out, config, flat_ground, autocast, backend, realtime,
            learning, learn_out, overwrite, quiet, inputs,
        )  # fmt: skip
        return _report(rig_summary, rig_learner, learn_out, out)
    mask = _read_ego_mask(ego_mask) if ego_mask is not None else None
    src = open_source(
        source,
        topics,
        need_extrinsics=T_bc is None,
        use_depth=not flat_ground,
        camera=names[0] if names else None,
    )
    if mask is not None:
        src.ego_mask = mask
    learner, predictor = _predictor(run, src, T_bc, learning, autocast, backend)
    _print_compiled(predictor)
    summary = run_replay(
        src,
        predictor,
        out,
        config=config,
        T_base_camera=T_bc,
        overwrite=overwrite,
        show_progress=not quiet,
        pace=RealTimePacer() if realtime else None,
        learner=learner,
        learn_out=learn_out if learner is not None else None,
        checkpoint_every_s=learning.checkpoint_every,
        inputs=inputs,
    )
    return _report(summary, learner, learn_out, out)


def _replay_rig(
    source: Path,
    names: list[str],
    run: Path,
    out: Path,
    config: Any,
    flat_ground: bool,
    autocast: bool,
    backend: str,
    realtime: bool,
    learning: LearnFlags,
    learn_out: Path,
    overwrite: bool,
    quiet: bool,
    inputs: list[tuple[str, Path]],
) -> tuple[Any, Any]:
    """The replay of several cameras of a rig log into one fused costmap (and, with
    --learn, online learning from every camera); the summary and the learner."""
    from vstrong.inference import Predictor
    from vstrong.logs.log import read_meta
    from vstrong.runtime.replay import RealTimePacer
    from vstrong.runtime.rig_replay import replay_rig, rig_learner, rig_log_source

    src = rig_log_source(source, names, use_depth=not flat_ground)
    learner = None
    if learning.learn:
        vehicle = read_meta(source).vehicle
        learner = rig_learner(
            run, src, _online_config(learning, backend), learning.learn_from_nothing,
            autocast, vehicle,
        )  # fmt: skip
        predictor = learner.predictor
    else:
        predictor = Predictor.from_checkpoint(run, autocast=autocast, backend=backend)
    _print_compiled(predictor)
    summary = replay_rig(
        src,
        predictor,
        out,
        config=config,
        overwrite=overwrite,
        show_progress=not quiet,
        pace=RealTimePacer() if realtime else None,
        inputs=inputs,
        learner=learner,
        learn_out=learn_out if learner is not None else None,
        checkpoint_every_s=learning.checkpoint_every,
    )
    return summary, learner


def _print_compiled(predictor: Any) -> None:
    """Say which compiled encoder the predictor runs (and what compiling it cost)."""
    compiled = getattr(predictor, "encoder_backend", None)
    if compiled is not None:
        from vstrong.inference.files import compiled_line

        print(compiled_line(compiled))


def _chosen_cameras(source: Path, cameras: str | None) -> list[str] | None:
    """The cameras of a rig log source to replay (None: a one-camera log or a bag, all
    cameras not chosen); ``--cameras`` on a bag source is refused."""
    from vstrong.logs.rig import parse_camera_list, select_cameras
    from vstrong.runtime.replay import ReplayError

    wanted = parse_camera_list(cameras)
    if not (source.is_dir() and (source / "log.yaml").is_file()):
        if wanted is not None:
            raise ReplayError("--cameras", "chooses cameras of a vstrong rig log, not of a bag")
        return None
    from vstrong.logs.log import read_meta

    meta = read_meta(source)
    if not meta.is_rig and wanted is None:
        return None
    return select_cameras(meta, wanted, source / "log.yaml")


def _refuse_rig_flags(extrinsics: Path | None, ego_mask: Path | None) -> None:
    """The one-camera flags that a replay of several cameras cannot take."""
    from vstrong.runtime.replay import ReplayError

    for flag, given in (
        ("--extrinsics", extrinsics is not None),
        ("--ego-mask", ego_mask is not None),
    ):
        if given:
            raise ReplayError(
                flag,
                "applies to one camera; a replay of several cameras takes each camera's "
                "extrinsics and ego mask from the log (choose one with --cameras NAME)",
            )


def _report(summary: Any, learner: Any, learn_out: Path, out: Path) -> int:
    """Print the replay's summary; 0."""
    for line in summary.lines():
        print(line)
    if learner is not None:
        for line in learner.stats.lines():
            print(line)
        print(f"adapted model: {learn_out}")
    counts = ", ".join(f"{n} {k}" for k, n in summary.counts.items())
    print(f"wrote {out} ({counts})")
    if summary.stats.processed == 0:
        print("warning: no frame was processed (see the skip counts above)", file=sys.stderr)
    return 0


def _topics(source: Path, bag: BagFlags) -> Any:
    """The bag topics of a ROS bag source (None for a vstrong log)."""
    from vstrong.runtime.replay import BagTopics, ReplayError

    if source.is_dir() and (source / "log.yaml").is_file():
        return None
    missing = [
        flag
        for flag, v in (
            ("--image-topic", bag.image_topic),
            ("--camera-info-topic", bag.camera_info_topic),
            ("--pose-source", bag.pose_source),
        )
        if not v
    ]
    if missing and source.exists():
        raise ReplayError(source, f"a ROS bag source needs {', '.join(missing)}")
    if missing:
        return None  # open_source says the source does not exist
    return BagTopics(
        image_topic=str(bag.image_topic),
        camera_info_topic=str(bag.camera_info_topic),
        pose_source=str(bag.pose_source),
        depth_topic=bag.depth_topic,
        base_frame=bag.base_frame,
        camera_frame=bag.camera_frame,
        camera_frame_convention=bag.camera_frame_convention,
        sync_tolerance=bag.sync_tolerance,
    )


def _runtime_config(m: MapFlags, learning: LearnFlags) -> Any:
    """The runtime settings of the flags (a bad value names its flag)."""
    import math

    from vstrong.costmap import CostmapConfig
    from vstrong.runtime import RuntimeConfig
    from vstrong.runtime.replay import ReplayError
    from vstrong.utils.config import ConfigFieldError

    if not learning.checkpoint_every > 0:
        raise ReplayError(
            "--checkpoint-every", f"must be positive, got {learning.checkpoint_every}"
        )
    if not (math.isfinite(learning.lr) and learning.lr > 0):
        raise ReplayError("--lr", f"must be a positive finite number, got {learning.lr}")
    if learning.steps_per_frame < 1:
        raise ReplayError("--steps-per-frame", f"must be >= 1, got {learning.steps_per_frame}")
    # Not given: CostmapConfig's own defaults (the one number, not a copy of it here).
    given = {
        k: v
        for k, v in (
            ("lethal_probability", m.lethal_probability),
            ("uncertainty_policy", m.uncertainty_policy),
            ("uncertainty_threshold", m.uncertainty_threshold),
        )
        if v is not None
    }
    try:
        return RuntimeConfig(
            odom_frame=m.odom_frame,
            costmap=CostmapConfig(
                extent_x=m.extent,
                extent_y=m.extent,
                resolution=m.resolution,
                **given,
            ),
            decay=m.decay,
            max_pose_gap_s=m.max_pose_gap,
            max_rate_hz=m.max_rate,
        )
    except ConfigFieldError as e:
        flag = {
            "extent_x": "--extent",
            "max_pose_gap_s": "--max-pose-gap",
            "max_rate_hz": "--max-rate",
        }.get(e.key, f"--{e.key.replace('_', '-')}")
        raise ReplayError(flag, e.problem) from None


def _predictor(
    run: Path, src: Any, T_bc: Any, learning: LearnFlags, autocast: bool, backend: str
) -> tuple[OnlineLearner | None, Any]:
    """The predictor of the replay: RUN's model, or the online learner's served model."""
    from vstrong.inference import Predictor

    if not learning.learn:
        return None, Predictor.from_checkpoint(run, autocast=autocast, backend=backend)
    learner = _learner(run, src, T_bc, learning, autocast, backend)
    return learner, learner.predictor


def _online_config(learning: LearnFlags, backend: str) -> Any:
    """The learner's settings of the learning flags."""
    from vstrong.runtime.online import OnlineConfig

    return OnlineConfig(
        lr=learning.lr,
        steps_per_frame=learning.steps_per_frame,
        mode="sync" if learning.learn_sync else "thread",
        backend=cast(Any, backend),
    )


def _learner(
    run: Path, src: Any, T_bc: Any, learning: LearnFlags, autocast: bool, backend: str
) -> OnlineLearner:
    """The online learner of ``vstrong replay --learn``."""
    from vstrong.logs.log import read_meta
    from vstrong.runtime.online import build_learner
    from vstrong.runtime.replay import ReplayError

    cfg = _online_config(learning, backend)
    root = Path(src.name)
    # The vehicle is the whole log's (one for every camera of a rig); the source already
    # holds the chosen camera's ego mask (or --ego-mask's).
    vehicle = read_meta(root).vehicle if (root / "log.yaml").is_file() else None
    T = src.T_base_camera if T_bc is None else T_bc
    if T is None:
        raise ReplayError(src.name, "no camera extrinsics in the source; pass --extrinsics")
    return build_learner(
        run,
        T,
        cfg,
        from_nothing=learning.learn_from_nothing,
        autocast=autocast,
        vehicle=vehicle,
        ego_mask=src.ego_mask,
    )
