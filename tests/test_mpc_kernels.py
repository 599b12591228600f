"""The compiled arithmetic (``MPCConfig.kernels = "numba"``) against the numpy one.

Kernel by kernel (rollout and sensitivities, QP assembly, warm-start projection) and for
whole solves, alone, in a team and along a closed loop: the plans agree with
``solve_sqp``'s to round-off (``1e-9``), with the same iteration counts and statuses.
The choice of arithmetic itself (``auto``, a missing numba) is checked without numba.
"""

from __future__ import annotations

from dataclasses import replace
from importlib.util import find_spec

import numpy as np
import pytest

from formula_mpc.config import MPCConfig, RobotParams
from formula_mpc.controllers import make_controller
from formula_mpc.mpc import (
    FastSolver,
    SolveStatus,
    clf_problem,
    make_solver,
    solve_sqp,
    solve_sqp_team,
)
from formula_mpc.mpc import sqp as sqp_module
from formula_mpc.mpc.model import project_inputs, rollout_with_sensitivities
from formula_mpc.mpc.qp import warm_sense
from formula_mpc.mpc.sqp import SQPOptions, resolve_kernels
from formula_mpc.mpc.team import qp_buffer
from formula_mpc.scenarios import load_scenario
from formula_mpc.simulate import simulate

ROBOT, DT = RobotParams(), 0.05
PLAN_TOL = 1e-9
"""Largest allowed difference between the two arithmetics' plans [m/s^2, rad/s]."""

needs_numba = pytest.mark.skipif(
    find_spec("numba") is None, reason="numba is not installed (the fast extra)"
)


def _warm_problems(count: int, seed: int, cfg: MPCConfig):
    """Robots 0.3-1 m off a slot moving at 0.3 m/s, each with a one-step-old plan."""
    rng = np.random.default_rng(seed)
    solver = make_solver(replace(cfg, kernels="numpy"))
    problems, warms = [], []
    for _ in range(count):
        x0 = np.array([*rng.uniform(-1, 1, 2), rng.uniform(-np.pi, np.pi), rng.uniform(0, 0.4)])
        x_hat = np.zeros((cfg.horizon_steps + 1, 4))
        x_hat[:, 0] = 0.3 * DT * np.arange(cfg.horizon_steps + 1)
        x_hat[:, 3] = 0.3
        first = solver.solve(clf_problem(x0, x_hat, ROBOT, cfg, DT), None)
        problems.append(clf_problem(x0, x_hat, ROBOT, cfg, DT, first.warm_start.inputs))
        warms.append(first.warm_start)
    return problems, warms


def _assert_close(got, want) -> None:
    """The same solve up to round-off: plan, states, cost; the same counts and status."""
    np.testing.assert_allclose(got.inputs, want.inputs, rtol=0, atol=PLAN_TOL)
    np.testing.assert_allclose(got.states, want.states, rtol=0, atol=PLAN_TOL)
    assert got.cost == pytest.approx(want.cost, rel=1e-9, abs=1e-12)
    assert (got.status, got.iterations, got.info) == (want.status, want.iterations, want.info)
    np.testing.assert_allclose(got.warm_start.inputs, want.warm_start.inputs, atol=PLAN_TOL)
    np.testing.assert_allclose(
        got.warm_start.multipliers, want.warm_start.multipliers, rtol=1e-6, atol=1e-6
    )


def _team_of(problems):
    """The numpy batch's shared data, the kernels' data and the kernels module."""
    from formula_mpc.mpc import _kernels, compiled
    from formula_mpc.mpc.team import _Team

    team = _Team(problems)
    return team, compiled._data(problems, team.layout), _kernels


@needs_numba
def test_kernel_rollout_and_sensitivities_match_the_model() -> None:
    problems, _ = _warm_problems(4, 1, MPCConfig())
    team, data, kernels = _team_of(problems)
    rng = np.random.default_rng(1)
    inputs = rng.uniform(-1.5, 1.5, (4, team.n, 2))
    it = kernels.Iterates.empty(4, team.n, np.zeros((4, team.n)), np.zeros((4, 4 * team.n)))
    kernels.start(data, inputs, it)
    for r, p in enumerate(problems):
        states, sens = rollout_with_sensitivities(p.x0, it.inputs[r], DT)
        np.testing.assert_allclose(it.states[r], states, rtol=0, atol=1e-12)
        np.testing.assert_allclose(it.sens[r], sens, rtol=0, atol=1e-12)


@needs_numba
def test_kernel_start_projects_warm_starts_as_project_inputs() -> None:
    problems, _ = _warm_problems(3, 2, MPCConfig())
    team, data, kernels = _team_of(problems)
    n = team.n
    guesses = np.stack(
        [
            np.tile([ROBOT.a_max * 3, 0.2], (n, 1)),  # beyond the box, then the speed band
            np.tile([ROBOT.a_min, -0.5], (n, 1)),  # braking below the band
            np.zeros((n, 2)),  # inside
        ]
    )
    it = kernels.Iterates.empty(3, n, np.zeros((3, n)), np.zeros((3, 4 * n)))
    kernels.start(data, guesses, it)
    for r, p in enumerate(problems):
        want = project_inputs(p.x0, guesses[r], p.u_lower, p.u_upper, p.v_lower, p.v_upper, DT)
        np.testing.assert_allclose(it.inputs[r], want, rtol=0, atol=1e-15)
        speeds = it.states[r, 1:, 3]
        assert np.all(speeds >= p.v_lower - 1e-12) and np.all(speeds <= p.v_upper + 1e-12)


@needs_numba
@pytest.mark.parametrize("curvature", ["lagrangian", "rows", "none"])
def test_kernel_qps_match_the_numpy_batch(curvature: str) -> None:
    from formula_mpc.mpc.compiled import _CURVATURE_MODES

    problems, warms = _warm_problems(5, 3, MPCConfig())
    team, data, kernels = _team_of(problems)
    b, n = len(problems), team.n
    mult = np.array([w.multipliers for w in warms])
    duals = np.array([w.qp_duals for w in warms])
    it = kernels.Iterates.empty(b, n, mult, duals)
    kernels.start(data, np.array([w.inputs for w in warms]), it)
    rows = np.arange(b)
    *_, want = team.qps(None, it.inputs, it.states, it.sens, mult, curvature)
    *_, buffer = qp_buffer(b, n)
    sense = np.empty((b, len(team.layout.sense)), dtype=team.layout.sense.dtype)
    finite = np.zeros(b, dtype=np.bool_)
    mode = _CURVATURE_MODES[curvature]
    kernels.build(data, rows, it, mode, team.layout.sense, buffer, sense, finite)
    scale = 1.0 + np.abs(want)
    np.testing.assert_allclose(buffer / scale, want / scale, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(sense, warm_sense(team.layout.sense, duals))
    assert finite.all()
    it.states[2, 4, 0] = np.nan  # a non-finite state: that robot's QP data are not finite
    kernels.build(data, rows, it, mode, team.layout.sense, buffer, sense, finite)
    assert finite.tolist() == [True, True, False, True, True]


@needs_numba
@pytest.mark.parametrize(
    "change",
    [
        {},
        {"line_search": False},
        {"clf_curvature": "rows"},
        {"clf_curvature": "none"},
        {"max_iterations": 3, "transient_iterations": 0},
        {"transient_iterations": 6, "max_backtracks": 1},
    ],
)
def test_compiled_solves_match_the_numpy_solves(change: dict) -> None:
    problems, warms = _warm_problems(6, 4, MPCConfig())
    numpy_options = replace(make_solver(MPCConfig(kernels="numpy")).options, **change)
    options = replace(numpy_options, kernels="numba")
    team = solve_sqp_team(problems, warms, options)
    for problem, warm, got in zip(problems, warms, team, strict=True):
        want = solve_sqp(problem, warm, numpy_options)
        _assert_close(got, want)
        _assert_close(FastSolver(options).solve(problem, warm), want)


@needs_numba
def test_compiled_team_step_matches_numpy_along_a_closed_loop(monkeypatch) -> None:
    """``paper-8`` with FORMULA (filter and deadlock resolver in the loop), team step on
    the compiled kernels: every batch it solved, solved again robot by robot in numpy."""
    from formula_mpc.mpc import compiled

    batches = []
    real = compiled.solve_batch

    def spy(problems, warms, options):
        solved = real(problems, warms, options)
        batches.append((problems, warms, options, solved))
        return solved

    monkeypatch.setattr(compiled, "solve_batch", spy)
    scenario = load_scenario("paper-8", seed=0)
    scenario = type(scenario).model_validate({**scenario.to_yaml_dict(), "duration": 4.0})
    method = make_controller("formula", scenario.robot_params(), scenario.sim_config())
    assert method.solver.options.kernels == "numba"
    result = simulate(scenario, method, team_step=True)
    assert np.isfinite(result.states).all()
    assert len(batches) >= 70  # every step after the cold start
    iterations = set()
    for problems, warms, options, solved in batches:
        numpy_options = replace(options, kernels="numpy")
        for problem, warm, got in zip(problems, warms, solved, strict=True):
            _assert_close(got, solve_sqp(problem, warm, numpy_options))
            iterations.add(got.iterations)
    assert len(iterations) > 1  # transients: robots stop after different counts


@needs_numba
def test_a_robot_whose_compiled_qp_data_turn_non_finite_fails_alone(monkeypatch) -> None:
    from formula_mpc.mpc import _kernels

    real = _kernels.build

    def poisoned(data, rows, it, mode, base_sense, buffer, sense, finite):
        real(data, rows, it, mode, base_sense, buffer, sense, finite)
        if rows[0] == 0:
            finite[0] = False  # the first robot's QP data, as if they held a NaN

    monkeypatch.setattr(_kernels, "build", poisoned)
    problems, warms = _warm_problems(4, 5, MPCConfig())
    options = make_solver(MPCConfig(kernels="numba")).options
    solved = solve_sqp_team(problems, warms, options)
    assert solved[0].status == SolveStatus.SOLVER_FAILED and np.isfinite(solved[0].u).all()
    monkeypatch.undo()
    numpy_options = replace(options, kernels="numpy")
    for problem, warm, got in zip(problems[1:], warms[1:], solved[1:], strict=True):
        _assert_close(got, solve_sqp(problem, warm, numpy_options))


def test_auto_kernels_follow_numba_and_numba_without_it_is_a_clear_error(monkeypatch) -> None:
    installed = find_spec("numba") is not None
    assert resolve_kernels("auto") == ("numba" if installed else "numpy")
    assert resolve_kernels("numpy") == "numpy"
    monkeypatch.setattr(sqp_module.importlib.util, "find_spec", lambda name: None)
    assert resolve_kernels("auto") == "numpy"
    assert make_solver(MPCConfig()).options.kernels == "numpy"
    with pytest.raises(ImportError, match=r"formula-mpc\[fast\]"):
        make_solver(MPCConfig(kernels="numba"))


def test_unknown_kernels_are_rejected() -> None:
    with pytest.raises(ValueError, match="kernels must be"):
        MPCConfig(kernels="cuda")
    options = SQPOptions.from_config(MPCConfig(kernels="numpy"))
    with pytest.raises(ValueError, match="kernels must be"):
        replace(options, kernels="auto")  # the solver's options hold a resolved choice


@pytest.mark.parametrize("controller", ["mpc-clf", "formula"])
def test_a_run_records_the_arithmetic_it_used(controller: str) -> None:
    scenario = load_scenario("paper-4", seed=0)
    method = make_controller(controller, scenario.robot_params(), scenario.sim_config())
    recorded = method.parameters()["mpc"]["kernels"]
    assert recorded == method.solver.options.kernels == resolve_kernels("auto")
