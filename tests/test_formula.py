"""The FORMULA controller: safe in closed loop, and its switches do what they say."""

from __future__ import annotations

import numpy as np
import pytest

from formula_mpc.barriers import DistanceBarrier
from formula_mpc.barriers.certified import LearnedBarrier
from formula_mpc.barriers.neural import DEFAULT_WEIGHTS, sha256_file
from formula_mpc.config import RobotParams, SimConfig
from formula_mpc.controllers import make_controller
from formula_mpc.run import run

SEEDS = range(3)  # the 20-seed figures are in docs/results.md (formula reproduce)


@pytest.mark.slow
@pytest.mark.parametrize("scenario", ["paper-2", "paper-4", "paper-8"])
def test_formula_never_collides_and_is_safe_at_every_feasible_step(scenario: str) -> None:
    for seed in SEEDS:
        metrics = run(scenario, "formula", seed=seed).metrics
        assert metrics["collisions"] == 0, (scenario, seed)
        assert metrics["unsafe_feasible_steps"] == 0, (scenario, seed, metrics["min_distance"])
        assert metrics["min_distance"] >= 0.05 - 1e-9


def test_formula_filters_with_the_shipped_neural_barrier_by_default() -> None:
    method = make_controller("formula", RobotParams(), SimConfig())
    assert isinstance(method.barrier, LearnedBarrier) and method.barrier.certified
    assert method.parameters()["barrier"] == {
        "kind": "neural",
        "weights": None,
        "sha256": sha256_file(DEFAULT_WEIGHTS),
        "allow_uncertified": False,
    }
    analytic = make_controller(
        "formula", RobotParams(), SimConfig(), {"barrier": {"kind": "analytic"}}
    )
    assert isinstance(analytic.barrier, DistanceBarrier)


def test_formula_refuses_weights_trained_for_another_robot_radius() -> None:
    with pytest.raises(ValueError, match="robot radius"):
        make_controller("formula", RobotParams(radius=0.2), SimConfig())


def test_formula_input_is_bounded_and_the_filter_changes_it_near_obstacles() -> None:
    result = run("paper-4", "formula", seed=0)
    trajectory = result.trajectory
    p = result.scenario.robot_params()
    assert np.all(np.isfinite(trajectory.inputs))
    assert np.all(np.abs(trajectory.inputs[..., 1]) <= p.omega_max + 1e-12)
    assert result.metrics["filter_active_fraction"] > 0.0
    changed = np.linalg.norm(trajectory.inputs - trajectory.nominal_inputs, axis=-1) > 1e-9
    assert changed.any() and not changed.all()


@pytest.mark.slow
@pytest.mark.parametrize("scenario", ["intersection", "head-on", "narrow-passage"])
def test_formula_with_its_resolver_completes_the_deadlock_scenarios_safely(scenario: str) -> None:
    for seed in range(2):  # seed 0 is the exactly symmetric case; 100 seeds: docs/results.md
        metrics = run(scenario, "formula", seed=seed).metrics
        assert metrics["success"] is True, (scenario, seed, metrics["time_to_goal_s"])
        assert metrics["collisions"] == 0 and metrics["unsafe_feasible_steps"] == 0
        assert metrics["workspace_exits"] == 0


@pytest.mark.slow
@pytest.mark.parametrize("scenario", ["intersection", "narrow-passage"])
def test_formula_without_its_resolver_stalls_on_the_symmetric_deadlock_scenarios(
    scenario: str,
) -> None:
    # head-on is left out: its two robots swerve past each other on round-off alone at
    # seed 0 (as without the resolver on most perturbed seeds; docs/deadlock.md).
    result = run(scenario, "formula", seed=0, params={"deadlock": {"enabled": False}})
    metrics = result.metrics
    assert metrics["success"] is False and None in metrics["time_to_goal_s"]
    assert metrics["collisions"] == 0 and metrics["deadlock_events"] >= 1
    assert not result.trajectory.extras["resolver_active"].any()
