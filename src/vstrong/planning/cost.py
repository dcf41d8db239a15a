"""Running cost over a costmap: bilinear lookup (torch grid_sample) plus goal progress;
lethal cells are collisions (+inf)."""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import numpy as np
import torch
from numpy.typing import ArrayLike
from scipy.ndimage import distance_transform_edt
from torch.nn.functional import grid_sample

from vstrong.costmap.levels import lethal_mask
from vstrong.geometry import GridSpec
from vstrong.planning.config import MPPIConfig


def _normaliser(grid: GridSpec) -> tuple[float, float, float, float]:
    """(sx, bx, sy, by) with grid_sample coordinates gx = sx * x + bx, gy = sy * y + by.

    grid_sample with align_corners=False puts -1 / +1 at the outer edges of the first /
    last cells, which is exactly GridSpec's layout (columns along x, rows along y)."""
    rows, cols = grid.shape
    sx = 2.0 / (grid.resolution * cols)
    sy = 2.0 / (grid.resolution * rows)
    return sx, -1.0 - sx * grid.origin[0], sy, -1.0 - sy * grid.origin[1]


def bilinear_lookup(
    maps: torch.Tensor, grid: GridSpec, xy: torch.Tensor, outside: float | Sequence[float] = 1.0
) -> torch.Tensor:
    """Bilinear values of grid maps at world points.

    Cell values sit at cell centres; between centres values blend linearly; beyond the
    outermost centres they blend towards ``outside``, and further than half a cell
    outside the grid the value is ``outside`` itself.

    Args:
        maps: (rows, cols) or (C, rows, cols) float tensor on ``grid``.
        grid: the maps' grid.
        xy: (..., 2) world points.
        outside: value(s) outside the grid (one per channel, or one for all).

    Returns:
        (...,) for a 2-D ``maps``, else (..., C); dtype of ``maps``.
    """
    single = maps.dim() == 2
    m = maps[None] if single else maps
    c = m.shape[0]
    out = torch.as_tensor(outside, dtype=m.dtype).reshape(-1)
    out = out.expand(c) if out.numel() == 1 else out
    sx, bx, sy, by = _normaliser(grid)
    lead = xy.shape[:-1]
    g = xy.reshape(1, 1, -1, 2).to(m.dtype)
    g = torch.stack((g[..., 0] * sx + bx, g[..., 1] * sy + by), dim=-1)
    # Zero padding of (map - outside), plus outside, = padding with the outside value.
    shifted = (m - out[:, None, None])[None]
    v = grid_sample(shifted, g, mode="bilinear", padding_mode="zeros", align_corners=False)
    v = v[0, :, 0].T + out  # (N, C)
    v = v.reshape(*lead, c)
    return v[..., 0] if single else v


def inflate_lethal(lethal: ArrayLike, grid: GridSpec, radius: float) -> np.ndarray:
    """(rows, cols) float32 1 where a cell centre is within ``radius`` metres of a lethal
    cell's centre (the cell itself included), else 0."""
    lethal = np.asarray(lethal, dtype=bool)
    if not lethal.any():
        return np.zeros(lethal.shape, dtype=np.float32)
    dist = distance_transform_edt(~lethal) * grid.resolution
    return (dist <= radius).astype(np.float32)


class CostmapCost:
    """The planner's running cost, a callable ``(state (K, 3), control (K, 2)) -> (K,)``.

    For each sampled state the body is covered by ``config.footprint_circles`` (n)
    circles along its length, centred at p_1..p_n; the cost is::

        cost_weight * (1/n) sum_k c(p_k)          # mean costmap value under the body
      + lethal_penalty * sum_k L(p_k)             # per circle near the blocked zone
      + goal_weight * |(x, y) - goal|             # progress towards the goal
      (+ terminal_weight * |(x, y) - goal| at the last horizon step)

    and **+inf when any circle centre is in the blocked zone** B, so such a state, and
    every sequence through it, is never chosen (MPPI weights exp(-inf) = 0).

    c is the bilinear costmap (``outside_cost`` off the map and for NaN cells). Lethal
    cells are those :func:`vstrong.costmap.levels.lethal_mask` calls lethal at
    ``config.lethal_probability`` (the cells the costmap publishes as 100; with
    ``unknown_lethal`` also NaN cells and everything off the map). B is the lethal cells
    inflated by :attr:`blocked_radius` = circle radius + sqrt(2) * resolution +
    ``config.step_sweep`` and read at the cell containing each circle centre: the
    circles cover the body rectangle, a point is within resolution / sqrt(2) of its
    cell's centre, and a cell centre within resolution / sqrt(2) of every point of that
    cell, so a circle centre outside B keeps the body off every lethal cell, at the state
    and along the motion to the next state (``step_sweep``). The test is conservative by
    at most sqrt(2) * resolution + ``step_sweep`` (about 0.5 m at 0.2 m cells). L is the
    bilinear indicator of the lethal cells inflated by :attr:`blocked_radius` +
    ``safety_margin``: a soft penalty that keeps plans off B's edge.

    The two bilinear maps are pre-combined into one weighted layer
    ``cost_weight / n * c + lethal_penalty * L`` (bilinear interpolation is linear), so
    each step costs one bilinear ``grid_sample`` over the K n circle centres, plus one
    nearest one for B when the map has lethal cells.
    """

    def __init__(
        self,
        costmap: torch.Tensor | ArrayLike,
        grid: GridSpec,
        goal_xy: ArrayLike,
        config: MPPIConfig | None = None,
    ) -> None:
        self.config = config or MPPIConfig()
        self._offsets = torch.tensor(self.config.circle_offsets, dtype=torch.float32)
        self._gbuf: dict[int, torch.Tensor] = {}
        self.set_goal(goal_xy)
        self.set_costmap(costmap, grid)

    def set_goal(self, goal_xy: ArrayLike) -> None:
        """Change the goal (world x, y)."""
        self.goal = torch.as_tensor(np.asarray(goal_xy, dtype=np.float32)[:2])

    def set_costmap(self, costmap: torch.Tensor | ArrayLike, grid: GridSpec) -> None:
        """Replace the costmap (rows, cols) and its grid (e.g. a new frame)."""
        cfg = self.config
        raw = costmap.detach().cpu().numpy() if torch.is_tensor(costmap) else np.asarray(costmap)
        if raw.shape != grid.shape:
            raise ValueError(f"costmap {raw.shape} does not match grid {grid.shape}")
        unknown = ~np.isfinite(raw)
        lethal = lethal_mask(raw, cfg.lethal_probability)
        if cfg.unknown_lethal:
            lethal |= unknown
        c = np.where(unknown, cfg.outside_cost, raw).astype(np.float32)
        self.grid = grid
        self.costmap = torch.from_numpy(c)
        """(rows, cols) the costmap as used (unknown replaced by ``outside_cost``)."""
        self.lethal = torch.from_numpy(lethal)
        """(rows, cols) bool, the lethal cells."""
        self.blocked_radius = cfg.circle_radius + math.sqrt(2.0) * grid.resolution + cfg.step_sweep
        """Metres from a lethal cell's centre within which a circle centre is blocked."""
        # Inflated on a grid padded by the radius: a centre just off the map can still
        # reach a lethal cell at its edge.
        pad = math.ceil(self.blocked_radius / grid.resolution)
        padded = np.pad(lethal, pad, constant_values=cfg.unknown_lethal)
        # 1 where a circle centre is blocked (+inf cost), else 0, on the padded grid.
        blocked = inflate_lethal(padded, grid, self.blocked_radius)
        rows, cols = grid.shape
        self.inflated_lethal = torch.from_numpy(
            inflate_lethal(lethal, grid, self.blocked_radius + cfg.safety_margin)
        )
        """(rows, cols) 1 inside the soft (penalised) zone."""
        n = cfg.footprint_circles
        layer = cfg.cost_weight / n * self.costmap + cfg.lethal_penalty * self.inflated_lethal
        # Off the map: outside_cost, and lethal (penalised and blocked) only if unknown is.
        off_lethal = float(cfg.unknown_lethal)
        outside = cfg.cost_weight / n * cfg.outside_cost + cfg.lethal_penalty * off_lethal
        # grid_sample reads (layer - outside) with zero padding; the outside value comes
        # back as one constant per sample (n circles). Both layers live on the padded
        # grid (the cost layer padded with zeros, which is what grid_sample's zero padding
        # reads anyway), so one set of circle coordinates serves both lookups.
        self._layer = torch.nn.functional.pad(layer - outside, (pad, pad, pad, pad))[None, None]
        self._const = float(n * outside)
        self._blocked_layer = torch.from_numpy(blocked - off_lethal)[None, None].contiguous()
        self._blocked_off = off_lethal
        self._any_blocked = bool(lethal.any()) or cfg.unknown_lethal
        res = grid.resolution
        padded_grid = GridSpec(
            origin=(grid.origin[0] - pad * res, grid.origin[1] - pad * res),
            resolution=res,
            shape=(rows + 2 * pad, cols + 2 * pad),
        )
        sx, bx, sy, by = _normaliser(padded_grid)
        self._sxy, self._bxy = (sx, sy), (bx, by)
        # Circle offsets pre-scaled into grid_sample units, (n, 1) per axis.
        self._offsets_x = (self._offsets * sx)[:, None]
        self._offsets_y = (self._offsets * sy)[:, None]

    def __call__(
        self, state: torch.Tensor, control: torch.Tensor | None = None, t: int | None = None
    ) -> torch.Tensor:
        """(K,) running cost of states (K, 3). ``control`` is unused (pytorch-mppi adds
        its own control cost); at the last horizon step ``t == horizon - 1`` the
        terminal term is added (folded in here so pytorch-mppi need not store every
        sampled state)."""
        cfg = self.config
        w_goal = cfg.goal_weight
        if t is not None and t == cfg.horizon - 1:
            w_goal += cfg.terminal_weight
        return self._cost(state, w_goal)

    def total(self, states: torch.Tensor) -> torch.Tensor:
        """(K,) summed running cost of whole trajectories (K, T, 3), the terminal term
        at the last step included: the same as calling the cost at every step t."""
        return self.total_components(states[..., 0], states[..., 1], states[..., 2])

    def total_components(self, x: torch.Tensor, y: torch.Tensor, yaw: torch.Tensor) -> torch.Tensor:
        """:meth:`total` from (K, T) x, y, yaw (e.g. ``BicycleModel.rollout_components``)."""
        k, T = x.shape
        cfg = self.config
        c = self._cost_flat(x.reshape(-1), y.reshape(-1), yaw.reshape(-1), cfg.goal_weight)
        c = c.view(k, T).sum(dim=1)
        if cfg.terminal_weight:
            last = torch.hypot(x[:, -1] - self.goal[0], y[:, -1] - self.goal[1])
            c.add_(last, alpha=cfg.terminal_weight)
        return c

    def _cost(self, state: torch.Tensor, w_goal: float) -> torch.Tensor:
        return self._cost_flat(state[:, 0], state[:, 1], state[:, 2], w_goal)

    def blocked_components(
        self, x: torch.Tensor, y: torch.Tensor, yaw: torch.Tensor
    ) -> torch.Tensor:
        """(K,) bool: which of K trajectories, given as (K, T) x, y, yaw, have a state
        in the blocked zone (their cost is +inf)."""
        k, T = x.shape
        if not self._any_blocked:
            return torch.zeros(k, dtype=torch.bool)
        x, y, yaw = x.reshape(-1).float(), y.reshape(-1).float(), yaw.reshape(-1).float()
        return self._blocked_at(self._circle_grid(x, y, yaw)).view(k, T).any(dim=1)

    def _circle_grid(self, x: torch.Tensor, y: torch.Tensor, yaw: torch.Tensor) -> torch.Tensor:
        """(1, n, N, 2) grid_sample coordinates of the circle centres of N float32 states."""
        sx, sy = self._sxy
        bx, by = self._bxy
        # Written straight into an (1, n, N, 2) buffer: the contiguous N axis keeps every
        # op vectorised.
        g = self._grid_buffer(x.shape[0])
        torch.addcmul(
            x.mul(sx).add_(bx)[None], self._offsets_x, torch.cos(yaw)[None], out=g[0, :, :, 0]
        )
        torch.addcmul(
            y.mul(sy).add_(by)[None], self._offsets_y, torch.sin(yaw)[None], out=g[0, :, :, 1]
        )
        return g

    def _blocked_at(self, g: torch.Tensor) -> torch.Tensor:
        """(N,) bool: a circle centre of ``g`` (1, n, N, 2) lies in a blocked cell (the
        cell containing it: nearest-centre lookup)."""
        b = grid_sample(
            self._blocked_layer, g, mode="nearest", padding_mode="zeros", align_corners=False
        )[0, 0]  # (n, N)
        return b.amax(dim=0) + self._blocked_off > 0.5

    def _cost_flat(
        self, x: torch.Tensor, y: torch.Tensor, yaw: torch.Tensor, w_goal: float
    ) -> torch.Tensor:
        """(N,) cost of N states given as (N,) x, y, yaw (computed in float32); +inf for
        a blocked state."""
        if x.dtype != torch.float32:
            x, y, yaw = x.float(), y.float(), yaw.float()
        n = self._offsets.shape[0]
        g = self._circle_grid(x, y, yaw)
        v = grid_sample(self._layer, g, mode="bilinear", padding_mode="zeros", align_corners=False)[
            0, 0
        ]  # (n, N)
        out = v.sum(dim=0) if n > 1 else v[0].clone()
        out.add_(torch.hypot(x - self.goal[0], y - self.goal[1]), alpha=w_goal)
        out.add_(self._const)
        if self._any_blocked:
            out.masked_fill_(self._blocked_at(g), math.inf)
        return out

    def _grid_buffer(self, N: int) -> torch.Tensor:
        buf = self._gbuf.get(N)
        if buf is None:
            if len(self._gbuf) > 4:
                self._gbuf.clear()
            buf = self._gbuf[N] = torch.empty(1, self._offsets.shape[0], N, 2)
        return buf


def make_running_cost(
    costmap: torch.Tensor | ArrayLike,
    grid: GridSpec,
    goal_xy: ArrayLike,
    config: MPPIConfig | None = None,
) -> Callable[[torch.Tensor, torch.Tensor], torch.Tensor]:
    """The running cost ``(state (K, 3), control (K, 2)) -> (K,)`` of :class:`CostmapCost`."""
    return CostmapCost(costmap, grid, goal_xy, config)
