"""Closed-loop behaviour of the CLF+CBF-QP baseline on the paper scenarios."""

from __future__ import annotations

import numpy as np
import pytest

from formula_mpc.run import run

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
