"""MPPI planner (pytorch-mppi) over a costmap, and closed-loop rollouts."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch
from numpy.typing import ArrayLike, NDArray
from pytorch_mppi import MPPI
from pytorch_mppi.mppi import SpecificActionSampler

from vstrong.geometry import GridSpec
from vstrong.planning.config import MPPIConfig
from vstrong.planning.cost import CostmapCost
from vstrong.planning.dynamics import BicycleModel


class ArcSampler(SpecificActionSampler):
    """Deterministic extra samples: constant-steering arcs and swerves (steer one way
    for the first half of the horizon, back the other way for the second).

    White per-step noise averages out over a horizon, so plain MPPI rarely samples a
    sequence that leaves the nominal path far enough to get round an obstacle ahead and
    settles in front of it; a handful of structured sequences among the K samples
    fixes that local minimum cheaply (they replace the first samples, K stays fixed).
    """

    def __init__(self, config: MPPIConfig) -> None:
        super().__init__()
        T, d = config.horizon, config.max_steering
        steers = np.linspace(-d, d, 2 * config.arc_steps + 1)
        speeds = (config.cruise_speed, 0.5 * (config.cruise_speed + config.max_speed))
        seqs = []
        half = T // 2
        for v in speeds:
            for st in steers:
                seqs.append(np.tile([v, st], (T, 1)))
                if st != 0:
                    swerve = np.tile([v, st], (T, 1))
                    swerve[half:, 1] = -st
                    seqs.append(swerve)
        # Never more than half the samples: the rest stay random.
        self.actions = torch.tensor(np.asarray(seqs), dtype=torch.float32)[
            : config.num_samples // 2
        ]

    def sample_trajectories(self, state: torch.Tensor, info: object) -> torch.Tensor:
        return self.actions


class NoPathError(RuntimeError):
    """Every sampled control sequence would take the vehicle's footprint into a lethal
    cell: the planner has no path and does not drive in."""


class _BlockAwareMPPI(MPPI):
    """pytorch-mppi's MPPI with blocked (+inf cost) sequences weighted 0, and no update
    at all when every sequence is blocked (pytorch-mppi would compute inf - inf = NaN)."""

    def _compute_weighting(self, cost_total: torch.Tensor) -> torch.Tensor:
        if not bool(torch.isfinite(cost_total).any()):
            self.omega = torch.zeros_like(cost_total)
            return self.omega
        # exp(-(inf - finite min) / lambda) = 0: a blocked sequence gets no weight.
        return super()._compute_weighting(cost_total)


class _VectorisedMPPI(_BlockAwareMPPI):
    """pytorch-mppi's MPPI (sampling, bounding, control cost, weighting, update, shift)
    with the rollout replaced by the bicycle's closed-form sequence rollout and one
    batched cost over all K x T states: a handful of tensor ops per command instead of
    about 25 per horizon step, which is what dominates at K=1000, T=30 on a CPU."""

    def __init__(
        self, *args: object, model: BicycleModel, cost: CostmapCost, **kwargs: object
    ) -> None:
        super().__init__(*args, **kwargs)
        self._model = model
        self._cost_fn = cost

    def _compute_rollout_costs(
        self, perturbed_actions: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        K = perturbed_actions.shape[0]
        state = (
            self.state if self.state.shape == (K, self.nx) else self.state.view(1, -1).expand(K, -1)
        )
        actions = self.u_scale * perturbed_actions
        x, y, yaw = self._model.rollout_components(state, actions)
        # No (M, K, T, nx) states tensor: interleaving them costs more than the rollout;
        # pytorch-mppi keeps None then, as it does without a terminal cost.
        return self._cost_fn.total_components(x, y, yaw), None, None


class MPPIPlanner:
    """Model-predictive path integral control of a bicycle over a costmap.

    A thin owner of a ``pytorch_mppi.MPPI``: the dynamics is :class:`BicycleModel`, the
    running cost :class:`CostmapCost`, float32 on the CPU. **Lethal cells are
    collisions**: a sampled sequence whose footprint may reach a cell with cost >=
    ``config.lethal_probability`` costs +inf and gets no weight; when the weighted
    nominal sequence itself would reach one, the best unblocked sample replaces it; when
    every sample is blocked, :meth:`command` raises :class:`NoPathError` instead of
    driving in. With
    ``config.vectorised_rollout`` (default) the per-step rollout loop is replaced by the
    model's closed-form :meth:`BicycleModel.rollout` and one batched cost; False keeps
    pytorch-mppi's own loop (same result up to float rounding). Its random stream is private
    (seeded by ``seed`` or ``config.seed``), so runs are reproducible and the global
    torch RNG is left as it was.

    Args:
        costmap: (rows, cols) cost in [0, 1] on ``grid`` (NaN = ``outside_cost``).
        grid: the costmap's grid; states and goal are in its frame.
        goal_xy: (2,) goal position.
        config: planner settings.
        seed: overrides ``config.seed``.
    """

    def __init__(
        self,
        costmap: torch.Tensor | ArrayLike,
        grid: GridSpec,
        goal_xy: ArrayLike,
        config: MPPIConfig | None = None,
        seed: int | None = None,
    ) -> None:
        self.config = cfg = config or MPPIConfig()
        self.model = BicycleModel(
            wheelbase=cfg.wheelbase,
            dt=cfg.dt,
            min_speed=cfg.min_speed,
            max_speed=cfg.max_speed,
            max_steering=cfg.max_steering,
        )
        self.cost = CostmapCost(costmap, grid, goal_xy, cfg)
        gen = torch.Generator().manual_seed(cfg.seed if seed is None else int(seed))
        # Private stream: pytorch-mppi draws from the global RNG, so command() swaps this
        # state in and out (a few microseconds).
        with torch.random.fork_rng(devices=[]):
            torch.set_rng_state(gen.get_state())
            std = torch.tensor(cfg.noise_std, dtype=torch.float32)
            u_init = torch.tensor([cfg.cruise_speed, 0.0], dtype=torch.float32)
            cls: type[MPPI] = _BlockAwareMPPI
            extra: dict[str, object] = {}
            if cfg.vectorised_rollout:
                cls, extra = _VectorisedMPPI, {"model": self.model, "cost": self.cost}
            self.mppi = cls(
                self._dynamics,
                self.cost,
                nx=3,
                noise_sigma=torch.diag(std**2),
                num_samples=cfg.num_samples,
                horizon=cfg.horizon,
                lambda_=cfg.lambda_,
                u_min=self.model.u_min,
                u_max=self.model.u_max,
                u_init=u_init,
                U_init=u_init.repeat(cfg.horizon, 1),
                # The terminal term lives in the step-dependent running cost, so MPPI
                # does not have to store all K x T states.
                step_dependent_dynamics=True,
                specific_action_sampler=ArcSampler(cfg) if cfg.arc_steps > 0 else None,
                **extra,
            )
            self._rng_state = torch.get_rng_state()

    def _dynamics(self, state: torch.Tensor, control: torch.Tensor, t: int) -> torch.Tensor:
        return self.model(state, control)

    @property
    def grid(self) -> GridSpec:
        return self.cost.grid

    def set_costmap(self, costmap: torch.Tensor | ArrayLike, grid: GridSpec | None = None) -> None:
        """Replace the costmap (the nominal control sequence is kept: warm start)."""
        self.cost.set_costmap(costmap, grid or self.cost.grid)

    def set_goal(self, goal_xy: ArrayLike) -> None:
        self.cost.set_goal(goal_xy)

    def reset(self) -> None:
        """Forget the nominal sequence (back to straight driving at cruise speed)."""
        u_init = torch.tensor([self.config.cruise_speed, 0.0], dtype=torch.float32)
        self.mppi.U = u_init.repeat(self.config.horizon, 1)

    def command(self, state: ArrayLike) -> NDArray[np.float32]:
        """The control (speed, steering) (2,) to apply now, from state (3,) x, y, yaw:
        the first of a sequence whose footprint reaches no lethal cell.

        Raises:
            NoPathError: every sampled sequence is blocked.
        """
        s = torch.as_tensor(np.asarray(state, dtype=np.float32))
        threads = torch.get_num_threads()
        n = self.config.num_threads
        if n is not None and n != threads:
            torch.set_num_threads(n)
        try:
            with torch.random.fork_rng(devices=[]), torch.no_grad():
                torch.set_rng_state(self._rng_state)
                self.mppi.command(s)
                self._rng_state = torch.get_rng_state()
                u = self._unblocked_first_action(s)
        finally:
            if n is not None and n != threads:
                torch.set_num_threads(threads)
        lo, hi = self.model.u_min, self.model.u_max
        return torch.clamp(u, lo, hi).numpy().astype(np.float32)

    def _unblocked_first_action(self, state: torch.Tensor) -> torch.Tensor:
        """The nominal sequence's first control, after making the nominal sequence one
        that is not blocked: MPPI's weighted mean of unblocked samples can still pass
        through a lethal cell (the mean of going left and right round it is straight
        into it), and then the lowest-cost unblocked sample is used instead.

        Every sample blocked is "no path" even if the nominal sequence is not: the
        vehicle can always stand still (speed is commanded directly), so a sequence
        that is safe only by barely moving is no way to the goal."""
        m = self.mppi
        costs = m.cost_total
        if costs is None or not bool(torch.isfinite(costs).any()):
            raise NoPathError(
                "no path: every sampled control sequence would take the footprint into a "
                f"lethal cell (cost >= {self.config.lethal_probability:g})"
            )
        x, y, yaw = self.model.rollout_components(state, m.U[None])
        if bool(self.cost.blocked_components(x, y, yaw)[0]):
            m.U = m.perturbed_action[int(torch.argmin(costs))].clone()
        return m.U[0]

    def nominal_rollout(self, state: ArrayLike) -> NDArray[np.float32]:
        """(T, 3) states of the current nominal control sequence from ``state``."""
        s = torch.as_tensor(np.asarray(state, dtype=np.float32))[None]
        out = []
        with torch.no_grad():
            for u in self.mppi.U:
                s = self.model(s, u[None])
                out.append(s[0])
        return torch.stack(out).numpy()

    def step(self, state: ArrayLike, control: ArrayLike) -> NDArray[np.float64]:
        """The model's next state (3,) (float64 for accumulation over long rollouts)."""
        s = torch.as_tensor(np.asarray(state, dtype=np.float64))[None]
        u = torch.as_tensor(np.asarray(control, dtype=np.float64))[None]
        return self.model(s, u)[0].numpy()


@dataclass(frozen=True)
class Rollout:
    """An executed closed-loop run."""

    path: NDArray[np.float64]
    """(N, 3) x, y, yaw, from the start state (N = steps + 1)."""
    controls: NDArray[np.float32]
    """(steps, 2) applied (speed, steering)."""
    reached: bool
    """The goal was within ``goal_tolerance`` before ``max_steps``."""
    steps: int
    """Controls applied."""
    blocked: bool = False
    """The run stopped because the planner found no path (:class:`NoPathError`: every
    sequence would reach a lethal cell); ``reached`` is then False."""


CostUpdate = Callable[
    [int, NDArray[np.float64]], "tuple[torch.Tensor | ArrayLike, GridSpec] | None"
]
"""``(step, state) -> (costmap, grid)`` to replace the planner's costmap before that
step's command, or None to keep it."""


def rollout_closed_loop(
    planner: MPPIPlanner,
    start_state: ArrayLike,
    goal_xy: ArrayLike,
    cost_update: CostUpdate | None = None,
    max_steps: int = 300,
    goal_tolerance: float = 1.0,
) -> Rollout:
    """Drive: command, apply the first control through the planner's model, replan.

    Stops when the (x, y) of the state is within ``goal_tolerance`` of the goal
    (``reached``), after ``max_steps`` controls, or where the planner finds no path
    (``blocked``: it stops rather than drive into a lethal cell). The world is the
    planner's own model (a perfect-model simulation); pass ``cost_update`` to feed new
    costmaps as the vehicle moves (e.g. a :class:`~vstrong.costmap.RollingCostmap`).

    Args:
        planner: a configured planner (its goal is set to ``goal_xy``).
        start_state: (3,) x, y, yaw in the planner's grid frame.
        goal_xy: (2,) goal.
        cost_update: optional per-step costmap source.
        max_steps: step limit.
        goal_tolerance: metres.

    Returns:
        Rollout with the executed path.
    """
    goal = np.asarray(goal_xy, dtype=np.float64)[:2]
    planner.set_goal(goal)
    state = np.asarray(start_state, dtype=np.float64).reshape(3)
    path = [state.copy()]
    controls: list[NDArray[np.float32]] = []
    reached = bool(np.hypot(*(state[:2] - goal)) <= goal_tolerance)
    blocked = False
    while not reached and len(controls) < max_steps:
        if cost_update is not None:
            update = cost_update(len(controls), state)
            if update is not None:
                planner.set_costmap(*update)
        try:
            u = planner.command(state)
        except NoPathError:
            blocked = True
            break
        state = planner.step(state, u)
        path.append(state.copy())
        controls.append(u)
        reached = bool(np.hypot(*(state[:2] - goal)) <= goal_tolerance)
    return Rollout(
        path=np.asarray(path),
        controls=np.asarray(controls, dtype=np.float32).reshape(-1, 2),
        reached=reached,
        steps=len(controls),
        blocked=blocked,
    )
