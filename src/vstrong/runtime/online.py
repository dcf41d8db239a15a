"""Online self-supervised learning in the live runtime: the robot labels its own drive.

The pieces, in the order a frame meets them (see ``docs/online.md``):

1. **Waiting for the horizon.** Every frame (image + depth) is kept in a bounded
   :class:`RingReservoir` (a ring of the newest frames plus a reservoir of older ones,
   with a byte cap) until the pose table holds the frame's whole footprint horizon (the
   label config's ``horizon`` after the frame: ``samples`` / ``seconds`` / ``metres``).
2. **Labels.** A ready frame is labelled with the offline code itself,
   :func:`vstrong.labels.compute_frame_labels`, run on a one-frame view of the stream
   (:class:`StreamLog`) whose pose table is the poses that have arrived; the frame's
   position in the stream is its label seed, so replaying a log gives the offline labels
   of every frame exactly.
3. **Features.** The frozen encoder runs once per labelled frame
   (:func:`vstrong.training.features.encode_images`, or the served predictor's compiled
   encoder when ``backend`` compiled one), stored as float16 as the offline feature cache
   stores them, in a second :class:`RingReservoir` of training samples.
   Every ``holdout_every``-th labelled frame is held back instead (never trained on).
4. **Steps.** The decoder is trained with the offline step
   (:func:`vstrong.training.trainer.decoder_step`, Adam, the offline contrastive loss) and z is
   updated by the same EMA with warm-up as offline training; from nothing, z is set from
   the first labelled batch.
5. **Swaps.** Every ``publish_every`` steps the trained decoder and z are copied into a
   new, immutable model and swapped into :class:`OnlinePredictor` by one reference
   assignment under a lock, so every prediction uses one consistent model. A candidate is
   published only when its loss on the held-back frames is not worse than the starting
   model's (by ``degrade_tolerance``); otherwise the starting model keeps serving.

**Compute.** In ``"thread"`` mode a background thread does 2-4 with one intra-op thread
at a lower OS priority (``worker_nice``), so inference keeps the cores it needs and the
learner gets what is left at the camera rate. Each labelled frame buys at most
``steps_per_frame`` steps. When the learner falls behind, ready frames beyond
``max_ready`` are dropped unlabelled (oldest first, ``label_dropped``) and fewer steps are
taken per second (``steps``, ``steps_per_s``); both are in :class:`OnlineStats`. In
``"sync"`` mode nothing runs in the background: :meth:`OnlineLearner.work` labels every
ready frame and takes every step it buys, so results do not depend on the machine's speed.

**Guards.** Learning stops for good (``stopped``, ``stop_reason``) at the first
non-finite loss, decoder weight or z, or the first error of a unit of work (the worker
thread never dies with a traceback); the model being served stays the last finite one,
and the stop is logged as one line. Frames whose image does not match their camera info
are not stored (``bad_frames``), as the runtime skips them. Before the first learned
model, a model without z is served as unknown (NaN cost), never as cost 0.5.
It pauses (``paused_reason``) while the last ``vanish_frames`` ready frames all failed to
give trajectory positives (the robot is stopped or reversing, so the footprint is behind
the camera) and resumes at the next labelled frame.
"""

from __future__ import annotations

import contextlib
import copy
import logging
import math
import os
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Generic, Literal, TypeVar, cast

import numpy as np
import torch
from numpy.typing import NDArray

from vstrong.geometry.camera import CameraIntrinsics
from vstrong.labels import (
    FrameLabels,
    LabelConfig,
    LabelError,
    SkipFrame,
    compute_frame_labels,
    create_proposer,
)
from vstrong.labels.config import FootprintConfig
from vstrong.labels.errors import HorizonError
from vstrong.labels.footprint import horizon_poses
from vstrong.labels.geometric import geometric_truth
from vstrong.logs import LogMeta, VehicleGeometry
from vstrong.losses import LossForm
from vstrong.models.backends import BACKENDS, CompiledEncoder
from vstrong.models.calibration import Calibration
from vstrong.models.decoder import sample_points
from vstrong.models.model import TraversabilityModel
from vstrong.models.preprocess import prepare_images, scale_uv
from vstrong.runtime.core import flat_ground_depth
from vstrong.runtime.types import CameraInfo, ImageFrame, PoseSample, frame_matches_camera
from vstrong.training.calibrate import (
    NOT_TRAVERSABLE_PIXEL,
    UNLABELLED_PIXEL,
    CalibrationConfig,
    calibration_targets,
    fit_pixels,
)
from vstrong.training.config import LossConfig, OptimConfig
from vstrong.training.data import Sample
from vstrong.training.features import encode_images
from vstrong.training.trainer import decoder_step
from vstrong.utils.config import ConfigFieldError

T = TypeVar("T")

ONLINE_LOSS_FORM: LossForm = "infonce"
"""The online learner's contrastive loss form, never ``"paper"`` (``LossConfig.form``): the
held-back guard compares losses by a relative tolerance, which needs a loss >= 0."""


# ---- configuration ---------------------------------------------------------------------------


@dataclass(frozen=True)
class OnlineConfig:
    """Knobs of the online learner (defaults: the offline paper settings where they exist).

    Attributes:
        labels: label settings (footprint horizon, proposer, sampling), as ``vstrong labels``.
        lr: Adam learning rate (offline: 1e-3).
        weight_decay: Adam weight decay.
        batch_size: labelled frames per decoder step (offline: 2).
        tau, mask_weight: the contrastive loss (offline: 0.05, 0.05).
        ema_warmup_steps: EMA warm-up of z, as offline training.
        reset_z: when starting from a trained model, set z afresh from the first labelled
            batch (as few-shot adaptation does); False continues the model's EMA.
        steps_per_frame: decoder steps each labelled (training) frame buys.
        label_stride: keep every n-th frame for labelling (1: all of them; at 10 Hz
            neighbouring frames are nearly the same picture, so 2 halves the labelling
            cost for little information).
        max_ready: ready frames waiting to be labelled; when the learner falls behind,
            older ones are dropped unlabelled.
        frame_ring, frame_reservoir, frame_memory_mb: frames waiting for their horizon.
        sample_ring, sample_reservoir, sample_memory_mb: labelled training samples
            (features + label points).
        holdout_every: every n-th labelled frame is held back for the degradation check
            (0: none; then candidates are always published).
        holdout_frames: held-back frames kept (newest).
        calibrate: refit the score -> cost calibration on the held-back frames at every
            publish (their footprints, masks and the ground / obstacles their depth shows,
            as offline training does); frames without measured depth give no negatives,
            and with too few of either kind the served model keeps its calibration.
        publish_every: steps between two swaps of the served model.
        memory_per_frame: for a model with a feature memory (its uncertainty), at most
            this many feature cells of each labelled training frame's positives (the
            ground the robot drove over, and the mask grown around it) join the memory,
            those farther than its familiar distance from every entry (0: the memory
            stays as trained). The published models' uncertainty then falls on terrain the
            robot has driven; obstacles it only saw stay unfamiliar.
        memory_entries: most entries added to the trained memory; beyond it the oldest
            added ones are replaced. The nearest-entry search grows with the memory: 512
            on the default 2048 is 25 % more search time (docs/online.md).
        degrade_tolerance: a candidate whose held-back loss exceeds the starting model's
            by more than this fraction is not published.
        vanish_frames: pause learning when this many ready frames in a row had no
            trajectory positives.
        mode: ``"thread"`` (background worker) or ``"sync"`` (caller runs :meth:`work`).
        worker_threads: torch intra-op threads of the worker.
        worker_nice: added OS niceness of the worker thread (Linux; 0 = none).
        seed: batch sampling and reservoir seed.
        device: torch device of the learner.
        backend: who runs the frozen encoder of the served predictor
            (``vstrong.models.backends``): ``auto`` (openvino for a V-STRONG model on
            the CPU when it is installed, else torch), ``torch`` or ``openvino``. Compiled
            once for the starting model and reused by every published one; the learner's
            own encoder pass (the features of each labelled frame) runs on it too.
    """

    labels: LabelConfig = field(default_factory=LabelConfig)
    lr: float = OptimConfig.lr
    weight_decay: float = OptimConfig.weight_decay
    batch_size: int = OptimConfig.batch_size
    tau: float = LossConfig.tau
    mask_weight: float = LossConfig.mask_weight
    ema_warmup_steps: int = 50
    reset_z: bool = True
    steps_per_frame: int = 2
    label_stride: int = 2
    max_ready: int = 4
    frame_ring: int = 96
    frame_reservoir: int = 32
    frame_memory_mb: float = 256.0
    sample_ring: int = 64
    sample_reservoir: int = 192
    sample_memory_mb: float = 256.0
    holdout_every: int = 5
    holdout_frames: int = 8
    calibrate: bool = True
    publish_every: int = 5
    memory_per_frame: int = 16
    memory_entries: int = 512
    degrade_tolerance: float = 0.02
    vanish_frames: int = 5
    mode: str = "thread"
    worker_threads: int = 1
    worker_nice: int = 10
    seed: int = 0
    device: str = "cpu"
    backend: Literal["auto", "torch", "openvino"] = "auto"

    def __post_init__(self) -> None:
        positive_ints = (
            "batch_size",
            "steps_per_frame",
            "label_stride",
            "max_ready",
            "frame_ring",
            "sample_ring",
            "holdout_frames",
            "publish_every",
            "vanish_frames",
            "worker_threads",
        )
        for name in positive_ints:
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ConfigFieldError(name, f"must be a positive integer, got {v!r}")
        for name in (
            "frame_reservoir",
            "sample_reservoir",
            "holdout_every",
            "ema_warmup_steps",
            "memory_per_frame",
            "memory_entries",
        ):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 0:
                raise ConfigFieldError(name, f"must be an integer >= 0, got {v!r}")
        if not (math.isfinite(self.lr) and self.lr > 0):
            raise ConfigFieldError("lr", f"must be a positive finite number, got {self.lr}")
        if not (math.isfinite(self.tau) and self.tau > 0):
            raise ConfigFieldError("tau", f"must be a positive finite number, got {self.tau}")
        if not 0 <= self.mask_weight <= 1:
            raise ConfigFieldError("mask_weight", f"must be in [0, 1], got {self.mask_weight}")
        for name in ("frame_memory_mb", "sample_memory_mb"):
            if not getattr(self, name) > 0:
                raise ConfigFieldError(name, f"must be positive, got {getattr(self, name)}")
        if self.mode not in ("thread", "sync"):
            raise ConfigFieldError("mode", f"must be 'thread' or 'sync', got {self.mode!r}")
        if self.backend not in BACKENDS:
            known = ", ".join(repr(b) for b in BACKENDS)
            raise ConfigFieldError("backend", f"must be one of {known}, got {self.backend!r}")


# ---- bounded storage -------------------------------------------------------------------------


class RingReservoir(Generic[T]):
    """The newest ``ring`` items plus a uniform reservoir of older ones, under a byte cap.

    An item pushed out of the full ring enters the reservoir by reservoir sampling
    (Vitter's algorithm R over everything that ever left the ring), so the reservoir is a
    uniform sample of the older stream. When the total size exceeds ``max_bytes``, random
    reservoir items go first, then the oldest ring items.

    Args:
        ring: newest items kept.
        reservoir: older items kept (0: none).
        max_bytes: cap on the sum of the items' sizes.
        size_of: bytes of one item.
        rng: for the reservoir.
    """

    def __init__(
        self,
        ring: int,
        reservoir: int,
        max_bytes: int,
        size_of: Callable[[T], int],
        rng: np.random.Generator,
    ) -> None:
        self.ring: deque[T] = deque()
        self.reservoir: list[T] = []
        self.ring_size, self.reservoir_size, self.max_bytes = ring, reservoir, int(max_bytes)
        self._size_of, self._rng = size_of, rng
        self._spilled = 0
        self.nbytes = 0
        self.dropped = 0
        """Items dropped (not sampled into the reservoir, replaced in it, or over the cap)."""

    def __len__(self) -> int:
        return len(self.ring) + len(self.reservoir)

    def __iter__(self) -> Iterator[T]:
        yield from self.reservoir
        yield from self.ring

    def push(self, item: T) -> None:
        self.ring.append(item)
        self.nbytes += self._size_of(item)
        if len(self.ring) > self.ring_size:
            self._spill(self.ring.popleft())
        while self.nbytes > self.max_bytes and len(self) > 1:
            if self.reservoir:
                self._drop(self.reservoir.pop(int(self._rng.integers(len(self.reservoir)))))
            else:
                self._drop(self.ring.popleft())

    def remove(self, items: list[T]) -> None:
        """Take ``items`` out (by identity), without counting them as dropped."""
        ids = {id(x) for x in items}
        for x in items:
            self.nbytes -= self._size_of(x)
        self.ring = deque(x for x in self.ring if id(x) not in ids)
        self.reservoir = [x for x in self.reservoir if id(x) not in ids]

    def newest(self) -> T | None:
        return self.ring[-1] if self.ring else None

    def _spill(self, item: T) -> None:
        self._spilled += 1
        if len(self.reservoir) < self.reservoir_size:
            self.reservoir.append(item)
            return
        j = int(self._rng.integers(self._spilled))
        if j < self.reservoir_size:
            self._drop(self.reservoir[j])
            self.reservoir[j] = item
        else:
            self._drop(item)

    def _drop(self, item: T) -> None:
        self.nbytes -= self._size_of(item)
        self.dropped += 1


# ---- the stream as a log, for the offline label code ----------------------------------------


@dataclass
class _Record:
    timestamp: float


@dataclass
class StoredFrame:
    """A frame waiting for its horizon: its position in the stream (the label seed)."""

    seq: int
    stamp: float
    image: NDArray[np.uint8]
    """(H, W, 3) uint8 RGB."""
    depth: NDArray[np.float32]
    """(H, W) float32 metres, NaN unknown (flat-ground depth when the frame had none)."""
    camera: CameraInfo
    measured_depth: bool = True
    """False when ``depth`` is the made-up flat ground (it cannot show an obstacle)."""
    camera_name: str | None = None
    """Its rig camera (``OnlineLearner(cameras=)``), whose extrinsics and ego mask label
    it; None: the learner's own camera."""

    @property
    def nbytes(self) -> int:
        return int(self.image.nbytes + self.depth.nbytes)


def camera_intrinsics(camera: CameraInfo) -> CameraIntrinsics:
    """The geometry module's pinhole camera of a runtime :class:`CameraInfo`."""
    K = camera.K
    return CameraIntrinsics(
        camera.width,
        camera.height,
        float(K[0, 0]),
        float(K[1, 1]),
        float(K[0, 2]),
        float(K[1, 2]),
        tuple(camera.distortion or ()),
    )


class StreamLog:
    """One stream frame seen as a log by :func:`vstrong.labels.compute_frame_labels`: the
    same attributes and loaders a :class:`vstrong.logs.Log` offers, for frame position
    ``frame.seq`` only, with the pose table the stream has delivered.

    Args:
        frame: the frame.
        pose_times: (N,) increasing stamps; poses: (N, 4, 4) T_odom_base.
        T_base_camera: (4, 4) camera pose in the base frame.
        vehicle: the vehicle (track width for the footprint).
        ego_mask: (H, W) bool own-vehicle pixels, or None for none.
    """

    def __init__(
        self,
        frame: StoredFrame,
        pose_times: NDArray[np.float64],
        poses: NDArray[np.float64],
        T_base_camera: NDArray[np.float64],
        vehicle: VehicleGeometry,
        ego_mask: NDArray[np.bool_] | None,
    ) -> None:
        self._frame = frame
        cam = frame.camera
        self.meta = LogMeta(
            camera=camera_intrinsics(cam), T_vehicle_camera=T_base_camera, vehicle=vehicle
        )
        self.records = {frame.seq: _Record(frame.stamp)}
        self.pose_times = pose_times
        self.poses = poses
        self.ego_mask = np.zeros((cam.height, cam.width), bool) if ego_mask is None else ego_mask

    def load_image(self, i: int) -> NDArray[np.uint8]:
        return self._frame.image

    def load_depth(self, i: int) -> NDArray[np.float32]:
        return self._frame.depth


# ---- the served model ------------------------------------------------------------------------


class OnlinePredictor:
    """What the runtime calls to predict: one :class:`vstrong.inference.Predictor` per
    published model, swapped by one reference assignment.

    A published model is never modified afterwards (the learner trains its own copy), so
    the predictor a call picks up predicts the whole frame with one decoder and one z.

    A model whose z was never set (learning from nothing, before the first learned model
    is swapped in) knows nothing: every pixel would score alike (cost 0.5, a made-up
    "medium" cell). Its predictions are :class:`UnknownPrediction` instead, NaN
    everywhere and marked ``no_model``, so the runtime publishes unknown (-1) cells; their
    uncertainty is all NaN too when the served model has a feature memory (so the
    uncertainty grid is there, unknown, from the first frame on, as it will be once a
    model predicts), None when it has none (as that model's own predictions).

    The frozen encoder is compiled once, for the starting model (``backend``), and every
    swapped-in model reuses that compiled encoder (``Predictor(compiled=...)``): the
    published models share the starting model's encoder, so a publish never converts or
    compiles again.

    Args:
        model: the model served until the first swap.
        device: torch device.
        autocast: bf16 autocast (as ``Predictor``).
        backend: who runs the frozen encoder: ``auto``, ``torch`` or ``openvino`` (as
            ``Predictor``; ``self.backend`` says which one runs).
        cache_dir: compiled-encoder cache root (default ``$XDG_CACHE_HOME/vstrong/compiled``).
    """

    def __init__(
        self,
        model: TraversabilityModel,
        device: str = "cpu",
        autocast: bool = False,
        backend: str = "auto",
        cache_dir: str | os.PathLike[str] | None = None,
    ) -> None:
        from vstrong.inference import Predictor

        first = Predictor(
            model, device=device, autocast=autocast, backend=backend, cache_dir=cache_dir
        )
        self.backend: str = first.backend
        """The backend that runs the encoder (``auto`` resolved)."""
        compiled = first.encoder_backend
        self.encoder_backend: CompiledEncoder | None = (
            None if compiled is None else _serialised(compiled)
        )
        """The compiled encoder every served model runs (its ``compile_seconds`` and
        ``from_cache`` say what the first use cost), safe to call from the learner's
        thread; None for torch."""
        self._make = lambda m: Predictor(
            m, device=device, autocast=autocast, backend=self.backend, compiled=self.encoder_backend
        )
        self._lock = threading.Lock()
        self._current = first if compiled is None else self._make(model)
        self.version = 0
        """How many swaps so far (0: the starting model)."""

    @property
    def model(self) -> TraversabilityModel:
        """The model being served."""
        return cast(TraversabilityModel, self._current.model)

    @property
    def input_size(self) -> tuple[int, int]:
        return self.model.input_size

    def swap(self, model: TraversabilityModel) -> None:
        """Serve ``model`` from the next prediction on (it must not be modified later)."""
        p = self._make(model)
        with self._lock:
            self._current = p
            self.version += 1

    def current(self) -> tuple[Any, int]:
        """The predictor a call would use now and its version."""
        with self._lock:
            return self._current, self.version

    def __call__(self, images: Any) -> Any:
        predictor, _ = self.current()
        if not bool(getattr(predictor.model, "z_initialised", True)):
            single = isinstance(images, np.ndarray) and images.ndim == 3
            batch = [images] if single else list(images)
            has_u = getattr(predictor, "memory", None) is not None
            out = [UnknownPrediction.of(np.shape(img)[:2], has_u) for img in batch]
            return out[0] if single else out
        return predictor(images)


def _serialised(encoder: CompiledEncoder) -> CompiledEncoder:
    """``encoder`` behind a lock. An OpenVINO encoder runs one infer request whose input
    and output buffers every call reuses, and the runtime's thread (inference) and the
    learner's worker (the features of a labelled frame) both call it: two calls at once
    would read each other's outputs."""
    lock = threading.Lock()

    def run(x: torch.Tensor) -> list[torch.Tensor]:
        with lock:
            return encoder(x)

    return CompiledEncoder(
        encoder.backend,
        run,
        encoder.levels,
        encoder.input_size,
        encoder.compile_seconds,
        encoder.from_cache,
        encoder.path,
    )


@dataclass
class UnknownPrediction:
    """The prediction of a model that has no traversability vector z yet: score and cost
    (H, W) float32 NaN (unknown), ``no_model`` True (the runtime counts such frames in
    ``unknown_frames``, not as non-finite pixels); ``uncertainty`` (H, W) float32 NaN for
    a model with a feature memory, None for one without (as
    :class:`vstrong.inference.Prediction`)."""

    score: NDArray[np.float32]
    cost: NDArray[np.float32]
    no_model: bool = True
    uncertainty: NDArray[np.float32] | None = None

    @classmethod
    def of(cls, size: tuple[int, ...], uncertainty: bool = False) -> UnknownPrediction:
        """All-unknown outputs of an image of ``size`` (H, W), with an all-unknown
        uncertainty when ``uncertainty``."""
        nan = np.full(tuple(int(v) for v in size), np.nan, np.float32)
        return cls(score=nan, cost=nan.copy(), uncertainty=nan.copy() if uncertainty else None)


def frozen_copy(
    model: TraversabilityModel, decoder: torch.nn.Module | None = None
) -> TraversabilityModel:
    """A new model sharing ``model``'s frozen encoder, with copies of ``decoder`` (default:
    the model's own) and of z; eval mode, no gradients."""
    snap = _copy_sharing_encoder(model)
    if decoder is not None:
        snap.decoder.load_state_dict(decoder.state_dict())
    for p in snap.decoder.parameters():
        p.requires_grad_(False)
        p.grad = None
    return snap.eval()


def _copy_sharing_encoder(model: TraversabilityModel) -> TraversabilityModel:
    """A deep copy of everything but the (frozen, shared) encoder; draws no random numbers
    (building a new decoder would consume the global torch generator)."""
    return copy.deepcopy(model, memo={id(model.encoder): model.encoder})


# ---- stats -----------------------------------------------------------------------------------


@dataclass
class OnlineStats:
    """Counters of the learner (see the module doc for the policies behind them).

    Attributes:
        frames_in: frames offered; kept: frames stored to wait for their horizon.
        bad_frames: frames not stored because their image (or depth) does not match their
            camera info, or is empty (the runtime skips them too, as ``bad_frame``).
        frames_evicted: stored frames dropped before their horizon (ring / reservoir / cap).
        label_dropped: ready frames dropped unlabelled because the learner was behind.
        labelled: frames labelled with positives; training / holdout: where they went.
        label_skipped: ready frames without labels, by reason (``few_positives`` ...).
        steps: decoder steps; steps_owed: steps bought but not yet taken.
        publishes: swaps of the served model; refused: candidates not published because
            their held-back loss was worse than the starting model's.
        calibrations: publishes whose calibration was refitted on the held-back frames;
            calibration: the served model's calibration (``source`` and fit facts).
        holdout_loss_start / holdout_loss_current: the last check's losses (NaN: none).
        stopped / stop_reason: learning stopped for good (non-finite values, or the
            learner failed); the model served then is the last one it published.
        paused_reason: why learning is paused now ("" when it is not).
        pauses: times learning paused.
        label_s / encode_s / step_s / memory_s: seconds spent in each, summed.
        memory_added: feature cells added to the uncertainty's memory
            (``OnlineConfig.memory_per_frame``).
        poses_dropped: poses not appended (not newer than the last one, or non-finite).
    """

    frames_in: int = 0
    kept: int = 0
    bad_frames: int = 0
    frames_evicted: int = 0
    label_dropped: int = 0
    labelled: int = 0
    training: int = 0
    holdout: int = 0
    label_skipped: dict[str, int] = field(default_factory=dict)
    steps: int = 0
    steps_owed: int = 0
    publishes: int = 0
    refused: int = 0
    calibrations: int = 0
    calibration: dict[str, Any] = field(default_factory=dict)
    holdout_loss_start: float = float("nan")
    holdout_loss_current: float = float("nan")
    last_loss: float = float("nan")
    stopped: bool = False
    stop_reason: str = ""
    paused_reason: str = ""
    pauses: int = 0
    label_s: float = 0.0
    encode_s: float = 0.0
    step_s: float = 0.0
    poses_dropped: int = 0
    memory_added: int = 0
    memory_s: float = 0.0

    def as_dict(self) -> dict[str, Any]:
        d = dict(self.__dict__)
        d["label_skipped"] = dict(self.label_skipped)
        d["calibration"] = dict(self.calibration)
        for k in ("holdout_loss_start", "holdout_loss_current", "last_loss"):
            d[k] = None if not math.isfinite(d[k]) else round(d[k], 6)
        for k in ("label_s", "encode_s", "step_s", "memory_s"):
            d[k] = round(d[k], 3)
        return d

    def lines(self) -> list[str]:
        """A human summary."""
        skipped = ", ".join(f"{n} {k}" for k, n in sorted(self.label_skipped.items()))
        per = lambda s, n: f"{1000 * s / n:.0f} ms" if n else "n/a"  # noqa: E731
        out = [
            f"learning: {self.frames_in} frames in, {self.labelled} labelled "
            f"({self.training} training, {self.holdout} held back), "
            f"{self.label_dropped} dropped while behind, {self.frames_evicted} evicted"
            + (f", {self.bad_frames} not matching their camera info" if self.bad_frames else "")
            + (f"; no labels: {skipped}" if skipped else ""),
            f"learning: {self.steps} steps ({self.steps_owed} owed), {self.publishes} swaps, "
            f"{self.refused} refused; per frame label {per(self.label_s, self.labelled)}, "
            f"encode {per(self.encode_s, self.labelled)}, per step {per(self.step_s, self.steps)}",
            f"learning: held-back loss start {self.holdout_loss_start:.4f}, "
            f"served {self.holdout_loss_current:.4f}; {self.calibrations} calibration fits "
            f"(served: {self.calibration.get('source', 'as loaded')})",
        ]
        if self.memory_added:
            out.append(
                f"learning: {self.memory_added} driven-over feature cells added to the "
                f"uncertainty memory ({per(self.memory_s, self.training)} per frame)"
            )
        if self.stopped:
            out.append(f"learning stopped: {self.stop_reason}")
        elif self.paused_reason:
            out.append(f"learning paused: {self.paused_reason}")
        return out


# ---- the learner -----------------------------------------------------------------------------


@dataclass
class _Labelled:
    seq: int
    stamp: float
    features: list[torch.Tensor]
    """One (C_i, h_i, w_i) float16 tensor per encoder scale the decoder reads."""
    sample: Sample
    start_loss: float = float("nan")
    """The starting model's loss on it (held-back frames only)."""
    targets: NDArray[np.uint8] | None = None
    """(h, w) calibration targets at the model input size (held-back frames with measured
    depth only; ``vstrong.training.calibrate.calibration_targets``)."""

    @property
    def nbytes(self) -> int:
        s = self.sample
        pts = sum(t.numel() * 4 for t in (s.traj_pos, s.traj_neg, s.mask_pos, s.mask_neg))
        targets = 0 if self.targets is None else self.targets.nbytes
        return int(sum(f.numel() * f.element_size() for f in self.features) + pts + targets)


def horizon_complete(
    times: NDArray[np.float64],
    poses: NDArray[np.float64],
    stamps: NDArray[np.float64],
    labels: LabelConfig,
) -> NDArray[np.bool_]:
    """Which frame ``stamps`` (F,) have their whole footprint horizon in the delivered pose
    table ``times`` (N,) / ``poses`` (N, 4, 4): ``horizon`` samples after the stamp
    (``samples``), a sample ``horizon`` seconds after it (``seconds``) or ``horizon``
    metres of path after it (``metres``)."""
    fc = labels.footprint
    after = np.searchsorted(times, stamps, side="right")
    if fc.horizon_unit == "samples":
        return (len(times) - after) >= int(fc.horizon)
    if not len(times):
        return np.zeros(len(stamps), dtype=bool)
    if fc.horizon_unit == "seconds":
        return times[-1] >= stamps + fc.horizon
    steps = np.linalg.norm(np.diff(poses[:, :2, 3], axis=0), axis=1)
    dist = np.concatenate([[0.0], np.cumsum(steps)])  # path length at each sample
    # From the first sample after the stamp: a little less than the path from the stamp
    # itself, so a frame is never declared ready before its horizon has been driven.
    start = dist[np.minimum(after, len(dist) - 1)]
    return (dist[-1] - start) >= fc.horizon


def positive_mean(losses: list[Any], dim: int) -> torch.Tensor:
    """(D,) mean trajectory-positive feature of a step's frames (the EMA input, as the
    offline step computes it)."""
    feats = [fl.traj_features for fl in losses if fl.traj_features.shape[0]]
    if not feats:
        return torch.zeros(dim)
    return torch.cat(feats).mean(0)


class OnlineLearner:
    """Learns the served model from the drive (see the module doc).

    Args:
        model: the starting model (a trained checkpoint, or a fresh one: then z is set from
            the first labelled batch). It is kept unchanged as the reference the
            degradation check compares with.
        T_base_camera: (4, 4) camera pose in the base frame.
        config: the learner's knobs.
        vehicle: vehicle geometry (the footprint's track width).
        ego_mask: (H, W) own-vehicle pixels (excluded from labels), or None.
        predictor: the served predictor to swap into (default: a new one around ``model``
            on ``config.backend``); its compiled encoder, if any, also gives the features
            of the labelled frames.
        log: optional ``log(reason, message)`` (a :class:`RateLimitedLog`).
        cameras: several cameras learnt from at once: camera name -> its
            ``(T_base_camera, ego_mask or None)``. A frame offered with ``camera=NAME``
            is labelled with that camera's geometry (its footprint projected through its
            own extrinsics, its own ego mask left out); frames of every camera train the
            one decoder. Frames without a camera use ``T_base_camera`` / ``ego_mask``.
    """

    def __init__(
        self,
        model: TraversabilityModel,
        T_base_camera: NDArray[np.float64],
        config: OnlineConfig | None = None,
        vehicle: VehicleGeometry | None = None,
        ego_mask: NDArray[np.bool_] | None = None,
        predictor: OnlinePredictor | None = None,
        log: Callable[[str, str], object] | None = None,
        cameras: dict[str, tuple[NDArray[np.float64], NDArray[np.bool_] | None]] | None = None,
    ) -> None:
        self.config = cfg = config or OnlineConfig()
        self.T_base_camera = np.asarray(T_base_camera, dtype=np.float64)
        self.vehicle = vehicle or VehicleGeometry()
        self.ego_mask = ego_mask
        self.cameras = {
            name: (np.asarray(T, dtype=np.float64), mask)
            for name, (T, mask) in (cameras or {}).items()
        }
        self.log = log
        self.stats = OnlineStats()
        self.start_model = frozen_copy(model)
        self.has_start = bool(model.z_initialised)
        self.predictor = predictor or OnlinePredictor(
            self.start_model, device=cfg.device, backend=cfg.backend
        )
        # The trained copy: only the worker touches it (and :meth:`snapshot` under the lock).
        # The encoder is shared by every copy and must never leave eval mode: the worker
        # and inference run it concurrently, and BatchNorm in train mode would update it.
        model.encoder.eval()
        self.model = _copy_sharing_encoder(model).to(cfg.device)
        for p in self.model.decoder.parameters():
            p.requires_grad_(True)
        if self.has_start and cfg.reset_z:
            self.model.z_initialised.fill_(False)
        self.model.decoder.train()
        self.optimizer = torch.optim.Adam(
            [p for p in self.model.decoder.parameters() if p.requires_grad],
            lr=cfg.lr,
            weight_decay=cfg.weight_decay,
        )
        self.served = self.start_model
        """The model the predictor serves (the starting one until the first swap)."""
        self._rng = np.random.default_rng(cfg.seed)
        self._torch_rng = torch.Generator().manual_seed(cfg.seed)
        mb = 1 << 20
        self.frames: RingReservoir[StoredFrame] = RingReservoir(
            cfg.frame_ring,
            cfg.frame_reservoir,
            int(cfg.frame_memory_mb * mb),
            lambda f: f.nbytes,
            self._rng,
        )
        self.samples: RingReservoir[_Labelled] = RingReservoir(
            cfg.sample_ring,
            cfg.sample_reservoir,
            int(cfg.sample_memory_mb * mb),
            lambda s: s.nbytes,
            self._rng,
        )
        self.holdout: deque[_Labelled] = deque(maxlen=cfg.holdout_frames)
        self._ready: deque[StoredFrame] = deque()
        self._times: list[float] = []
        self._poses: list[NDArray[np.float64]] = []
        self._seq = 0
        self._fresh: deque[_Labelled] = deque()
        self._no_positives = 0
        self._lock = threading.Lock()
        self._wake = threading.Condition(self._lock)
        self._quit = False
        self._thread: threading.Thread | None = None
        self._proposer = create_proposer(cfg.labels.proposer)
        self._flat: dict[tuple[object, ...], NDArray[np.float32]] = {}
        # Convert the shared encoder's memory format once, before any thread predicts: the
        # first encode_images call would otherwise do it while inference runs.
        if torch.device(cfg.device).type == "cpu":
            model.encoder.to(memory_format=torch.channels_last)

    # ---- input (the runtime's thread) -------------------------------------------------------

    def add_pose(self, pose: PoseSample) -> None:
        """Append one odometry sample (stamps must increase; others are counted, dropped)."""
        T = np.asarray(pose.T_odom_base, dtype=np.float64)
        stamp = float(pose.stamp)
        with self._lock:
            if (
                T.shape != (4, 4)
                or not (math.isfinite(stamp) and np.isfinite(T).all())
                or (self._times and stamp <= self._times[-1])
            ):
                self.stats.poses_dropped += 1
                return
            self._times.append(stamp)
            self._poses.append(T.copy())
            self._collect_ready()
            self._wake.notify_all()

    def geometry(self, camera: str | None) -> tuple[NDArray[np.float64], NDArray[np.bool_] | None]:
        """``(T_base_camera, ego_mask)`` of rig camera ``camera`` (None: the learner's own)."""
        if camera is None:
            return self.T_base_camera, self.ego_mask
        return self.cameras[camera]

    def add_frame(self, frame: ImageFrame, camera: str | None = None) -> None:
        """Offer one camera frame (stored every ``label_stride``-th one); ``camera``: its
        rig camera (``cameras``), whose geometry labels it."""
        with self._lock:
            seq = self._seq
            self._seq += 1
            self.stats.frames_in += 1
            if not frame_matches_camera(frame) or (
                camera is not None and camera not in self.cameras
            ):
                # The runtime skips it too; labelling it would fail on the shapes.
                self.stats.bad_frames += 1
                return
            if seq % self.config.label_stride or self.stats.stopped:
                return
            depth = frame.depth
            measured = depth is not None
            if depth is None:
                depth = self._flat_depth(frame.camera, camera)
            self.frames.push(
                StoredFrame(
                    seq,
                    float(frame.stamp),
                    np.asarray(frame.image),
                    depth,
                    frame.camera,
                    measured,
                    camera,
                )
            )
            self.stats.kept += 1
            self.stats.frames_evicted = self.frames.dropped
            self._collect_ready()
            self._wake.notify_all()

    def _flat_depth(self, camera: CameraInfo, name: str | None = None) -> NDArray[np.float32]:
        key = (camera.key(), name)
        if key not in self._flat:
            if len(self._flat) > 4 * (len(self.cameras) + 1):
                self._flat = {}  # camera infos that keep changing: do not grow without end
            self._flat[key] = flat_ground_depth(camera, self.geometry(name)[0])
        return self._flat[key]

    def _collect_ready(self) -> None:
        """Move frames whose horizon has arrived to the ready queue (lock held)."""
        if not self._times or not len(self.frames):
            return
        waiting = list(self.frames)
        unit = self.config.labels.footprint.horizon_unit
        poses = np.stack(self._poses) if unit == "metres" else np.zeros((0, 4, 4))
        ok = horizon_complete(
            np.asarray(self._times),
            poses,
            np.array([f.stamp for f in waiting]),
            self.config.labels,
        )
        ready = [f for f, r in zip(waiting, ok, strict=True) if r]
        if not ready:
            return
        self.frames.remove(ready)
        for f in sorted(ready, key=lambda f: f.seq):
            self._ready.append(f)
        while len(self._ready) > self.config.max_ready and self.config.mode == "thread":
            self._ready.popleft()
            self.stats.label_dropped += 1
        self._trim_poses()

    def _trim_poses(self) -> None:
        """Forget poses no waiting frame can need (one sample before the oldest is kept)."""
        oldest = min((f.stamp for f in (*self.frames, *self._ready)), default=self._times[-1])
        cut = max(int(np.searchsorted(self._times, oldest, side="left")) - 2, 0)
        if cut > 256:
            del self._times[:cut], self._poses[:cut]

    # ---- work (the worker thread, or the caller in sync mode) -------------------------------

    def work(self) -> int:
        """Sync mode: label every ready frame and take every step owed; returns the steps."""
        done = 0
        while self._guarded_work_once():
            done += 1
        return done

    def _guarded_work_once(self) -> bool:
        """:meth:`_work_once`; an unexpected error stops learning for good (``stopped``,
        ``stop_reason`` naming it, one logged line) instead of killing the worker thread
        with a traceback while the runtime goes on serving the last published model."""
        try:
            return self._work_once()
        except Exception as e:  # any failure of the learner ends learning, never the run
            detail = " ".join(str(e).split()) or "no message"
            self._stop(
                f"the learner failed ({type(e).__name__}: {detail}); the served model is "
                "the last one it published"
            )
            return False

    def _stop(self, reason: str) -> None:
        """Stop learning for good with ``reason`` and say so once."""
        with self._lock:
            if self.stats.stopped:
                return
            self.stats.stopped = True
            self.stats.stop_reason = reason
        self._say("stopped", f"learning stopped: {reason}")

    def _work_once(self) -> bool:
        """One unit of work (label one frame, or take one step); False when there is none."""
        with self._lock:
            if self.stats.stopped:
                return False
            owed = 0 if self.stats.paused_reason else self.stats.steps_owed
            can_step = owed > 0 and len(self.samples) > 0
            # A frame's worth of owed steps goes first: labelling every ready frame when
            # behind would buy steps that are never taken. Ready frames that pile up
            # meanwhile are dropped by the bounded queue (label_dropped).
            frame = None
            if not (can_step and owed >= self.config.steps_per_frame) and self._ready:
                frame = self._ready.popleft()
        if frame is not None:
            self._label(frame)
            return True
        if can_step:
            self._step()
            return True
        return False

    def _label(self, frame: StoredFrame) -> None:
        cfg = self.config
        with self._lock:
            times = np.array(self._times)
            poses = np.stack(self._poses)
        T_bc, ego = self.geometry(frame.camera_name)
        view = StreamLog(frame, times, poses, T_bc, self.vehicle, ego)
        t0 = time.perf_counter()
        try:
            fl = compute_frame_labels(cast(Any, view), frame.seq, cfg.labels, self._proposer)
        except (SkipFrame, LabelError) as e:
            reason = getattr(e, "reason", type(e).__name__)
            self.stats.label_s += time.perf_counter() - t0
            with self._lock:
                self.stats.label_skipped[reason] = self.stats.label_skipped.get(reason, 0) + 1
                if reason not in ("few_positives", "short_horizon"):
                    return  # a pose gap or bad depth says nothing about the driving
                self._no_positives += 1
                if self._no_positives >= cfg.vanish_frames and not self.stats.paused_reason:
                    self.stats.paused_reason = (
                        f"the last {self._no_positives} frames gave no trajectory positives "
                        f"({reason}): the robot is stopped or reversing"
                    )
                    self.stats.pauses += 1
                    self._say("paused", f"learning paused: {self.stats.paused_reason}")
            return
        self.stats.label_s += time.perf_counter() - t0
        t1 = time.perf_counter()
        item = self._encode(frame, fl)
        self.stats.encode_s += time.perf_counter() - t1
        with self._lock:
            self._no_positives = 0
            if self.stats.paused_reason:
                self._say("resumed", "learning resumed: labelled positives are back")
                self.stats.paused_reason = ""
            self.stats.labelled += 1
            held = cfg.holdout_every > 0 and self.stats.labelled % cfg.holdout_every == 0
            if held:
                self.stats.holdout += 1
            else:
                self.stats.training += 1
                self.stats.steps_owed += cfg.steps_per_frame
        if held:
            if self.has_start:
                item.start_loss = self._loss(self.start_model.decoder, [item])
            if cfg.calibrate and frame.measured_depth:
                item.targets = self._calibration_targets(frame, fl, times, poses)
            self.holdout.append(item)
        else:
            self.samples.push(item)
            self._fresh.append(item)
            self._remember(item)

    def _remember(self, item: _Labelled) -> None:
        """Add the unfamiliar cells under the frame's positives to the trained copy's
        feature memory (published with the next swap)."""
        cfg, memory = self.config, self.model.memory
        if memory is None or cfg.memory_per_frame < 1 or cfg.memory_entries < 1:
            return
        t0 = time.perf_counter()
        levels = [f[None].float() for f in item.features[: memory.levels]]
        with torch.no_grad():
            y = memory.project(levels)[0]  # (dim, h0, w0)
            dim, h0, w0 = y.shape
            w, h = self.model.input_size
            uv = torch.cat([item.sample.traj_pos, item.sample.mask_pos]).reshape(-1, 2)
            col = (uv[:, 0] * (w0 / w)).long().clamp(0, w0 - 1)
            row = (uv[:, 1] * (h0 / h)).long().clamp(0, h0 - 1)
            cells = torch.unique(row * w0 + col)
            picks = memory.new_entries(y.reshape(dim, -1).T[cells], cfg.memory_per_frame)
            added = memory.append(picks, cfg.memory_entries)
        with self._lock:
            self.stats.memory_added += added
            self.stats.memory_s += time.perf_counter() - t0

    def _calibration_targets(
        self,
        frame: StoredFrame,
        fl: FrameLabels,
        times: NDArray[np.float64],
        poses: NDArray[np.float64],
    ) -> NDArray[np.uint8] | None:
        """What a held-back frame says of its pixels (traversable, not, unknown), at the
        model input size; None when its pose is not in the stream's table."""
        import cv2

        geometry = CalibrationConfig().geometry
        horizon = FootprintConfig(horizon=geometry.horizon_m, horizon_unit="metres")
        try:
            _, T = horizon_poses(times, poses, frame.stamp, horizon)
        except HorizonError:
            return None
        T_bc, ego = self.geometry(frame.camera_name)
        truth = geometric_truth(
            frame.depth,
            camera_intrinsics(frame.camera),
            T_bc,
            T,
            geometry,
            vehicle=self.vehicle,
            ignore=ego,
        )
        vouched = np.asarray(fl.traj_mask, dtype=bool)
        if fl.mask is not None:
            vouched = vouched | np.asarray(fl.mask, dtype=bool)
        allowed = None if ego is None else ~np.asarray(ego, dtype=bool)
        targets = calibration_targets(truth.label, vouched, allowed)
        w, h = self.model.input_size
        return cv2.resize(targets, (w, h), interpolation=cv2.INTER_NEAREST)

    @torch.no_grad()
    def _fit_calibration(self, held: list[_Labelled]) -> Calibration | None:
        """The calibration of the model being trained, fitted on the held-back frames'
        targets; None when they hold too few pixels of either kind."""
        cfg = CalibrationConfig()
        scores, labels = [], []
        # Its own generator (the shared one also drives the reservoirs, on the input
        # thread), seeded by the learner's seed and the publish count: a sync replay refits
        # the same calibrations.
        rng = np.random.default_rng((self.config.seed, self.stats.publishes))
        for it in held:
            if it.targets is None:
                continue
            s, y = self._held_pixels(it, cfg.pixels_per_frame, rng)
            scores.append(s)
            labels.append(y)
        info = {"frames": len(scores), "held_out": True, "online_step": self.stats.steps}
        cal = fit_pixels(scores, labels, cfg, info)
        return None if cal.is_legacy else cal

    @torch.no_grad()
    def _held_pixels(
        self, item: _Labelled, n: int, rng: np.random.Generator
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """A uniform sample of at most ``n`` of a held-back frame's labelled pixels:
        ``(score, not_traversable)``, each (M,), M <= n.

        The pixels ``vstrong.training.calibrate.frame_pixels`` draws with ``rng``, scored
        as the Predictor scores them (bilinear upsampling of the decoder output to the
        model input, normalised, dot z), but read at the sampled pixels only
        (``sample_points``, the training path): upsampling all D channels to every input
        pixel cost about 4x the held-back loss at every publish.
        """
        targets = cast(NDArray[np.uint8], item.targets)  # (h, w) at the model input size
        h, w = targets.shape
        idx = np.flatnonzero(targets != UNLABELLED_PIXEL)
        if len(idx) > n:
            idx = np.sort(rng.choice(idx, size=n, replace=False))
        if not len(idx):
            return np.zeros(0), np.zeros(0)
        model, device = self.model, self.config.device
        uv = torch.from_numpy(np.stack([idx % w, idx // w], axis=1).astype(np.float32))
        feats = [f[None].float().to(device) for f in item.features]
        unit = sample_points(model.decoder(feats), uv[None].to(device), (w, h))[0]  # (M, D)
        s = (unit @ model.z.to(unit.dtype)).clamp(-1.0, 1.0).cpu().numpy().astype(np.float64)
        y = (targets.ravel()[idx] == NOT_TRAVERSABLE_PIXEL).astype(np.float64)
        # A non-finite score means non-finite weights, which stop learning before any
        # publish; dropped all the same rather than fitted on.
        finite = np.isfinite(s)
        return s[finite], y[finite]

    def labels_for(self, frame: StoredFrame) -> FrameLabels:
        """The labels the learner makes for ``frame`` with the poses delivered so far."""
        with self._lock:
            times = np.array(self._times)
            poses = np.stack(self._poses)
        T_bc, ego = self.geometry(frame.camera_name)
        view = StreamLog(frame, times, poses, T_bc, self.vehicle, ego)
        return compute_frame_labels(cast(Any, view), frame.seq, self.config.labels, self._proposer)

    def encoder_features(self, image: NDArray[np.uint8]) -> list[torch.Tensor]:
        """uint8 ``(H, W, 3)`` RGB image → the frozen encoder's features at the model input
        size: one ``(1, C_i, h_i, w_i)`` float32 tensor per scale the decoder reads.

        Run by the served predictor's compiled encoder when it has one for this encoder
        (the same resize and normalisation as ``encode_images``; OpenVINO's CPU plugin
        agrees with torch within about 1e-5, below the float16 the features are stored
        in), else by ``training.features.encode_images``, the offline cache's encoder pass.
        """
        model = self.model
        compiled = self._compiled_encoder()
        if compiled is None:
            size, device = model.input_size, self.config.device
            return encode_images(model.encoder, [image], size, device, levels=model.decoder.used)
        meta = model.encoder.meta
        return compiled(prepare_images([image], model.input_size, meta.mean, meta.std))

    def _compiled_encoder(self) -> CompiledEncoder | None:
        """The served predictor's compiled encoder, when it was compiled from this model's
        encoder for its input size and decoder levels (else None: torch runs it)."""
        compiled = getattr(self.predictor, "encoder_backend", None)
        served = getattr(self.predictor, "model", None)
        model = self.model
        if (
            isinstance(compiled, CompiledEncoder)
            and getattr(served, "encoder", None) is model.encoder
            and compiled.levels == model.decoder.used
            and tuple(compiled.input_size) == tuple(model.input_size)
        ):
            return compiled
        return None

    def _encode(self, frame: StoredFrame, fl: FrameLabels) -> _Labelled:
        model = self.model
        size = model.input_size
        feats = self.encoder_features(frame.image)
        # Stored as the offline feature cache stores them (float16), and half the memory.
        stored = [f[0].to("cpu", torch.float16) for f in feats]
        src = (frame.camera.width, frame.camera.height)

        def pts(uv: NDArray[np.float32]) -> torch.Tensor:
            t = torch.from_numpy(np.asarray(uv, dtype=np.float32).reshape(-1, 2))
            return scale_uv(t, src, size)

        sample = Sample(
            cache=cast(Any, None),
            position=frame.seq,
            traj_pos=pts(fl.traj_pos),
            traj_neg=pts(fl.traj_neg),
            mask_pos=pts(fl.mask_pos),
            mask_neg=pts(fl.mask_neg),
        )
        return _Labelled(frame.seq, frame.stamp, stored, sample)

    def _batch(self) -> list[_Labelled]:
        """The newest not-yet-trained sample (if any) and random others."""
        cfg = self.config
        with self._lock:
            pool = list(self.samples)
            first = self._fresh.popleft() if self._fresh else None
        batch = [first] if first is not None and any(first is p for p in pool) else []
        rest = [p for p in pool if not any(p is b for b in batch)]
        k = min(cfg.batch_size - len(batch), len(rest))
        if k > 0:
            idx = self._rng.choice(len(rest), size=k, replace=False)
            batch += [rest[int(i)] for i in idx]
        return batch

    def _step(self) -> None:
        cfg, model = self.config, self.model
        batch = self._batch()
        t0 = time.perf_counter()
        feats = [
            torch.stack(level).float().to(cfg.device)
            for level in zip(*(b.features for b in batch), strict=True)
        ]
        w, h = model.input_size
        loss, losses = decoder_step(
            model.decoder,
            self.optimizer,
            feats,
            [b.sample for b in batch],
            w,
            h,
            cfg.tau,
            cfg.mask_weight,
            ONLINE_LOSS_FORM,
        )
        step = self.stats.steps
        with torch.no_grad():
            alpha = model.config.ema_alpha
            if cfg.ema_warmup_steps > 0:
                alpha = min(alpha, (1 + step) / (cfg.ema_warmup_steps + step))
            model.update_z(positive_mean(losses, model.dim)[None], alpha=alpha)
        self.stats.step_s += time.perf_counter() - t0
        problem = _non_finite(float(loss), model)
        with self._lock:
            self.stats.steps += 1
            self.stats.steps_owed = max(self.stats.steps_owed - 1, 0)
            self.stats.last_loss = float(loss)
        if problem is not None:
            self._stop(
                f"{problem} at online step {step + 1}; the served model is the last "
                "finite one (lower the learning rate)"
            )
            return
        if self.stats.steps % cfg.publish_every == 0:
            self.publish()

    @torch.no_grad()
    def _loss(self, decoder: torch.nn.Module, items: list[_Labelled]) -> float:
        """Mean loss of ``decoder`` on ``items`` (no step: the held-back check)."""
        from vstrong.training.trainer import frame_loss

        cfg = self.config
        w, h = self.model.input_size
        out = []
        for it in items:
            dense = decoder([f[None].float().to(cfg.device) for f in it.features])
            fl = frame_loss(dense, it.sample, w, h, cfg.tau, cfg.mask_weight, ONLINE_LOSS_FORM)
            out.append(float(fl.total))
        return float(np.mean(out)) if out else float("nan")

    def publish(self) -> bool:
        """Swap the trained model in if z is set and it passes the held-back check;
        returns whether it was swapped in."""
        if not bool(self.model.z_initialised) or self.stats.stopped:
            return False
        held = list(self.holdout)
        cand = self._loss(self.model.decoder, held) if held else float("nan")
        self.stats.holdout_loss_current = cand
        if self.has_start and self.config.holdout_every > 0:
            if not held:
                return False  # no signal yet: keep serving the starting model
            start = float(np.mean([it.start_loss for it in held]))
            self.stats.holdout_loss_start = start
            if cand > start * (1 + self.config.degrade_tolerance):
                self.stats.refused += 1
                if self.served is not self.start_model:
                    self.served = self.start_model
                    self.predictor.swap(self.start_model)
                    # The stats describe the served model: the start's own calibration.
                    self.stats.calibration = {}
                self._say("refused", f"held-back loss {cand:.4f} > start {start:.4f}: not swapped")
                return False
        # Set on the trained copy before the copy below, never on a served model: each
        # snapshot deep-copies its calibration and nothing ever rebinds a snapshot's, so a
        # later refit leaves every model already served as it was.
        cal = self._fit_calibration(held) if self.config.calibrate else None
        if cal is not None:
            self.model.calibration = cal
        snap = frozen_copy(self.model)
        self.served = snap
        self.predictor.swap(snap)
        self.stats.publishes += 1
        if cal is not None:
            # Recorded once served: the stats never name a fit no model has served yet.
            self.stats.calibrations += 1
            self.stats.calibration = {"source": cal.source, **dict(cal.info)}
        return True

    def snapshot(self) -> TraversabilityModel:
        """The model being served now (immutable; for scoring or saving)."""
        return self.served

    def save(self, folder: str | os.PathLike[str]) -> Path:
        """Write the served model as a normal checkpoint (``predict`` / ``evaluate`` /
        ``replay`` load it) with ``online_stats.json`` and the :data:`ADAPTED_MARKER`
        beside it, as one unit: the files go into a temporary folder beside ``folder``
        which then replaces it (``utils.atomic.replace_dir``).

        Raises:
            OutputExistsError: ``folder`` is neither missing, empty, nor an adapted-model
                folder vstrong wrote (:func:`check_adapted_output`); nothing is written.
        """
        import json
        import shutil

        from vstrong.methods import save_checkpoint
        from vstrong.utils.atomic import atomic_write_text, make_temp_dir, replace_dir

        folder = Path(folder)
        check_adapted_output(folder)
        folder.parent.mkdir(parents=True, exist_ok=True)
        tmp = make_temp_dir(folder.parent, f".{folder.name}{ADAPTED_TMP_INFIX}")
        try:
            atomic_write_text(tmp / ADAPTED_MARKER, json.dumps(_adapted_marker(), indent=1) + "\n")
            save_checkpoint(self.served, tmp, {"online": _plain_config(self.config)})
            atomic_write_text(
                tmp / "online_stats.json", json.dumps(self.stats.as_dict(), indent=2) + "\n"
            )
            replace_dir(tmp, folder)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        return folder

    # ---- the background worker ------------------------------------------------------------

    def start(self) -> None:
        """Start the background worker (thread mode)."""
        if self.config.mode != "thread" or self._thread is not None:
            return
        self._quit = False
        self._thread = threading.Thread(target=self._run, name="vstrong-online", daemon=True)
        self._thread.start()

    def close(self, timeout: float = 30.0) -> None:
        """Stop the worker after its current unit of work."""
        with self._lock:
            self._quit = True
            self._wake.notify_all()
        if self._thread is not None:
            self._thread.join(timeout)
            self._thread = None

    def _run(self) -> None:
        cfg = self.config
        torch.set_num_threads(cfg.worker_threads)  # this thread's intra-op pool only
        if cfg.worker_nice and hasattr(os, "setpriority"):
            # Linux: niceness is per thread, so inference keeps its priority.
            with contextlib.suppress(OSError):
                os.setpriority(
                    os.PRIO_PROCESS,
                    threading.get_native_id(),
                    min(os.getpriority(os.PRIO_PROCESS, 0) + cfg.worker_nice, 19),
                )
        while True:
            with self._lock:
                if self._quit:
                    return
            if not self._guarded_work_once():
                with self._lock:
                    if self._quit:
                        return
                    self._wake.wait(0.05)

    def _say(self, reason: str, message: str) -> None:
        if self.log is not None:
            self.log(f"online_{reason}", message)
        elif reason == "stopped":
            # Learning ending for good must never pass unseen (the runtime's logger, as
            # RateLimitedLog's default, prints one line on stderr).
            logging.getLogger("vstrong.runtime").warning(message)


def build_learner(
    run: str | os.PathLike[str],
    T_base_camera: NDArray[np.float64],
    config: OnlineConfig | None = None,
    from_nothing: bool = False,
    autocast: bool = False,
    vehicle: VehicleGeometry | None = None,
    ego_mask: NDArray[np.bool_] | None = None,
    log: Callable[[str, str], object] | None = None,
    cache_dir: str | os.PathLike[str] | None = None,
    cameras: dict[str, tuple[NDArray[np.float64], NDArray[np.bool_] | None]] | None = None,
) -> OnlineLearner:
    """The learner of ``vstrong replay --learn`` and of the ROS 1 node's ``learn``.

    Args:
        run: checkpoint (run) folder of the starting model.
        T_base_camera: (4, 4) camera pose in the base frame.
        config: the learner's knobs (its ``device`` and ``backend`` are the served
            predictor's too).
        from_nothing: start from a fresh decoder with RUN's model settings, not its weights.
        autocast: bf16 autocast of the served predictor.
        vehicle, ego_mask, log, cameras: as :class:`OnlineLearner`.
        cache_dir: compiled-encoder cache root of ``config.backend`` (default
            ``$XDG_CACHE_HOME/vstrong/compiled``).

    Returns:
        The learner; the runtime predicts with its ``predictor`` (an
        :class:`OnlinePredictor` serving RUN's model until the first swap).

    Raises:
        CheckpointError: RUN is not a readable V-STRONG checkpoint.
    """
    from vstrong.models.checkpoint import load_model, read_checkpoint

    cfg = config or OnlineConfig()
    folder = Path(run)
    model = TraversabilityModel(read_checkpoint(folder)[0]) if from_nothing else load_model(folder)
    predictor = OnlinePredictor(
        model, device=cfg.device, autocast=autocast, backend=cfg.backend, cache_dir=cache_dir
    )
    return OnlineLearner(
        model,
        T_base_camera,
        cfg,
        vehicle=vehicle,
        ego_mask=ego_mask,
        predictor=predictor,
        log=log,
        cameras=cameras,
    )


def _non_finite(loss: float, model: TraversabilityModel) -> str | None:
    if not math.isfinite(loss):
        return f"the loss is {loss}"
    for name, p in model.decoder.named_parameters():
        if not torch.isfinite(p).all():
            return f"decoder weight {name} is not finite"
    if not torch.isfinite(model.z).all():
        return "the traversability vector z is not finite"
    return None


def _plain_config(cfg: OnlineConfig) -> dict[str, Any]:
    from vstrong.utils.config import to_plain

    return cast(dict[str, Any], to_plain(cfg))


# ---- the adapted-model folder (``--learn-out``) ------------------------------------------

ADAPTED_MARKER = "adapted_model.json"
"""The file that marks a folder as an adapted model :meth:`OnlineLearner.save` wrote."""
ADAPTED_FORMAT = "vstrong-adapted-model"
ADAPTED_FILES = frozenset({"model.yaml", "model.safetensors", "online_stats.json", ADAPTED_MARKER})
"""Exactly the names :meth:`OnlineLearner.save` writes in its folder."""
ADAPTED_TMP_INFIX = ".save-"
"""``.<name>.save-<hex>``: the temporary folder a save is written into, beside its folder."""


def _adapted_marker() -> dict[str, Any]:
    import vstrong

    return {"format": ADAPTED_FORMAT, "version": 1, "vstrong_version": vstrong.__version__}


def is_adapted_model(folder: Path) -> bool:
    """Whether ``folder`` is an adapted model vstrong wrote: a real folder holding nothing
    but :data:`ADAPTED_FILES`, among them the :data:`ADAPTED_MARKER` with
    ``format: vstrong-adapted-model``; or one saved before the marker existed (exactly
    the other three files, the learner's settings under ``config.online`` in
    ``model.yaml``)."""
    import json

    import yaml

    folder = Path(folder)
    if folder.is_symlink() or not folder.is_dir():
        return False
    names = {p.name for p in folder.iterdir()}
    if not names <= ADAPTED_FILES:
        return False
    if ADAPTED_MARKER not in names:
        if names != ADAPTED_FILES - {ADAPTED_MARKER}:
            return False
        try:
            doc = yaml.safe_load((folder / "model.yaml").read_text(encoding="utf-8"))
        except (OSError, ValueError, yaml.YAMLError):
            return False
        config = doc.get("config") if isinstance(doc, dict) else None
        return isinstance(config, dict) and isinstance(config.get("online"), dict)
    try:
        doc = json.loads((folder / ADAPTED_MARKER).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return False
    return isinstance(doc, dict) and doc.get("format") == ADAPTED_FORMAT


def check_adapted_output(
    folder: Path, overwrite: bool | None = None, flag: str = "--learn-out"
) -> None:
    """Raise unless an adapted model may be written at ``folder``: nothing there, an empty
    folder, or an adapted model vstrong wrote (:func:`is_adapted_model`; with
    ``overwrite=False`` an existing one is refused too, as ``replay --out`` refuses an
    existing bag; ``None``: the check of every save, ownership only).

    Raises:
        OutputExistsError: naming ``flag`` and the folder.
    """
    from vstrong.logs.errors import OutputExistsError

    folder = Path(folder)
    if not os.path.lexists(folder):
        return
    if folder.is_symlink() or not folder.is_dir():
        raise OutputExistsError(
            folder, f"{flag} exists and is not a folder; an adapted model is never written over it"
        )
    if not any(folder.iterdir()):
        return
    if not is_adapted_model(folder):
        raise OutputExistsError(
            folder,
            f"{flag} is not an adapted model vstrong wrote (no {ADAPTED_MARKER}, or other "
            "files) and not empty; vstrong writes the adapted model only into a new or empty "
            "folder or its own earlier one: choose another " + flag,
        )
    if overwrite is False:
        raise OutputExistsError(
            folder, f"{flag} already holds an adapted model (--overwrite replaces it)"
        )
