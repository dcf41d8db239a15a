"""The collision protocol's numbers come from vstrong.planning's definitions: known answers
on hand-made runs, and the paper's collision rate (among successful runs only)."""

import math

import numpy as np

from vstrong.evaluation.evaluate import PlanRun, planning_metrics


def _run(
    reached: bool, collided: bool | None, length: float, expert: float, blocked: bool = False
) -> PlanRun:
    path = np.array([[0.0, 0.0, 0.0], [length, 0.0, 0.0]])
    expert_path = np.array([[0.0, 0.0, 0.0], [0.0, expert, 0.0]])
    return PlanRun(
        frame=0,
        reached=reached,
        collided=collided,
        path_vehicle=path,
        expert_vehicle=expert_path,
        goal_vehicle=np.array([length, 0.0]),
        path_length=length,
        expert_length=expert,
        costmap=np.zeros((2, 2), np.float32),
        lethal_vehicle=None,
        blocked=blocked,
    )


def test_known_answers():
    runs = [
        _run(True, True, 12.0, 10.0),  # success with a collision
        _run(True, False, 10.0, 10.0),  # clean success
        _run(True, False, 9.0, 0.0),  # success, expert did not move: no ratio
        _run(False, True, 3.0, 10.0),  # failure with a collision: not in the paper's rate
    ]
    m = planning_metrics(runs)
    assert m["collision_rate"] == 1 / 3  # collisions among the 3 successes
    assert m["success_rate"] == 3 / 4
    assert m["path_length_ratio"] == (1.2 + 1.0) / 2
    assert (m["planning_runs"], m["planning_successes"], m["planning_collisions"]) == (4, 3, 1)
    assert m["collisions_any_run"] == 2


def test_rates_without_runs_are_none():
    assert planning_metrics([]) == {
        "collision_rate": None,
        "success_rate": None,
        "path_length_ratio": None,
        "planning_runs": 0,
        "planning_successes": 0,
        "planning_collisions": 0,
        "collisions_any_run": 0,
        "planning_blocked": 0,
    }
    m = planning_metrics([_run(False, False, 1.0, 5.0)])
    assert m["collision_rate"] is None and m["success_rate"] == 0.0
    assert m["path_length_ratio"] is None


def test_unknown_collision_is_not_a_collision():
    m = planning_metrics([_run(True, None, 5.0, 5.0), _run(True, True, 5.0, 5.0)])
    assert m["collision_rate"] == 0.5 and m["collisions_any_run"] == 1


def test_same_numbers_as_the_former_inline_definitions():
    rng = np.random.default_rng(0)
    for _ in range(50):
        runs = [
            _run(bool(rng.random() < 0.7), bool(rng.random() < 0.3), *rng.uniform(1, 20, 2))
            for _ in range(int(rng.integers(1, 9)))
        ]
        ok = [r for r in runs if r.reached]
        col = [r for r in ok if r.collided is True]
        ratios = [r.path_length / r.expert_length for r in ok if r.expert_length > 0]
        m = planning_metrics(runs)
        assert m["collision_rate"] == ((len(col) / len(ok)) if ok else None)
        assert m["success_rate"] == len(ok) / len(runs)
        if ratios:
            assert math.isclose(m["path_length_ratio"], float(np.mean(ratios)), rel_tol=1e-15)
        else:
            assert m["path_length_ratio"] is None


def test_a_run_stopped_for_want_of_a_path_says_so_and_is_counted():
    blocked = _run(False, False, 2.0, 10.0, blocked=True)
    timed_out = _run(False, False, 2.0, 10.0)
    assert "no path" in blocked.verdict and "no path" not in timed_out.verdict
    assert timed_out.verdict.endswith("goal not reached")
    m = planning_metrics([blocked, timed_out, _run(True, False, 10.0, 10.0)])
    assert m["planning_blocked"] == 1 and m["success_rate"] == 1 / 3
