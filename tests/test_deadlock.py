"""Deadlock detector, resolver and mission metrics (paper III-C, issue 5; docs/deadlock.md)."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from formula_mpc.barriers import DistanceBarrier
from formula_mpc.config import DeadlockConfig
from formula_mpc.controllers.base import Observation, advance_detector, yielding_teammates
from formula_mpc.controllers.clf_cbf_qp_dr import build
from formula_mpc.deadlock import (
    DeadlockSignals,
    DeadlockState,
    activations,
    choose_turn,
    filter_change,
    perturb_nominal,
    perturb_velocity,
    replay,
    resolver_step,
    transformation,
    update,
)
from formula_mpc.dynamics import Unicycle, wrap_angle
from formula_mpc.metrics import compute_metrics, deadlock_flags, mission_metrics
from formula_mpc.run_output import read_trajectory_csv, write_run
from formula_mpc.safety_filter import SafetyFilter
from formula_mpc.scenarios import Scenario, load_scenario, scenario_from_dict
from formula_mpc.scenarios.generators import perturb_starts_goals
from formula_mpc.simulate import Trajectory, robot_specs, simulate

CFG = DeadlockConfig()
DT = 0.05
STALLED = DeadlockSignals(speed=0.0, accel_cut=0.5, turn_change=0.0, target_distance=1.0)
MOVING = DeadlockSignals(speed=0.3, accel_cut=0.0, turn_change=0.0, target_distance=1.0)


def perturbed(name: str, seed: int) -> Scenario:
    """A scenario's seeded variant: starts and goals moved by up to 5 cm and 3 degrees."""
    return perturb_starts_goals(load_scenario(name), 0.05, np.deg2rad(3.0), seed)


def run_dr(scenario: Scenario, **deadlock: object) -> tuple[Trajectory, dict[str, object]]:
    controller = build(scenario.robot_params(), scenario.sim_config(), {"deadlock": deadlock})
    trajectory = simulate(scenario, controller)
    return trajectory, compute_metrics(trajectory, scenario)


def flags(signals: list[DeadlockSignals], cfg: DeadlockConfig = CFG) -> list[bool]:
    """The flag in force at each step when the detector is fed ``signals``."""
    state, out = DeadlockState(), []
    for s in signals:
        out.append(state.active)
        _, state = update(cfg, state, s, DT)
    return out


# -- detector ---------------------------------------------------------------------------


def test_detector_fires_once_a_robot_braked_to_rest_far_from_its_goal_stays_stalled_a_window():
    window = round(CFG.stall_window / DT)
    history = flags([STALLED] * (window + 5))
    # Stalled during steps 0 .. window - 1 (one stall window): applied from step `window`.
    assert not any(history[:window])
    assert all(history[window:])


def test_detector_needs_all_three_conditions():
    window = round(CFG.stall_window / DT) + 5
    merely_slow = replace(STALLED, accel_cut=0.0, turn_change=0.0)  # the filter does nothing
    near_goal = replace(STALLED, target_distance=0.5 * CFG.distance_threshold)
    creeping = replace(STALLED, speed=1.5 * CFG.speed_threshold)
    for signals in (merely_slow, near_goal, creeping):
        assert not any(flags([signals] * window)), signals
    kept_from_turning = replace(STALLED, accel_cut=0.0, turn_change=1.0)
    assert flags([kept_from_turning] * window)[-1]


def test_an_interrupted_stall_starts_the_window_again():
    window = round(CFG.stall_window / DT)
    signals = ([STALLED] * (window - 2) + [MOVING]) * 5
    assert not any(flags(signals))


def test_input_box_saturation_alone_is_not_a_filter_intervention():
    # A robot at rest turning in place: the nominal asks 4 rad/s, the box allows 2 rad/s.
    dynamics = Unicycle()
    state = np.array([0.0, 0.0, 0.0, 0.0])
    lower, upper = dynamics.input_bounds(state, DT)
    u_nominal = np.array([1.5, 4.0])
    u_applied = dynamics.saturate(state, u_nominal, DT)
    np.testing.assert_allclose(filter_change(u_nominal, u_applied, lower, upper), 0.0)
    braked = np.array([0.0, 2.0])
    np.testing.assert_allclose(filter_change(u_nominal, braked, lower, upper), [1.0, 0.0])


def test_detector_does_not_fire_on_a_robot_that_is_merely_slow_far_from_obstacles():
    # A lone leader cruising at 0.04 m/s (below the speed threshold) on an empty floor.
    data = {
        "name": "slow",
        "workspace": {"x_min": 0.0, "x_max": 6.0, "y_min": 0.0, "y_max": 2.0},
        "duration": 20.0,
        "robots": [{"name": "L", "role": "leader", "start": [0.5, 1.0, 0.0], "goal": [5.5, 1.0]}],
    }
    scenario = scenario_from_dict(data, "slow")
    controller = build(
        scenario.robot_params(), scenario.sim_config(), {"leader": {"cruise_speed": 0.04}}
    )
    trajectory = simulate(scenario, controller)
    speed = trajectory.states[10:, 0, 3]
    assert speed.max() < CFG.speed_threshold  # slow the whole time
    assert np.all(np.linalg.norm(trajectory.states[:, 0, :2] - [5.5, 1.0], axis=1) > 4.0)
    metrics = compute_metrics(trajectory, scenario)
    assert metrics["deadlock_events"] == 0
    assert metrics["time_in_deadlock_s"] == 0.0
    assert not np.any(trajectory.extras["deadlock_detected"])


# -- hysteresis -------------------------------------------------------------------------


def run_lengths(history: list[bool]) -> list[tuple[bool, int]]:
    runs: list[tuple[bool, int]] = []
    for value in history:
        if runs and runs[-1][0] == value:
            runs[-1] = (value, runs[-1][1] + 1)
        else:
            runs.append((value, 1))
    return runs


def test_hysteresis_never_toggles_on_consecutive_steps():
    # Worst case: the conflict appears and clears at every step once active.
    window = round(CFG.stall_window / DT)
    history = flags([STALLED] * (window + 1) + [STALLED, MOVING] * 400)
    changes = np.flatnonzero(np.diff(np.asarray(history, dtype=int)))
    assert len(changes) > 0 and np.all(np.diff(changes) > 1)
    rng = np.random.default_rng(0)
    for _ in range(20):
        history = flags([STALLED if rng.random() < 0.7 else MOVING for _ in range(2000)])
        runs = run_lengths(history)
        minimum = min(CFG.min_active_time, CFG.stall_window) / DT - 1e-6
        assert all(length >= minimum for _, length in runs[1:-1]), runs


def test_resolver_stays_on_at_least_the_minimum_time_and_releases_after_the_robot_moves():
    window = round(CFG.stall_window / DT)
    on = round(CFG.min_active_time / DT)
    history = flags([STALLED] * (window + 1) + [MOVING] * (on + 40))
    first = history.index(True)
    assert all(history[first : first + on])
    off = history.index(False, first)
    assert off - first >= on
    assert (off - first) * DT <= CFG.min_active_time + CFG.release_window + 2 * DT


def test_resolver_gives_up_after_the_maximum_time_and_needs_a_new_window():
    window = round(CFG.stall_window / DT)
    history = flags([STALLED] * (window + 1 + round(CFG.max_active_time / DT) + window + 5))
    runs = run_lengths(history)
    assert runs[1] == (True, round(CFG.max_active_time / DT))
    assert runs[2] == (False, window)


# -- perturbation -----------------------------------------------------------------------


def test_perturbation_is_a_bounded_clockwise_rotation_about_the_robot():
    rng = np.random.default_rng(1)
    x = np.column_stack(
        [rng.uniform(-5, 5, (500, 2)), rng.uniform(-np.pi, np.pi, 500), rng.uniform(0, 0.5, 500)]
    )
    x_hat = x + np.column_stack(
        [rng.normal(0, 1, (500, 2)), rng.uniform(-3, 3, 500), rng.uniform(-0.5, 0.5, 500)]
    )
    for angle in (np.pi / 6, np.pi / 2, 2.5):
        cfg = DeadlockConfig(turn_angle=angle)
        x_tilde = perturb_nominal(cfg, x, x_hat)
        d_hat, d_tilde = x_hat[:, :2] - x[:, :2], x_tilde[:, :2] - x[:, :2]
        # Bounded: same distance to the robot, same speed, heading moved by exactly phi.
        np.testing.assert_allclose(
            np.linalg.norm(d_tilde, axis=1), np.linalg.norm(d_hat, axis=1), rtol=1e-12
        )
        np.testing.assert_array_equal(x_tilde[:, 3], x_hat[:, 3])
        np.testing.assert_allclose(wrap_angle(x_tilde[:, 2] - x_hat[:, 2]), -angle, atol=1e-12)
        # Clockwise (to the robot's right) by exactly phi.
        cross = d_hat[:, 0] * d_tilde[:, 1] - d_hat[:, 1] * d_tilde[:, 0]
        turned = np.arctan2(cross, np.einsum("ij,ij->i", d_hat, d_tilde))
        np.testing.assert_allclose(turned, -angle, atol=1e-9)
        # The paper's form x_tilde = T (x_hat - x) + x, T = blockdiag(R(-phi), 1, 1).
        plain = replace(cfg, rotate_heading=False)
        np.testing.assert_allclose(
            perturb_nominal(plain, x, x_hat), (x_hat - x) @ transformation(cfg).T + x, atol=1e-12
        )


def test_perturbation_of_a_horizon_rotates_the_whole_nominal_trajectory_rigidly():
    x = np.array([1.0, 2.0, 0.3, 0.2])
    t = np.arange(21) * DT
    x_hat = np.column_stack([1.5 + 0.3 * t, 2.0 + 0 * t, 0 * t, 0.3 + 0 * t])  # (H + 1, 4)
    right = DeadlockConfig(turn_angle=np.pi / 2)
    x_tilde = perturb_nominal(right, x, x_hat)
    assert x_tilde.shape == (21, 4)
    for k in range(21):
        np.testing.assert_array_equal(x_tilde[k], perturb_nominal(right, x, x_hat[k]))
    velocity = np.diff(x_tilde[:, :2], axis=0) / DT
    expected = perturb_velocity(right, np.tile([0.3, 0.0], (20, 1)))
    np.testing.assert_allclose(velocity, expected, atol=1e-12)
    np.testing.assert_allclose(velocity, [[0.0, -0.3]] * 20, atol=1e-12)  # east -> south
    np.testing.assert_allclose(x_tilde[:, 2], -np.pi / 2)  # heading turned with it
    with pytest.raises(ValueError, match="last axis of 4"):
        perturb_nominal(CFG, x[:3], x_hat)


def test_one_turning_convention_sends_face_to_face_robots_to_opposite_sides():
    west = np.array([-1.0, 0.0, 0.0, 0.0])
    east = np.array([1.0, 0.0, np.pi, 0.0])
    west_target = perturb_nominal(CFG, west, np.array([1.0, 0.0, 0.0, 0.3]))
    east_target = perturb_nominal(CFG, east, np.array([-1.0, 0.0, np.pi, 0.3]))
    # Each swerves to its own right: the west robot south, the east robot north.
    assert west_target[1] < -1.0 and east_target[1] > 1.0


def test_left_turn_is_the_mirror_image_of_the_right_turn_and_as_bounded():
    rng = np.random.default_rng(3)
    for _ in range(200):
        x = np.append(rng.uniform(-2, 2, 3), 0.2)
        x_hat = np.append(rng.uniform(-2, 2, 3), 0.3)
        right = perturb_nominal(CFG, x, x_hat, turn=1)
        left = perturb_nominal(CFG, x, x_hat, turn=-1)
        d_hat, d_right, d_left = x_hat[:2] - x[:2], right[:2] - x[:2], left[:2] - x[:2]
        assert np.linalg.norm(d_left) == pytest.approx(np.linalg.norm(d_hat), abs=1e-12)
        cross = lambda a, b: a[0] * b[1] - a[1] * b[0]  # noqa: E731
        if np.linalg.norm(d_hat) > 1e-6:
            assert cross(d_hat, d_right) < 0 < cross(d_hat, d_left)  # right, then left
        assert wrap_angle(left[2] - x_hat[2]) == pytest.approx(CFG.turn_angle, abs=1e-12)
    with pytest.raises(ValueError, match="turn must be"):
        perturb_nominal(CFG, x, x_hat, turn=2)


def test_follower_stalled_by_obstacles_alone_turns_towards_the_robots_it_follows():
    x = np.array([3.5, 1.75, 0.0, 0.0])  # at a wall, facing it
    x_hat = np.array([5.5, 1.75, 0.0, 0.3])  # its slot lies behind the wall
    leader_left, leader_right = np.array([6.0, 2.25]), np.array([6.0, 1.25])
    nobody = np.zeros((0, 4))
    assert choose_turn(CFG, x, x_hat, nobody, leader_left) == -1
    assert choose_turn(CFG, x, x_hat, nobody, leader_right) == 1
    # A leader, or a robot outside any formation, keeps right.
    assert choose_turn(CFG, x, x_hat, nobody, None) == 1
    # A robot-robot conflict keeps one convention for everyone.
    teammate = np.array([[3.6, 2.1, 0.0, 0.0]])
    assert choose_turn(CFG, x, x_hat, teammate, leader_left) == 1
    far_teammate = np.array([[2.0, 3.0, 0.0, 0.0]])
    assert choose_turn(CFG, x, x_hat, far_teammate, leader_left) == -1
    assert choose_turn(replace(CFG, follow_sources=False), x, x_hat, nobody, leader_left) == 1


def test_a_robot_whose_only_close_robots_yield_to_it_holds_its_nominal():
    x = np.array([3.75, 2.39, -0.5, 0.0])  # the first follower, wedged in a doorway
    x_hat = np.array([5.5, 2.75, 0.0, 0.3])
    second = np.array([[3.75, 2.11, 0.5, 0.0]])  # the second follower, beside it
    leader = np.array([6.0, 2.25])
    assert choose_turn(CFG, x, x_hat, second, leader, yielding=second) == 0
    # The second follower does not hold: the first does not yield to it.
    assert choose_turn(CFG, second[0], x_hat, x[None], leader, yielding=np.zeros((0, 4))) == 1
    # Anyone else close by: back to the common rule.
    stranger = np.array([[3.4, 2.6, 0.0, 0.0]])
    both = np.vstack([second, stranger])
    assert choose_turn(CFG, x, x_hat, both, leader, yielding=second) == 1
    no_priority = replace(CFG, teammate_priority=False)
    assert choose_turn(no_priority, x, x_hat, second, leader, yielding=second) == 1
    # Holding is no perturbation at all.
    np.testing.assert_allclose(perturb_nominal(CFG, x, x_hat, turn=0), x_hat, atol=1e-12)


def test_teammates_that_yield_are_the_sources_with_a_higher_index():
    spec = robot_specs(load_scenario("narrow-passage"))[1]  # F1: hears L (0) and F2 (2)
    states = np.array([[0.0, 0.0, 0.0, 0.0], [2.0, 0.0, 0.0, 0.0]])
    obs = Observation(
        t=0.0,
        state=np.zeros(4),
        source_states=states[: len(spec.sources)],
        source_plans=None,
        obstacles=np.zeros((0, 3)),
        others=np.zeros((0, 4)),
        others_radius=np.zeros(0),
    )
    assert spec.index == 1 and sorted(spec.sources) == [0, 2]
    f2 = states[list(spec.sources).index(2)]  # only F2 (index 2) yields to F1
    np.testing.assert_array_equal(yielding_teammates(spec, obs), f2[None])


def test_an_event_keeps_the_side_it_fired_with():
    state = DeadlockState()
    window = round(CFG.stall_window / DT)
    for _ in range(window):
        _, state = update(CFG, state, STALLED, DT, turn=-1)
    assert state.active and state.turn == -1
    for _ in range(5):
        _, state = update(CFG, state, STALLED, DT, turn=1)
    assert state.active and state.turn == -1


def test_a_released_event_records_whether_it_timed_out_and_its_side():
    window = round(CFG.stall_window / DT)
    state = DeadlockState()
    for _ in range(window):
        _, state = update(CFG, state, STALLED, DT, turn=0)
    for _ in range(round(CFG.max_active_time / DT)):
        _, state = update(CFG, state, STALLED, DT)
    assert not state.active and state.timed_out and state.turn == 0 and state.events == 1
    # An event whose conflict clears is not a time-out.
    for _ in range(window):
        _, state = update(CFG, state, STALLED, DT, turn=0)
    assert state.active and not state.timed_out
    for _ in range(round(CFG.min_active_time / DT)):
        _, state = update(CFG, state, MOVING, DT)
    assert not state.active and not state.timed_out and state.events == 2


def test_a_robot_whose_hold_timed_out_keeps_right_next_time():
    spec = robot_specs(load_scenario("narrow-passage"))[1]  # F1: F2 (index 2) yields to it
    x = np.array([3.75, 2.39, -0.5, 0.0])  # wedged in the doorway, F2 beside it
    f2 = np.array([3.75, 2.11, 0.5, 0.0])
    leader = np.array([6.0, 2.25, 0.0, 0.3])
    sources = np.array([leader if j == 0 else f2 for j in spec.sources])
    obs = Observation(
        t=0.0,
        state=x,
        source_states=sources,
        source_plans=None,
        obstacles=np.zeros((0, 3)),
        others=f2[None],
        others_radius=np.array([0.1]),
    )
    x_hat = np.array([5.5, 2.75, 0.0, 0.3])
    bounds = (np.array([-1.0, -2.0]), np.array([1.0, 2.0]))
    braked = (np.array([1.0, 0.0]), np.zeros(2))  # the filter cuts a = 1 to 0: stalled
    about_to_fire = DeadlockState(stall_time=CFG.stall_window - DT, turn=0)

    def side(before: DeadlockState) -> int:
        new = advance_detector(CFG, before, spec, obs, x_hat, *braked, bounds)
        assert new.active
        return new.turn

    assert side(about_to_fire) == 0  # it holds while F2 yields
    assert side(replace(about_to_fire, timed_out=True)) == 1  # F2 did not: keep right
    assert side(replace(about_to_fire, turn=1, timed_out=True)) == 0  # a right turn timed out


def test_config_rejects_unphysical_settings():
    with pytest.raises(ValueError, match="turn_angle"):
        DeadlockConfig(turn_angle=0.0)
    with pytest.raises(ValueError, match="release_speed"):
        DeadlockConfig(release_speed=0.01)
    with pytest.raises(ValueError, match="min_active_time"):
        DeadlockConfig(min_active_time=10.0, max_active_time=5.0)
    with pytest.raises(ValueError, match="crowd_radius"):
        DeadlockConfig(crowd_radius=0.0)


# -- integration point: the resolver changes the nominal, never the filter --------------


def test_resolving_robot_gets_exactly_the_filters_answer_to_the_perturbed_nominal():
    scenario = load_scenario("head-on")
    controller = build(scenario.robot_params(), scenario.sim_config(), {})
    spec = robot_specs(scenario)[0]
    other = np.array([[0.35, 0.0, np.pi, 0.0]])
    obs = Observation(
        t=0.0,
        state=np.array([0.0, 0.0, 0.0, 0.0]),
        source_states=np.zeros((0, 4)),
        source_plans=None,
        obstacles=np.zeros((0, 3)),
        others=other,
        others_radius=np.array([0.1]),
    )
    state = controller.init(spec)
    u_plain, _, info_plain = controller.act(obs, state)
    resolving = replace(state, deadlock=DeadlockState(active=True))
    u, _, info = controller.act(obs, resolving)
    assert info.extra["resolver_active"] == 1.0 and info_plain.extra["resolver_active"] == 0.0
    assert info.u_nominal[1] < 0.0  # the perturbed nominal turns the robot to its right
    barrier = DistanceBarrier(robot_radius=0.1, clearance=0.05 + controller.safety.margin)
    same_filter = SafetyFilter(barrier, Unicycle(controller.robot), controller.safety, DT)
    expected = same_filter.certify_one(obs.state, info.u_nominal, obs.obstacles, other, [0.1])
    np.testing.assert_array_equal(u, expected.u)
    assert not np.array_equal(u, u_plain)


def test_resolver_step_uses_the_box_clipped_nominal():
    lower, upper = Unicycle().input_bounds(np.zeros(4), DT)
    state = DeadlockState()
    for _ in range(round(CFG.stall_window / DT) + 1):
        active, state = resolver_step(
            CFG,
            state,
            speed=0.0,
            u_nominal=np.array([0.5, 3.0]),
            u_safe=np.array([0.0, 2.0]),
            bounds=(lower, upper),
            target_distance=2.0,
            dt=DT,
        )
    assert active and state.events == 1


# -- closed loop with the analytic filter -----------------------------------------------


@pytest.mark.parametrize("name", ["head-on", "intersection"])
def test_symmetric_scenario_stalls_without_the_resolver(name: str):
    trajectory, metrics = run_dr(load_scenario(name), enabled=False)
    assert metrics["success"] is False
    assert metrics["collisions"] == 0
    assert metrics["deadlock_events"] >= 1
    assert None in metrics["time_to_goal_s"]
    final_speed = trajectory.states[-1, :, 3]
    assert np.all(final_speed < CFG.speed_threshold)  # stopped, not merely late
    assert not np.any(trajectory.extras["resolver_active"])


@pytest.mark.parametrize("name", ["head-on", "intersection"])
def test_resolver_breaks_the_stall_on_the_symmetric_and_perturbed_scenarios(name: str):
    for seed in range(4):
        scenario = perturbed(name, seed)
        trajectory, metrics = run_dr(scenario)
        if seed == 0:
            assert metrics["deadlock_events"] >= 1  # the exactly symmetric case needed it
        assert metrics["success"] is True, (name, seed)
        assert metrics["collisions"] == 0
        assert metrics["unsafe_feasible_steps"] == 0
        assert metrics["safety_rate_feasible"] == 1.0
        assert max(metrics["time_to_goal_s"]) < scenario.duration
        # The metric's offline replay is exactly the flag the controller used.
        online = trajectory.extras["deadlock_detected"] > 0
        np.testing.assert_array_equal(deadlock_flags(trajectory, scenario), online)
        assert metrics["deadlock_events"] == int(activations(online).sum())


def test_deadlock_metrics_are_recomputed_exactly_from_the_run_files(tmp_path: Path):
    scenario = load_scenario("head-on")
    controller = build(
        scenario.robot_params(), scenario.sim_config(), {"deadlock": {"enabled": False}}
    )
    trajectory = simulate(scenario, controller)
    metrics = compute_metrics(trajectory, scenario)
    assert metrics["deadlock_events"] >= 1 and metrics["time_in_deadlock_s"] > 0.0
    write_run(tmp_path, scenario, controller.name, controller.parameters(), trajectory, metrics)
    recorded = read_trajectory_csv(tmp_path / "trajectory.csv")  # no extras in the CSV
    assert recorded.extras == {}
    assert compute_metrics(recorded, scenario) == metrics


# -- mission metrics on a hand-made trajectory ------------------------------------------


def straight_line_trajectory(scenario: Scenario, speed: float) -> Trajectory:
    """Every robot slides on its straight line from start to goal at ``speed``."""
    starts = scenario.start_states()
    goals = np.array([g for g in scenario.goals()])
    length = np.linalg.norm(goals - starts[:, :2], axis=1)
    times = np.arange(0.0, length.max() / speed + 1.0, DT)
    fraction = np.clip(times[:, None] * speed / length[None, :], 0.0, 1.0)
    states = np.repeat(starts[None], len(times), axis=0)
    states[:, :, :2] = starts[None, :, :2] + fraction[..., None] * (goals - starts[:, :2])
    n = len(times) - 1
    return Trajectory(
        times=times,
        states=states,
        inputs=np.zeros((n, scenario.n_robots, 2)),
        nominal_inputs=np.zeros((n, scenario.n_robots, 2)),
        filter_status=np.ones((n, scenario.n_robots), dtype=np.int8),
        control_time=np.zeros((n, scenario.n_robots)),
    )


def test_time_to_goal_and_success_known_answers():
    scenario = load_scenario("head-on")
    lateral = scenario_from_dict(
        {
            **scenario.model_dump(mode="json", exclude_none=True),
            "robots": [
                {"name": "W", "role": "leader", "start": [-2.0, -0.5, 0.0], "goal": [2.0, -0.5]},
                {"name": "E", "role": "leader", "start": [2.0, 0.5, np.pi], "goal": [-2.0, 0.5]},
            ],
        },
        "lanes",
    )
    metrics = mission_metrics(straight_line_trajectory(lateral, 0.25), lateral)
    # 4 m at 0.25 m/s, arriving within the 0.15 m tolerance: (4 - 0.15) / 0.25 = 15.4 s.
    np.testing.assert_allclose(metrics["time_to_goal_s"], [15.4, 15.4], atol=DT + 1e-9)
    assert metrics["success"] is True and metrics["workspace_exits"] == 0
    assert metrics["deadlock_events"] == 0
    # The same motion on one line drives the two footprints through each other.
    collided = mission_metrics(straight_line_trajectory(scenario, 0.25), scenario)
    assert collided["success"] is False
    # Leaving the workspace is not a success either.
    trajectory = straight_line_trajectory(lateral, 0.25)
    trajectory.states[5, 0, 1] = -1.45  # one state with the footprint through the wall
    escaped = mission_metrics(trajectory, lateral)
    assert escaped["workspace_exits"] == 1 and escaped["success"] is False


def test_formation_succeeds_only_when_the_team_arrives_together():
    scenario = load_scenario("paper-2", seed=0)
    trajectory, metrics = run_dr(scenario)
    assert metrics["success"] is True
    leader_time, *follower_times = metrics["time_to_goal_s"]
    assert all(t is not None and t >= leader_time for t in follower_times)
    # Followers that stay at their start never arrive, so the team does not.
    stuck = replace(trajectory, states=trajectory.states.copy())
    stuck.states[:, 1:, :] = trajectory.states[0, 1:, :]
    late = mission_metrics(stuck, scenario)
    assert late["time_to_goal_s"][1:] == [None, None] and late["success"] is False


def test_replay_rejects_mismatched_shapes():
    with pytest.raises(ValueError, match="change needs shape"):
        replay(CFG, np.zeros((3, 2)), np.zeros((3, 2)), np.zeros((3, 2)), DT)
