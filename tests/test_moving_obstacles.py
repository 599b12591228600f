"""Moving obstacles: schema, motion, the filter's rows, closed loop, metrics and files."""

from __future__ import annotations

import importlib.util
import math
import sys
from pathlib import Path

import numpy as np
import pytest

from formula_mpc.clearance import collision_count
from formula_mpc.config import BarrierChoice, BarrierFilterConfig, RobotParams, SimConfig
from formula_mpc.controllers import make_controller
from formula_mpc.controllers.formula import make_barrier
from formula_mpc.metrics import compute_metrics
from formula_mpc.obstacle_motion import obstacle_tracks
from formula_mpc.run_output import read_run, write_run
from formula_mpc.safety_filter import pair_rows
from formula_mpc.scenarios import ScenarioError, load_scenario, resolve_scenario, scenario_from_dict
from formula_mpc.simulate import simulate
from formula_mpc.world import World

ROBOT = RobotParams()
SIM = SimConfig()


def _scenario(obstacles: list[dict], start=(0.5, 2.0, 0.0), goal=(5.5, 2.0), **extra):
    document = {
        "name": "moving",
        "workspace": {"x_min": 0.0, "x_max": 6.0, "y_min": 0.0, "y_max": 4.0},
        "robots": [{"name": "L", "role": "leader", "start": list(start), "goal": list(goal)}],
        "obstacles": obstacles,
        **extra,
    }
    return scenario_from_dict(document, source="moving.yaml")


WALKER = {"x": 3.0, "y": 3.0, "r": 0.2, "motion": {"kind": "random-walk", "speed": 0.4}}


# -- schema ------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("motion", "message"),
    [
        ({"kind": "constant-velocity", "velocity": [3.0, 0.0]}, "velocity: speed 3 m/s exceeds"),
        ({"kind": "constant-velocity", "velocity": [math.nan, 0.0]}, "finite number"),
        ({"kind": "random-walk", "speed": -0.1}, "greater than or equal to 0"),
        ({"kind": "waypoints", "points": [[9.0, 1.0]], "speed": 0.2}, "motion.points.0"),
        ({"kind": "teleport"}, "does not match any of the expected tags"),
        ({"kind": "waypoints", "points": [], "speed": 0.2}, "at least 1 item"),
    ],
)
def test_schema_rejects_bad_motions_with_one_line_errors(motion: dict, message: str) -> None:
    with pytest.raises(ScenarioError) as info:
        _scenario([{"x": 3.0, "y": 1.0, "r": 0.2, "motion": motion}])
    text = str(info.value)
    assert "\n" not in text and text.startswith("moving.yaml: obstacles.0")
    assert message in text


def test_a_moving_circle_must_start_inside_the_walls() -> None:
    with pytest.raises(ScenarioError, match="must start inside the workspace"):
        _scenario([{**WALKER, "y": 3.9}])


def test_static_obstacles_have_no_motion_and_no_track() -> None:
    scenario = load_scenario("paper-2", seed=0)
    assert not scenario.moving()
    world = World(scenario)
    observations = world.reset()
    assert all(o.obstacle_velocities is None for o in observations)
    assert world.trajectory().obstacles is None


# -- motion ------------------------------------------------------------------------------


def test_each_step_moves_an_obstacle_by_its_velocity_and_keeps_it_inside() -> None:
    scenario = resolve_scenario(
        _scenario(
            [
                {
                    "x": 3.0,
                    "y": 0.5,
                    "r": 0.2,
                    "motion": {"kind": "constant-velocity", "velocity": [0.0, 1.5]},
                },
                WALKER,
                {
                    "x": 1.0,
                    "y": 3.0,
                    "r": 0.2,
                    "motion": {
                        "kind": "waypoints",
                        "points": [[2.0, 3.0], [2.0, 1.0]],
                        "speed": 0.3,
                        "loop": True,
                    },
                },
            ]
        ),
        seed=4,
    )
    track = obstacle_tracks(scenario, 600)
    p, v = track.circles[..., :2], track.velocities
    np.testing.assert_allclose(p[1:], p[:-1] + v[:-1] * scenario.dt, atol=1e-12)
    r = track.circles[..., 2]
    assert np.all(p[..., 0] >= r - 1e-12) and np.all(p[..., 0] <= 6.0 - r + 1e-12)
    assert np.all(p[..., 1] >= r - 1e-12) and np.all(p[..., 1] <= 4.0 - r + 1e-12)
    assert np.all(v[:, 0, 1] != 0) and (v[:, 0, 1] < 0).any()  # bounced off the top wall
    np.testing.assert_allclose(np.linalg.norm(v[:, 1], axis=1), 0.4)
    chord = np.linalg.norm(v[:, 2], axis=1)  # shorter only where a step cuts a corner
    assert np.all(chord <= 0.3 + 1e-9) and np.mean(np.isclose(chord, 0.3)) > 0.95


def test_a_random_walk_is_seeded_and_replays_identically() -> None:
    base = _scenario([WALKER])
    first = obstacle_tracks(resolve_scenario(base, seed=7), 400).circles
    again = obstacle_tracks(resolve_scenario(base, seed=7), 400).circles
    other = obstacle_tracks(resolve_scenario(base, seed=8), 400).circles
    np.testing.assert_array_equal(first, again)
    assert not np.allclose(first, other)
    controller = make_controller("clf-cbf-qp", ROBOT, resolve_scenario(base, 7).sim_config())
    one = simulate(resolve_scenario(base, seed=7), controller)
    two = simulate(resolve_scenario(base, seed=7), controller)
    np.testing.assert_array_equal(one.states, two.states)
    np.testing.assert_array_equal(one.obstacles, two.obstacles)


# -- the filter's rows -------------------------------------------------------------------


@pytest.mark.parametrize("kind", ["analytic", "neural"])
def test_row_is_the_second_time_derivative_of_h_against_a_moving_circle(kind: str) -> None:
    safety = BarrierFilterConfig()
    barrier, _ = make_barrier(BarrierChoice(kind=kind), ROBOT, SIM, safety)
    theta, v = 0.4, 0.3
    p, c = np.array([1.0, 1.0]), np.array([math.cos(theta), math.sin(theta)])
    normal = np.array([-c[1], c[0]])
    circle = np.array([1.9, 1.3, 0.2])
    v_o = np.array([-0.1, 0.25])
    u = np.array([0.4, -0.7])

    def h_at(t: float) -> float:
        position = p + v * c * t + 0.5 * (u[0] * c + v * u[1] * normal) * t * t
        moved = circle.copy()
        moved[:2] += v_o * t
        return float(barrier.evaluate(position[None], moved[None]).h[0])

    eps = 1e-4
    h, h_dot = h_at(0.0), (h_at(eps) - h_at(-eps)) / (2 * eps)
    h_ddot = (h_at(eps) - 2 * h + h_at(-eps)) / eps**2
    values = barrier.evaluate(p[None], circle[None])
    A, b = pair_rows(
        c[0],
        c[1],
        v,
        values.h,
        values.grad,
        values.hess,
        v_o[None],
        np.ones(1),
        safety.alpha1,
        safety.alpha2,
    )
    assert h_dot + safety.alpha1 * h >= 0  # no rate adaptation at this state
    k1, k0 = safety.alpha1 + safety.alpha2, safety.alpha1 * safety.alpha2
    np.testing.assert_allclose(A[0] @ u - b[0], h_ddot + k1 * h_dot + k0 * h, rtol=1e-4, atol=1e-5)


# -- closed loop -------------------------------------------------------------------------


def test_an_obstacle_crossing_at_0_3_m_s_in_front_of_a_robot_is_avoided() -> None:
    """Inside the condition (docs/faults.md): slower than the robot, seen early."""
    scenario = resolve_scenario(
        _scenario(
            [
                {
                    "x": 2.5,
                    "y": 0.4,
                    "r": 0.25,
                    "motion": {"kind": "constant-velocity", "velocity": [0.0, 0.3]},
                }
            ],
            duration=30.0,
        )
    )
    for method in ("clf-cbf-qp", "formula"):
        controller = make_controller(method, scenario.robot_params(), scenario.sim_config())
        trajectory = simulate(scenario, controller)
        metrics = compute_metrics(trajectory, scenario, controller.parameters())
        assert metrics["collisions"] == 0, method
        assert metrics["min_distance_swept"] >= scenario.safety_distance - 1e-3, method
        assert metrics["goal_reached"], method


def test_an_obstacle_faster_than_the_robot_from_behind_is_reported() -> None:
    """Outside the condition: 1.5 m/s against the robot's 0.5 m/s top speed."""
    scenario = resolve_scenario(
        _scenario(
            [
                {
                    "x": 0.4,
                    "y": 2.0,
                    "r": 0.2,
                    "motion": {"kind": "constant-velocity", "velocity": [1.5, 0.0]},
                }
            ],
            start=(1.5, 2.0, 0.0),
            duration=4.0,
        )
    )
    controller = make_controller("formula", scenario.robot_params(), scenario.sim_config())
    trajectory = simulate(scenario, controller)
    metrics = compute_metrics(trajectory, scenario, controller.parameters())
    assert metrics["collisions"] > 0
    assert metrics["filter_infeasible"] > 0
    assert metrics["safety_rate"] < 1.0 and not metrics["success"]
    assert np.isfinite(trajectory.states).all()


# -- metrics and files -------------------------------------------------------------------


def test_the_swept_check_sees_an_obstacle_jump_through_a_robot_between_states() -> None:
    states = np.zeros((2, 1, 4))
    obstacles = np.array([[[-1.0, 0.0, 0.2]], [[1.0, 0.0, 0.2]]])  # through the robot
    collisions, between = collision_count(states, 0.1, obstacles)
    assert (collisions, between) == (1, 1)
    static = collision_count(states, 0.1, obstacles[0])
    assert static == (0, 0)


def test_a_moving_run_records_obstacles_and_its_metrics_recompute_from_files(
    tmp_path: Path,
) -> None:
    scenario = resolve_scenario(_scenario([WALKER], duration=3.0), seed=2)
    controller = make_controller("clf-cbf-qp", ROBOT, scenario.sim_config())
    trajectory = simulate(scenario, controller)
    metrics = compute_metrics(trajectory, scenario, controller.parameters())
    paths = write_run(
        tmp_path, scenario, controller.name, controller.parameters(), trajectory, metrics
    )
    assert "obstacles.csv" in paths
    again, replayed = read_run(tmp_path)
    np.testing.assert_array_equal(again.obstacles, trajectory.obstacles)
    assert replayed.moving()
    recomputed = compute_metrics(again, replayed, controller.parameters())
    for key in ("collisions", "safety_rate", "min_distance", "min_distance_swept"):
        assert recomputed[key] == metrics[key]


def test_bench_moving_runs_a_few_seeds() -> None:
    path = Path(__file__).parents[1] / "benchmarks" / "bench_moving.py"
    spec = importlib.util.spec_from_file_location("bench_moving", path)
    assert spec is not None and spec.loader is not None
    bench = importlib.util.module_from_spec(spec)
    sys.modules["bench_moving"] = bench  # its dataclass looks its module up
    try:
        spec.loader.exec_module(bench)
    finally:
        sys.modules.pop("bench_moving", None)
    rows, summary = bench.run_seeds(range(2), "clf-cbf-qp")
    assert summary.seeds == 2 and len(rows) == 2
    assert 0.0 <= summary.safety_rate <= 1.0


def test_a_robot_with_faults_still_perceives_the_obstacles_velocities() -> None:
    """Sensing noise perturbs where obstacles are seen, never drops how they move."""
    scenario = load_scenario("moving-crossing", seed=0)
    noisy = scenario.model_validate(
        {**scenario.model_dump(), "faults": {"sensing": {"position_std": 0.02}}}
    )
    clean_world, noisy_world = World(scenario), World(noisy)
    for clean, seen in zip(clean_world.reset(), noisy_world.reset(), strict=True):
        assert seen.obstacle_velocities is not None
        np.testing.assert_array_equal(seen.obstacle_velocities, clean.obstacle_velocities)
