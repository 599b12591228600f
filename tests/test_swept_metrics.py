"""Collisions between recorded states: the swept check of the metrics (docs/output-format.md)."""

from __future__ import annotations

import numpy as np
import pytest

from formula_mpc.clearance import closest_approach, collision_count, swept_clearances
from formula_mpc.metrics import compute_metrics
from formula_mpc.scenarios import Scenario
from formula_mpc.simulate import Trajectory

RADIUS = 0.1
OBSTACLE = np.array([[2.0, 2.0, 0.3]])


def states_of(*paths: list[tuple[float, float]]) -> np.ndarray:
    """States ``(T + 1, N, 4)`` from one list of positions per robot (heading 0, speed 0)."""
    out = np.zeros((len(paths[0]), len(paths), 4))
    for i, path in enumerate(paths):
        out[:, i, :2] = path
    return out


def one_robot_scenario(dt: float) -> Scenario:
    return Scenario.model_validate(
        {
            "name": "jump",
            "workspace": {"x_min": 0.0, "x_max": 10.0, "y_min": 0.0, "y_max": 4.0},
            "dt": dt,
            "duration": 4 * dt,
            "robot": {"radius": RADIUS},
            "robots": [
                {"name": "L", "role": "leader", "start": [0.5, 2.0, 0.0, 0.0], "goal": [9.0, 2.0]}
            ],
            "obstacles": [{"x": 2.0, "y": 2.0, "r": 0.3}],
        }
    )


def trajectory_of(states: np.ndarray, dt: float) -> Trajectory:
    n_steps, n = len(states) - 1, states.shape[1]
    return Trajectory(
        times=np.arange(n_steps + 1) * dt,
        states=states,
        inputs=np.zeros((n_steps, n, 2)),
        nominal_inputs=np.zeros((n_steps, n, 2)),
        filter_status=np.zeros((n_steps, n), dtype=np.int8),
        control_time=np.zeros((n_steps, n)),
    )


def test_a_step_that_jumps_through_an_obstacle_is_a_collision() -> None:
    # 1.0 m either side of the obstacle's centre: both samples 0.6 m clear of its surface
    states = states_of([(0.5, 2.0), (1.0, 2.0), (3.0, 2.0), (3.5, 2.0)])
    assert collision_count(states, RADIUS, OBSTACLE) == (1, 1)
    scenario = one_robot_scenario(dt=1.0)
    metrics = compute_metrics(trajectory_of(states, 1.0), scenario)
    assert metrics["collisions"] == 1 and metrics["collisions_between_states"] == 1
    assert metrics["min_distance"] == pytest.approx(0.6)  # what the samples alone show
    assert metrics["min_distance_swept"] == pytest.approx(-0.4)  # through the centre
    assert metrics["success"] is False


def test_a_grazing_pass_that_stays_clear_is_not_a_collision() -> None:
    # passes 1 cm above the obstacle's surface (centre distance 0.3 + 0.1 + 0.01)
    y = 2.0 + 0.41
    states = states_of([(0.5, y), (1.0, y), (3.0, y), (3.5, y)])
    assert collision_count(states, RADIUS, OBSTACLE) == (0, 0)
    metrics = compute_metrics(trajectory_of(states, 1.0), one_robot_scenario(dt=1.0))
    assert metrics["collisions"] == 0
    assert metrics["min_distance_swept"] == pytest.approx(0.01)


def test_a_collision_seen_at_a_state_is_counted_once_per_state() -> None:
    # the middle state overlaps the obstacle: counted at the state, not again for its steps
    states = states_of([(1.0, 2.0), (2.0, 2.0), (3.0, 2.0)])
    assert collision_count(states, RADIUS, OBSTACLE) == (1, 0)


def test_robots_collide_only_where_they_are_at_the_same_time() -> None:
    # both cross the origin at mid-step: a collision no sample shows
    crossing = states_of([(-1.0, 0.0), (1.0, 0.0)], [(0.0, -1.0), (0.0, 1.0)])
    robot_robot, _ = swept_clearances(crossing, RADIUS, np.zeros((0, 3)))
    assert robot_robot[0, 0] == pytest.approx(-2 * RADIUS)
    assert collision_count(crossing, RADIUS, np.zeros((0, 3))) == (1, 1)
    # the same crossing paths, one robot a step later: never closer than sqrt(2) * 1 m
    later = states_of([(-1.0, 0.0), (1.0, 0.0)], [(0.0, 1.0), (0.0, 3.0)])
    robot_robot, _ = swept_clearances(later, RADIUS, np.zeros((0, 3)))
    assert robot_robot[0, 0] == pytest.approx(np.sqrt(2.0) - 2 * RADIUS)
    assert collision_count(later, RADIUS, np.zeros((0, 3))) == (0, 0)


def test_swept_clearances_match_fine_sub_sampling_of_random_segments() -> None:
    rng = np.random.default_rng(7)
    n_states, n_robots, n_fine = 40, 3, 4001
    states = np.zeros((n_states, n_robots, 4))
    states[..., :2] = rng.uniform(0.0, 4.0, (n_states, n_robots, 2))
    obstacles = np.column_stack([rng.uniform(0.0, 4.0, (5, 2)), rng.uniform(0.1, 0.5, 5)])
    robot_robot, robot_obstacle = swept_clearances(states, RADIUS, obstacles)

    tau = np.linspace(0.0, 1.0, n_fine)[:, None, None]
    rows, cols = np.triu_indices(n_robots, k=1)
    for k in range(n_states - 1):
        a, b = states[k, :, :2], states[k + 1, :, :2]
        fine = a + tau * (b - a)  # (n_fine, N, 2)
        pair = np.linalg.norm(fine[:, rows] - fine[:, cols], axis=-1).min(axis=0) - 2 * RADIUS
        centre = np.linalg.norm(fine[:, :, None] - obstacles[:, :2], axis=-1).min(axis=0)
        circle = centre - RADIUS - obstacles[:, 2]
        # sampling misses at most half a sub-step of travel (relative travel for a pair)
        step = np.linalg.norm(b - a, axis=-1)
        relative = np.linalg.norm((b - a)[rows] - (b - a)[cols], axis=-1)
        assert np.all(robot_robot[k] <= pair + 1e-12)
        assert np.all(robot_robot[k] >= pair - relative / (n_fine - 1) / 2 - 1e-12)
        assert np.all(robot_obstacle[k] <= circle + 1e-12)
        assert np.all(robot_obstacle[k] >= circle - step[:, None] / (n_fine - 1) / 2 - 1e-12)


def test_closest_approach_of_a_point_that_does_not_move_is_its_distance() -> None:
    start = np.array([[3.0, 4.0], [0.0, 0.0]])
    assert closest_approach(start, np.zeros((2, 2))).tolist() == [5.0, 0.0]
