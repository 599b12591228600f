"""A team step is local: in one batched ``act_team`` call, a robot's input depends only on
its own observation (what it may know), never on another robot's.

The team's MPCs and filters are built and solved in batches (``mpc.sqp.solve_batch``,
``SafetyFilter.certify``), so a bug that mixes rows between robots would let one robot's
sensing leak into another's input. The check: take a real mid-run team step, change one
robot's observation (its state and what it perceives), and step the team again. That
robot's input must change, every other robot's must not (to round-off: batched products
may round differently when the batch's contents change).
"""

from __future__ import annotations

import copy
import dataclasses

import numpy as np
import pytest

from formula_mpc.controllers import make_controller
from formula_mpc.scenarios import load_scenario
from formula_mpc.world import World

STEPS_BEFORE = 60
"""Team steps run before the checked one (3 s: the team is moving, among obstacles)."""
INPUT_TOL = 1e-9
"""Largest change allowed in an unperturbed robot's input [m/s^2, rad/s]."""


def _mid_run(method: str):
    """The controller, the team's observations and controller states after
    ``STEPS_BEFORE`` batched steps of ``paper-4`` seed 0."""
    scenario = load_scenario("paper-4", seed=0)
    controller = make_controller(method, scenario.robot_params(), scenario.sim_config())
    world = World(scenario)
    observations = world.reset()
    states = [controller.init(spec) for spec in world.specs]
    for _ in range(STEPS_BEFORE):
        results = controller.act_team(observations, states)
        states = [state for _, state, _ in results]
        observations, _ = world.step(
            np.array([u for u, _, _ in results]), [info for _, _, info in results]
        )
    return controller, observations, states


def _inputs(controller, observations, states) -> np.ndarray:
    """The team's inputs for one batched step (the states copied: a step may not change
    the caller's)."""
    results = controller.act_team(observations, copy.deepcopy(states))
    return np.array([u for u, _, _ in results])


@pytest.mark.parametrize("method", ["formula", "mpc-clf", "mpc-cbf"])
def test_changing_one_robots_observation_changes_only_its_input(method: str) -> None:
    controller, observations, states = _mid_run(method)
    before = _inputs(controller, observations, states)
    assert np.isfinite(before).all()
    for j in range(len(observations)):
        obs = observations[j]
        moved = obs.state + np.array([0.05, -0.04, 0.3, -0.05])
        moved[3] = np.clip(moved[3], 0.0, controller.robot.v_max)
        changed = dataclasses.replace(
            obs, state=moved, obstacles=obs.obstacles[: max(len(obs.obstacles) - 1, 0)]
        )
        perturbed = [changed if i == j else o for i, o in enumerate(observations)]
        after = _inputs(controller, perturbed, states)
        others = np.arange(len(observations)) != j
        np.testing.assert_allclose(after[others], before[others], rtol=0, atol=INPUT_TOL)
        assert np.abs(after[j] - before[j]).max() > 1e-6, f"robot {j}'s input ignored its change"
