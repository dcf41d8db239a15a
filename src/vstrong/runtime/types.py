"""The runtime's data types: camera frames and poses in, costmaps out (no ROS types).

Stamps are seconds as float (ROS time ``sec + nanosec * 1e-9``). Poses follow REP 105:
``T_odom_base`` maps base_link coordinates into the ``odom`` frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from vstrong.costmap.config import CostmapConfig
from vstrong.utils.config import ConfigFieldError


@dataclass(frozen=True, eq=False)
class CameraInfo:
    """Intrinsics of one camera stream (sensor_msgs/CameraInfo without the ROS type).

    Attributes:
        width, height: image size in pixels.
        K: (3, 3) float64 intrinsics.
        distortion_model: ``"plumb_bob"`` / ``"rational_polynomial"`` (only the first
            five coefficients k1, k2, p1, p2, k3 are used) or ``"none"``.
        D: distortion coefficients, empty for none.
        frame_id: optical frame of the camera (the ImageFrame's header.frame_id).
    """

    width: int
    height: int
    K: NDArray[np.float64]
    distortion_model: str = "plumb_bob"
    D: tuple[float, ...] = ()
    frame_id: str = "camera"

    def __post_init__(self) -> None:
        K = np.array(self.K, dtype=np.float64)
        if K.shape != (3, 3) or not np.all(np.isfinite(K)):
            raise ValueError(f"CameraInfo.K must be a finite (3, 3) array, got {K.shape}")
        K.setflags(write=False)
        object.__setattr__(self, "K", K)
        object.__setattr__(self, "D", tuple(float(v) for v in self.D))
        object.__setattr__(self, "width", int(self.width))
        object.__setattr__(self, "height", int(self.height))
        if self.width <= 0 or self.height <= 0:
            raise ValueError(f"CameraInfo size must be positive, got {self.width}x{self.height}")

    @property
    def distortion(self) -> tuple[float, ...] | None:
        """(k1, k2, p1, p2[, k3]) for the geometry module, or None when there is none."""
        d = self.D[:5]
        if not d or not any(d):
            return None
        return d

    def key(self) -> tuple[object, ...]:
        """What the projector's cached rays depend on (size, K, distortion)."""
        return (self.width, self.height, self.K.tobytes(), self.distortion)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, CameraInfo):
            return NotImplemented
        return self.key() == other.key() and self.frame_id == other.frame_id

    def __hash__(self) -> int:
        return hash((self.key(), self.frame_id))


@dataclass(frozen=True)
class ImageFrame:
    """One camera image.

    Attributes:
        stamp: capture time, seconds.
        image: (H, W, 3) uint8 RGB.
        camera: its intrinsics (H, W must match ``camera.height, camera.width``).
        depth: optional (H, W) float32 z-depth in metres (NaN / <= 0 unknown); None
            means flat-ground depth computed from the extrinsics (see
            :func:`vstrong.runtime.flat_ground_depth`).
    """

    stamp: float
    image: NDArray[np.uint8]
    camera: CameraInfo
    depth: NDArray[np.float32] | None = None


def frame_matches_camera(frame: ImageFrame) -> bool:
    """Whether ``frame`` can be used with its own camera info: an (H, W, 3) uint8 image
    and, if any, an (H, W) depth, with (H, W) = (camera.height, camera.width).

    The runtime skips other frames (``skipped_bad_frame``) and the online learner does
    not store them, so a camera_info that disagrees with its images (or an empty image)
    is a counted refusal in both, never a crash.
    """
    cam = frame.camera
    img = np.asarray(frame.image)
    if img.dtype != np.uint8 or img.shape != (cam.height, cam.width, 3):
        return False
    return frame.depth is None or np.shape(frame.depth) == (cam.height, cam.width)


@dataclass(frozen=True)
class PoseSample:
    """One odometry / tf sample: ``T_odom_base`` (4, 4) float64 at ``stamp`` seconds."""

    stamp: float
    T_odom_base: NDArray[np.float64]


@dataclass(frozen=True)
class RuntimeConfig:
    """How the runtime fuses frames and when it refuses one.

    Attributes:
        odom_frame: frame id of the rolling costmap (REP 105 ``odom``).
        base_frame: the robot's body frame (``base_link``).
        costmap: extent, resolution, height band, range, aggregation of the fused map
            (the robot sits at its centre; ``forward_offset`` is ignored by fusion), the
            lethal level and what an uncertain cell becomes (``uncertainty_policy``,
            ``uncertainty_threshold``).
        decay: recency weighting of the rolling fusion, in (0, 1]; 1 = running mean.
        max_pose_gap_s: a frame is projected only when the two pose samples around its
            stamp are at most this far apart (and an exact-stamp sample always counts).
        max_rate_hz: process at most this many frames per second of *stamp* time
            (frames closer than 1 / rate to the last processed one are skipped and
            counted); None = every frame.
        pose_buffer: most pose samples kept (oldest dropped first).
        ground_z: height of the ground plane in the base frame, metres, for flat-ground
            depth (0: base_link on the ground, as vstrong's vehicle frame; a base_link
            at the axle height 0.3 m above the ground would be -0.3).
        flat_ground_max_depth: flat-ground depth beyond this (metres) is unknown (rays
            near the horizon hit the plane at huge, meaningless distances).
    """

    odom_frame: str = "odom"
    base_frame: str = "base_link"
    costmap: CostmapConfig = field(default_factory=CostmapConfig)
    decay: float = 1.0
    max_pose_gap_s: float = 0.25
    max_rate_hz: float | None = None
    pose_buffer: int = 2000
    ground_z: float = 0.0
    flat_ground_max_depth: float = 60.0

    def __post_init__(self) -> None:
        for name in ("odom_frame", "base_frame"):
            value = getattr(self, name)
            # An empty frame id gives messages no tf consumer (RViz, Nav2) can place.
            if not isinstance(value, str) or not value.strip("/ "):
                raise ConfigFieldError(name, f"must be a frame id, got {value!r}")
        if not 0 < self.decay <= 1:
            raise ConfigFieldError("decay", f"must be in (0, 1], got {self.decay}")
        if not (math.isfinite(self.max_pose_gap_s) and self.max_pose_gap_s > 0):
            raise ConfigFieldError(
                "max_pose_gap_s", f"must be a positive number, got {self.max_pose_gap_s}"
            )
        if self.max_rate_hz is not None and not (
            math.isfinite(self.max_rate_hz) and self.max_rate_hz > 0
        ):
            raise ConfigFieldError(
                "max_rate_hz", f"must be a positive number or None, got {self.max_rate_hz}"
            )
        if self.pose_buffer < 2:
            raise ConfigFieldError("pose_buffer", f"must be at least 2, got {self.pose_buffer}")
        if not math.isfinite(self.ground_z):
            raise ConfigFieldError("ground_z", f"must be a finite number, got {self.ground_z}")
        if not self.flat_ground_max_depth > 0:
            raise ConfigFieldError(
                "flat_ground_max_depth", f"must be positive, got {self.flat_ground_max_depth}"
            )


@dataclass
class RuntimeOutput:
    """One processed frame's result.

    Attributes:
        stamp: the image stamp, seconds.
        frame_id: the costmap frame (``RuntimeConfig.odom_frame``).
        resolution: metres per cell.
        width, height: cells along x (columns) and y (rows).
        origin_xy: (x, y) of the bottom-left (outer) corner of cell (0, 0) in
            ``frame_id`` (nav_msgs/OccupancyGrid ``info.origin.position``, yaw 0).
        cost: (height, width) float32 in [0, 1], NaN unknown; row 0 is the row at the
            origin (lowest y), rows grow with +y, columns with +x. The published cost:
            the fused cost after ``costmap.uncertainty_policy``
            (:func:`vstrong.costmap.levels.apply_uncertainty`, default ``"cost"``; with
            ``"ignore"``, or a model without uncertainty, the fused cost itself).
        occupancy: (height * width,) int8 OccupancyGrid data of ``cost``, 0..100, -1
            unknown, row-major from the origin cell.
        cost_image: (H, W) float32 per-pixel cost in [0, 1], NaN unknown (the model's,
            before any uncertainty policy).
        camera_frame_id: the image's frame id.
        T_odom_base: (4, 4) the interpolated robot pose at ``stamp``.
        latency_s: seconds per stage: ``"predict"``, ``"project"``, ``"fuse"``,
            ``"total"`` (``"total"`` is from :meth:`Runtime.step` entry to return).
        uncertainty: (height, width) float32 fused uncertainty in [0, 1] (1 =
            unfamiliar), NaN where no frame with an uncertainty saw the cell, on the grid
            of ``cost``; None when the frame's prediction has no uncertainty (a model
            without a feature memory: the baselines, older checkpoints).
        uncertainty_occupancy: (height * width,) int8 OccupancyGrid data of
            ``uncertainty``: ``round(100 u)`` in 0..100, -1 unknown, row-major from the
            origin cell as ``occupancy``; None with ``uncertainty``.
        uncertainty_image: (H, W) float32 per-pixel uncertainty in [0, 1], NaN unknown;
            None with ``uncertainty``.
    """

    stamp: float
    frame_id: str
    resolution: float
    width: int
    height: int
    origin_xy: tuple[float, float]
    cost: NDArray[np.float32]
    occupancy: NDArray[np.int8]
    cost_image: NDArray[np.float32]
    camera_frame_id: str
    T_odom_base: NDArray[np.float64]
    latency_s: dict[str, float]
    uncertainty: NDArray[np.float32] | None = None
    uncertainty_occupancy: NDArray[np.int8] | None = None
    uncertainty_image: NDArray[np.float32] | None = None


SKIP_REASONS = ("no_pose", "gap", "future", "out_of_order", "rate", "bad_frame", "ego_mask_size")
"""Why a frame was not projected (each counted in :class:`RuntimeStats`)."""


@dataclass
class RuntimeStats:
    """Counters of the runtime (all start at 0).

    Attributes:
        frames_in: frames passed to ``add_frame``.
        poses_in: poses passed to ``add_pose``.
        processed: frames predicted, projected and fused.
        replaced: pending frames dropped because a newer one arrived first (newest wins).
        skipped_no_pose: frame older than every buffered pose (or no pose at all when it
            was flushed).
        skipped_gap: the poses around the stamp are more than ``max_pose_gap_s`` apart.
        skipped_future: newer than the newest pose when a newer frame replaced it or
            :meth:`Runtime.flush` dropped it (while pending it waits for the pose).
        skipped_out_of_order: stamp not after the last processed frame (duplicates too).
        skipped_rate: dropped by ``max_rate_hz``.
        skipped_bad_frame: image / depth shape or dtype does not match its CameraInfo.
        skipped_ego_mask_size: the runtime's ego mask is not the image's size.
        nonfinite_pixels: predicted pixels whose cost was not finite (sent as unknown).
        unknown_frames: frames predicted while the predictor had no model yet (online
            learning from nothing, before its first learned model): their whole cost is
            unknown (NaN, OccupancyGrid -1), never a made-up value.
        poses_dropped: pose samples dropped (buffer full, non-finite, duplicate stamp).
        camera_changes: times the camera (size, K, distortion) changed and the projector
            was rebuilt (the first camera counts as 0).
    """

    frames_in: int = 0
    poses_in: int = 0
    processed: int = 0
    replaced: int = 0
    skipped_no_pose: int = 0
    skipped_gap: int = 0
    skipped_future: int = 0
    skipped_out_of_order: int = 0
    skipped_rate: int = 0
    skipped_bad_frame: int = 0
    skipped_ego_mask_size: int = 0
    nonfinite_pixels: int = 0
    unknown_frames: int = 0
    poses_dropped: int = 0
    camera_changes: int = 0

    @property
    def skipped(self) -> int:
        """All skipped frames (not counting ``replaced``)."""
        return sum(getattr(self, f"skipped_{r}") for r in SKIP_REASONS)

    def as_dict(self) -> dict[str, int]:
        """Every counter by name (for logs and summaries)."""
        return {k: int(v) for k, v in self.__dict__.items()}
