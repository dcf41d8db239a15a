"""Replay a rig log (several cameras) through the :class:`~vstrong.runtime.rig.RigRuntime`
into one ROS 2 bag.

The bag holds, beside the one fused ``/vstrong/costmap`` (and ``/vstrong/uncertainty`` for a
model with one) of a one-camera replay, per camera ``<name>``:

- ``/vstrong/<name>/cost_image``: 32FC1 per-pixel cost of each processed frame, in frame
  ``<name>`` (the camera's optical frame), stamped with that frame's stamp;
- ``/<name>/image_raw`` (rgb8, every input frame) and ``/<name>/camera_info``;

and ``/tf_static`` (base_link -> every camera frame, one message) and ``/tf`` (odom ->
base_link at every processed frame's stamp, its own interpolated pose). Each fused map is
stamped with the newest frame it took in. A one-camera log (or one camera chosen of a rig)
replays through :func:`vstrong.runtime.replay.replay` with exactly its topics.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from vstrong.runtime.core import RateLimitedLog
from vstrong.runtime.replay import (
    COSTMAP_TOPIC,
    BagSink,
    Event,
    ReplaySource,
    ReplaySummary,
    _claimed_outputs,
    _drive,
    _write_bag,
    camera_info_of,
    merged_events,
)
from vstrong.runtime.rig import CameraSpec, RigOutput, RigRuntime, rig_specs
from vstrong.runtime.types import ImageFrame, RuntimeConfig


def rig_cost_image_topic(name: str) -> str:
    """The per-pixel cost topic of camera ``name``."""
    return f"/vstrong/{name}/cost_image"


def rig_image_topic(name: str) -> str:
    """The input image topic of camera ``name`` (its camera_info beside it)."""
    return f"/{name}/image_raw"


@dataclass
class RigSource(ReplaySource):
    """A rig log's drive: every chosen camera's frames in one stamp-ordered stream (each
    frame's ``camera.frame_id`` is its camera's name) and the shared poses.

    Attributes:
        specs: the cameras (extrinsics, ego mask) in the log's order.
        group_ends: (camera, stamp) of the last frame of each frame group
            (:meth:`vstrong.logs.Rig.groups`): the replay steps the runtime after it.
    """

    specs: list[CameraSpec] = field(default_factory=list)
    group_ends: set[tuple[str, float]] = field(default_factory=set)

    def step_after(self) -> Callable[[Event], bool]:
        """A ``run_loop`` ``step_after``: no step while a frame group is half fed (its
        cameras' frames are then predicted in one batch), else after every event."""
        open_group = [False]

        def decide(ev: Event) -> bool:
            if isinstance(ev, ImageFrame):
                open_group[0] = (ev.camera.frame_id, float(ev.stamp)) not in self.group_ends
            return not open_group[0]

        return decide


def rig_log_source(
    path: Path, cameras: Sequence[str] | None = None, use_depth: bool = True
) -> RigSource:
    """The rig log at ``path`` with the chosen ``cameras`` (default all)."""
    from vstrong.logs import Rig

    rig = Rig.open(path, cameras)
    specs, logs = rig_specs(rig)
    ends = set()
    for g in rig.groups():
        ends.add(max(((float(logs[c].records[i].timestamp), c) for c, i in g.members.items())))
    infos = {n: camera_info_of(log.meta.camera, n) for n, log in logs.items()}

    def frames() -> Iterator[ImageFrame]:
        order = sorted(
            (float(rec.timestamp), ci, i)
            for ci, log in enumerate(logs.values())
            for i, rec in enumerate(log.records)
        )
        views = list(logs.items())
        for t, ci, i in order:
            name, log = views[ci]
            depth = log.load_depth(i) if use_depth else None
            if depth is not None and not np.isfinite(depth).any():
                depth = None
            yield ImageFrame(t, log.load_image(i), infos[name], depth)

    first = next(iter(logs.values()))
    return RigSource(
        name=str(path),
        T_base_camera=np.asarray(specs[0].T_base_camera, dtype=np.float64),
        image_topic=rig_image_topic(specs[0].name),
        n_frames=sum(len(log) for log in logs.values()),
        pose_times=np.asarray(first.pose_times, dtype=np.float64),
        poses=np.asarray(first.poses, dtype=np.float64),
        frames=frames,
        specs=specs,
        group_ends={(c, t) for t, c in ends},
    )


class RigBagSink(BagSink):
    """Writes a rig runtime's outputs and every camera's input frames (module doc).

    Args:
        path: the bag folder to create.
        specs: the cameras.
        config: for the frame ids.
    """

    def __init__(self, path: Path, specs: Sequence[CameraSpec], config: RuntimeConfig) -> None:
        self._open(path, config)
        self.specs = list(specs)
        self._names = {s.frame: s.name for s in specs}
        self._keep = 4 * len(self.specs)
        add = self._add
        self.conn = {"costmap": add(COSTMAP_TOPIC, "nav_msgs/msg/OccupancyGrid")}
        for s in self.specs:
            info_topic = rig_image_topic(s.name).rsplit("/", 1)[0] + "/camera_info"
            self.conn[f"{s.name}/cost_image"] = add(
                rig_cost_image_topic(s.name), "sensor_msgs/msg/Image"
            )
            self.conn[f"{s.name}/image"] = add(rig_image_topic(s.name), "sensor_msgs/msg/Image")
            self.conn[f"{s.name}/camera_info"] = add(info_topic, "sensor_msgs/msg/CameraInfo")
        self.conn["tf"] = add("/tf", "tf2_msgs/msg/TFMessage")
        self.conn["tf_static"] = add("/tf_static", "tf2_msgs/msg/TFMessage")
        self.counts = dict.fromkeys(self.conn, 0)

    def frame(self, frame: ImageFrame, T_base_camera: Any = None) -> None:
        """One camera's input image and camera_info; /tf_static (every camera) first."""
        if not self._static_done:
            cams = [(s.frame, np.asarray(s.T_base_camera, np.float64)) for s in self.specs]
            self._static_tf(frame.stamp, cams)
        name = self._names.get(frame.camera.frame_id)
        if name is not None:
            self._input(frame, (name, frame.stamp), f"{name}/image", f"{name}/camera_info")

    def output(self, out: RigOutput) -> None:  # type: ignore[override]
        """One fused step: the grids, each camera's cost image, odom -> base_link at each
        processed stamp."""
        self._grids(out)
        done: set[float] = set()
        for name, cam in out.cameras.items():
            self._cost_image(f"{name}/cost_image", cam.stamp, cam.cost_image, cam.camera_frame_id)
            if cam.stamp not in done:
                done.add(cam.stamp)
                self._base_tf(cam.stamp, cam.T_odom_base)
        image = self._recent.get((out.camera, out.stamp))
        if image is not None:
            self.preview.add(image, out)


def replay_rig(
    source: RigSource,
    predictor: Any,
    out: Path,
    config: RuntimeConfig | None = None,
    overwrite: bool = False,
    show_progress: bool = True,
    log: RateLimitedLog | None = None,
    pose_lookahead_s: float | None = None,
    pace: Callable[[float], bool | None] | None = None,
    inputs: Sequence[tuple[str, Path]] | None = None,
    learner: Any = None,
    learn_out: Path | None = None,
    checkpoint_every_s: float | None = None,
) -> ReplaySummary:
    """Run the rig runtime over ``source`` and write the bag ``out`` atomically (as
    :func:`vstrong.runtime.replay.replay`, whose arguments these are). A ``learner``
    (:func:`rig_learner`) is fed every camera's frames, each with its camera's name.

    Returns:
        the summary: ``stats`` summed over the cameras, ``cameras`` each one's, and
        ``fused`` the number of fused maps written.
    """
    from vstrong.utils.optional import require
    from vstrong.utils.progress import progress

    require("rosbags", "vstrong replay (writing the output bag)")
    cfg = config or RuntimeConfig()
    out = Path(os.path.abspath(out))
    learn_out = None if learner is None or learn_out is None else Path(os.path.abspath(learn_out))
    inputs = [("--source", Path(source.name))] if inputs is None else list(inputs)
    runtime = RigRuntime(predictor, source.specs, cfg, log=log or RateLimitedLog())
    lookahead = cfg.max_pose_gap_s if pose_lookahead_s is None else pose_lookahead_s

    def drive(sink: BagSink) -> ReplaySummary:
        bar = progress(
            desc=f"replay {Path(source.name).name}",
            unit="frame",
            total=source.n_frames,
            enabled=show_progress,
        )
        try:
            return _drive(
                runtime,  # type: ignore[arg-type]
                merged_events(source, lookahead),
                sink,
                source.T_base_camera,  # type: ignore[arg-type]
                pace,
                lambda: bar.update(1),
                learner,
                learn_out,
                checkpoint_every_s,
                step_after=source.step_after(),
                camera_of=lambda f: runtime.camera_of(f),
            )
        finally:
            bar.close()
            source.close()

    with _claimed_outputs(out, overwrite, learn_out, inputs):
        summary, sink = _write_bag(
            out, source, cfg, drive, lambda d: RigBagSink(d, source.specs, cfg)
        )
    summary.stats = runtime.stats
    summary.cameras = runtime.camera_stats
    summary.fused = runtime.steps
    summary.counts = dict(sink.counts)
    summary.out = out
    return summary


def rig_learner(
    run: Path,
    source: RigSource,
    config: Any,
    from_nothing: bool = False,
    autocast: bool = False,
    vehicle: Any = None,
) -> Any:
    """The online learner of a rig replay: every camera's frames labelled with that
    camera's extrinsics and ego mask (:class:`vstrong.runtime.online.OnlineLearner`
    ``cameras``), one decoder trained on them all."""
    from vstrong.runtime.online import build_learner

    cams = {s.name: (np.asarray(s.T_base_camera, np.float64), s.ego_mask) for s in source.specs}
    first = source.specs[0]
    return build_learner(
        run,
        cams[first.name][0],
        config,
        from_nothing=from_nothing,
        autocast=autocast,
        vehicle=vehicle,
        ego_mask=first.ego_mask,
        cameras=cams,
    )
