"""Controllers see local information only; every method runs on every scenario."""

from __future__ import annotations

import numpy as np
import pytest

from formula_mpc.controllers import controller_names, make_controller
from formula_mpc.scenarios import load_scenario, scenario_names
from formula_mpc.simulate import perceive, simulate


def _with_extra_obstacle(scenario, obstacle):
    document = scenario.to_yaml_dict()
    added = dict(zip(("x", "y", "r"), obstacle, strict=True))
    document["obstacles"] = [*document["obstacles"], added]
    return type(scenario).model_validate(document)


def test_perception_drops_obstacles_and_robots_beyond_the_sensing_radius() -> None:
    states = np.array([[0.0, 0.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0], [5.0, 0.0, 0.0, 0.0]])
    obstacles = np.array([[0.0, 1.5, 0.2], [0.0, 1.9, 0.2]])
    seen, others, radii = perceive(0, states, 0.1, obstacles, sensing_radius=1.25)
    np.testing.assert_array_equal(seen, obstacles[:1])  # surface gaps 1.2 and 1.6
    np.testing.assert_array_equal(others, states[1:2])
    np.testing.assert_array_equal(radii, [0.1])


def test_an_obstacle_changes_nothing_until_some_robot_perceives_it() -> None:
    base = load_scenario("paper-2", seed=0)
    sim = base.sim_config()
    # Far ahead near the goal, off the path: first out of every robot's range.
    extra = (8.6, 3.0, 0.2)
    scenario = _with_extra_obstacle(base, extra)
    controller = make_controller("clf-cbf-qp", base.robot_params(), sim)
    a = simulate(base, controller)
    b = simulate(scenario, controller)
    radius = base.robot_params().radius
    gap = np.linalg.norm(a.states[:, :, :2] - np.array(extra[:2]), axis=-1) - radius - extra[2]
    first_seen = int(np.argmax((gap <= sim.sensing_radius).any(axis=1)))
    assert 10 < first_seen < len(a.inputs)
    np.testing.assert_array_equal(a.inputs[:first_seen], b.inputs[:first_seen])
    np.testing.assert_array_equal(a.states[: first_seen + 1], b.states[: first_seen + 1])


def test_a_follower_ignores_robots_it_neither_hears_nor_sees() -> None:
    scenario = load_scenario("paper-8", seed=1)
    formation = scenario.formation()
    controller = make_controller("clf-cbf-qp", scenario.robot_params(), scenario.sim_config())
    from formula_mpc.controllers.base import Observation
    from formula_mpc.simulate import robot_specs

    specs = robot_specs(scenario)
    follower = formation.followers[-1]
    spec = specs[follower]
    states = scenario.start_states()
    state = controller.init(spec)

    def observe(x: np.ndarray) -> Observation:
        seen, others, radii = perceive(follower, x, 0.1, scenario.obstacle_array(), 1.5)
        return Observation(
            t=0.0,
            state=x[follower],
            source_states=x[list(spec.sources)],
            source_plans=None,
            obstacles=seen,
            others=others,
            others_radius=radii,
            frame_heading=float(x[formation.leader, 2]),
        )

    strangers = [
        j
        for j in range(len(states))
        if j not in spec.sources and j != follower and j != formation.leader
    ]
    assert strangers
    far, farther = states.copy(), states.copy()
    far[strangers, :2] += 30.0  # out of sensing range in both versions, different states
    farther[strangers, :2] += 40.0
    farther[strangers, 2:] = [2.0, 0.4]
    u1, _, _ = controller.act(observe(far), state)
    u2, _, _ = controller.act(observe(farther), state)
    np.testing.assert_array_equal(u1, u2)


@pytest.mark.parametrize("scenario_name", scenario_names())
@pytest.mark.parametrize("method", controller_names())
def test_every_method_runs_every_scenario_deterministically(
    scenario_name: str, method: str
) -> None:
    scenario = load_scenario(scenario_name, seed=2)
    short = type(scenario).model_validate({**scenario.to_yaml_dict(), "duration": 1.0})
    controller = make_controller(method, short.robot_params(), short.sim_config())
    a = simulate(short, controller)
    b = simulate(short, controller)
    n = short.n_robots
    assert a.states.shape == (21, n, 4) and a.inputs.shape == (20, n, 2)
    assert np.all(np.isfinite(a.states)) and np.all(np.isfinite(a.inputs))
    np.testing.assert_array_equal(a.states, b.states)
