"""The transport-free runtime: frames and poses in (any order), fused costmaps out.

No ROS import here: a ROS 1 node, ``vstrong replay`` and the benchmark feed the same
:class:`Runtime` with plain dataclasses (:mod:`vstrong.runtime.types`).

**Newest wins.** At most one frame is pending. A frame that arrives before the pending
one was processed replaces it (``replaced``), so when inference is slower than the
camera the runtime processes the newest image and never builds a queue.

**Poses.** Samples are kept in a bounded buffer sorted by stamp (they may arrive in any
order). A frame is projected only with a pose *interpolated* between the two samples
around its stamp (linear translation, slerp rotation) that are at most
``max_pose_gap_s`` apart; it is never extrapolated. A frame newer than the newest pose
waits (``step`` returns None) until odometry catches up; a frame older than the oldest
buffered pose, or inside a gap, is skipped and counted. Nothing here raises on bad
input at run time: every refusal is a counter in :class:`RuntimeStats` and, when a
:class:`RateLimitedLog` is given, a rate-limited message.

**Depth.** A frame's own depth is used when it has one; otherwise each pixel's ray is
intersected with the ground plane ``z = ground_z`` of the base frame (**flat-ground
assumption**: the terrain is a plane through the wheels, level with base_link; slopes,
bumps and obstacles are placed where their ray meets that plane, i.e. an upright
obstacle is smeared along the ground behind its foot, and pixels above the horizon get
no depth).

**Unknown.** A non-finite predicted cost is counted and becomes NaN in the cost image;
the projector skips NaN pixels, a cell no pixel reached stays NaN, and NaN is -1
(unknown) in the OccupancyGrid data, never 0 (free). A predictor that has no model yet
(online learning from nothing, before its first learned model) marks its prediction
``no_model``: the whole frame is unknown and counted in ``unknown_frames``.

**Lethal.** A fused cell whose cost is at or above ``costmap.lethal_probability`` is 100
in the OccupancyGrid data and only such a cell is; below it the cost stays graded, at most
99 (:mod:`vstrong.costmap.levels`).

**Uncertainty.** A prediction with an ``uncertainty`` ((H, W) in [0, 1], 1 = unfamiliar;
a model with a feature memory) has it fused per cell beside the cost
(:meth:`RollingCostmap.update`, same weights). The published cost is the fused cost after
``costmap.uncertainty_policy`` (:func:`vstrong.costmap.levels.apply_uncertainty`: with
the default ``"cost"`` raised toward lethal by the uncertainty but never lethal by it;
with ``"ignore"`` the fused cost itself), and the fused uncertainty is published on its own grid
(``RuntimeOutput.uncertainty_occupancy``: ``round(100 u)``, -1 unknown). A prediction
without one (``None``: the baselines, older checkpoints) leaves the costmap unchanged
and has no uncertainty grid. A non-finite uncertainty is unknown (NaN); a frame without
a model (``no_model``) has an all-unknown uncertainty like its cost.
"""

from __future__ import annotations

import bisect
import logging
import math
import time
from collections.abc import Callable
from typing import Any, Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray

from vstrong.costmap.config import CostmapConfig, vehicle_grid
from vstrong.costmap.export import to_occupancy_grid
from vstrong.costmap.fusion import RollingCostmap
from vstrong.costmap.levels import DEFAULT_LETHAL_PROBABILITY, apply_uncertainty
from vstrong.costmap.projection import BevProjector
from vstrong.geometry import GridSpec, pixel_grid, pixel_rays, rigidity_error
from vstrong.geometry.se3 import interpolate_poses
from vstrong.runtime.types import (
    CameraInfo,
    ImageFrame,
    PoseSample,
    RuntimeConfig,
    RuntimeOutput,
    RuntimeStats,
    frame_matches_camera,
)

RIGID_TOLERANCE = 1e-5
"""Largest :func:`vstrong.geometry.rigidity_error` of an accepted ``T_base_camera`` (the
tolerance of a log's ``T_vehicle_camera``); a mirror (determinant -1) is far beyond it."""


def extrinsics_problem(T: ArrayLike) -> str | None:
    """Why ``T`` is not a usable camera pose, or None.

    The one check of a ``T_base_camera`` given by hand (``vstrong replay --extrinsics``,
    the ROS 1 node's ``T_base_camera``) and of the runtime's own. It measures with
    :func:`vstrong.geometry.rigidity_error`, as a log's and an imported folder's
    extrinsics are measured, so a mirrored (determinant -1), scaled or sheared matrix is
    refused everywhere instead of projecting the costmap mirrored.

    Args:
        T: the matrix ((4, 4) expected).

    Returns:
        A short reason to follow the matrix's name, or None for a rigid (4, 4) transform.
    """
    try:
        M = np.asarray(T, dtype=np.float64)
    except (TypeError, ValueError):
        return "must be a 4x4 matrix of numbers"
    if M.shape != (4, 4) or not np.isfinite(M).all():
        return f"must be a finite 4x4 matrix, got shape {M.shape}"
    err = float(rigidity_error(M))
    if err > RIGID_TOLERANCE:
        det = float(np.linalg.det(M[:3, :3]))
        what = "a mirror: rotation determinant -1" if det < 0 else f"error {err:.2g}"
        return (
            f"is not a rigid transform ({what}; it needs an orthonormal rotation with "
            "determinant +1 and the last row 0 0 0 1)"
        )
    return None


class CostPredictor(Protocol):
    """What the runtime needs of :class:`vstrong.inference.Predictor`: one (H, W, 3)
    uint8 RGB image in, an object with an (H, W) float ``cost`` attribute out (and
    optionally an (H, W) float ``uncertainty`` in [0, 1] or None, and a true
    ``no_model`` attribute when the predictor has no model yet, so nothing is known)."""

    def __call__(self, images: NDArray[np.uint8]) -> Any: ...


def occupancy_from_cost(
    cost: ArrayLike, lethal_probability: float = DEFAULT_LETHAL_PROBABILITY
) -> NDArray[np.int8]:
    """nav_msgs/OccupancyGrid ``data`` of a (rows, cols) grid-order costmap.

    Args:
        cost: (rows, cols) cost in [0, 1], NaN (or any non-finite value) unknown; row 0 is
            the row at the grid origin (lowest y), as :class:`vstrong.geometry.GridSpec`.
        lethal_probability: cost at or above which a cell is lethal (the runtime passes
            ``RuntimeConfig.costmap.lethal_probability``).

    Returns:
        (rows * cols,) int8 (:func:`vstrong.costmap.export.to_occupancy_grid`): 100
        lethal, min(round(100 * cost), 99) below, -1 unknown, row-major starting at the
        origin cell (the message's layout: index = row * width + col).
    """
    c = np.asarray(cost, dtype=np.float64)
    if c.ndim != 2:
        raise ValueError(f"cost must be (rows, cols), got shape {c.shape}")
    return np.ascontiguousarray(to_occupancy_grid(c, lethal_probability)).reshape(-1)


def occupancy_from_uncertainty(uncertainty: ArrayLike) -> NDArray[np.int8]:
    """nav_msgs/OccupancyGrid ``data`` of a (rows, cols) grid-order uncertainty map.

    Args:
        uncertainty: (rows, cols) in [0, 1] (clipped), NaN (or any non-finite value)
            unknown; row 0 at the grid origin, as :func:`occupancy_from_cost`.

    Returns:
        (rows * cols,) int8: ``round(100 u)`` in 0..100 (no lethal level: 100 is simply
        the most unfamiliar), -1 unknown, row-major from the origin cell.
    """
    u = np.asarray(uncertainty, dtype=np.float64)
    if u.ndim != 2:
        raise ValueError(f"uncertainty must be (rows, cols), got shape {u.shape}")
    known = np.isfinite(u)
    out = np.rint(100.0 * np.clip(np.where(known, u, 0.0), 0.0, 1.0)).astype(np.int8)
    out[~known] = -1
    return np.ascontiguousarray(out).reshape(-1)


def flat_ground_depth(
    camera: CameraInfo, T_base_camera: ArrayLike, ground_z: float = 0.0, max_depth: float = 60.0
) -> NDArray[np.float32]:
    """z-depth of every pixel's ray where it meets the plane ``z = ground_z`` of the base
    frame (the flat-ground assumption of the module doc).

    Args:
        camera: intrinsics (size, K, distortion).
        T_base_camera: (4, 4) camera (OpenCV optical frame) pose in the base frame.
        ground_z: plane height in the base frame, metres.
        max_depth: depths beyond this are unknown.

    Returns:
        (H, W) float32 z-depth in metres; NaN where the ray does not go down to the plane
        (at or above the horizon, or the camera below the plane) or beyond ``max_depth``.
    """
    T = np.asarray(T_base_camera, dtype=np.float64)
    rays = pixel_rays(pixel_grid(camera.width, camera.height), camera.K, camera.distortion)
    dz = rays @ T[2, :3]  # base-frame z component of each (x, y, 1) camera ray
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (ground_z - T[2, 3]) / dz  # rays have camera z = 1, so s is the z-depth
    ok = np.isfinite(s) & (s > 0) & (s <= max_depth)
    return np.where(ok, s, np.nan).astype(np.float32)


def grid_fields(grid: GridSpec) -> dict[str, Any]:
    """A :class:`RuntimeOutput`'s ``resolution``, ``width``, ``height`` and ``origin_xy``
    of the rolling map's current ``grid``."""
    rows, cols = grid.shape
    return {
        "resolution": float(grid.resolution),
        "width": int(cols),
        "height": int(rows),
        "origin_xy": (float(grid.origin[0]), float(grid.origin[1])),
    }


def with_uncertainty(
    rolling: RollingCostmap, fused: NDArray[np.float32], costmap: CostmapConfig
) -> tuple[NDArray[np.float32], NDArray[np.float32], NDArray[np.int8]]:
    """The published cost of the (rows, cols) fused cost ``fused`` of ``rolling`` under
    ``costmap.uncertainty_policy``, the (rows, cols) fused uncertainty and its
    (rows * cols,) OccupancyGrid data (the one- and the several-camera runtime's rule)."""
    fused_u = rolling.uncertainty()
    if costmap.uncertainty_policy != "ignore":  # "ignore" leaves the cost exactly as it was
        fused = apply_uncertainty(
            fused,
            fused_u,
            costmap.uncertainty_policy,
            costmap.lethal_probability,
            costmap.uncertainty_threshold,
        )
    return fused, fused_u, occupancy_from_uncertainty(fused_u)


class RateLimitedLog:
    """At most one message per reason per ``period_s`` seconds (others are counted).

    The runtime, the ROS node and ``vstrong replay`` report refusals through one of
    these so a stream of bad frames does not flood the console.

    Args:
        period_s: minimum seconds between two messages of the same reason.
        sink: called with each message that passes; default: ``logging`` at WARNING on
            the ``vstrong.runtime`` logger.
        clock: seconds (monotonic); injectable for tests.
    """

    def __init__(
        self,
        period_s: float = 5.0,
        sink: Callable[[str], None] | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.period_s = float(period_s)
        self._sink = sink or logging.getLogger("vstrong.runtime").warning
        self._clock = clock
        self._last: dict[str, float] = {}
        self.suppressed: dict[str, int] = {}

    def __call__(self, reason: str, message: str) -> bool:
        """Emit ``message`` unless ``reason`` was emitted less than ``period_s`` ago;
        returns whether it was emitted. The number suppressed since the last emitted one
        is appended."""
        now = self._clock()
        last = self._last.get(reason)
        if last is not None and now - last < self.period_s:
            self.suppressed[reason] = self.suppressed.get(reason, 0) + 1
            return False
        n = self.suppressed.pop(reason, 0)
        self._last[reason] = now
        self._sink(f"{message} ({n} more suppressed)" if n else message)
        return True


class PoseBuffer:
    """Bounded, stamp-sorted pose samples with interpolation (see the module doc).

    Args:
        capacity: most samples kept; the oldest is dropped first.
    """

    def __init__(self, capacity: int) -> None:
        self.capacity = int(capacity)
        self._stamps: list[float] = []
        self._poses: list[NDArray[np.float64]] = []

    def __len__(self) -> int:
        return len(self._stamps)

    @property
    def oldest(self) -> float | None:
        return self._stamps[0] if self._stamps else None

    @property
    def newest(self) -> float | None:
        return self._stamps[-1] if self._stamps else None

    def add(self, stamp: float, T: NDArray[np.float64]) -> bool:
        """Insert a sample; False (not kept) for a duplicate stamp or one older than a
        full buffer's oldest."""
        i = bisect.bisect_left(self._stamps, stamp)
        if i < len(self._stamps) and self._stamps[i] == stamp:
            return False
        if len(self._stamps) >= self.capacity:
            if i == 0:
                return False
            del self._stamps[0], self._poses[0]
            i -= 1
        self._stamps.insert(i, stamp)
        self._poses.insert(i, T)
        return True

    def lookup(self, stamp: float, max_gap: float) -> tuple[str, NDArray[np.float64] | None]:
        """The pose at ``stamp``.

        Returns:
            ("ok", (4, 4) pose) or (reason, None) with reason ``"future"`` (newer than
            the newest sample: wait), ``"no_pose"`` (older than the oldest) or ``"gap"``
            (the bracketing samples are more than ``max_gap`` apart).
        """
        if not self._stamps or stamp > self._stamps[-1]:
            return "future", None
        if stamp < self._stamps[0]:
            return "no_pose", None
        i = bisect.bisect_left(self._stamps, stamp)
        if self._stamps[i] == stamp:
            return "ok", self._poses[i].copy()
        t0, t1 = self._stamps[i - 1], self._stamps[i]
        if t1 - t0 > max_gap:
            return "gap", None
        T = interpolate_poses(
            np.array([t0, t1]), np.stack([self._poses[i - 1], self._poses[i]]), stamp
        )
        return "ok", T


def add_pose_sample(poses: PoseBuffer, stats: RuntimeStats, pose: PoseSample) -> None:
    """Buffer ``pose`` in ``poses``, counting it in ``stats`` (``poses_in``, and
    ``poses_dropped`` for a non-finite one, a duplicate stamp or a full buffer's oldest)."""
    stats.poses_in += 1
    T = np.asarray(pose.T_odom_base, dtype=np.float64)
    stamp = float(pose.stamp)
    if T.shape != (4, 4) or not (math.isfinite(stamp) and np.all(np.isfinite(T))):
        stats.poses_dropped += 1
        return
    if not poses.add(stamp, T.copy()):
        stats.poses_dropped += 1


_REASON_TEXT = {
    "no_pose": "older than every buffered pose",
    "gap": "the poses around it are more than max_pose_gap_s apart",
    "future": "newer than the newest pose, replaced before odometry caught up",
    "out_of_order": "not newer than the last processed frame",
    "rate": "within 1 / max_rate_hz of the last processed frame",
    "bad_frame": "image / depth shape or dtype does not match its camera info",
    "ego_mask_size": "the ego mask's size is not the image's",
}


class Runtime:
    """Camera frames + odometry in, fused rolling costmaps out (see the module doc).

    Args:
        predictor: a :class:`vstrong.inference.Predictor` (or anything with its call
            signature for one image).
        T_base_camera: (4, 4) camera (OpenCV optical frame) pose in the base frame.
        config: frames, fusion and refusal settings.
        log: optional rate-limited log for refusals (skips, camera changes).
        backend: projector backend (``"auto"``, ``"numba"``, ``"numpy"``).
        ego_mask: (H, W) bool, True on the own vehicle's pixels (the hood, a bumper):
            they are left out of the costmap. A hood seen with depth lands just ahead of
            the vehicle and would put its own cost (or, with an uncertainty policy, a
            lethal wall of unfamiliar pixels) in the robot's path. A frame of another
            size is skipped (``ego_mask_size``). The per-pixel cost image keeps them.
    """

    def __init__(
        self,
        predictor: CostPredictor,
        T_base_camera: ArrayLike,
        config: RuntimeConfig | None = None,
        log: RateLimitedLog | None = None,
        backend: str = "auto",
        ego_mask: ArrayLike | None = None,
    ) -> None:
        problem = extrinsics_problem(T_base_camera)
        if problem is not None:
            raise ValueError(f"T_base_camera {problem}")
        mask = None if ego_mask is None else np.asarray(ego_mask)
        if mask is not None and (mask.ndim != 2 or mask.dtype != np.bool_):
            raise ValueError(
                f"ego_mask must be an (H, W) bool array, got {mask.dtype} {mask.shape}"
            )
        self.ego_mask = mask if mask is not None and mask.any() else None
        T = np.array(T_base_camera, dtype=np.float64)
        self.predictor = predictor
        self.T_base_camera = T
        self.config = config or RuntimeConfig()
        self.log = log
        self.backend = backend
        self.stats = RuntimeStats()
        self.poses = PoseBuffer(self.config.pose_buffer)
        self._pending: ImageFrame | None = None
        self._last_stamp: float | None = None
        self._camera: CameraInfo | None = None
        self._projector: BevProjector | None = None
        self._flat_depth: NDArray[np.float32] | None = None
        self._rolling: RollingCostmap | None = None
        self.last_skip: str | None = None
        """Reason of the most recent skipped frame (a key of ``SKIP_REASONS``)."""

    # ---- input ---------------------------------------------------------------------------

    def add_pose(self, pose: PoseSample) -> None:
        """Buffer one odometry sample (any order; non-finite or duplicate stamps dropped)."""
        add_pose_sample(self.poses, self.stats, pose)

    def add_frame(self, frame: ImageFrame) -> None:
        """Make ``frame`` the pending frame (newest wins).

        A pending frame it replaces is counted as ``replaced`` (or ``skipped_future`` when
        it was waiting for a pose); a frame whose stamp is not newer than the pending one
        (or the last processed one) is dropped as ``skipped_out_of_order``.
        """
        self.stats.frames_in += 1
        stamp = float(frame.stamp)
        if not math.isfinite(stamp) or (self._last_stamp is not None and stamp <= self._last_stamp):
            self._skip("out_of_order", stamp)
            return
        if self._pending is not None:
            if stamp <= self._pending.stamp:
                self._skip("out_of_order", stamp)
                return
            newest = self.poses.newest
            if newest is None or self._pending.stamp > newest:
                self._skip("future", self._pending.stamp)
            else:
                self.stats.replaced += 1
        self._pending = frame

    @property
    def pending(self) -> ImageFrame | None:
        """The frame :meth:`step` would process next, if any."""
        return self._pending

    def flush(self) -> None:
        """Drop a pending frame that is still waiting for a pose (end of a recording),
        counting it as ``skipped_future``."""
        if self._pending is not None:
            self._skip("future", self._pending.stamp)
            self._pending = None

    # ---- processing ------------------------------------------------------------------------

    def step(self) -> RuntimeOutput | None:
        """Process the pending frame if its pose can be interpolated.

        Returns:
            the frame's :class:`RuntimeOutput`; None when nothing is pending, the frame
            waits for a newer pose, or it was skipped (see :attr:`stats`,
            :attr:`last_skip`).
        """
        t_start = time.perf_counter()
        ready = self._take_ready()
        if ready is None:
            return None
        frame, T_odom_base = ready
        cfg = self.config
        stamp = float(frame.stamp)
        self._use_camera(frame.camera)
        assert self._projector is not None and self._rolling is not None

        t0 = time.perf_counter()
        cost, unc = self._predict(frame.image, stamp)
        t1 = time.perf_counter()
        depth = self._frame_depth(frame)
        T_odom_vehicle = T_odom_base
        self._rolling.update(cost, depth, T_odom_vehicle, uncertainty=unc)
        t2 = time.perf_counter()
        fused, grid = self._rolling.costmap()
        fused_u = u_occupancy = None
        if unc is not None:
            fused, fused_u, u_occupancy = self._with_uncertainty(fused)
        occupancy = occupancy_from_cost(fused, cfg.costmap.lethal_probability)
        t3 = time.perf_counter()
        self._last_stamp = stamp
        self.stats.processed += 1
        return RuntimeOutput(
            stamp=stamp,
            frame_id=cfg.odom_frame,
            **grid_fields(grid),
            cost=fused,
            occupancy=occupancy,
            cost_image=cost,
            camera_frame_id=frame.camera.frame_id,
            T_odom_base=T_odom_base,
            latency_s={
                "predict": t1 - t0,
                "project": t2 - t1,
                "fuse": t3 - t2,
                "total": time.perf_counter() - t_start,
            },
            uncertainty=fused_u,
            uncertainty_occupancy=u_occupancy,
            uncertainty_image=unc,
        )

    def process(self, frame: ImageFrame) -> RuntimeOutput | None:
        """``add_frame(frame)`` then :meth:`step` (offline loops with poses first)."""
        self.add_frame(frame)
        return self.step()

    # ---- internals -------------------------------------------------------------------------

    def _take_ready(self) -> tuple[ImageFrame, NDArray[np.float64]] | None:
        """The pending frame and its interpolated pose, taken off the pending slot; None
        when nothing is pending, it waits for a newer pose (kept pending), or it was
        refused or has no pose (skipped and counted)."""
        frame = self._pending
        if frame is None:
            return None
        stamp = float(frame.stamp)
        refused = self._refusal(frame, stamp)
        if refused is not None:
            self._pending = None
            self._skip(refused, stamp)
            return None
        reason, T_odom_base = self.poses.lookup(stamp, self.config.max_pose_gap_s)
        if reason == "future":
            return None  # keep it: odometry usually lags the camera a little
        self._pending = None
        if T_odom_base is None:
            self._skip(reason, stamp)
            return None
        return frame, T_odom_base

    def _frame_depth(self, frame: ImageFrame) -> NDArray[np.float32]:
        """(H, W) depth to project ``frame`` with: its own, else flat-ground; NaN on the
        ego mask (after :meth:`_use_projector` for its camera)."""
        depth = frame.depth if frame.depth is not None else self._flat_depth
        assert depth is not None
        if self.ego_mask is not None:
            depth = np.where(self.ego_mask, np.float32(np.nan), depth)
        return depth

    def _predict(
        self, image: NDArray[np.uint8], stamp: float
    ) -> tuple[NDArray[np.float32], NDArray[np.float32] | None]:
        """(H, W) float32 cost of ``image``, NaN (counted) where it is not finite, and
        NaN everywhere when the predictor has no model yet; and its (H, W) float32
        uncertainty (NaN where not finite, everywhere without a model), or None when the
        prediction has none."""
        return self._prediction_arrays(self.predictor(image), stamp)

    def _prediction_arrays(
        self, pred: Any, stamp: float
    ) -> tuple[NDArray[np.float32], NDArray[np.float32] | None]:
        """The (H, W) cost and uncertainty of one prediction ``pred`` as :meth:`_predict`
        returns them (a rig runtime predicts a batch, then reads each prediction here)."""
        cost = np.array(pred.cost, dtype=np.float32)
        raw_u = getattr(pred, "uncertainty", None)
        unc = None
        if raw_u is not None:
            unc = np.array(raw_u, dtype=np.float32)
            if unc.shape != cost.shape:
                # A predictor bug, not bad input: it would project onto the wrong pixels.
                raise ValueError(
                    f"prediction uncertainty {unc.shape} and cost {cost.shape} differ in shape"
                )
            unc[~np.isfinite(unc)] = np.nan
        if getattr(pred, "no_model", False):
            # Not a model failure: there is no model yet, so nothing is known.
            cost[:] = np.nan
            if unc is not None:
                unc[:] = np.nan
            self.stats.unknown_frames += 1
            if self.log is not None:
                self.log("no_model", f"no model yet at {stamp:.3f}: its costmap is unknown")
            return cost, unc
        bad = ~np.isfinite(cost)
        n_bad = int(bad.sum())
        if n_bad:
            self.stats.nonfinite_pixels += n_bad
            cost[bad] = np.nan
            if self.log is not None:
                self.log("nonfinite", f"{n_bad} non-finite cost pixels at {stamp:.3f} -> unknown")
        return cost, unc

    def _with_uncertainty(
        self, fused: NDArray[np.float32]
    ) -> tuple[NDArray[np.float32], NDArray[np.float32], NDArray[np.int8]]:
        """The published cost of the (rows, cols) fused cost ``fused`` under the costmap's
        uncertainty policy, the (rows, cols) fused uncertainty and its (rows * cols,)
        OccupancyGrid data."""
        assert self._rolling is not None
        return with_uncertainty(self._rolling, fused, self.config.costmap)

    def _skip(self, reason: str, stamp: float) -> None:
        setattr(self.stats, f"skipped_{reason}", getattr(self.stats, f"skipped_{reason}") + 1)
        self.last_skip = reason
        if self.log is not None:
            self.log(reason, f"frame at {stamp:.3f} skipped: {_REASON_TEXT[reason]}")

    def _frame_ok(self, frame: ImageFrame) -> bool:
        return frame_matches_camera(frame)

    def _refusal(self, frame: ImageFrame, stamp: float) -> str | None:
        """Why the pending frame is skipped before its pose is looked up (a key of
        ``SKIP_REASONS``), or None."""
        cfg = self.config
        if (
            cfg.max_rate_hz is not None
            and self._last_stamp is not None
            # A nanosecond of slack: 0.3 - 0.1 is 0.19999999999999998 in floats.
            and stamp - self._last_stamp < 1.0 / cfg.max_rate_hz - 1e-9
        ):
            return "rate"
        if not self._frame_ok(frame):
            return "bad_frame"
        if self.ego_mask is not None and self.ego_mask.shape != frame.image.shape[:2]:
            return "ego_mask_size"
        return None

    def _use_camera(self, camera: CameraInfo) -> None:
        """Build (or rebuild, when size / K / distortion changed) the projector; the fused
        map itself lives in the odom frame and survives a camera change."""
        if not self._use_projector(camera):
            return
        if self._rolling is None:
            assert self._projector is not None
            self._rolling = RollingCostmap(self._projector, decay=self.config.decay)
        else:
            self._rolling.projector = self._projector

    def _use_projector(self, camera: CameraInfo) -> bool:
        """Build (or rebuild, when size / K / distortion changed) the projector and the
        flat-ground depth of ``camera``; whether it was (re)built."""
        if self._camera is not None and self._camera.key() == camera.key():
            return False
        cfg = self.config
        if self._camera is not None:
            self.stats.camera_changes += 1
            if self.log is not None:
                self.log(
                    "camera_change",
                    f"camera info changed to {camera.width}x{camera.height}, "
                    "rebuilding the projector",
                )
        self._projector = BevProjector(
            camera.K,
            self.T_base_camera,
            vehicle_grid(cfg.costmap),
            (camera.width, camera.height),
            camera.distortion,
            cfg.costmap,
            backend=self.backend,  # type: ignore[arg-type]
        )
        self._flat_depth = flat_ground_depth(
            camera, self.T_base_camera, cfg.ground_z, cfg.flat_ground_max_depth
        )
        self._camera = camera
        return True
