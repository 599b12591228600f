"""Closed-loop behaviour of the CLF+CBF-QP baseline on the paper scenarios."""

from __future__ import annotations

import numpy as np
import pytest

from formula_mpc.controllers import make_controller
from formula_mpc.controllers.clf_cbf_qp_dr import build as build_resolving
from formula_mpc.run import run
from formula_mpc.safety_filter import FilterStatus
from formula_mpc.scenarios import load_scenario
from formula_mpc.simulate import simulate

SEEDS = range(10)


@pytest.mark.slow
@pytest.mark.parametrize("scenario", ["paper-2", "paper-4", "paper-8"])
def test_clf_cbf_qp_never_collides_and_is_safe_at_every_feasible_step(scenario: str) -> None:
    for seed in SEEDS:
        metrics = run(scenario, "clf-cbf-qp", seed=seed).metrics
        assert metrics["collisions"] == 0, (scenario, seed)
        assert metrics["unsafe_feasible_steps"] == 0, (scenario, seed, metrics["min_distance"])
        assert metrics["safety_rate_feasible"] == 1.0
        assert metrics["min_distance"] > 0.0


@pytest.mark.slow
@pytest.mark.parametrize("scenario", ["paper-2", "paper-4", "paper-8"])
def test_unfiltered_formation_controller_collides_on_most_seeds(scenario: str) -> None:
    # The scenarios are not trivially easy: without a barrier the formation hits obstacles.
    collided = [run(scenario, "clf", seed=seed).metrics["collisions"] > 0 for seed in SEEDS]
    assert np.mean(collided) >= 0.7, collided


def test_leader_reaches_its_goal_on_an_open_floor() -> None:
    result = run("paper-2", "clf-cbf-qp", seed=0)
    assert result.metrics["goal_reached"]
    goal = result.scenario.goals()[0]
    assert np.linalg.norm(result.trajectory.states[-1, 0, :2] - goal) <= 0.15


@pytest.mark.parametrize("method", ["clf-cbf-qp", "clf-cbf-qp-dr"])
def test_the_team_step_gives_the_run_of_every_robot_alone(method: str) -> None:
    """``act_team`` (one batched filter call for the team) and every robot's own ``act``
    drive the same closed loop: every state, input and filter status agree to rounding.
    ``clf-cbf-qp-dr`` stands for :class:`ClfCbfQpDr`, which is not a registered method."""
    scenario = load_scenario("paper-8", seed=3).model_copy(update={"duration": 8.0})
    if method == "clf-cbf-qp-dr":
        controller = build_resolving(scenario.robot_params(), scenario.sim_config(), {})
    else:
        controller = make_controller(method, scenario.robot_params(), scenario.sim_config())
    team = simulate(scenario, controller, team_step=True)
    alone = simulate(scenario, controller, team_step=False)
    assert team.n_steps == alone.n_steps > 100
    np.testing.assert_allclose(team.states, alone.states, rtol=0, atol=1e-9)
    np.testing.assert_allclose(team.inputs, alone.inputs, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(team.filter_status, alone.filter_status)
    assert (team.filter_status == FilterStatus.ACTIVE).any()  # the filter acted
