"""Kinematic bicycle model as a batched torch callable (pytorch-mppi's dynamics)."""

from __future__ import annotations

from dataclasses import dataclass

import torch


@dataclass(frozen=True)
class BicycleModel:
    """Kinematic bicycle about the rear axle: state (x, y, yaw), control (speed, steering).

    One step of ``dt`` with speed v and steering angle delta (both clamped to their
    bounds first) turns by ``dyaw = v tan(delta) / wheelbase * dt`` and moves ``v dt``
    along the *mid-step* heading ``yaw + dyaw / 2`` (second-order accurate, and exact
    for straight driving), so a planner's rollouts do not drift from a finer simulation.
    Yaw is not wrapped (a continuous heading is easier for costs and plots).
    """

    wheelbase: float = 2.5
    """Axle distance, metres (the log's ``VehicleGeometry.wheelbase``)."""
    dt: float = 0.1
    """Step, seconds."""
    min_speed: float = 0.0
    """Lowest speed, m/s (0: no reversing, as an off-road expert drives)."""
    max_speed: float = 3.0
    """Highest speed, m/s."""
    max_steering: float = 0.5
    """Steering bound, radians (symmetric)."""

    def __post_init__(self) -> None:
        if not (self.wheelbase > 0 and self.dt > 0):
            raise ValueError("wheelbase and dt must be positive")
        if not self.min_speed <= self.max_speed:
            raise ValueError("min_speed must not exceed max_speed")
        if not self.max_steering > 0:
            raise ValueError("max_steering must be positive")
        # Cached bound tensors (not fields): one clamp per step instead of two.
        object.__setattr__(self, "_bounds", (self.u_min, self.u_max))

    @property
    def u_min(self) -> torch.Tensor:
        """(2,) lower control bounds (speed, steering), float32."""
        return torch.tensor([self.min_speed, -self.max_steering], dtype=torch.float32)

    @property
    def u_max(self) -> torch.Tensor:
        """(2,) upper control bounds, float32."""
        return torch.tensor([self.max_speed, self.max_steering], dtype=torch.float32)

    def __call__(self, state: torch.Tensor, control: torch.Tensor) -> torch.Tensor:
        """Next states.

        Args:
            state: (K, 3) x, y, yaw.
            control: (K, 2) speed (m/s), steering (rad); clamped to the bounds.

        Returns:
            (K, 3) states after ``dt``, same dtype as ``state``.
        """
        lo, hi = self._bounds
        if lo.dtype != control.dtype:
            lo, hi = lo.to(control.dtype), hi.to(control.dtype)
        u = torch.clamp(control, lo, hi)
        v, delta = u[:, 0], u[:, 1]
        vdt = v * self.dt
        dyaw = torch.tan(delta).mul_(vdt).mul_(1.0 / self.wheelbase)
        heading = torch.add(state[:, 2], dyaw, alpha=0.5)
        # Fewer, fused ops: this runs K x T times per command.
        return torch.stack(
            (
                torch.addcmul(state[:, 0], vdt, torch.cos(heading)),
                torch.addcmul(state[:, 1], vdt, torch.sin(heading)),
                state[:, 2] + dyaw,
            ),
            dim=1,
        )

    def rollout(self, state: torch.Tensor, controls: torch.Tensor) -> torch.Tensor:
        """All states of control sequences at once, without a loop over time.

        The model's step is integrable in closed form along a sequence: the yaw after
        step t is ``yaw0 + cumsum(dyaw)``, the mid-step heading is that minus
        ``dyaw / 2``, and the position is ``p0 + cumsum(v dt [cos, sin](heading))``.
        Equal to iterating :meth:`__call__` up to float rounding of the cumulative
        sums (about 1e-6 relative in float32).

        Args:
            state: (K, 3) or (3,) start states.
            controls: (K, T, 2) speed, steering; clamped to the bounds.

        Returns:
            (K, T, 3) the states after each step.
        """
        return torch.stack(self.rollout_components(state, controls), dim=-1)

    def rollout_components(
        self, state: torch.Tensor, controls: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """:meth:`rollout` as three contiguous (K, T) tensors x, y, yaw (no interleaving
        copy, which costs more than the arithmetic at K x T = 30000)."""
        lo, hi = self._bounds
        if lo.dtype != controls.dtype:
            lo, hi = lo.to(controls.dtype), hi.to(controls.dtype)
        u = torch.clamp(controls, lo, hi)
        vdt = u[..., 0] * self.dt
        dyaw = torch.tan(u[..., 1]).mul_(vdt).mul_(1.0 / self.wheelbase)
        s0 = state.reshape(-1, 3)
        yaw = torch.cumsum(dyaw, dim=1).add_(s0[:, 2:3])
        heading = torch.add(yaw, dyaw, alpha=-0.5)
        x = torch.cumsum(vdt * torch.cos(heading), dim=1).add_(s0[:, 0:1])
        y = torch.cumsum(vdt.mul_(torch.sin(heading)), dim=1).add_(s0[:, 1:2])
        return x, y, yaw
