"""The steppable World: reset, step, recording, and teams driven by anything."""

from __future__ import annotations

import numpy as np
import pytest

from formula_mpc.clearance import clearances
from formula_mpc.controllers import FilterStatus, make_controller
from formula_mpc.dynamics import wrap_angle
from formula_mpc.metrics import SAFETY_TOLERANCE
from formula_mpc.scenarios import load_scenario
from formula_mpc.simulate import simulate
from formula_mpc.world import World


def go_to_goal(state: np.ndarray, goal: np.ndarray, speed: float = 0.3) -> np.ndarray:
    """A user's leader policy: turn towards the goal, hold ``speed`` [m/s]."""
    bearing = np.arctan2(goal[1] - state[1], goal[0] - state[0])
    return np.array([2.0 * (speed - state[3]), 2.0 * wrap_angle(bearing - state[2])])


def test_reset_puts_every_robot_at_its_start_and_the_seed_picks_the_layout() -> None:
    world = World("paper-4")
    observations = world.reset(seed=3)
    scenario = load_scenario("paper-4", seed=3)
    assert len(observations) == scenario.n_robots
    assert all(o.t == 0.0 for o in observations)
    np.testing.assert_array_equal([o.state for o in observations], scenario.start_states())
    np.testing.assert_array_equal(world.obstacles, scenario.obstacle_array())
    world.reset(seed=4)
    assert not np.array_equal(world.obstacles, scenario.obstacle_array())
    world.reset(seed=3)
    np.testing.assert_array_equal(world.obstacles, scenario.obstacle_array())
    assert world.step_count == 0 and world.trajectory().n_steps == 0


def test_step_saturates_the_inputs_and_integrates_one_dt() -> None:
    world = World("paper-4")
    world.reset(seed=0)
    params = world.dynamics.params
    before = world.states
    observations, info = world.step(np.tile([50.0, -50.0], (world.n_robots, 1)))
    dt = world.sim.dt
    # From rest the admissible acceleration is a_max (v_max is not reached in one step).
    np.testing.assert_allclose(info.inputs, np.tile([params.a_max, params.omega_min], (5, 1)))
    np.testing.assert_allclose(info.states[:, 3], before[:, 3] + params.a_max * dt)
    assert info.t == pytest.approx(dt) and info.step == 1 and not info.truncated
    np.testing.assert_array_equal([o.state for o in observations], info.states)
    recorded = world.trajectory()
    np.testing.assert_array_equal(recorded.inputs[0], info.inputs)
    np.testing.assert_array_equal(recorded.nominal_inputs[0], np.tile([50.0, -50.0], (5, 1)))
    assert (recorded.filter_status == FilterStatus.NONE).all()


def test_world_stops_at_the_scenarios_time_limit() -> None:
    scenario = load_scenario("paper-4", seed=0).model_copy(update={"duration": 0.2})
    world = World(scenario)
    world.reset()
    steps = [world.step(np.zeros((5, 2)))[1] for _ in range(4)]
    assert [s.truncated for s in steps] == [False, False, False, True]
    with pytest.raises(RuntimeError, match="time limit"):
        world.step(np.zeros((5, 2)))
    assert world.trajectory().n_steps == 4
    world.reset()
    assert world.step_count == 0


def test_step_rejects_inputs_of_the_wrong_shape() -> None:
    world = World("paper-4")
    with pytest.raises(RuntimeError, match="reset"):
        world.step(np.zeros((5, 2)))
    world.reset()
    with pytest.raises(ValueError, match=r"\(5, 2\), got \(4, 2\)"):
        world.step(np.zeros((4, 2)))


def test_a_world_stepped_by_hand_with_a_controller_gives_simulates_run() -> None:
    scenario = load_scenario("paper-4", seed=0).model_copy(update={"duration": 1.0})
    controller = make_controller("clf-cbf-qp", scenario.robot_params(), scenario.sim_config())
    world = World(scenario)
    observations = world.reset()
    states = [controller.init(spec) for spec in world.specs]
    while not world.truncated:
        results = [controller.act(o, s) for o, s in zip(observations, states, strict=True)]
        states = [s for _, s, _ in results]
        observations, _ = world.step(np.array([u for u, _, _ in results]), [r[2] for r in results])
    by_hand = world.trajectory()
    run = simulate(scenario, controller)
    assert by_hand.n_steps == run.n_steps == 20
    np.testing.assert_array_equal(by_hand.states, run.states)
    np.testing.assert_array_equal(by_hand.filter_status, run.filter_status)


def test_a_users_leader_with_formula_followers_keeps_formation_and_clearance() -> None:
    """The leader runs a user's function, the followers FORMULA's act_team on their own
    observations: the leader heads for its goal, the followers close on their slots, and
    no robot comes closer than s to anything."""
    world = World("paper-4")
    observations = world.reset(seed=0)
    scenario = world.scenario
    formula = make_controller("formula", scenario.robot_params(), scenario.sim_config())
    leader = world.formation.leader
    followers = [i for i in range(world.n_robots) if i != leader]
    states = {i: formula.init(world.specs[i]) for i in followers}
    goal = world.specs[leader].goal
    assert goal is not None
    for _ in range(60):
        inputs = np.zeros((world.n_robots, 2))
        infos: list = [None] * world.n_robots
        inputs[leader] = go_to_goal(observations[leader].state, goal)
        results = formula.act_team(
            [observations[i] for i in followers], [states[i] for i in followers]
        )
        for i, (u, state, info) in zip(followers, results, strict=True):
            inputs[i], states[i], infos[i] = u, state, info
        observations, _ = world.step(inputs, infos)
    run = world.trajectory()
    start_gap = np.linalg.norm(run.states[0, leader, :2] - goal)
    end_gap = np.linalg.norm(run.states[-1, leader, :2] - goal)
    assert start_gap - end_gap > 0.5  # 3 s at up to 0.3 m/s
    error = run.states[:, followers, :2] - np.array(
        [world.formation.nominal_states(x)[followers, :2] for x in run.states]
    )
    error_norm = np.linalg.norm(error, axis=-1).max(axis=1)
    assert error_norm[-1] < 0.25
    assert (run.filter_status[:, leader] == FilterStatus.NONE).all()
    assert set(np.unique(run.filter_status[:, followers])) <= {
        FilterStatus.INACTIVE,
        FilterStatus.ACTIVE,
    }
    robot_robot, robot_obstacle = clearances(run.states, world.radius, world.obstacles)
    s = world.sim.safety_distance
    assert robot_robot.min() >= s - SAFETY_TOLERANCE
    assert robot_obstacle.min() >= s - SAFETY_TOLERANCE
