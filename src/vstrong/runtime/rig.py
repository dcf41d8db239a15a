"""Several cameras fused into one rolling costmap: :class:`RigRuntime`.

The one-camera :class:`~vstrong.runtime.Runtime`'s rules hold per camera: each camera has
its own extrinsics (``T_base_camera``), camera info, ego mask and projector, and at most
one pending frame (**newest wins per camera**, ``replaced`` counted per camera). The
cameras share the odometry (one pose buffer) and the map.

**A step.** :meth:`RigRuntime.step` takes every camera's pending frame whose pose can be
interpolated (a camera whose frame is newer than the newest pose keeps it pending; the
others are not held back by it), predicts all of them in **one batched predictor call**
(a list of images in, a list of predictions out, as :class:`vstrong.inference.Predictor`),
projects each with its own interpolated pose, extrinsics and ego mask, and fuses them into
the one :class:`~vstrong.costmap.fusion.RollingCostmap`, oldest stamp first, so the window
is last re-centred on the newest pose. The output's stamp and ``T_odom_base`` are the newest
processed frame's; each camera's cost image (and uncertainty) is in ``RigOutput.cameras``.

**Fusion rule.** Frames of different cameras fuse like frames of one camera: with the
default ``aggregation="mean"`` a cell seen by several cameras holds the mean of all their
pixels in it (each frame weighted by its pixel count there); with ``"max"`` the mean of each
frame's per-cell maximum. A cell only one camera sees is exactly that camera's value.
``decay`` is applied once per step (not once per camera), so a rig forgets at the rate a
one-camera runtime stepped as often would.

Refusals are the one-camera runtime's, counted in that camera's :class:`RuntimeStats`
(``camera_stats``), so a camera whose ego mask has another size than its images is skipped
(``ego_mask_size``) while the others go on. A frame of an unknown camera is counted in
``unknown_camera`` and dropped.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field, fields
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from vstrong.costmap.fusion import RollingCostmap
from vstrong.runtime.core import (
    CostPredictor,
    PoseBuffer,
    RateLimitedLog,
    Runtime,
    add_pose_sample,
    grid_fields,
    occupancy_from_cost,
    with_uncertainty,
)
from vstrong.runtime.types import (
    ImageFrame,
    PoseSample,
    RuntimeConfig,
    RuntimeOutput,
    RuntimeStats,
)


@dataclass(frozen=True, eq=False)
class CameraSpec:
    """One camera of a rig.

    Attributes:
        name: the camera's name (a rig log's camera name; a ROS node's ``cameras[].name``).
        T_base_camera: (4, 4) camera (OpenCV optical frame) pose in the base frame.
        ego_mask: (H, W) bool own-vehicle pixels left out of the costmap, or None.
        frame_id: the ``CameraInfo.frame_id`` its frames carry, by which
            :meth:`RigRuntime.add_frame` finds the camera when none is named; default
            ``name``.
    """

    name: str
    T_base_camera: ArrayLike
    ego_mask: NDArray[np.bool_] | None = None
    frame_id: str | None = None

    @property
    def frame(self) -> str:
        """The frame id its frames carry."""
        return self.frame_id or self.name


@dataclass
class CameraOutput:
    """One camera's frame of a fused step.

    Attributes:
        stamp: its image stamp, seconds.
        cost_image: (H, W) float32 per-pixel cost in [0, 1], NaN unknown.
        camera_frame_id: its image's frame id.
        T_odom_base: (4, 4) the robot pose interpolated at its stamp.
        uncertainty_image: (H, W) float32 per-pixel uncertainty, None without one.
    """

    stamp: float
    cost_image: NDArray[np.float32]
    camera_frame_id: str
    T_odom_base: NDArray[np.float64]
    uncertainty_image: NDArray[np.float32] | None = None


@dataclass
class RigOutput(RuntimeOutput):
    """A fused step: the :class:`RuntimeOutput` fields of the one map (``stamp``,
    ``T_odom_base``, ``cost_image``, ``camera_frame_id`` and ``uncertainty_image`` are the
    newest processed frame's) and every processed camera's frame.

    Attributes:
        cameras: camera name -> its :class:`CameraOutput`, in stamp order.
        camera: the newest processed frame's camera.
    """

    cameras: dict[str, CameraOutput] = field(default_factory=dict)
    camera: str = ""


class _CameraLog:
    """A camera's refusals through the rig's log, named and rate-limited per camera."""

    def __init__(self, log: RateLimitedLog, name: str) -> None:
        self.log, self.name = log, name

    def __call__(self, reason: str, message: str) -> bool:
        return self.log(f"{self.name}/{reason}", f"camera {self.name}: {message}")


class RigRuntime:
    """Frames of several cameras + odometry in, one fused rolling costmap out (module doc).

    Args:
        predictor: a :class:`vstrong.inference.Predictor` (a list of images in, a list of
            predictions out); with ``batched=False`` anything that predicts one image.
        cameras: the cameras (distinct names and frame ids).
        config: as :class:`~vstrong.runtime.Runtime`'s (shared by every camera).
        log: optional rate-limited log for refusals (each message names its camera).
        backend: projector backend.
        batched: predict a step's frames in one call (False: one call per frame).
    """

    def __init__(
        self,
        predictor: CostPredictor,
        cameras: Sequence[CameraSpec],
        config: RuntimeConfig | None = None,
        log: RateLimitedLog | None = None,
        backend: str = "auto",
        batched: bool = True,
    ) -> None:
        if not cameras:
            raise ValueError("a rig runtime needs at least one camera")
        for what, keys in (
            ("name", [c.name for c in cameras]),
            ("frame id", [c.frame for c in cameras]),
        ):
            if len(set(keys)) != len(keys):
                raise ValueError(f"the rig's camera {what}s must differ, got {keys}")
        self.predictor = predictor
        self.config = config or RuntimeConfig()
        self.log = log
        self.batched = batched
        self.poses = PoseBuffer(self.config.pose_buffer)
        self.specs = {c.name: c for c in cameras}
        self._slots: dict[str, Runtime] = {}
        for c in cameras:
            try:
                slot = Runtime(
                    predictor,
                    c.T_base_camera,
                    self.config,
                    log=None if log is None else _CameraLog(log, c.name),  # type: ignore[arg-type]
                    backend=backend,
                    ego_mask=c.ego_mask,
                )
            except ValueError as e:
                raise ValueError(f"camera {c.name!r}: {e}") from None
            slot.poses = self.poses  # one odometry for every camera
            self._slots[c.name] = slot
        self._by_frame = {c.frame: c.name for c in cameras}
        self._pose_stats = RuntimeStats()
        self._rolling: RollingCostmap | None = None
        self.unknown_camera = 0
        """Frames whose camera is not in the rig (dropped)."""
        self.steps = 0
        """Fused outputs returned (one per step that processed any frame)."""

    @property
    def names(self) -> tuple[str, ...]:
        """The camera names, in the order given."""
        return tuple(self._slots)

    @property
    def camera_stats(self) -> dict[str, RuntimeStats]:
        """Each camera's counters (its frames; ``poses_in`` is the rig's, in :attr:`stats`)."""
        return {n: s.stats for n, s in self._slots.items()}

    @property
    def stats(self) -> RuntimeStats:
        """Every camera's counters summed, with the rig's pose counters (a fresh object)."""
        total = RuntimeStats()
        for f in fields(RuntimeStats):
            parts = [getattr(s.stats, f.name) for s in self._slots.values()]
            setattr(total, f.name, sum(parts) + getattr(self._pose_stats, f.name))
        return total

    @property
    def last_skip(self) -> dict[str, str | None]:
        """Each camera's most recent skip reason (a key of ``SKIP_REASONS``) or None."""
        return {n: s.last_skip for n, s in self._slots.items()}

    @property
    def pending(self) -> dict[str, ImageFrame]:
        """The cameras' pending frames."""
        return {n: s.pending for n, s in self._slots.items() if s.pending is not None}

    # ---- input ---------------------------------------------------------------------------

    def add_pose(self, pose: PoseSample) -> None:
        """Buffer one odometry sample (shared by every camera)."""
        add_pose_sample(self.poses, self._pose_stats, pose)

    def camera_of(self, frame: ImageFrame, camera: str | None = None) -> str | None:
        """The rig camera of ``frame``: ``camera`` when given, else the one whose frame id
        its camera info carries; None when there is none."""
        if camera is not None:
            return camera if camera in self._slots else None
        return self._by_frame.get(frame.camera.frame_id)

    def add_frame(self, frame: ImageFrame, camera: str | None = None) -> None:
        """Make ``frame`` its camera's pending frame (newest wins per camera).

        Args:
            frame: the image.
            camera: its camera's name; default: found by ``frame.camera.frame_id``.
        """
        name = self.camera_of(frame, camera)
        if name is None:
            self.unknown_camera += 1
            if self.log is not None:
                what = camera if camera is not None else frame.camera.frame_id
                self.log("unknown_camera", f"frame of unknown camera {what!r} dropped")
            return
        self._slots[name].add_frame(frame)

    def flush(self) -> None:
        """Drop every pending frame still waiting for a pose (``skipped_future``)."""
        for slot in self._slots.values():
            slot.flush()

    def process(self, frame: ImageFrame, camera: str | None = None) -> RigOutput | None:
        """``add_frame`` then :meth:`step`."""
        self.add_frame(frame, camera)
        return self.step()

    # ---- processing ------------------------------------------------------------------------

    def step(self) -> RigOutput | None:
        """Predict, project and fuse every camera's pending frame whose pose can be
        interpolated (one batched prediction).

        Returns:
            the fused :class:`RigOutput`; None when no camera had a frame ready.
        """
        t_start = time.perf_counter()
        ready: list[tuple[str, ImageFrame, NDArray[np.float64]]] = []
        for name, slot in self._slots.items():
            taken = slot._take_ready()
            if taken is not None:
                ready.append((name, *taken))
        if not ready:
            return None
        ready.sort(key=lambda r: float(r[1].stamp))
        t0 = time.perf_counter()
        preds = self._predict([f.image for _, f, _ in ready])
        t1 = time.perf_counter()
        cams: dict[str, CameraOutput] = {}
        for i, ((name, frame, T), pred) in enumerate(zip(ready, preds, strict=True)):
            cams[name] = self._fuse(name, frame, T, pred, first=i == 0)
        t2 = time.perf_counter()
        out = self._output(cams, ready[-1][0])
        out.latency_s = {
            "predict": t1 - t0,
            "project": t2 - t1,
            "fuse": time.perf_counter() - t2,
            "total": time.perf_counter() - t_start,
        }
        self.steps += 1
        return out

    def _predict(self, images: list[NDArray[np.uint8]]) -> list[Any]:
        """One prediction per image: one batched call (or one call each, unbatched)."""
        if not self.batched:
            return [self.predictor(img) for img in images]
        preds = self.predictor(images)  # type: ignore[arg-type]
        if not isinstance(preds, (list, tuple)) or len(preds) != len(images):
            # A predictor bug, not bad input: the predictions would go to the wrong cameras.
            raise TypeError(
                f"the predictor returned {type(preds).__name__} for a batch of "
                f"{len(images)} images, not a list of {len(images)} predictions "
                "(RigRuntime(batched=False) calls it once per image)"
            )
        return list(preds)

    def _fuse(
        self, name: str, frame: ImageFrame, T: NDArray[np.float64], pred: Any, first: bool
    ) -> CameraOutput:
        """Project one camera's predicted frame into the shared map."""
        slot = self._slots[name]
        stamp = float(frame.stamp)
        cost, unc = slot._prediction_arrays(pred, stamp)
        slot._use_projector(frame.camera)
        assert slot._projector is not None
        if self._rolling is None:
            self._rolling = RollingCostmap(slot._projector, decay=self.config.decay)
        depth = slot._frame_depth(frame)
        self._rolling.update(
            cost, depth, T, uncertainty=unc, projector=slot._projector, decay=first
        )
        slot._last_stamp = stamp
        slot.stats.processed += 1
        return CameraOutput(stamp, cost, frame.camera.frame_id, T, unc)

    def _output(self, cams: dict[str, CameraOutput], newest: str) -> RigOutput:
        """The fused map after this step's frames, stamped with the newest one."""
        assert self._rolling is not None
        cfg = self.config
        fused, grid = self._rolling.costmap()
        fused_u = u_occ = None
        if any(c.uncertainty_image is not None for c in cams.values()):
            fused, fused_u, u_occ = with_uncertainty(self._rolling, fused, cfg.costmap)
        last = cams[newest]
        return RigOutput(
            stamp=last.stamp,
            frame_id=cfg.odom_frame,
            **grid_fields(grid),
            cost=fused,
            occupancy=occupancy_from_cost(fused, cfg.costmap.lethal_probability),
            cost_image=last.cost_image,
            camera_frame_id=last.camera_frame_id,
            T_odom_base=last.T_odom_base,
            latency_s={},
            uncertainty=fused_u,
            uncertainty_occupancy=u_occ,
            uncertainty_image=last.uncertainty_image,
            cameras=cams,
            camera=newest,
        )


def rig_specs(rig: Any) -> tuple[list[CameraSpec], dict[str, Any]]:
    """The :class:`CameraSpec` of every camera of an open :class:`vstrong.logs.Rig`
    (extrinsics, ego mask, frame id = camera name) and its one-camera
    :class:`~vstrong.logs.Log` views by name."""
    specs = []
    for name in rig.names:
        log = rig[name]
        mask = log.ego_mask
        specs.append(
            CameraSpec(
                name,
                np.asarray(log.meta.T_vehicle_camera, dtype=np.float64),
                mask if mask is not None and mask.any() else None,
            )
        )
    return specs, {n: rig[n] for n in rig.names}
