"""Fault models (docs/faults.md): noise statistics, drop and delay, failures, replay."""

from __future__ import annotations

import numpy as np
import pytest

from formula_mpc.bus import MessageBus
from formula_mpc.clearance import collision_count
from formula_mpc.controllers import make_controller
from formula_mpc.faults import CommsFaults, Faults, relay_sources, robust_margin
from formula_mpc.metrics import adrift, compute_metrics
from formula_mpc.scenarios import ScenarioError, load_scenario, scenario_from_dict
from formula_mpc.simulate import simulate
from formula_mpc.world import World


def with_faults(name: str, faults: dict | None, seed: int = 1, **changes):
    scenario = load_scenario(name, seed=seed)
    return scenario.model_validate({**scenario.model_dump(), **changes, "faults": faults})


@pytest.mark.parametrize(
    ("faults", "field"),
    [
        ({"comms": {"drop": 1.0}}, "faults.comms.drop"),
        ({"sensing": {"position_std": -0.1}}, "faults.sensing.position_std"),
        ({"comms": {"delay_s": {"min": 0.2, "max": 0.1}}}, "faults.comms.delay_s"),
        ({"failures": [{"robot": "F9", "at_s": 1.0}]}, "faults.failures.0.robot"),
        ({"sensing": {"position": 0.1}}, "faults.sensing.position"),
    ],
)
def test_invalid_faults_are_one_line_errors_naming_the_field(faults, field):
    data = load_scenario("paper-4", seed=0).model_dump(mode="json")
    with pytest.raises(ScenarioError) as err:
        scenario_from_dict({**data, "faults": faults}, "f.yaml")
    assert field in str(err.value) and "\n" not in str(err.value)


def test_perceived_positions_scatter_with_the_declared_sigma():
    sigma, heading = 0.03, 0.05
    scenario = with_faults(
        "paper-4",
        {"sensing": {"position_std": sigma, "heading_std": heading, "obstacle_std": sigma}},
    )
    world = World(scenario)
    own, others, obstacles = [], [], []
    observations = world.reset()
    truth = world.scenario.obstacle_array()
    for _ in range(200):
        x = world.states
        for i, obs in enumerate(observations):
            own.append(obs.state - x[i])
            others.append(obs.others[:, :2] - x[world.neighbours(i), :2])
            nearest = np.argmin(
                np.linalg.norm(truth[None, :, :2] - obs.obstacles[:, None, :2], axis=-1), axis=1
            )
            obstacles.append(obs.obstacles[:, :2] - truth[nearest, :2])
        observations, _ = world.step(np.zeros((world.n_robots, 2)))
    own = np.array(own)
    assert np.allclose(own[:, :2].std(axis=0), sigma, rtol=0.1)
    assert np.allclose(own[:, 2].std(), heading, rtol=0.1)
    assert np.allclose(own[:, :2].mean(axis=0), 0.0, atol=4 * sigma / np.sqrt(len(own)))
    assert np.allclose(np.concatenate(others).std(axis=0), sigma, rtol=0.1)
    assert np.allclose(np.concatenate(obstacles).std(axis=0), sigma, rtol=0.1)
    assert np.array_equal(world.trajectory().states[0], scenario.start_states())


def test_messages_are_lost_at_the_declared_rate():
    bus = MessageBus(10, CommsFaults(drop=0.2), 0.05, seed=3)
    for step in range(500):
        for sender in range(10):
            bus.publish("state", step, sender, np.zeros(4))
    assert bus.sent == 500 * 10 * 9
    assert bus.dropped / bus.sent == pytest.approx(0.2, abs=0.01)


def test_a_delayed_message_arrives_exactly_k_steps_later():
    dt, delay_steps = 0.05, 2
    bus = MessageBus(2, CommsFaults(delay_s=delay_steps * dt), dt, seed=0)
    bus.publish("state", 10, 0, np.array([1.0, 2.0, 0.0, 0.0]))
    for step in range(10, 10 + delay_steps):
        bus.deliver(step)
        assert bus.state_sent[1, 0] < 10
    bus.deliver(10 + delay_steps)
    assert bus.state_sent[1, 0] == 10
    assert bus.state_age(1, 0, 10 + delay_steps) == delay_steps
    assert np.array_equal(bus.state_estimate(1, 0, 10 + delay_steps), [1.0, 2.0, 0.0, 0.0])


def test_a_stale_state_is_advanced_along_its_senders_plan():
    bus = MessageBus(2, CommsFaults(delay_s=0.1), 0.05, seed=0)
    plan = np.zeros((5, 4))
    plan[:, 0] = np.arange(5.0)
    bus.publish("state", 0, 0, plan[0])
    bus.publish("plan", 0, 0, plan)
    for step in range(4):
        bus.deliver(step)
    # State sent at 0 arrives at 2; the plan made at 0 arrives at 3: at step 3 the state
    # is read off that plan, three steps on.
    assert np.array_equal(bus.state_estimate(1, 0, 3), plan[3])
    assert np.array_equal(bus.plan_estimate(1, 0, 3)[0], plan[2])


def test_observations_carry_the_age_of_delayed_messages():
    world = World(with_faults("paper-4", {"comms": {"delay_s": 0.1}}))
    world.reset()
    for _ in range(5):
        observations, _ = world.step(np.zeros((world.n_robots, 2)))
    follower = observations[1]
    assert np.array_equal(follower.source_ages, [2.0] * len(world.specs[1].sources))


def test_an_empty_faults_section_reproduces_the_fault_free_run():
    controller = make_controller("formula", *_params(load_scenario("paper-2", seed=0)), {})
    plain = with_faults("paper-2", None, seed=0, duration=3.0)
    empty = with_faults("paper-2", {}, seed=0, duration=3.0)
    a, b = simulate(plain, controller), simulate(empty, controller)
    assert np.array_equal(a.states, b.states)
    assert np.array_equal(a.inputs, b.inputs)


def test_a_run_with_faults_replays_exactly_from_its_record():
    scenario = with_faults(
        "paper-4-faults", load_scenario("paper-4-faults").faults.model_dump(), seed=2, duration=3.0
    )
    controller = make_controller("formula", *_params(scenario), {"safety": {"margin": 0.105}})
    first = simulate(scenario, controller)
    replayed = scenario_from_dict(scenario.to_yaml_dict(), "scenario.yaml")
    assert replayed.faults == scenario.faults
    second = simulate(replayed, controller)
    assert np.array_equal(first.states, second.states)
    other = simulate(
        with_faults("paper-4-faults", scenario.faults.model_dump(), seed=3, duration=3.0),
        controller,
    )
    assert not np.array_equal(first.states[-1], other.states[-1])


def test_followers_of_a_failed_robot_follow_the_robots_it_followed():
    formation = load_scenario("paper-4", seed=0).formation()
    assert relay_sources(formation, receiver=3, source=1, failed={1}) == [0]
    assert relay_sources(formation, receiver=4, source=2, failed={2}) == [0]
    assert relay_sources(formation, receiver=3, source=1, failed={1, 0}) == []


def test_the_team_arrives_around_a_robot_that_stops_mid_run():
    scenario = load_scenario("paper-4-robot-fault", seed=1)
    controller = make_controller("formula", *_params(scenario), {})
    trajectory = simulate(scenario, controller)
    metrics = compute_metrics(trajectory, scenario)
    assert metrics["collisions"] == 0
    assert metrics["success"]
    stop = round(5.0 / scenario.dt)
    failed = scenario.names().index("F1")
    assert trajectory.states[-1, failed, 3] == 0.0
    assert np.allclose(
        trajectory.states[stop + 20 :, failed, :2], trajectory.states[-1, failed, :2]
    )


def test_the_robust_margin_grows_with_the_noise():
    assert robust_margin(None) == 0.02
    faults = Faults.model_validate({"sensing": {"position_std": 0.02}})
    assert robust_margin(faults) == pytest.approx(0.02 + 3 * np.sqrt(2) * 0.02)
    assert load_scenario("paper-4-faults").controller.params["safety"]["margin"] >= robust_margin(
        load_scenario("paper-4-faults").faults
    )


def _params(scenario):
    return scenario.robot_params(), scenario.sim_config()


def test_moving_obstacles_with_noise_drop_and_delay_together_keep_the_team_safe() -> None:
    """All three target faults at once, among obstacles crossing at 0.3 m/s (one seed;
    benchmarks/bench_faults.py runs 100)."""
    faults = {"sensing": {"position_std": 0.02}, "comms": {"drop": 0.2, "delay_s": 0.1}}
    scenario = load_scenario("moving-crossing", seed=0)
    scenario = scenario.model_validate({**scenario.model_dump(), "faults": faults})
    margin = robust_margin(Faults.model_validate(faults))
    controller = make_controller(
        "formula", scenario.robot_params(), scenario.sim_config(), {"safety": {"margin": margin}}
    )
    metrics = compute_metrics(simulate(scenario, controller), scenario, controller.parameters())
    assert metrics["collisions"] == 0
    assert metrics["min_distance_swept"] >= scenario.safety_distance - 1e-3


def test_a_team_that_settles_without_its_failed_robot_has_not_timed_out() -> None:
    scenario = load_scenario("paper-4", seed=0)
    scenario = scenario.model_validate(
        {**scenario.model_dump(), "faults": {"failures": [{"robot": "F1", "at_s": 5.0}]}}
    )
    controller = make_controller("formula", scenario.robot_params(), scenario.sim_config())
    metrics = compute_metrics(simulate(scenario, controller), scenario, controller.parameters())
    assert metrics["success"]
    assert metrics["steps"] < round(scenario.duration / scenario.sim_config().dt)
    assert not metrics["timed_out"]
    f1 = scenario.names().index("F1")
    assert metrics["time_to_goal_s"][f1] is None  # the failed robot never arrives
    others = [t for i, t in enumerate(metrics["time_to_goal_s"]) if i != f1]
    assert metrics["mission_time_s"] == max(others)


def _line(start, velocity, steps=10, dt=0.1):
    """States ``(steps + 1, 4)`` of a robot moving at a constant velocity."""
    t = np.arange(steps + 1)[:, None] * dt
    p = np.asarray(start) + t * np.asarray(velocity)
    speed = np.hypot(*velocity)
    return np.column_stack(
        [p, np.full(len(t), np.arctan2(velocity[1], velocity[0])), np.full(len(t), speed)]
    )


def test_a_failed_robots_own_contact_with_an_obstacle_is_not_the_teams():
    obstacle = np.array([[1.0, 0.0, 0.2]])
    # robot 0 drifts into the obstacle after failing at step 2; robot 1 stays clear of it
    states = np.stack([_line([0.0, 0.0], [1.0, 0.0]), _line([0.0, 2.0], [0.0, 0.0])], axis=1)
    failed = np.zeros((len(states), 2), dtype=bool)
    failed[3:, 0] = True
    assert collision_count(states, 0.1, obstacle)[0] > 0
    assert collision_count(states, 0.1, obstacle, failed) == (0, 0)
    # a robot under control that touches the failed one still counts
    states[:, 1] = _line([2.0, 0.0], [-1.0, 0.0])
    hit = collision_count(states, 0.1, np.zeros((0, 3)), failed)
    assert hit[0] > 0 and hit == collision_count(states, 0.1, np.zeros((0, 3)))
    # two failed robots meeting: nobody steers either
    failed[3:, 1] = True
    assert collision_count(states, 0.1, np.zeros((0, 3)), failed) == (0, 0)


def test_robots_are_adrift_from_the_step_after_they_fail():
    scenario = with_faults("paper-4", {"failures": [{"robot": "F2", "at_s": 0.5}]})
    mask = adrift(scenario, 30)
    step, f2 = round(0.5 / scenario.sim_config().dt), scenario.names().index("F2")
    assert mask.shape == (30, scenario.n_robots)
    assert not mask[: step + 1].any() and mask[step + 1 :, f2].all()
    assert mask[:, [i for i in range(scenario.n_robots) if i != f2]].sum() == 0
    assert adrift(load_scenario("paper-4", seed=0), 30) is None
