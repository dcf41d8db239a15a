"""MPPI planner configuration (defaults: the paper-scale K=1000, T=30)."""

from __future__ import annotations

import math
from dataclasses import dataclass

from vstrong.costmap.levels import DEFAULT_LETHAL_PROBABILITY, lethal_probability_problem
from vstrong.utils.config import ConfigFieldError


@dataclass(frozen=True)
class MPPIConfig:
    """MPPI over a costmap with a kinematic bicycle model."""

    num_samples: int = 1000
    """K, sampled control sequences per command."""
    horizon: int = 30
    """T, steps per sampled sequence (T * dt = 3 s look-ahead by default)."""
    dt: float = 0.1
    """Control step, seconds."""
    wheelbase: float = 2.5
    """Vehicle wheelbase, metres."""
    min_speed: float = 0.0
    """Lowest commanded speed, m/s."""
    max_speed: float = 3.0
    """Highest commanded speed, m/s."""
    max_steering: float = 0.5
    """Steering bound, radians."""
    cruise_speed: float = 2.0
    """Speed of the initial nominal sequence (and of the new last step after each shift)."""
    noise_std: tuple[float, float] = (1.0, 0.3)
    """Standard deviation of the sampled (speed, steering) perturbations; pytorch-mppi
    gets the covariance diag(std^2)."""
    lambda_: float = 1.0
    """MPPI temperature: larger explores more (weights exp(-cost / lambda))."""
    cost_weight: float = 10.0
    """Weight of the costmap term, per step: cost_weight * mean cost under the body."""
    goal_weight: float = 1.0
    """Weight of the progress term, per step: goal_weight * distance to the goal (m)."""
    terminal_weight: float = 5.0
    """Extra weight on the distance to the goal at the last state of a sample (makes
    progress beyond the horizon count); 0 disables it."""
    lethal_probability: float = DEFAULT_LETHAL_PROBABILITY
    """Cells with cost >= this are lethal, in (0, 1]: collisions, never driven into (a
    sampled sequence whose footprint may reach one costs +inf). The same number as the
    costmap's ``CostmapConfig.lethal_probability`` (the cells published as 100) and its
    default; set it from there (``evaluate`` does)."""
    lethal_threshold: float | None = None
    """Removed: the planner's lethal level is ``lethal_probability``, the costmap's one
    number, so a config that still sets this is refused (one line naming the
    replacement) rather than silently planning at another level than the map's."""
    lethal_penalty: float = 1000.0
    """Per-step penalty when a body circle comes within ``safety_margin`` of where it
    would be blocked by a lethal cell (soft: keeps the plan off the hard boundary)."""
    outside_cost: float = 0.7
    """Cost of any point outside the costmap and of unknown (NaN) cells in the running
    cost (bilinear lookups blend towards it at the border): costly, but not lethal
    unless ``unknown_lethal``."""
    unknown_lethal: bool = False
    """Treat unknown cells and points off the map as lethal (blocked) too. Off by
    default: unknown is -1 in the published grid, not the lethal 100."""
    vehicle_length: float = 3.5
    """Body length, metres (``VehicleGeometry.length``)."""
    vehicle_width: float = 1.9
    """Body width, metres."""
    rear_overhang: float = 0.5
    """Body extent behind the state's origin (the rear axle), metres."""
    footprint_circles: int = 3
    """The body is covered by this many equal circles along its length; the costmap is
    read at their centres and lethal cells are inflated by their radius."""
    safety_margin: float = 0.2
    """Soft clearance beyond the blocked zone (``lethal_penalty`` applies inside it),
    metres."""
    arc_steps: int = 4
    """Structured extra samples (see ``ArcSampler``): 2 * arc_steps + 1 steering angles
    from -max to +max, as arcs and swerves at two speeds (4 gives 34 of the K samples);
    0 disables them (plain MPPI)."""
    vectorised_rollout: bool = True
    """Roll all K x T states out in closed form and cost them in one batch instead of
    pytorch-mppi's per-step loop (several times faster on a CPU; same result up to
    float rounding)."""
    seed: int = 0
    """Seed of the planner's private random stream (the global torch RNG is untouched)."""
    num_threads: int | None = 1
    """torch threads inside ``command()`` (restored after); small-tensor work runs
    steadier on one thread. None leaves the setting alone."""

    def __post_init__(self) -> None:
        # ConfigFieldError is a UserError: the vehicle values come from log.yaml, and a bad
        # one must be reported as one line naming the key, not crash inside the rollout.
        if self.lethal_threshold is not None:
            raise ConfigFieldError(
                "lethal_threshold",
                "was replaced by lethal_probability (the costmap's "
                "CostmapConfig.lethal_probability, one lethal level for map and planner); "
                f"set that instead of lethal_threshold={self.lethal_threshold}",
            )
        problem = lethal_probability_problem(self.lethal_probability)
        if problem is not None:
            raise ConfigFieldError("lethal_probability", problem)
        for name in ("num_samples", "horizon", "footprint_circles"):
            if getattr(self, name) < 1:
                raise ConfigFieldError(name, f"must be >= 1, got {getattr(self, name)}")
        for name in (
            "dt",
            "wheelbase",
            "lambda_",
            "max_steering",
            "vehicle_length",
            "vehicle_width",
        ):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ConfigFieldError(name, f"must be a positive number, got {value}")
        if not self.min_speed <= self.max_speed:
            raise ConfigFieldError(
                "min_speed", f"must not exceed max_speed ({self.max_speed}), got {self.min_speed}"
            )
        if not 0.0 <= self.rear_overhang <= self.vehicle_length:
            raise ConfigFieldError(
                "rear_overhang",
                f"must be between 0 and vehicle_length ({self.vehicle_length}), "
                f"got {self.rear_overhang}",
            )
        if not self.safety_margin >= 0:
            raise ConfigFieldError("safety_margin", f"must be >= 0, got {self.safety_margin}")
        if len(self.noise_std) != 2 or not min(self.noise_std) > 0:
            raise ConfigFieldError(
                "noise_std", f"must be two positive numbers, got {self.noise_std}"
            )
        if self.arc_steps < 0:
            raise ConfigFieldError("arc_steps", f"must be >= 0, got {self.arc_steps}")
        if self.num_threads is not None and self.num_threads < 1:
            raise ConfigFieldError("num_threads", f"must be >= 1 or None, got {self.num_threads}")

    @property
    def circle_offsets(self) -> tuple[float, ...]:
        """x offsets (vehicle frame) of the footprint circle centres."""
        n = self.footprint_circles
        return tuple(
            -self.rear_overhang + self.vehicle_length * (2 * k + 1) / (2 * n) for k in range(n)
        )

    @property
    def circle_radius(self) -> float:
        """Radius of the circles covering the body rectangle."""
        half_seg = self.vehicle_length / (2 * self.footprint_circles)
        return float((half_seg**2 + (self.vehicle_width / 2) ** 2) ** 0.5)

    @property
    def step_sweep(self) -> float:
        """Farthest a point between two consecutive states' circle centres can be from
        the nearer of them, metres: half the most a centre moves in one step (speed times
        ``dt``, plus its offset times the largest yaw change) plus the arc's bulge. Added
        to the blocked radius so that the motion between checked states cannot reach a
        lethal cell either."""
        speed = max(abs(self.min_speed), abs(self.max_speed))
        if self.max_steering < 0.5 * math.pi:
            dyaw = min(math.pi, speed * math.tan(self.max_steering) / self.wheelbase * self.dt)
        else:
            dyaw = math.pi  # the steering bound does not bound the turn rate
        offset = max(abs(o) for o in self.circle_offsets)
        # A rotation by dyaw moves a centre at most offset * dyaw (the chord is shorter).
        travel = speed * self.dt + offset * dyaw
        return 0.5 * travel + offset * (1.0 - math.cos(0.5 * dyaw))
