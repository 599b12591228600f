"""Cold restarts of the fast MPC solver (``MPCConfig.restart_cost``, ``sqp.with_restarts``).

A warm-started solve that ends above ``restart_cost`` is solved again from zero inputs and
the cheaper plan is kept: checked against the two solves it chooses between, in a team
batch as alone, and in a closed loop, where it must lower the start-up formation error.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from formula_mpc.config import MPCConfig, RobotParams, config_from_dict
from formula_mpc.mpc import SolveStatus, WarmStart, clf_problem, make_solver, solve_sqp
from formula_mpc.mpc.solution import fallback_solution
from formula_mpc.mpc.sqp import SQPOptions, with_restarts
from formula_mpc.run import run

ROBOT, DT = RobotParams(), 0.05
N = MPCConfig().horizon_steps


def _problem(warm_inputs: np.ndarray, cfg: MPCConfig):
    """A robot at 0.2 m/s, 0.5 m behind a slot that moves along +x at 0.3 m/s."""
    x0 = np.array([0.0, 0.0, 0.0, 0.2])
    x_hat = np.zeros((N + 1, 4))
    x_hat[:, 0] = 0.5 + 0.3 * DT * np.arange(N + 1)
    x_hat[:, 3] = 0.3
    return clf_problem(x0, x_hat, ROBOT, cfg, DT, warm_inputs)


# Braking hard while spinning at full rate, the whole horizon long.
SPINNING = np.column_stack([np.full(N, ROBOT.a_min), np.full(N, ROBOT.omega_max)])


def _converged(cfg: MPCConfig):
    """A converged plan of :func:`_problem`, and the problem built around it."""
    converged = make_solver(dataclasses.replace(cfg, restart_cost=None, cold_start_iterations=50))
    plan = converged.solve(_problem(np.zeros((N, 2)), cfg), None)
    return plan, _problem(plan.inputs, cfg)


def _plain(options: SQPOptions) -> SQPOptions:
    """``options`` without restarts: the warm-started solve alone."""
    return dataclasses.replace(options, restart_cost=None)


def with_restart(problem, warm, first, options):  # one robot
    return with_restarts([problem], [warm], [first], options)[0]


def _assert_same_plan(a, b) -> None:
    np.testing.assert_array_equal(a.inputs, b.inputs)
    assert a.cost == b.cost and a.iterations == b.iterations and a.info == b.info


def test_a_restart_keeps_the_cold_plan_where_it_is_cheaper() -> None:
    cfg = MPCConfig(restart_cost=0.0, transient_iterations=0)
    solver = make_solver(cfg)
    problem, warm = _problem(SPINNING, cfg), WarmStart(inputs=SPINNING)
    first = solve_sqp(problem, warm, _plain(solver.options))
    cold = solve_sqp(problem, None, solver.options)
    got = with_restart(problem, warm, first, solver.options)
    assert cold.cost < 0.9 * first.cost  # the bad start's RTI stays far from the optimum
    np.testing.assert_array_equal(got.inputs, cold.inputs)
    np.testing.assert_array_equal(got.u, cold.u)
    assert got.cost == cold.cost
    assert got.iterations == first.iterations + cold.iterations
    for key in ("qp_iterations", "backtracks"):
        assert got.info[key] == first.info[key] + cold.info[key]
    assert got.info["restarted"] == 1.0
    assert got.solve_time > first.solve_time
    _assert_same_plan(solver.solve(problem, warm), got)  # what the solver itself does


def test_a_restart_keeps_the_warm_plan_where_it_is_cheaper() -> None:
    # A one-iteration cold start from zero inputs cannot match a converged plan.
    cfg = MPCConfig(restart_cost=0.0, cold_start_iterations=1)
    solver = make_solver(cfg)
    plan, problem = _converged(cfg)
    warm = dataclasses.replace(plan.warm_start, inputs=plan.inputs)
    first = solve_sqp(problem, warm, _plain(solver.options))
    cold = solve_sqp(problem, None, solver.options)
    got = solver.solve(problem, warm)
    assert first.cost < cold.cost
    np.testing.assert_array_equal(got.inputs, first.inputs)
    assert got.cost == first.cost
    assert got.iterations == first.iterations + cold.iterations
    assert got.info["restarted"] == 0.0


def test_a_failed_warm_solve_is_replaced_by_a_successful_cold_one() -> None:
    # The fallback holds a converged plan, cheaper than a one-iteration cold start: the
    # cold plan is kept all the same, because the fallback is no solution.
    cfg = MPCConfig(restart_cost=1.0e9, cold_start_iterations=1)  # a failure restarts
    solver = make_solver(cfg)
    plan, problem = _converged(cfg)
    warm = WarmStart(inputs=plan.inputs)
    failed = fallback_solution(problem, warm, SolveStatus.SOLVER_FAILED, 0.0, 0.0)
    cold = solve_sqp(problem, None, solver.options)
    assert cold.ok and failed.cost < cold.cost
    got = with_restart(problem, warm, failed, solver.options)
    assert got.ok and got.info["restarted"] == 1.0
    np.testing.assert_array_equal(got.inputs, cold.inputs)


def test_a_nan_warm_start_is_replaced_and_a_nan_problem_is_not_retried() -> None:
    cfg = MPCConfig(restart_cost=0.0)
    solver = make_solver(cfg)
    problem = _problem(np.zeros((N, 2)), cfg)
    warm = WarmStart(inputs=np.full((N, 2), np.nan))
    got = solver.solve(problem, warm)
    assert got.ok and got.info["restarted"] == 1.0
    broken = dataclasses.replace(problem, x0=np.array([np.nan, 0.0, 0.0, 0.0]))
    first = solve_sqp(broken, WarmStart(inputs=np.zeros((N, 2))), _plain(solver.options))
    assert first.status == SolveStatus.INVALID_INPUT
    assert with_restart(broken, WarmStart(inputs=np.zeros((N, 2))), first, solver.options) is first


def test_no_restart_at_or_below_the_cost_or_without_a_warm_start() -> None:
    cfg = MPCConfig(restart_cost=1.0e9)
    solver = make_solver(cfg)
    problem, warm = _problem(SPINNING, cfg), WarmStart(inputs=SPINNING)
    got, plain = solver.solve(problem, warm), solve_sqp(problem, warm, _plain(solver.options))
    np.testing.assert_array_equal(got.inputs, plain.inputs)
    assert got.iterations == plain.iterations and "restarted" not in got.info
    at_limit = dataclasses.replace(solver.options, restart_cost=plain.cost)
    assert with_restart(problem, warm, plain, at_limit) is plain
    cold_cfg = MPCConfig(restart_cost=0.0)
    cold = make_solver(cold_cfg).solve(_problem(SPINNING, cold_cfg), None)
    assert "restarted" not in cold.info  # a cold start is not started again


def test_restart_cost_must_be_none_or_non_negative() -> None:
    with pytest.raises(ValueError, match="restart_cost"):
        MPCConfig(restart_cost=-1.0)
    with pytest.raises(ValueError, match="restart_cost"):
        MPCConfig(restart_cost=float("nan"))
    assert config_from_dict(MPCConfig, {"restart_cost": 1.0e-3}).restart_cost == 1.0e-3
    assert config_from_dict(MPCConfig, {"restart_cost": None}).restart_cost is None
    with pytest.raises(ValueError, match="restart_cost must be a number"):
        config_from_dict(MPCConfig, {"restart_cost": "often"})


def test_team_restarts_give_each_robots_solve() -> None:
    cfg = MPCConfig(restart_cost=0.0)
    solver = make_solver(cfg)
    rng = np.random.default_rng(5)
    starts = [SPINNING, np.zeros((N, 2)), rng.uniform(-1.0, 1.0, (N, 2)), SPINNING[::-1]]
    problems = [_problem(inputs, cfg) for inputs in starts]
    warms = [WarmStart(inputs=inputs) for inputs in starts]
    team = solver.solve_batch(problems, warms)
    restarted = []
    for problem, warm, got in zip(problems, warms, team, strict=True):
        alone = solver.solve(problem, warm)
        np.testing.assert_array_equal(got.inputs, alone.inputs)
        np.testing.assert_array_equal(got.states, alone.states)
        assert got.cost == alone.cost and got.iterations == alone.iterations
        assert got.info == alone.info
        restarted.append(got.info["restarted"])
    assert 1.0 in restarted  # the spinning start at least is replaced


def test_restarts_lower_the_start_up_formation_error() -> None:
    # FORMULA's V (heading weight 0.1) on the obstacle-free paper-4: from rest the warm
    # start stays on a worse local minimum (docs/mpc.md, "Cold restarts").
    weights = list(MPCConfig.formula().error_weights)
    errors = {}
    for restart in (None, 1.0e-3):
        params = {"mpc": {"error_weights": weights, "restart_cost": restart}}
        result = run("paper-4", "mpc-clf", seed=0, params=params)
        errors[restart] = result.metrics["avg_formation_error"]
    assert errors[1.0e-3] < 0.85 * errors[None]  # measured: 0.587 against 0.762 mm


def test_an_mpc_behind_a_filter_keeps_the_short_iteration_rule() -> None:
    # The MPC-CLF defaults restart a costly warm start and iterate on; the settings of an
    # MPC behind a filter (FORMULA's) take at most 1 + 3 iterations and never restart.
    for cfg in (MPCConfig.filtered(), MPCConfig.formula()):
        problem, warm = _problem(SPINNING, cfg), WarmStart(inputs=SPINNING)
        got = make_solver(cfg).solve(problem, warm)
        assert got.ok and got.iterations <= 4 and "restarted" not in got.info
    assert MPCConfig.formula().error_weights == (1.0, 1.0, 0.1, 1.0)
    cfg = MPCConfig()
    got = make_solver(cfg).solve(_problem(SPINNING, cfg), WarmStart(inputs=SPINNING))
    assert got.ok and got.iterations > 4 and "restarted" in got.info
