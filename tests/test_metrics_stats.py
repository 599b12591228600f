"""The per-robot clearance, the infeasible-step fraction and the mission time (metrics.py)."""

from __future__ import annotations

import numpy as np
import pytest

from formula_mpc.clearance import robot_clearances
from formula_mpc.controllers.base import FilterStatus
from formula_mpc.metrics import compute_metrics, mission_time
from formula_mpc.scenarios import Scenario
from formula_mpc.simulate import Trajectory

RADIUS = 0.1


def scenario_of(starts: list[tuple[float, float]], obstacles: list[dict] | None = None) -> Scenario:
    """Independent leaders (no formation) at ``starts``, each with a goal 20 m away."""
    robots = [
        {"name": f"R{i}", "role": "leader", "start": [x, y, 0.0, 0.0], "goal": [x, y + 20.0]}
        for i, (x, y) in enumerate(starts)
    ]
    return Scenario.model_validate(
        {
            "name": "still",
            "workspace": {"x_min": -50.0, "x_max": 50.0, "y_min": -50.0, "y_max": 50.0},
            "dt": 1.0,
            "duration": 2.0,
            "robot": {"radius": RADIUS},
            "robots": robots,
            "obstacles": obstacles or [],
        }
    )


def still(scenario: Scenario, n_steps: int = 2, status: int = 0) -> Trajectory:
    """Every robot standing at its start for ``n_steps`` steps."""
    start = np.array([r.start for r in scenario.robots], dtype=float)
    states = np.repeat(start[None], n_steps + 1, axis=0)
    n = len(start)
    return Trajectory(
        times=np.arange(n_steps + 1) * 1.0,
        states=states,
        inputs=np.zeros((n_steps, n, 2)),
        nominal_inputs=np.zeros((n_steps, n, 2)),
        filter_status=np.full((n_steps, n), status, dtype=np.int8),
        control_time=np.zeros((n_steps, n)),
    )


def test_two_robots_alone_each_see_the_pair_distance() -> None:
    scenario = scenario_of([(0.0, 0.0), (1.0, 0.0)])  # centres 1 m apart: 0.8 m surfaces
    metrics = compute_metrics(still(scenario), scenario)
    assert metrics["avg_min_distance_robot"] == pytest.approx(0.8, abs=1e-12)
    assert metrics["avg_min_distance"] == pytest.approx(0.8, abs=1e-12)


def test_a_far_robot_raises_the_per_robot_mean_but_not_the_team_minimum() -> None:
    pair = scenario_of([(0.0, 0.0), (1.0, 0.0)])
    trio = scenario_of([(0.0, 0.0), (1.0, 0.0), (11.0, 0.0)])  # the third 10 m from the second
    two, three = (compute_metrics(still(s), s) for s in (pair, trio))
    assert three["avg_min_distance"] == pytest.approx(two["avg_min_distance"], abs=1e-12)
    assert three["avg_min_distance_robot"] == pytest.approx((0.8 + 0.8 + 9.8) / 3, abs=1e-12)
    assert three["avg_min_distance_robot"] > two["avg_min_distance_robot"]


def test_a_close_robot_shrinks_the_team_minimum_of_a_bigger_team() -> None:
    # Two well-separated pairs, one tight: the team-wide value only sees the tight pair.
    scenario = scenario_of([(0.0, 0.0), (2.0, 0.0), (20.0, 0.0), (20.5, 0.0)])
    metrics = compute_metrics(still(scenario), scenario)
    assert metrics["avg_min_distance"] == pytest.approx(0.3, abs=1e-12)
    assert metrics["avg_min_distance_robot"] == pytest.approx((1.8 + 1.8 + 0.3 + 0.3) / 4)


def test_a_robot_nearest_an_obstacle_counts_the_obstacle_surface() -> None:
    obstacle = {"x": 0.0, "y": 0.5, "r": 0.2}  # 0.5 - 0.1 - 0.2 = 0.2 m from robot 0
    scenario = scenario_of([(0.0, 0.0), (5.0, 0.0)], [obstacle])
    metrics = compute_metrics(still(scenario), scenario)
    far = np.hypot(5.0, 0.5) - 0.3  # robot 1: the obstacle's surface (4.72 m) before robot 0's
    assert far < 4.8
    assert metrics["avg_min_distance_robot"] == pytest.approx((0.2 + far) / 2)


def test_a_lone_robot_without_obstacles_has_no_clearance() -> None:
    scenario = scenario_of([(0.0, 0.0)])
    metrics = compute_metrics(still(scenario), scenario)
    assert metrics["avg_min_distance_robot"] is None and metrics["avg_min_distance"] is None


def test_per_robot_clearance_matches_a_loop_over_states_and_robots() -> None:
    rng = np.random.default_rng(3)
    states = np.zeros((6, 4, 4))
    states[..., :2] = rng.uniform(0.0, 5.0, (6, 4, 2))
    obstacles = np.column_stack([rng.uniform(0.0, 5.0, (3, 2)), rng.uniform(0.1, 0.4, 3)])
    expected = np.zeros((6, 4))
    for k, x in enumerate(states):
        for i in range(4):
            d = [np.hypot(*(x[i, :2] - x[j, :2])) - 2 * RADIUS for j in range(4) if j != i]
            d += [np.hypot(*(x[i, :2] - o[:2])) - RADIUS - o[2] for o in obstacles]
            expected[k, i] = min(d)
    np.testing.assert_allclose(robot_clearances(states, RADIUS, obstacles), expected, atol=1e-12)


def test_infeasible_fraction_is_per_robot_step() -> None:
    scenario = scenario_of([(0.0, 0.0), (1.0, 0.0)])
    trajectory = still(scenario, n_steps=4)
    trajectory.filter_status[1, 0] = int(FilterStatus.INFEASIBLE)
    trajectory.filter_status[3, 1] = int(FilterStatus.INFEASIBLE)
    metrics = compute_metrics(trajectory, scenario)
    assert metrics["filter_infeasible"] == 2
    assert metrics["filter_infeasible_fraction"] == pytest.approx(2 / 8)
    empty = compute_metrics(still(scenario, n_steps=0), scenario)
    assert empty["filter_infeasible_fraction"] == 0.0


def test_mission_time_is_the_last_arrival_and_none_if_one_never_arrived() -> None:
    assert mission_time([3.0, 7.5, 1.0]) == 7.5
    assert mission_time([3.0, None]) is None
    assert mission_time([]) is None and mission_time(None) is None
    # robots standing at their goals arrive at t = 0
    scenario = scenario_of([(0.0, 0.0), (1.0, 0.0)])
    arrived = Scenario.model_validate(
        {
            **scenario.model_dump(),
            "robots": [{**r.model_dump(), "goal": list(r.start[:2])} for r in scenario.robots],
        }
    )
    metrics = compute_metrics(still(arrived), arrived)
    assert metrics["time_to_goal_s"] == [0.0, 0.0] and metrics["mission_time_s"] == 0.0
    assert compute_metrics(still(scenario), scenario)["mission_time_s"] is None
