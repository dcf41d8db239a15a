"""``vstrong evaluate``: pixel metrics, BEV costmaps and the MPPI collision protocol for a
trained model on a log, written as ``metrics.json`` and a self-contained ``report.html``."""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from vstrong.costmap import CostmapConfig, fill_nearest, project_to_bev, vehicle_grid
from vstrong.costmap.levels import apply_uncertainty, lethal_probability_problem
from vstrong.evaluation.metrics import CalibrationAccumulator, PixelMetricAccumulator
from vstrong.geometry import GridSpec, transform_points, yaw_of
from vstrong.labels.errors import HorizonError
from vstrong.labels.frame import has_depth
from vstrong.labels.geometric import GROUND, OBSTACLE, GeometricTruthConfig, frame_geometric_truth
from vstrong.logs import Log, Rig
from vstrong.training.data import evenly_spaced
from vstrong.utils.atomic import atomic_write_text
from vstrong.utils.config import to_plain
from vstrong.utils.errors import ConfigError, UserError
from vstrong.utils.progress import progress as progress_bar


class EvaluationError(UserError, ValueError):
    """The log cannot be evaluated as asked (no labels, too little path ahead ...)."""


@dataclass
class PlanningEvalConfig:
    """The paper's collision-rate protocol: closed-loop MPPI on the predicted BEV costmap
    from evenly spaced start frames towards the expert's position ahead, each path judged
    against the log's ground-truth lethal cells."""

    runs: int = 8
    """Start frames, evenly spaced over the frames with enough expert path ahead."""
    goal_distance: float = 12.0
    """Goal = the expert's position this far ahead along its path, metres."""
    goal_tolerance: float = 1.5
    """A run succeeds when it gets this close to the goal, metres."""
    max_steps: int = 150
    """Closed-loop steps before a run is declared unsuccessful."""
    samples: int = 1000
    """MPPI samples per command (paper-scale: 1000)."""
    horizon: int = 30
    """MPPI horizon steps."""


TRUTHS = ("labels", "geometric")
"""What an evaluation can measure against (:attr:`EvalConfig.truth`)."""


@dataclass
class EvalConfig:
    """What ``vstrong evaluate`` measures and draws."""

    truth: Literal["labels", "geometric"] = "labels"
    """What the pixel metrics and the calibration are measured against. ``labels``: the
    log's ground-truth label images, through its ontology. ``geometric``: the geometric
    truth of each frame's depth (``vstrong.labels.geometric``): ground is traversable,
    obstacles are not, the band between them, pixels without depth and the ego mask are
    left out; for drives without human labels (the log needs depth or LiDAR)."""
    geometry: GeometricTruthConfig = field(default_factory=GeometricTruthConfig)
    """Thresholds of the geometric truth (read with ``truth = "geometric"``)."""
    max_frames: int | None = None
    """Evaluate at most this many frames, evenly spaced (None: every frame)."""
    report_frames: int = 6
    """Frames shown in the report grid."""
    autocast: bool = False
    """bf16 autocast for inference."""
    backend: Literal["auto", "torch", "openvino"] = "auto"
    """Who runs the frozen encoder (``vstrong.models.backends``): ``openvino`` compiles
    it once for this CPU and caches it (``pip install 'vstrong[openvino]'``); ``auto`` is
    openvino for a V-STRONG model on the CPU when it is installed, else torch
    (``VSTRONG_ENCODER_BACKEND`` pins it); the decoder, score and calibration stay in
    torch."""
    ece_bins: int = 10
    """Equal-width cost bins of the expected calibration error and the reliability
    diagram; 1 .. 1000."""
    novel_classes: tuple[str, ...] | None = None
    """Class names of the log's novel objects, for the uncertainty's novel-object AUROC
    (with ``truth = "labels"``). None: the classes of the log absent from the model's
    training frames, as its feature memory recorded them; ``()``: none."""
    costmap: CostmapConfig = field(default_factory=CostmapConfig)
    """The BEV costmaps of the planning protocol. Its ``lethal_probability`` is the one
    lethal level: the cells the map makes lethal (100) and the planner treats as
    collisions, and the cost at or above which lethal_recall and false_lethal_rate call a
    pixel lethal, so the calibration measures the threshold the robot plans with."""
    planning: PlanningEvalConfig = field(default_factory=PlanningEvalConfig)

    def validate(self, flag_prefix: str = "--config") -> None:
        """Raise :class:`ConfigError` naming the flag (``{flag_prefix}.ece-bins``,
        ``{flag_prefix}.costmap.lethal-probability``) for a value the evaluation cannot use.

        Called by :func:`evaluate` (and by the CLI before any work) rather than from
        ``__post_init__``: tyro turns a ValueError raised while it builds the config into
        a multi-line usage box. ``CostmapConfig`` checks its lethal probability when it is
        built; it is checked again here (the same check) so that the one-line error names
        the flag even for a config assembled or altered in code."""
        problem = lethal_probability_problem(self.costmap.lethal_probability)
        if problem is not None:
            raise ConfigError(
                f"{flag_prefix}.costmap.lethal-probability {problem} "
                "(config key costmap.lethal_probability)"
            )
        b = self.ece_bins
        if isinstance(b, bool) or not isinstance(b, int) or not 1 <= b <= MAX_ECE_BINS:
            raise _bad(f"{flag_prefix}.ece-bins", "ece_bins", f"an integer in 1..{MAX_ECE_BINS}", b)
        if self.backend not in ("auto", "torch", "openvino"):
            what = "'auto', 'torch' or 'openvino'"
            raise _bad(f"{flag_prefix}.backend", "backend", what, self.backend)
        if self.truth not in TRUTHS:
            raise _bad(f"{flag_prefix}.truth", "truth", "'labels' or 'geometric'", self.truth)
        self.geometry.validate(f"{flag_prefix}.geometry")


MAX_ECE_BINS = 1000
"""More reliability bins than the fine cost histogram has (1e-3 wide) resolve nothing."""


def _bad(flag: str, key: str, what: str, value: object) -> ConfigError:
    # The flag as typed first, then the key as written in metrics.json's config.
    return ConfigError(f"{flag} must be {what}, got {value!r} (config key {key})")


@dataclass
class PlanRun:
    frame: int
    reached: bool
    collided: bool | None
    """None when the log has no ground-truth BEV map to check the path against."""
    path_vehicle: NDArray[np.float64]
    expert_vehicle: NDArray[np.float64]
    goal_vehicle: NDArray[np.float64]
    path_length: float
    expert_length: float
    costmap: NDArray[np.float32]
    lethal_vehicle: NDArray[np.bool_] | None
    blocked: bool = False
    """The planner stopped because every sampled path entered a predicted lethal cell."""

    @property
    def verdict(self) -> str:
        if self.collided is None:
            collision = "collision unknown (no ground truth to check against: no bev_map)"
        else:
            collision = "collision" if self.collided else "no collision"
        if self.reached:
            return collision + ", reached goal"
        if self.blocked:
            return collision + ", stopped: no path (every sampled path entered a lethal cell)"
        return collision + ", goal not reached"

    def picture(self, grid: GridSpec, title: str = "") -> bytes:
        """PNG of the predicted costmap with GT lethal cells, expert (blue) and MPPI (red)."""
        from vstrong.evaluation.pictures import bev_png

        return bev_png(
            self.costmap,
            grid,
            self.lethal_vehicle,
            grid,
            {"expert": (self.expert_vehicle, "tab:blue"), "MPPI": (self.path_vehicle, "red")},
            goal=self.goal_vehicle,
            title=title or self.verdict,
        )


def expert_ahead(
    log: Log, t: float, distance: float
) -> tuple[NDArray[np.float64], NDArray[np.float64]] | None:
    """The expert path from time t until it has covered ``distance`` metres.

    Returns (path (N, 3) xy+yaw in the vehicle frame at t, goal (2,)), or None when the
    log ends first.
    """
    T0 = log.pose_at(t)
    after = log.pose_times > t
    T = np.concatenate([T0[None], log.poses[after]])
    xyz = T[:, :3, 3]
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xyz[:, :2], axis=0), axis=1))])
    if arc[-1] < distance:
        return None
    end = int(np.searchsorted(arc, distance)) + 1
    T0_inv = np.linalg.inv(T0)
    local = transform_points(T0_inv, xyz[:end])
    yaw = yaw_of(T0_inv @ T[:end])
    return np.column_stack([local[:, :2], yaw]), local[-1, :2]


def to_world(
    path_vehicle: NDArray[np.float64], T_world_vehicle: NDArray[np.float64]
) -> NDArray[np.float64]:
    """(N, 3) x, y, yaw in the vehicle frame -> world x, y, yaw (planar)."""
    p = np.column_stack([path_vehicle[:, :2], np.zeros(len(path_vehicle))])
    w = transform_points(T_world_vehicle, p)
    return np.column_stack([w[:, :2], path_vehicle[:, 2] + yaw_of(T_world_vehicle)])


def lethal_in_vehicle_grid(
    log: Log, T_world_vehicle: NDArray[np.float64], grid: GridSpec
) -> NDArray[np.bool_] | None:
    """Ground-truth lethal cells resampled onto a vehicle-frame grid (for pictures)."""
    bev = log.bev_map
    if bev is None:
        return None
    c = grid.cell_centres()
    pts = np.concatenate([c, np.zeros((*c.shape[:2], 1))], axis=-1)
    w = transform_points(T_world_vehicle, pts)[..., :2]
    rc, inside = bev.grid.world_to_cell(w)
    return np.where(inside, bev.lethal[rc[..., 0], rc[..., 1]], False)


@dataclass(frozen=True)
class PlanningView:
    """One camera's frame that the planning costmap of a rig adds: a camera view of the
    log and the frame position in it."""

    log: Log
    position: int


def _planning_costmap(
    log: Log,
    pred: Any,
    i: int,
    grid: GridSpec,
    config: EvalConfig,
    others: Sequence[tuple[PlanningView, Any]] = (),
) -> NDArray[np.float32]:
    """Frame ``i``'s prediction as the vehicle-frame BEV costmap the planner plans on
    (NaN where the projection left a cell empty): the cost, and for a model with an
    uncertainty the costmap's uncertainty policy applied to it, as the published
    costmap has it; unknown cells are then filled from their neighbours like every cell
    the projection left empty. The own vehicle's pixels (the log's ego mask) are left
    out: the hood has depth, lands under the vehicle's own front and is not terrain (an
    uncertain hood made lethal blocked every path).

    ``others``: the other cameras' frames of a rig's frame group, with their predictions.
    Each is projected with its own extrinsic, moved by the vehicle's motion between its
    stamp and frame ``i``'s, and fused as the rolling costmap fuses frames (pooled pixels
    for ``aggregation="mean"``, the maximum for ``"max"``)."""
    t = log.records[i].timestamp
    views = [(PlanningView(log, i), pred), *others]
    T_ref_inv = np.linalg.inv(log.pose_at(t)) if others else None
    costs, uncs, counts = [], [], []
    for view, p in views:
        unc = getattr(p, "uncertainty", None)
        maps, n = project_view(
            view, [p.cost] if unc is None else [p.cost, unc], grid, config.costmap, T_ref_inv
        )
        costs.append(maps[0])
        counts.append(n)
        uncs.append(maps[1] if unc is not None else None)
    cost_bev = _fuse_views(costs, counts, config.costmap.aggregation)
    if any(u is None for u in uncs) or config.costmap.uncertainty_policy == "ignore":
        return cost_bev
    return apply_uncertainty(
        cost_bev,
        _fuse_views(uncs, counts, config.costmap.aggregation),  # type: ignore[arg-type]
        config.costmap.uncertainty_policy,
        config.costmap.lethal_probability,
        config.costmap.uncertainty_threshold,
    )


def project_view(
    view: PlanningView,
    values: Sequence[np.ndarray],
    grid: GridSpec,
    config: CostmapConfig,
    T_ref_inv: NDArray[np.float64] | None = None,
) -> tuple[list[NDArray[np.float32]], NDArray[np.int64]]:
    """Project (H, W) per-pixel ``values`` of one camera frame into a vehicle-frame grid.

    The frame's depth is read once, with the camera's ego mask left out (the own vehicle
    is not terrain). ``T_ref_inv``: the inverse of ``T_world_vehicle`` at a reference
    time, to move a frame taken at another stamp into the vehicle frame of that time
    (None: the frame's own vehicle frame).

    Returns:
        One (rows, cols) map per value image (NaN where no pixel landed) and the
        (rows, cols) pixel counts per cell.
    """
    lg, j = view.log, view.position
    meta = lg.meta
    depth = np.where(lg.ego_mask, np.nan, lg.load_depth(j))
    T_vc = meta.T_vehicle_camera
    if T_ref_inv is not None:
        T_vc = T_ref_inv @ lg.pose_at(lg.records[j].timestamp) @ T_vc
    dist = meta.camera.distortion or None
    maps: list[NDArray[np.float32]] = []
    counts = np.zeros(grid.shape, dtype=np.int64)
    for v in values:
        m, counts = project_to_bev(v, depth, meta.camera.K, T_vc, grid, dist, config)
        maps.append(m)
    return maps, counts


def _fuse_views(
    maps: Sequence[NDArray[np.float32]], counts: Sequence[NDArray[np.int64]], aggregation: str
) -> NDArray[np.float32]:
    """(rows, cols) cameras' BEV maps (NaN empty) fused: NaN only where every one is."""
    if len(maps) == 1:
        return maps[0]
    stack = np.stack(maps)
    known = np.isfinite(stack)
    if aggregation == "max":
        out = np.where(known, stack, -np.inf).max(axis=0)
        return np.where(known.any(axis=0), out, np.nan).astype(np.float32)
    w = np.where(known, np.stack(counts), 0).astype(np.float64)
    total = w.sum(axis=0)
    s = (np.where(known, stack, 0.0) * w).sum(axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(total > 0, s / total, np.nan).astype(np.float32)


def plan_frame(
    log: Log,
    predictor: Any,
    i: int,
    config: EvalConfig,
    seed: int | None = None,
    others: Sequence[PlanningView] = (),
) -> PlanRun:
    """One run of the protocol from frame position ``i``: predicted BEV costmap, MPPI
    towards the expert's position ``goal_distance`` ahead, judged on the GT BEV map.
    ``others``: frames of a rig's other cameras fused into the costmap."""
    import torch

    from vstrong.planning import (
        MPPIConfig,
        MPPIPlanner,
        footprint_collides,
        path_length,
        rollout_closed_loop,
    )

    pc = config.planning
    meta = log.meta
    if not 0 <= i < len(log):
        raise EvaluationError(
            f"{log.root}: frame {i} is out of range (0..{len(log) - 1}); the log has "
            f"{len(log)} frames"
        )
    bev = log.bev_map
    t = log.records[i].timestamp
    ahead = expert_ahead(log, t, pc.goal_distance)
    if ahead is None:
        raise EvaluationError(
            f"{log.root}: frame {i} has less than {pc.goal_distance} m of expert path ahead"
        )
    expert, goal = ahead
    T_wv = log.pose_at(t)
    grid = vehicle_grid(config.costmap)
    extra = [(v, predictor.predict(v.log.load_image(v.position))) for v in others]
    cost_bev = _planning_costmap(log, predictor.predict(log.load_image(i)), i, grid, config, extra)
    filled = fill_nearest(cost_bev)
    wb, lp = meta.vehicle.wheelbase, config.costmap.lethal_probability  # the map's lethal level
    planner = MPPIPlanner(
        torch.from_numpy(filled.astype(np.float32)),
        grid,
        goal,
        MPPIConfig(num_samples=pc.samples, horizon=pc.horizon, wheelbase=wb, lethal_probability=lp),
        seed=i if seed is None else seed,
    )
    roll = rollout_closed_loop(
        planner, np.zeros(3), goal, max_steps=pc.max_steps, goal_tolerance=pc.goal_tolerance
    )
    collided: bool | None = None  # unknown without ground truth, not "safe"
    if bev is not None:
        path_w = to_world(roll.path, T_wv)
        collided = bool(
            footprint_collides(
                path_w,
                bev.lethal,
                bev.grid,
                meta.vehicle.length,
                meta.vehicle.width,
                meta.vehicle.rear_overhang,
            )
        )
    return PlanRun(
        i,
        bool(roll.reached),
        collided,
        roll.path,
        expert,
        goal,
        path_length(roll.path),
        path_length(expert),
        filled.astype(np.float32),
        lethal_in_vehicle_grid(log, T_wv, grid),
        blocked=bool(roll.blocked),
    )


def group_views(rig: Rig, first: str) -> dict[int, list[PlanningView]]:
    """For each frame position of camera ``first``, the other cameras' frames of its frame
    group (a camera missing from the group adds nothing)."""
    out: dict[int, list[PlanningView]] = {}
    for g in rig.groups():
        if first in g.members:
            out[g.members[first]] = [
                PlanningView(rig[c], j) for c, j in g.members.items() if c != first
            ]
    return out


def run_planning(
    log: Log,
    predictor: Any,
    config: EvalConfig,
    progress: bool = True,
    others: Mapping[int, Sequence[PlanningView]] | None = None,
) -> list[PlanRun]:
    """The paper's closed-loop protocol from ``planning.runs`` evenly spaced start frames.
    ``others``: frame position -> the rig's other cameras' frames fused into its costmap
    (:func:`group_views`)."""
    pc = config.planning
    if log.bev_map is None or pc.runs <= 0:
        return []
    candidates = [
        i
        for i in range(len(log))
        if expert_ahead(log, log.records[i].timestamp, pc.goal_distance) is not None
    ]
    starts = (
        [candidates[j] for j in evenly_spaced(list(range(len(candidates))), pc.runs)]
        if candidates
        else []
    )
    return [
        plan_frame(log, predictor, i, config, others=(others or {}).get(i, ()))
        for i in progress_bar(starts, desc="planning", unit="run", enabled=progress, leave=False)
    ]


def planning_metrics(runs: list[PlanRun]) -> dict[str, Any]:
    """The protocol's numbers over ``runs`` (``vstrong.planning``'s definitions; None where
    a rate has no runs to count: no successful run for the collision rate, no run at all
    for the success rate).

    collision_rate is the paper's: collisions among successful runs / successful runs.
    path_length_ratio is the mean over successful runs of planned / expert path length.
    """
    from vstrong.planning import collision_rate, path_length_ratio, success_rate

    reached = [r.reached for r in runs]
    # A run without ground truth (collided None) is not counted as a collision.
    collided = [r.collided is True for r in runs]
    successes = [r for r in runs if r.reached]
    ratios = [path_length_ratio(r.path_vehicle, r.expert_vehicle) for r in successes]
    ratios = [x for x in ratios if math.isfinite(x)]  # NaN: an expert path of length 0
    return {
        "collision_rate": _none_if_nan(collision_rate(collided, reached)),
        "success_rate": _none_if_nan(success_rate(reached)),
        "path_length_ratio": float(np.mean(ratios)) if ratios else None,
        "planning_runs": len(runs),
        "planning_successes": len(successes),
        "planning_collisions": sum(r.collided is True for r in successes),
        "collisions_any_run": sum(collided),
        # Failed runs that stopped because every sampled path was predicted lethal (the
        # others ran out of steps): a map that blocks the way, not a slow planner.
        "planning_blocked": sum(r.blocked and not r.reached for r in runs),
    }


def _none_if_nan(x: float) -> float | None:
    return None if math.isnan(x) else x


def planning_skip_reason(log: Log, config: EvalConfig, runs: list[PlanRun]) -> str | None:
    """Why the collision protocol has no run (None when it ran): no runs asked for, no
    ground-truth BEV map to judge a path against, or no frame with enough path ahead."""
    if runs:
        return None
    if config.planning.runs <= 0:
        return "planning.runs is 0"
    if log.bev_map is None:
        return (
            "the log has no ground-truth BEV map (bev_map in log.yaml) to judge collisions against"
        )
    return f"no frame has {config.planning.goal_distance:g} m of expert path ahead"


def row_reference_score(shape: tuple[int, int]) -> NDArray[np.float64]:
    """The "lower in the image = more drivable" score of an (H, W) image: the row index
    scaled onto the score range [-1, 1] (top row -1, bottom row 1), (H, W).

    It ranks pixels as ``vstrong.experiments.real.row_reference`` does (same AUROC / AP);
    the scaling only puts every row into its own bin of the streaming metrics."""
    h, w = shape
    rows = np.linspace(-1.0, 1.0, h) if h > 1 else np.zeros(1)
    return np.broadcast_to(rows[:, None], (h, w))


@dataclass
class _Scores:
    """What one pass over the frames accumulates: the model's score and the row
    reference against the truth, the calibration of the cost, the report frames
    ``(position, (H, W, 3) image, (H, W) truth 1 / 0 / -1, (H, W) cost)`` and the
    truth's own figures for metrics.json."""

    pixel: PixelMetricAccumulator
    reference: PixelMetricAccumulator
    calibration: CalibrationAccumulator
    frames: list[ReportFrame] = field(default_factory=list)
    extra: dict[str, Any] = field(default_factory=dict)
    uncertainty: UncertaintyScores | None = None
    """The uncertainty's figures, for a model that predicts one."""

    @classmethod
    def new(cls, config: EvalConfig, class_names: dict[int, str]) -> _Scores:
        lp, bins = config.costmap.lethal_probability, config.ece_bins
        return cls(
            PixelMetricAccumulator(),
            PixelMetricAccumulator(),
            CalibrationAccumulator(lp, bins, class_names),
        )

    def merge(self, other: _Scores) -> None:
        """Add another camera's pass (pooled metrics over a rig's cameras)."""
        self.pixel.merge(other.pixel)
        self.reference.merge(other.reference)
        self.calibration.merge(other.calibration)
        self.frames += other.frames
        if other.uncertainty is not None:
            if self.uncertainty is None:
                self.uncertainty = UncertaintyScores()
            self.uncertainty.merge(other.uncertainty)
        self.extra = _merge_extra(self.extra, other.extra)

    def camera_metrics(self) -> dict[str, Any]:
        """One camera's figures for metrics.json's ``cameras`` table."""
        out: dict[str, Any] = {
            **self.pixel.compute().to_dict(),
            **self.calibration.compute().to_dict(),
            "row_reference_auroc": self.reference.compute().to_dict()["auroc"],
        }
        if self.uncertainty is not None:
            out.update(self.uncertainty.to_dict(self.extra.get("novel_classes")))
        for k in ("frames_with_truth", "frames_skipped", "truth_ignored_share"):
            if k in self.extra:
                out[k] = self.extra[k]
        return out

    def add(
        self,
        frame: tuple[int, np.ndarray],
        pred: Any,
        trav: np.ndarray,
        valid: np.ndarray,
        class_ids: np.ndarray,
        shown: bool,
        novel: np.ndarray | None = None,
    ) -> None:
        """One frame ``(position, image)``: its prediction against ``trav`` (H, W) 1 / 0 /
        -1 on the ``valid`` (H, W) pixels, ``class_ids`` (H, W) for the per-class costs,
        ``novel`` (H, W) bool the novel-object pixels (None: no novel classes known)."""
        self.pixel.update(pred.score, trav, valid=valid)
        self.reference.update(row_reference_score(trav.shape), trav, valid=valid)
        self.calibration.update(pred.cost, trav, valid=valid, class_ids=class_ids)
        u = getattr(pred, "uncertainty", None)
        if u is not None:
            if self.uncertainty is None:
                self.uncertainty = UncertaintyScores()
            self.uncertainty.update(u, pred.cost, trav, valid, novel)
        if shown:
            self.frames.append((frame[0], frame[1], trav, pred.cost, u))


def _merge_extra(a: dict[str, Any], b: dict[str, Any]) -> dict[str, Any]:
    """Pool two cameras' truth figures: counts add, the ignored share is re-weighted by
    frames, anything else (the truth's kind and settings) is the first camera's."""
    if not a:
        return dict(b)
    out = dict(a)
    if "frames_with_truth" in a and "frames_with_truth" in b:
        na, nb = a["frames_with_truth"], b["frames_with_truth"]
        out["frames_with_truth"] = na + nb
        out["frames_skipped"] = {
            k: a["frames_skipped"].get(k, 0) + b["frames_skipped"].get(k, 0)
            for k in a["frames_skipped"]
        }
        sa, sb = a.get("truth_ignored_share"), b.get("truth_ignored_share")
        if sa is not None and sb is not None and na + nb:
            out["truth_ignored_share"] = (sa * na + sb * nb) / (na + nb)
    return out


ReportFrame = tuple[int, np.ndarray, np.ndarray, np.ndarray, "np.ndarray | None"]
"""A report frame: position, (H, W, 3) image, (H, W) truth 1 / 0 / -1, (H, W) cost and
(H, W) uncertainty (None without one)."""


@dataclass
class UncertaintyScores:
    """What the uncertainty is measured by: the AUROC with which it finds the calibrated
    cost's errors (a cost on the wrong side of 0.5 for the truth), the AUROC with which
    it finds novel-object pixels among every other judged pixel (when novel classes are
    known), and how much of the traversable truth it calls uncertain (>= 0.5)."""

    errors: PixelMetricAccumulator = field(default_factory=PixelMetricAccumulator)
    novel: PixelMetricAccumulator = field(default_factory=PixelMetricAccumulator)
    novel_pixels: int = 0
    traversable: int = 0
    traversable_uncertain: int = 0
    total: float = 0.0
    count: int = 0

    def update(
        self,
        u: np.ndarray,
        cost: np.ndarray,
        trav: np.ndarray,
        valid: np.ndarray,
        novel: np.ndarray | None,
    ) -> None:
        """One frame's (H, W) uncertainty, cost, truth 1 / 0 / -1, valid and novel mask."""
        judged = valid & (trav >= 0) & np.isfinite(u) & np.isfinite(cost)
        wrong = ((cost >= 0.5) & (trav == 1)) | ((cost < 0.5) & (trav == 0))
        # The accumulators rank their positive class (1) by a high score: "right" pixels
        # by a low uncertainty is the same ranking as errors by a high one.
        right = np.where(judged, (~wrong).astype(np.int8), -1).astype(np.int8)
        self.errors.update(1.0 - u, right, valid=judged)
        if novel is not None and novel[judged].any():
            familiar = np.where(judged, (~novel).astype(np.int8), -1).astype(np.int8)
            self.novel.update(1.0 - u, familiar, valid=judged)
            self.novel_pixels += int(np.count_nonzero(novel & judged))
        t = judged & (trav == 1)
        self.traversable += int(np.count_nonzero(t))
        self.traversable_uncertain += int(np.count_nonzero(t & (u >= 0.5)))
        self.total += float(u[judged].sum())
        self.count += int(np.count_nonzero(judged))

    def merge(self, other: UncertaintyScores) -> None:
        self.errors.merge(other.errors)
        self.novel.merge(other.novel)
        self.novel_pixels += other.novel_pixels
        self.traversable += other.traversable
        self.traversable_uncertain += other.traversable_uncertain
        self.total += other.total
        self.count += other.count

    def to_dict(self, novel_classes: list[str] | None) -> dict[str, Any]:
        """metrics.json's ``uncertainty_*`` entries."""
        err = self.errors.compute() if self.count else None
        nov = self.novel.compute() if self.novel_pixels else None
        return {
            "uncertainty_error_auroc": err.auroc if err is not None else None,
            "uncertainty_novel_auroc": nov.auroc if nov is not None else None,
            "uncertainty_mean": self.total / self.count if self.count else None,
            "uncertainty_high_traversable_share": (
                self.traversable_uncertain / self.traversable if self.traversable else None
            ),
            "novel_classes": novel_classes,
            "novel_pixels": self.novel_pixels,
        }


def novel_class_ids(log: Log, predictor: Any, config: EvalConfig) -> list[int] | None:
    """Ids of the log's novel classes (``config.novel_classes``, or those the model's
    feature memory never saw in training); None when unknown (no memory record)."""
    onto = log.meta.ontology
    names = config.novel_classes
    if names is None:
        memory = getattr(getattr(predictor, "model", None), "memory", None)
        seen = None if memory is None else memory.info.get("classes_seen")
        if seen is None:
            return None
        names = tuple(
            c.name for c in onto.classes if c.name not in seen and c.traversability != "ignored"
        )
    known = {c.name: c.id for c in onto.classes}
    missing = [n for n in names if n not in known]
    if missing:
        raise EvaluationError(
            f"{log.root}: --config.novel-classes names {missing}, which the log's ontology "
            f"does not have (it has {', '.join(known)})"
        )
    return [known[n] for n in names]


def _report_positions(positions: list[int], config: EvalConfig) -> set[int]:
    return {positions[j] for j in evenly_spaced(list(range(len(positions))), config.report_frames)}


def _score_labels(
    log: Log, predictor: Any, positions: list[int], config: EvalConfig, progress: bool
) -> _Scores:
    """Score every frame position against the log's label images (through its ontology)."""
    onto = log.meta.ontology
    scores = _Scores.new(config, {c.id: c.name for c in onto.classes})
    shown = _report_positions(positions, config)
    not_ego = ~log.ego_mask
    novel_ids = novel_class_ids(log, predictor, config)
    for i in progress_bar(positions, desc="predict", unit="frame", enabled=progress, leave=False):
        image = log.load_image(i)
        label = log.load_label(i)
        trav = onto.traversability(label)
        novel = np.isin(label, novel_ids) if novel_ids else None
        pred = predictor.predict(image)
        scores.add((i, image), pred, trav, not_ego, label, i in shown, novel)
    names = {c.id: c.name for c in onto.classes}
    scores.extra = {
        "truth": "labels",
        "novel_classes": None if novel_ids is None else [names[k] for k in novel_ids],
    }
    return scores


#: Class ids of the per-class table with geometric truth.
GEOMETRIC_CLASSES = {0: "ground", 1: "obstacle"}
#: Why a frame gives no geometric truth, as counted in metrics.json's ``frames_skipped``.
SKIP_REASONS = ("no_pose", "no_depth", "no_truth_pixels")


def geometric_traversability(
    log: Log, i: int, config: GeometricTruthConfig
) -> NDArray[np.int8] | str:
    """Frame position ``i``'s geometric truth as traversability, (H, W) int8: 1 ground,
    0 obstacle, -1 ignored (the band between, unknown depth or ground, the ego mask).

    Returns the reason instead (``no_depth``: the depth map knows under 1 % of the
    pixels; ``no_pose``: the frame's pose is missing, a gap of the pose table)."""
    if not has_depth(log.load_depth(i)):
        return "no_depth"
    try:
        label = frame_geometric_truth(log, i, config).label
    except HorizonError:
        return "no_pose"
    trav = np.full(label.shape, -1, np.int8)
    trav[label == GROUND] = 1
    trav[label == OBSTACLE] = 0
    trav[log.ego_mask] = -1
    return trav


def _score_geometric(
    log: Log, predictor: Any, positions: list[int], config: EvalConfig, progress: bool
) -> _Scores:
    """Score every frame position against its geometric truth; frames without one (no
    pose, no depth, nothing judged) are skipped and counted, never fatal, unless no
    frame is left."""
    scores = _Scores.new(config, GEOMETRIC_CLASSES)
    shown = _report_positions(positions, config)
    not_ego = ~log.ego_mask
    skipped = dict.fromkeys(SKIP_REASONS, 0)
    used = considered = ignored = 0
    for i in progress_bar(positions, desc="predict", unit="frame", enabled=progress, leave=False):
        trav = geometric_traversability(log, i, config.geometry)
        if isinstance(trav, str):
            skipped[trav] += 1
            continue
        kept = int(np.count_nonzero(trav >= 0))
        considered += int(np.count_nonzero(not_ego))
        ignored += int(np.count_nonzero(not_ego)) - kept
        if kept == 0:
            skipped["no_truth_pixels"] += 1
            continue
        used += 1
        image = log.load_image(i)
        class_ids = (trav == 0).astype(np.uint8)  # GEOMETRIC_CLASSES: 0 ground, 1 obstacle
        scores.add((i, image), predictor.predict(image), trav, not_ego, class_ids, i in shown)
    if used == 0:
        why = ", ".join(f"{n} {k.replace('_', ' ')}" for k, n in skipped.items() if n)
        raise EvaluationError(
            f"{log.root}: none of the {len(positions)} evaluated frames has geometric truth ({why})"
        )
    scores.extra = {
        "truth": "geometric",
        "geometric_truth": to_plain(config.geometry),
        "frames_with_truth": used,
        "frames_skipped": skipped,
        "truth_ignored_share": ignored / considered if considered else None,
    }
    return scores


def _score_cameras(
    chosen: Sequence[tuple[Log, list[int]]], predictor: Any, config: EvalConfig, progress: bool
) -> tuple[dict[str, _Scores], _Scores]:
    """Each camera's scores over its frame positions, and the scores pooled over them."""
    score = _score_geometric if config.truth == "geometric" else _score_labels
    per_camera = {
        lg.camera_name: score(lg, predictor, positions, config, progress)
        for lg, positions in chosen
    }
    if len(per_camera) == 1:
        return per_camera, next(iter(per_camera.values()))
    onto = chosen[0][0].meta.ontology
    names = (
        GEOMETRIC_CLASSES if config.truth == "geometric" else {c.id: c.name for c in onto.classes}
    )
    pooled = _Scores.new(config, names)
    for s in per_camera.values():
        pooled.merge(s)
    return per_camera, pooled


def _cameras_with_truth(
    rig: Rig, config: EvalConfig
) -> tuple[list[tuple[Log, list[int]]], dict[str, str]]:
    """The cameras to score with their frame positions, checked before the model is
    loaded. A rig camera that cannot give the truth (no labels, or no depth for the
    geometric truth: a camera looking at the sky) is left out and named with the reason;
    only when none can is it an error, naming each camera's reason."""
    chosen: list[tuple[Log, list[int]]] = []
    skipped: dict[str, str] = {}
    for lg in rig:
        positions = evenly_spaced(list(range(len(lg))), config.max_frames)
        try:
            _check_truth(lg, positions, config)
        except EvaluationError as e:
            if not rig.meta.is_rig:
                raise
            skipped[lg.camera_name] = str(e).split(": ", 1)[-1]
            continue
        chosen.append((lg, positions))
    if not chosen:
        why = "; ".join(f"camera {c}: {r}" for c, r in skipped.items())
        raise EvaluationError(f"{rig.root}: no camera can be scored ({why})")
    return chosen, skipped


def _rig_metrics(
    rig: Rig,
    chosen: Sequence[tuple[Log, list[int]]],
    per_camera: Mapping[str, _Scores],
    skipped: dict[str, str],
) -> dict[str, Any]:
    """metrics.json's rig entries: each scored camera's figures, the cameras left out of
    the scoring (with why), and the cameras planned on: every one, scored or not (a
    camera without truth still sees the ground it sees)."""
    return {
        "planning_cameras": list(rig.names),
        "cameras_skipped": skipped,
        "cameras": {
            lg.camera_name: {
                **per_camera[lg.camera_name].camera_metrics(),
                "frames_evaluated": len(p),
            }
            for lg, p in chosen
        },
    }


def _check_truth(log: Log, positions: list[int], config: EvalConfig) -> None:
    """Refuse a log that cannot give the asked truth, before the model is loaded."""
    if config.truth == "labels":
        if not log.has_labels:
            raise EvaluationError(
                f"{log.root}: the log has no ground-truth label images; pixel metrics need "
                "them (--truth geometric measures against the geometry of its depth instead)"
            )
        return
    if not any(has_depth(log.load_depth(i)) for i in positions):
        raise EvaluationError(
            f"{log.root}: no frame has depth (every depth map is unknown); geometric truth "
            "needs depth or LiDAR (import the log with its depth images or LiDAR clouds)"
        )


def evaluate(
    checkpoint: str | Path,
    log_dir: str | Path,
    out: str | Path,
    config: EvalConfig | None = None,
    progress: bool = True,
    on_compiled: Callable[[Any], object] | None = None,
    cameras: Sequence[str] | None = None,
) -> dict[str, Any]:
    """Evaluate a trained model on a log (every camera of a rig, or ``cameras``): against
    its ground-truth labels
    (``config.truth = "labels"``, the default) or against the geometric truth of its
    depth (``"geometric"``, for a log without labels).

    Writes ``metrics.json`` and ``report.html`` into ``out`` and returns the metrics.
    With a compiled encoder, ``on_compiled`` is called once with it (what its first use
    cost). A model with a feature memory also gets the uncertainty's figures
    (:class:`UncertaintyScores`). On a rig the top-level pixel and calibration figures
    pool the chosen cameras, ``metrics["cameras"]`` has each camera's own, and the
    planner plans on the chosen cameras' fused costmap (``planning_cameras``), from the
    first one's frames.

    Raises:
        EvaluationError: no labels (labels), no depth in any frame or no frame with
            geometric truth (geometric).
    """
    from vstrong.evaluation.report import write_report
    from vstrong.inference import Predictor

    config = config or EvalConfig()
    config.validate()
    out = Path(out)
    rig = Rig.open(log_dir, cameras)
    chosen, skipped = _cameras_with_truth(rig, config)
    predictor = Predictor.from_checkpoint(
        Path(checkpoint), autocast=config.autocast, backend=config.backend
    )
    if on_compiled is not None and predictor.encoder_backend is not None:
        on_compiled(predictor.encoder_backend)
    per_camera, scores = _score_cameras(chosen, predictor, config, progress)
    # The planning runs start at the first chosen camera's frames (the front one of the
    # standard rigs) and plan on every chosen camera's costmap of the frame group.
    log = chosen[0][0]
    pixel = scores.pixel.compute()
    cal = scores.calibration.compute()
    reference = scores.reference.compute().to_dict()
    others = group_views(rig, log.camera_name) if len(rig) > 1 else None
    runs = run_planning(log, predictor, config, progress=progress, others=others)
    metrics: dict[str, Any] = {**pixel.to_dict(), **cal.to_dict(), **planning_metrics(runs)}
    if scores.uncertainty is not None:
        metrics.update(scores.uncertainty.to_dict(scores.extra.get("novel_classes")))
    metrics.update(
        {
            "row_reference_auroc": reference["auroc"],
            "row_reference_ap": reference["ap"],
            **scores.extra,
            "planning_skipped": planning_skip_reason(log, config, runs),
            "frames_evaluated": sum(len(p) for _, p in chosen),
            "checkpoint": str(checkpoint),
            "log": str(log.root),
            "config": to_plain(config),
        }
    )
    if rig.meta.is_rig:
        metrics.update(_rig_metrics(rig, chosen, per_camera, skipped))
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "metrics.json", json.dumps(metrics, indent=2))
    write_report(
        out / "report.html",
        metrics,
        pixel,
        scores.frames,
        runs,
        log,
        grid=vehicle_grid(config.costmap),
        calibration=cal,
    )
    return metrics


__all__ = ["EvalConfig", "EvaluationError", "PlanningEvalConfig", "evaluate"]
