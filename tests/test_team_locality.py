"""A team step is local: in one batched ``act_team`` call, a robot's input depends only on
its own observation (what it may know), never on another robot's.

The team's MPCs and filters are built and solved in batches (``mpc.sqp.solve_batch``,
``SafetyFilter.certify``), so a bug that mixes rows between robots would let one robot's
sensing leak into another's input. The check: take a real mid-run team step, change one
robot's observation (its state and what it perceives), and step the team again. That
robot's input must change, every other robot's must not (to round-off: batched products
may round differently when the batch's contents change), nor their SQP iteration counts
or plans.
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
TOL = 1e-12
"""Largest change allowed in an unperturbed robot's input [m/s^2, rad/s] and plan."""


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


def _step(controller, observations, states) -> list:
    """The team's ``(u, state, info)`` for one batched step (the states copied: a step
    may not change the caller's)."""
    return controller.act_team(observations, copy.deepcopy(states))


def _without_nearest_obstacle(obs):
    """``obs`` with its robot moved and the obstacle nearest to it no longer perceived."""
    moved = obs.state + np.array([0.05, -0.04, 0.3, -0.05])
    moved[3] = max(moved[3], 0.0)
    obstacles = obs.obstacles
    if len(obstacles):
        nearest = np.argmin(np.hypot(*(obstacles[:, :2] - obs.state[:2]).T) - obstacles[:, 2])
        obstacles = np.delete(obstacles, nearest, axis=0)
    return dataclasses.replace(obs, state=moved, obstacles=obstacles)


@pytest.mark.parametrize("method", ["formula", "mpc-clf", "mpc-cbf"])
def test_changing_one_robots_observation_changes_only_its_input(method: str) -> None:
    controller, observations, states = _mid_run(method)
    before = _step(controller, observations, states)
    assert all(np.isfinite(u).all() for u, _, _ in before)
    for j in range(len(observations)):
        perturbed = list(observations)
        perturbed[j] = _without_nearest_obstacle(observations[j])
        after = _step(controller, perturbed, states)
        for i, ((u0, _, info0), (u1, _, info1)) in enumerate(zip(before, after, strict=True)):
            if i == j:
                assert np.abs(u1 - u0).max() > 1e-6, f"robot {j}'s input ignored its change"
                continue
            where = f"robot {i}, robot {j} perturbed"
            np.testing.assert_allclose(u1, u0, rtol=0, atol=TOL, err_msg=where)
            np.testing.assert_allclose(info1.plan, info0.plan, rtol=0, atol=TOL, err_msg=where)
            assert info1.extra.get("iterations") == info0.extra.get("iterations"), where
            assert info1.filter_status == info0.filter_status, where
