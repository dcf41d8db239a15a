import math

import numpy as np
import pytest
import torch

from vstrong.costmap import CostmapConfig
from vstrong.geometry import GridSpec
from vstrong.planning import (
    BicycleModel,
    CostmapCost,
    MPPIConfig,
    MPPIPlanner,
    NoPathError,
    bilinear_lookup,
    collision_rate,
    densify_path,
    first_collision,
    footprint_collides,
    inflate_lethal,
    make_running_cost,
    path_length,
    path_length_ratio,
    rollout_closed_loop,
    success_rate,
)
from vstrong.utils.config import ConfigFieldError

from ._reference import rect_hits_cell

L, WID, REAR = 3.5, 1.9, 0.5


# ---------------------------------------------------------------- dynamics


def test_bicycle_straight_and_arc():
    m = BicycleModel(wheelbase=2.0, dt=0.1, max_speed=5.0, max_steering=0.6)
    s = torch.tensor([[0.0, 0.0, 0.0], [1.0, 2.0, math.pi / 2]])
    u = torch.tensor([[2.0, 0.0], [10.0, 0.0]])  # second speed is clamped to 5
    nxt = m(s, u)
    torch.testing.assert_close(nxt, torch.tensor([[0.2, 0.0, 0.0], [1.0, 2.5, math.pi / 2]]))
    # Constant steering traces a circle of radius L / tan(delta) about the rear axle.
    delta = 0.3
    r = 2.0 / math.tan(delta)
    st = torch.zeros(1, 3, dtype=torch.float64)
    for _ in range(200):
        st = m(st, torch.tensor([[1.0, delta]], dtype=torch.float64))
    x, y = st[0, 0].item(), st[0, 1].item()
    assert math.hypot(x, y - r) == pytest.approx(r, rel=1e-3)
    # Steering is clamped to the bound.
    a = m(torch.zeros(1, 3), torch.tensor([[1.0, 5.0]]))
    b = m(torch.zeros(1, 3), torch.tensor([[1.0, 0.6]]))
    torch.testing.assert_close(a, b)
    assert st.dtype == torch.float64


def test_vectorised_rollout_equals_stepping():
    m = BicycleModel(wheelbase=2.5, dt=0.1)
    g = torch.Generator().manual_seed(0)
    u = torch.rand(64, 30, 2, generator=g) * torch.tensor([4.0, 1.4]) - torch.tensor([0.5, 0.7])
    s0 = torch.tensor([1.0, -2.0, 0.4])
    fast = m.rollout(s0, u)
    s, ref = s0.expand(64, 3), []
    for t in range(30):
        s = m(s, u[:, t])
        ref.append(s)
    torch.testing.assert_close(fast, torch.stack(ref, dim=1), atol=1e-5, rtol=0)
    grid = GridSpec(origin=(-20.0, -20.0), resolution=0.2, shape=(200, 200))
    # Below the lethal probability: the totals stay finite, so they are compared.
    c = 0.49 * np.random.default_rng(0).random(grid.shape).astype(np.float32)
    cost = CostmapCost(c, grid, (5.0, 1.0), MPPIConfig(horizon=30))
    per_step = sum(cost(fast[:, t], None, t) for t in range(30))
    torch.testing.assert_close(cost.total(fast), per_step, rtol=1e-5, atol=1e-3)


# ---------------------------------------------------------------- bilinear lookup


def test_bilinear_lookup_known_answers():
    grid = GridSpec(origin=(0.0, 0.0), resolution=1.0, shape=(2, 3))
    m = torch.tensor([[0.0, 1.0, 2.0], [10.0, 11.0, 12.0]])
    xy = torch.tensor(
        [
            [0.5, 0.5],  # centre of cell (0, 0)
            [2.5, 1.5],  # centre of cell (1, 2)
            [1.0, 0.5],  # midway between (0, 0) and (0, 1)
            [1.0, 1.0],  # centre of the four cells (0,0),(0,1),(1,0),(1,1)
            [10.0, 10.0],  # far outside
            [0.0, 0.5],  # on the left edge: half cell (0, 0), half outside
        ]
    )
    v = bilinear_lookup(m, grid, xy, outside=100.0)
    torch.testing.assert_close(v, torch.tensor([0.0, 12.0, 0.5, 5.5, 100.0, 50.0]))
    # Multi-channel with per-channel outside values.
    mm = torch.stack([m, -m])
    vv = bilinear_lookup(mm, grid, xy[:2], outside=[7.0, -7.0])
    torch.testing.assert_close(vv, torch.tensor([[0.0, -0.0], [12.0, -12.0]]))


def test_bilinear_matches_naive_interpolation():
    rng = np.random.default_rng(0)
    grid = GridSpec(origin=(-2.0, 3.0), resolution=0.5, shape=(7, 9))
    m = rng.random(grid.shape).astype(np.float32)
    pts = rng.uniform([-1.6, 3.4], [1.9, 5.9], size=(50, 2))  # strictly between centres
    got = bilinear_lookup(torch.from_numpy(m), grid, torch.from_numpy(pts).float()).numpy()
    rc = grid.world_to_continuous(pts)
    r0, c0 = np.floor(rc).astype(int).T
    fr, fc = (rc - np.floor(rc)).T
    ref = (
        m[r0, c0] * (1 - fr) * (1 - fc)
        + m[r0, c0 + 1] * (1 - fr) * fc
        + m[r0 + 1, c0] * fr * (1 - fc)
        + m[r0 + 1, c0 + 1] * fr * fc
    )
    np.testing.assert_allclose(got, ref, atol=1e-5)


def test_running_cost_terms():
    grid = GridSpec(origin=(-10.0, -10.0), resolution=0.5, shape=(40, 40))
    c = np.zeros(grid.shape, np.float32)
    c[:, 30:] = 0.4  # x >= 5 costs 0.4 (below the lethal probability 0.5: graded)
    cfg = MPPIConfig(cost_weight=2.0, goal_weight=1.0, lethal_penalty=1000.0, terminal_weight=0)
    cost = make_running_cost(c, grid, (3.0, 4.0), cfg)
    assert isinstance(cost, CostmapCost)
    s = torch.tensor([[0.0, 0.0, 0.0], [0.0, 4.0, 0.0], [7.0, 0.0, 0.0]])
    out = cost(s, torch.zeros(3, 2))
    torch.testing.assert_close(
        out, torch.tensor([5.0, 3.0, 2 * 0.4 + math.hypot(4, 4)]), atol=1e-4, rtol=0
    )
    # Terminal term at the last step.
    cfg2 = MPPIConfig(terminal_weight=5.0, goal_weight=1.0, horizon=10)
    cost2 = CostmapCost(c, grid, (3.0, 4.0), cfg2)
    assert cost2(s[:1], None, 9).item() == pytest.approx(cost2(s[:1], None, 0).item() + 25.0)
    # A lethal cell under the front circle: a collision, +inf.
    c3 = c.copy()
    c3[20, 24] = 1.0  # cell centre (2.25, 0.25)
    cost3 = CostmapCost(c3, grid, (3.0, 4.0), cfg)
    assert math.isinf(cost3(s[:1]).item())
    # Heading away from the cell with the rear circle on a cell centre 2.5 m from it:
    # beyond the blocked radius (2.05 m at 0.5 m cells), within safety_margin (0.6 here)
    # of it, so penalised but finite; one cell (0.5 m) closer it is blocked.
    cfg_soft = MPPIConfig(
        cost_weight=2.0, goal_weight=1.0, lethal_penalty=1000.0, terminal_weight=0,
        safety_margin=0.6,
    )  # fmt: skip
    cost_soft = CostmapCost(c3, grid, (3.0, 4.0), cfg_soft)
    assert 2.0 < cost_soft.blocked_radius < 2.5 < cost_soft.blocked_radius + 0.6
    rear = cfg_soft.circle_offsets[0]
    assert 900 < cost_soft(torch.tensor([[4.75 - rear, 0.25, 0.0]])).item() < math.inf
    assert math.isinf(cost_soft(torch.tensor([[4.25 - rear, 0.25, 0.0]])).item())
    assert cost3(torch.tensor([[-8.0, -8.0, 0.0]])).item() < 50
    # Off the map: outside_cost (0.7 by default; unknown is costly, not lethal).
    far = torch.tensor([[100.0, 4.0, 0.0]])
    assert cost3(far).item() == pytest.approx(2.0 * 0.7 + 97.0, abs=1e-3)
    nan_map = c.copy()
    nan_map[:, :] = np.nan
    assert CostmapCost(nan_map, grid, (3.0, 4.0), cfg)(s[:1]).item() == pytest.approx(
        2.0 * 0.7 + 5.0, abs=1e-3
    )
    # unknown_lethal: off the map and unknown cells are lethal too.
    lethal_out = CostmapCost(c3, grid, (3.0, 4.0), MPPIConfig(unknown_lethal=True))
    assert math.isinf(lethal_out(far).item())
    assert math.isinf(CostmapCost(nan_map, grid, (3.0, 4.0), lethal_out.config)(s[:1]).item())


def test_lethal_level_is_the_costmaps_one_number():
    assert MPPIConfig().lethal_probability == CostmapConfig().lethal_probability == 0.5
    # The old planner-only threshold is refused in one line naming its replacement.
    with pytest.raises(ConfigFieldError) as e:
        MPPIConfig(lethal_threshold=0.8)
    assert e.value.key == "lethal_threshold" and "lethal_probability" in str(e.value)
    assert "\n" not in str(e.value)
    for bad in (0.0, 1.5, math.nan, True):
        with pytest.raises(ConfigFieldError) as e:
            MPPIConfig(lethal_probability=bad)
        assert e.value.key == "lethal_probability"
    # The planner's lethal cells are exactly the cells the costmap publishes as 100.
    grid = GridSpec(origin=(0.0, 0.0), resolution=0.5, shape=(2, 3))
    c = np.array([[0.0, 0.29, 0.3], [np.nan, 0.99, 1.0]], np.float32)
    cost = CostmapCost(c, grid, (0.0, 0.0), MPPIConfig(lethal_probability=0.3))
    from vstrong.costmap import to_occupancy_grid

    np.testing.assert_array_equal(cost.lethal.numpy(), to_occupancy_grid(c, 0.3) == 100)


def _single_states(x, y, yaw):
    return (torch.tensor(x, dtype=torch.float32).reshape(-1, 1),
            torch.tensor(y, dtype=torch.float32).reshape(-1, 1),
            torch.tensor(yaw, dtype=torch.float32).reshape(-1, 1))  # fmt: skip


def test_blocked_zone_keeps_the_footprint_off_lethal_cells():
    """Whatever the planner does not block, the exact footprint check (the collision
    protocol's) finds collision-free: random poses, and random one-step motions
    (densified as the protocol does), around scattered lethal cells."""
    rng = np.random.default_rng(7)
    grid = GridSpec(origin=(0.0, 0.0), resolution=0.2, shape=(60, 60))
    c = np.where(rng.random(grid.shape) < 0.004, 0.7, 0.1).astype(np.float32)
    cfg = MPPIConfig()
    cost = CostmapCost(c, grid, (0.0, 0.0), cfg)
    lethal = c >= cfg.lethal_probability
    model = BicycleModel(cfg.wheelbase, cfg.dt, cfg.min_speed, cfg.max_speed, cfg.max_steering)
    n = 400
    s0 = np.stack([rng.uniform(-2, 14, n), rng.uniform(-2, 14, n), rng.uniform(-4, 4, n)], 1)
    u = np.stack([rng.uniform(0, 3, n), rng.uniform(-0.5, 0.5, n)], 1)
    s1 = model(torch.tensor(s0), torch.tensor(u)).numpy()
    blocked0 = cost.blocked_components(*_single_states(s0[:, 0], s0[:, 1], s0[:, 2])).numpy()
    blocked1 = cost.blocked_components(*_single_states(s1[:, 0], s1[:, 1], s1[:, 2])).numpy()
    free = ~blocked0 & ~blocked1
    assert 50 < free.sum() < n - 50  # both outcomes occur
    for i in np.flatnonzero(free):
        path = np.stack([s0[i], s1[i]])
        assert not footprint_collides(path, lethal, grid, L, WID, REAR), i
    # Every pose whose footprint does touch a lethal cell is blocked.
    for i in range(n):
        if footprint_collides(s0[i : i + 1], lethal, grid, L, WID, REAR):
            assert blocked0[i], i


def test_blocked_radius_known_answers_and_map_edge():
    grid = GridSpec(origin=(0.0, 0.0), resolution=0.2, shape=(50, 50))
    c = np.zeros(grid.shape, np.float32)
    c[25, 49] = 0.6  # at the +x edge, centre (9.9, 5.1)
    cfg = MPPIConfig()
    cost = CostmapCost(c, grid, (0.0, 0.0), cfg)
    r = cfg.circle_radius + math.sqrt(2) * 0.2 + cfg.step_sweep
    assert cost.blocked_radius == pytest.approx(r)
    assert 1.5 < r < 1.7  # circle 1.11 + 0.28 (two half cell diagonals) + 0.23 (half a step)
    # Heading +y, so only the circle centres' y matter: the rear one at y0 + 0.083.
    rear = cfg.circle_offsets[0]
    for dy, blocked in ((r + 0.15, False), (r - 0.15, True)):
        got = cost.blocked_components(*_single_states(9.9, 5.1 + dy - rear, math.pi / 2))
        assert bool(got) == blocked, dy
    # A circle centre off the map, 1 m beyond that edge cell, is still blocked.
    beyond = cost.blocked_components(*_single_states(10.9 - rear, 5.1, 0.0))
    assert bool(beyond)
    assert not bool(cost.blocked_components(*_single_states(13.0, 5.1, 0.0)))


def test_inflate_lethal():
    grid = GridSpec(origin=(0.0, 0.0), resolution=0.5, shape=(9, 9))
    lethal = np.zeros(grid.shape, bool)
    lethal[4, 4] = True
    infl = inflate_lethal(lethal, grid, radius=1.0)
    assert infl[4, 4] == 1 and infl[4, 6] == 1 and infl[4, 7] == 0 and infl[5, 5] == 1
    assert infl[6, 6] == 0  # sqrt(8) * 0.5 = 1.41 m away
    assert inflate_lethal(np.zeros((3, 3), bool), grid, 1.0).sum() == 0


# ---------------------------------------------------------------- footprint collision


def _lethal_cell_grid():
    grid = GridSpec(origin=(-10.0, -10.0), resolution=0.2, shape=(100, 150))
    lethal = np.zeros(grid.shape, bool)
    lethal[60, 60] = True  # cell spans x in [2.0, 2.2], y in [2.0, 2.2]
    return grid, lethal


def test_footprint_grazing_cell_collides_and_beside_does_not():
    grid, lethal = _lethal_cell_grid()
    xs = np.linspace(-5, 8, 40)
    # The body's left edge is at y + 0.95. Driving at y = 1.1 puts the edge at 2.05:
    # 5 cm into the cell's row band [2.0, 2.2] -> a graze the centre point never sees.
    graze = np.stack([xs, np.full_like(xs, 1.1), np.zeros_like(xs)], axis=1)
    assert footprint_collides(graze, lethal, grid, L, WID, REAR)
    # A point-robot check along the same path sees nothing.
    rc, inside = grid.world_to_cell(graze[:, :2])
    assert not lethal[rc[inside][:, 0], rc[inside][:, 1]].any()
    # 10 cm beside it (edge at 1.9): clear.
    beside = graze.copy()
    beside[:, 1] = 0.95
    assert not footprint_collides(beside, lethal, grid, L, WID, REAR)
    # Index of the first colliding pose: the front (x + 3.0) first reaches x = 2.0.
    i = first_collision(graze, lethal, grid, L, WID, REAR)
    assert i is not None
    assert graze[i, 0] + (L - REAR) <= 2.0 + 1e-9 < graze[i + 1, 0] + (L - REAR)


def test_footprint_rotated_corner_and_densified_segment():
    grid, lethal = _lethal_cell_grid()
    # Heading +y (yaw 90 deg): the body spans world x in [px - 0.95, px + 0.95] and
    # y in [py - 0.5, py + 3.0]. With py = 2.6 its rear edge is at y = 2.1, inside the
    # cell's y band [2.0, 2.2]; px = 3.8 keeps it beside the cell (x >= 2.85 > 2.2).
    pose = np.array([[3.8, 2.6, math.pi / 2]])
    assert not footprint_collides(pose, lethal, grid, L, WID, REAR)
    pose[0, 0] = 2.2 + 0.95 - 0.01  # a rear corner now 1 cm into the cell
    assert footprint_collides(pose, lethal, grid, L, WID, REAR)
    # Two far-apart poses whose straight segment crosses the cell collide after
    # densification, though neither end pose touches it.
    jump = np.array([[-6.0, 2.1, 0.0], [7.0, 2.1, 0.0]])
    assert footprint_collides(jump, lethal, grid, L, WID, REAR)
    assert first_collision(jump, lethal, grid, L, WID, REAR) == 0
    assert not footprint_collides(jump[:1], lethal, grid, L, WID, REAR)


def test_footprint_matches_naive_polygon_check():
    rng = np.random.default_rng(3)
    grid = GridSpec(origin=(0.0, 0.0), resolution=0.5, shape=(20, 20))
    lethal = rng.random(grid.shape) < 0.03
    outcomes = set()
    for _ in range(80):
        pose = np.array([[rng.uniform(2, 8), rng.uniform(2, 8), rng.uniform(-3, 3)]])
        ref = rect_hits_cell(pose[0], lethal, grid, L, WID, REAR)
        assert footprint_collides(pose, lethal, grid, L, WID, REAR) == ref
        outcomes.add(ref)
    assert outcomes == {True, False}


def test_densify_path():
    p = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 1.0], [1.0, 0.0, 1.0]])
    d, src = densify_path(p, 0.3)
    assert len(d) == 4 + 1 + 1
    np.testing.assert_allclose(d[:4, 0], [0, 0.25, 0.5, 0.75])
    np.testing.assert_allclose(d[2, 2], 0.5)
    assert src.tolist() == [0, 0, 0, 0, 1, 2]


# ---------------------------------------------------------------- run statistics


def test_rates_and_lengths():
    assert collision_rate([True, False, True, False], [True, True, False, False]) == 0.5
    assert math.isnan(collision_rate([True], [False]))  # no successful run
    assert success_rate([True, False, False, True]) == 0.5
    assert math.isnan(success_rate([]))
    path = np.array([[0, 0, 0], [3, 4, 0], [3, 5, 0]], float)
    assert path_length(path) == 6.0
    assert path_length_ratio(path, np.array([[0, 0], [3, 0]])) == 2.0
    assert math.isnan(path_length_ratio(path, np.zeros((1, 2))))


# ---------------------------------------------------------------- MPPI closed loop


def _block_world(with_block: bool):
    grid = GridSpec(origin=(-5.0, -10.0), resolution=0.2, shape=(100, 150))
    centres = grid.cell_centres()
    block = (np.abs(centres[..., 0] - 10) < 1.5) & (np.abs(centres[..., 1]) < 1.5)
    costmap = np.full(grid.shape, 0.05, np.float32)
    if with_block:
        costmap[block] = 1.0
    return grid, costmap, block


FAST = MPPIConfig(num_samples=256, horizon=30)


@pytest.mark.parametrize("vectorised", [True, False])
@pytest.mark.slow
def test_mppi_goes_around_a_lethal_block(vectorised):
    grid, costmap, block = _block_world(True)
    cfg = MPPIConfig(num_samples=256, horizon=30, vectorised_rollout=vectorised)
    planner = MPPIPlanner(costmap, grid, (20.0, 0.0), cfg)
    roll = rollout_closed_loop(planner, np.zeros(3), (20.0, 0.0), max_steps=200, goal_tolerance=1.5)
    assert roll.reached and roll.steps < 200
    assert roll.path.shape == (roll.steps + 1, 3) and roll.controls.shape == (roll.steps, 2)
    assert not footprint_collides(roll.path, block, grid, L, WID, REAR)
    assert np.abs(roll.path[:, 1]).max() > 2.5  # it really went round


def test_mppi_without_block_goes_nearly_straight():
    grid, costmap, block = _block_world(False)
    planner = MPPIPlanner(costmap, grid, (20.0, 0.0), FAST)
    roll = rollout_closed_loop(planner, np.zeros(3), (20.0, 0.0), max_steps=200, goal_tolerance=1.5)
    assert roll.reached
    assert np.abs(roll.path[:, 1]).max() < 0.5
    assert path_length_ratio(roll.path, np.array([[0.0, 0.0], [20.0, 0.0]])) < 1.02
    # The same run collides with the (unseen) block: the check catches it.
    assert footprint_collides(roll.path, block, grid, L, WID, REAR)


def test_planner_is_reproducible_and_keeps_global_rng():
    grid, costmap, _ = _block_world(True)
    torch.manual_seed(123)
    before = torch.get_rng_state()
    a = MPPIPlanner(costmap, grid, (20.0, 0.0), MPPIConfig(num_samples=64, horizon=10), seed=5)
    b = MPPIPlanner(costmap, grid, (20.0, 0.0), MPPIConfig(num_samples=64, horizon=10), seed=5)
    ua = [a.command(np.zeros(3)) for _ in range(3)]
    ub = [b.command(np.zeros(3)) for _ in range(3)]
    np.testing.assert_array_equal(np.array(ua), np.array(ub))
    assert torch.equal(torch.get_rng_state(), before)
    assert ua[0].dtype == np.float32 and ua[0].shape == (2,)
    n = torch.get_num_threads()
    a.command(np.zeros(3))
    assert torch.get_num_threads() == n
    assert a.nominal_rollout(np.zeros(3)).shape == (10, 3)


def _corridor(gap: bool):
    """A 10 m wide corridor along +x (walls: cost 0.9 at |y| >= 5) crossed at x = 10 by a
    1 m thick wall of cost 0.6 (lethal at the default 0.5, not at the old planner's 0.8),
    with a 5 m gap at -1 < y < 4 when ``gap``."""
    grid = GridSpec(origin=(-5.0, -8.0), resolution=0.2, shape=(80, 150))
    centres = grid.cell_centres()
    x, y = centres[..., 0], centres[..., 1]
    costmap = np.full(grid.shape, 0.05, np.float32)
    costmap[np.abs(y) >= 5] = 0.9
    wall = np.abs(x - 10) < 0.5
    if gap:
        wall &= ~((y > -1.0) & (y < 4.0))
    costmap[wall] = 0.6
    return grid, costmap, costmap >= 0.5


CORRIDOR = MPPIConfig(num_samples=256, horizon=30)
START, GOAL = np.array([0.0, -1.5, 0.0]), np.array([20.0, 0.0])


def _drive_checking_every_plan(planner, lethal, grid, max_steps):
    """The closed loop by hand, asserting after every command that the whole planned
    sequence (not only the executed step) keeps the footprint off the lethal cells."""
    state, path = START.copy(), [START.copy()]
    for _ in range(max_steps):
        planner.command(state)
        plan = np.vstack([state, planner.nominal_rollout(state)])
        assert not footprint_collides(plan, lethal, grid, L, WID, REAR)
        state = planner.step(state, planner.mppi.U[0].numpy())
        path.append(state)
        if np.hypot(*(state[:2] - GOAL)) <= 1.5:
            break
    return np.asarray(path)


def test_mppi_goes_through_the_gap_and_never_touches_a_lethal_cell():
    grid, costmap, lethal = _corridor(gap=True)
    planner = MPPIPlanner(costmap, grid, GOAL, CORRIDOR)
    roll = rollout_closed_loop(planner, START, GOAL, max_steps=150, goal_tolerance=1.5)
    assert roll.reached and not roll.blocked
    assert not footprint_collides(roll.path, lethal, grid, L, WID, REAR)
    at_wall = roll.path[np.argmin(np.abs(roll.path[:, 0] - 10.0))]
    assert -1.0 < at_wall[1] < 4.0  # through the gap
    # Every intermediate plan was collision-free too.
    path = _drive_checking_every_plan(MPPIPlanner(costmap, grid, GOAL, CORRIDOR), lethal, grid, 150)
    assert np.hypot(*(path[-1, :2] - GOAL)) <= 1.5


@pytest.mark.slow
def test_mppi_goes_through_the_gap_with_the_per_step_loop():
    grid, costmap, lethal = _corridor(gap=True)
    cfg = MPPIConfig(num_samples=256, horizon=30, vectorised_rollout=False)
    planner = MPPIPlanner(costmap, grid, GOAL, cfg)
    roll = rollout_closed_loop(planner, START, GOAL, max_steps=150, goal_tolerance=1.5)
    assert roll.reached and not roll.blocked
    assert not footprint_collides(roll.path, lethal, grid, L, WID, REAR)


@pytest.mark.parametrize("vectorised", [True, pytest.param(False, marks=pytest.mark.slow)])
def test_fully_blocked_corridor_reports_no_path_and_stops_short(vectorised):
    grid, costmap, lethal = _corridor(gap=False)
    cfg = MPPIConfig(num_samples=256, horizon=30, vectorised_rollout=vectorised)
    planner = MPPIPlanner(costmap, grid, GOAL, cfg)
    roll = rollout_closed_loop(planner, START, GOAL, max_steps=150, goal_tolerance=1.5)
    assert roll.blocked and not roll.reached and roll.steps < 150
    assert not footprint_collides(roll.path, lethal, grid, L, WID, REAR)
    assert roll.path[:, 0].max() + (L - REAR) < 9.5  # the body's front never reached the wall
    # 3.5 m before the wall, every sequence (even standing still: the front circle is
    # within the blocked radius) is blocked though the body touches nothing yet.
    close = np.array([6.0, 0.0, 0.0])
    assert not footprint_collides(close[None], lethal, grid, L, WID, REAR)
    with pytest.raises(NoPathError, match="no path"):
        MPPIPlanner(costmap, grid, GOAL, cfg).command(close)


def test_cost_update_callable_is_used():
    grid, costmap, _ = _block_world(False)
    planner = MPPIPlanner(costmap, grid, (20.0, 0.0), MPPIConfig(num_samples=64, horizon=15))
    seen = []

    def update(step, state):
        seen.append((step, state.copy()))
        return (costmap, grid) if step % 5 == 0 else None

    roll = rollout_closed_loop(
        planner, np.zeros(3), (20.0, 0.0), cost_update=update, max_steps=12, goal_tolerance=0.5
    )
    assert not roll.reached and not roll.blocked and roll.steps == 12 and len(seen) == 12
    np.testing.assert_array_equal(seen[3][1], roll.path[3])


# planning/'s import rules (its layer and "no perception code") are tests/test_architecture.py.
