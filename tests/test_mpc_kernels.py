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
import yaml

from formula_mpc.config import MPCConfig, RobotParams
from formula_mpc.controllers import make_controller
from formula_mpc.mpc import (
    FastSolver,
    SolveStatus,
    make_solver,
    solve_sqp,
    solve_sqp_team,
)
from formula_mpc.mpc import sqp as sqp_module
from formula_mpc.mpc.batch import qp_buffer
from formula_mpc.mpc.model import project_inputs, rollout_with_sensitivities
from formula_mpc.mpc.qp import warm_sense
from formula_mpc.mpc.sqp import SQPOptions, resolve_kernels, with_kernels_resolved
from formula_mpc.run import run
from formula_mpc.scenarios import load_scenario
from formula_mpc.simulate import simulate

ROBOT, DT = RobotParams(), 0.05
PLAN_TOL = 1e-9
"""Largest allowed difference between the two arithmetics' plans [m/s^2, rad/s]."""

needs_numba = pytest.mark.skipif(
    resolve_kernels("auto") != "numba", reason="numba is not installed (the fast extra)"
)


def _assert_close(got, want) -> None:
    """The same solve up to round-off: input, plan, states, cost, slacks, violations and
    warm start; the same counts and status."""
    np.testing.assert_allclose(got.u, want.u, rtol=0, atol=PLAN_TOL)
    np.testing.assert_allclose(got.inputs, want.inputs, rtol=0, atol=PLAN_TOL)
    np.testing.assert_allclose(got.states, want.states, rtol=0, atol=PLAN_TOL)
    assert got.cost == pytest.approx(want.cost, rel=1e-9, abs=1e-12)
    assert (got.status, got.iterations, got.info) == (want.status, want.iterations, want.info)
    a, b = got.evaluation, want.evaluation
    np.testing.assert_allclose(a.clf_slack, b.clf_slack, rtol=1e-9, atol=1e-12)
    assert a.input_violation == pytest.approx(b.input_violation, abs=1e-12)
    assert a.speed_violation == pytest.approx(b.speed_violation, abs=1e-12)
    np.testing.assert_allclose(got.warm_start.inputs, want.warm_start.inputs, atol=PLAN_TOL)
    # Multipliers scale with the slack price (1e3): a relative tolerance.
    for x, y in (
        (got.warm_start.multipliers, want.warm_start.multipliers),
        (got.warm_start.qp_duals, want.warm_start.qp_duals),
    ):
        np.testing.assert_allclose(x, y, rtol=1e-6, atol=1e-6)


def _team_of(problems):
    """The numpy batch's shared data, the kernels' data and the kernels module."""
    from formula_mpc.mpc import _kernels, compiled
    from formula_mpc.mpc.team import _Team

    team = _Team(problems)
    return team, compiled._data(problems, team.layout), _kernels


@needs_numba
def test_kernel_rollout_and_sensitivities_match_the_model(warm_problems) -> None:
    _, problems, _ = warm_problems(4, 1)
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
def test_kernel_start_projects_warm_starts_as_project_inputs(warm_problems) -> None:
    _, problems, _ = warm_problems(3, 2)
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
def test_kernel_qps_match_the_numpy_batch(curvature: str, warm_problems) -> None:
    from formula_mpc.mpc.compiled import _CURVATURE_MODES

    _, problems, warms = warm_problems(5, 3)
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
def test_compiled_solves_match_the_numpy_solves(iteration_change: dict, warm_problems) -> None:
    _, problems, warms = warm_problems(6, 4)
    numpy_options = replace(make_solver(MPCConfig(kernels="numpy")).options, **iteration_change)
    options = replace(numpy_options, kernels="numba")
    team = solve_sqp_team(problems, warms, options)
    for problem, warm, got in zip(problems, warms, team, strict=True):
        want = solve_sqp(problem, warm, numpy_options)
        _assert_close(got, want)
        _assert_close(FastSolver(options).solve(problem, warm), want)


@needs_numba
def test_compiled_line_search_backtracks_and_rejects_as_numpy(warm_problems) -> None:
    """Robots pushed off their plans (by up to 0.3 m and 1 rad, as a safety filter
    pushes them): full steps overshoot, so the line search halves some; with no halving
    allowed (``max_backtracks = 0``) those steps are rejected and the robots end on
    other plans. Both arithmetics take the same paths."""
    _, problems, warms = warm_problems(8, 6)
    rng = np.random.default_rng(7)  # four of the eight robots back-track
    pushed = [
        replace(p, x0=p.x0 + np.r_[rng.uniform(-0.3, 0.3, 2), rng.uniform(-1.0, 1.0), 0.0])
        for p in problems
    ]
    base = replace(make_solver(MPCConfig(kernels="numpy")).options, transient_iterations=6)
    plans = {}
    for max_backtracks in (4, 0):
        numpy_options = replace(base, max_backtracks=max_backtracks)
        options = replace(numpy_options, kernels="numba")
        solved = solve_sqp_team(pushed, warms, options)
        wants = [solve_sqp(p, w, numpy_options) for p, w in zip(pushed, warms, strict=True)]
        for got, want in zip(solved, wants, strict=True):
            _assert_close(got, want)
        plans[max_backtracks] = wants
    halved = [r for r, w in enumerate(plans[4]) if w.info["backtracks"] > 0]
    assert len(halved) >= 2  # the line search ran
    for r in halved:  # without halvings the same robots were rejected onto other plans
        assert np.abs(plans[0][r].inputs - plans[4][r].inputs).max() > 1e-6


@needs_numba
@pytest.mark.parametrize("failing_call", [1, 2, 3])
@pytest.mark.parametrize("how", ["exitflag", "nan"])
def test_compiled_qp_failures_end_a_solve_as_numpy(
    monkeypatch, failing_call, how, warm_problems
) -> None:
    """daqp failing on its k-th call of a solve: the fallback (first iteration) or the last
    good iterate (later), as ``solve_sqp`` gives them."""
    from formula_mpc.mpc import qp

    real = qp.solve_dense
    calls = [0]

    def flaky(P, q, A, lower, upper, sense, soft, tolerance):
        calls[0] += 1
        z, lam, exitflag, iterations = real(P, q, A, lower, upper, sense, soft, tolerance)
        if calls[0] != failing_call:
            return z, lam, exitflag, iterations
        if how == "nan":
            return np.full_like(z, np.nan), lam, exitflag, iterations
        return z, lam, -1, iterations

    monkeypatch.setattr(qp, "solve_dense", flaky)  # the daqp call of both arithmetics
    _, problems, warms = warm_problems(5, 7)
    numpy_options = replace(make_solver(MPCConfig(kernels="numpy")).options, transient_iterations=6)
    options = replace(numpy_options, kernels="numba")
    statuses, fired = set(), 0
    for problem, warm in zip(problems, warms, strict=True):
        calls[0] = 0
        got = FastSolver(options).solve(problem, warm)
        calls[0] = 0
        want = solve_sqp(problem, warm, numpy_options)
        fired += calls[0] >= failing_call  # the failure happened in this solve
        statuses.add(want.status)
        if want.status == SolveStatus.SOLVER_FAILED:  # the fallback: the projected warm plan
            assert got.status == want.status and got.iterations == want.iterations
            np.testing.assert_array_equal(got.inputs, want.inputs)
        else:
            _assert_close(got, want)
        assert np.isfinite(got.u).all()
    assert fired >= 1  # (seed 7: 2, 1, 3, 2 and 1 iterations; the third QP fails once)
    if failing_call == 1:
        assert statuses == {SolveStatus.SOLVER_FAILED}


@needs_numba
def test_kernel_finish_gives_the_numpy_warm_starts_and_violations(warm_problems) -> None:
    """Plans outside the input box and the speed band: the violations and the shifted
    warm starts of ``team._ends``, bit for bit."""
    from formula_mpc.mpc.team import _ends

    _, problems, warms = warm_problems(3, 8)
    team, data, kernels = _team_of(problems)
    b, n = len(problems), team.n
    rng = np.random.default_rng(8)
    it = kernels.Iterates.empty(b, n, rng.normal(size=(b, n)), rng.normal(size=(b, 4 * n)))
    kernels.start(data, np.array([w.inputs for w in warms]), it)
    it.inputs[0, 3, 0] = ROBOT.a_max + 0.25  # outside the box
    it.inputs[1, 5, 1] = -ROBOT.omega_max - 0.5
    it.states[2, 7, 3] = problems[2].v_upper[6] + 0.125  # too fast at step 7
    shift = team.layout.dual_shift
    out = (np.empty((b, n, 2)), np.empty((b, n)), np.empty((b, 4 * n)), np.empty((b, 2)))
    kernels.finish(data, it, shift, *out)
    want = _ends(team, (it.inputs, it.states), it.mult, it.duals)
    for got, expected in zip(out[:3], want[:3], strict=True):
        np.testing.assert_array_equal(got, expected)
    np.testing.assert_array_equal(out[3][:, 0], want[3])
    np.testing.assert_array_equal(out[3][:, 1], want[4])
    assert out[3][0, 0] == pytest.approx(0.25) and out[3][1, 0] == pytest.approx(0.5)
    assert out[3][2, 1] == pytest.approx(0.125)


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
def test_a_robot_whose_compiled_qp_data_turn_non_finite_fails_alone(
    monkeypatch, warm_problems
) -> None:
    from formula_mpc.mpc import _kernels

    real = _kernels.build

    def poisoned(data, rows, it, mode, base_sense, buffer, sense, finite):
        real(data, rows, it, mode, base_sense, buffer, sense, finite)
        if rows[0] == 0:
            finite[0] = False  # the first robot's QP data, as if they held a NaN

    monkeypatch.setattr(_kernels, "build", poisoned)
    _, problems, warms = warm_problems(4, 5)
    options = make_solver(MPCConfig(kernels="numba")).options
    solved = solve_sqp_team(problems, warms, options)
    assert solved[0].status == SolveStatus.SOLVER_FAILED and np.isfinite(solved[0].u).all()
    monkeypatch.undo()
    numpy_options = replace(options, kernels="numpy")
    for problem, warm, got in zip(problems[1:], warms[1:], solved[1:], strict=True):
        _assert_close(got, solve_sqp(problem, warm, numpy_options))


def test_auto_kernels_follow_numba_and_numba_without_it_is_a_clear_error(monkeypatch) -> None:
    installed = find_spec("numba") is not None
    assert resolve_kernels("auto") == ("numba" if installed else "numpy")  # and it works
    assert resolve_kernels("numpy") == "numpy"
    # A missing numba, or one that does not import (say, built for another numpy).
    monkeypatch.setattr(sqp_module, "_kernels_import", lambda: ImportError("no numba"))
    assert resolve_kernels("auto") == "numpy"
    assert make_solver(MPCConfig()).options.kernels == "numpy"
    with pytest.raises(ImportError, match=r"formula-mpc\[fast\].*no numba"):
        make_solver(MPCConfig(kernels="numba"))
    # The reference solver ignores the choice; a run of it records it as given.
    assert with_kernels_resolved(MPCConfig(solver="reference")).kernels == "auto"


def test_unknown_kernels_are_rejected() -> None:
    with pytest.raises(ValueError, match="kernels must be"):
        MPCConfig(kernels="cuda")
    options = SQPOptions.from_config(MPCConfig(kernels="numpy"))
    with pytest.raises(ValueError, match="kernels must be"):
        replace(options, kernels="auto")  # the solver's options hold a resolved choice


@pytest.mark.parametrize("controller", ["mpc-clf", "formula"])
def test_a_run_records_the_arithmetic_it_used(controller: str, tmp_path) -> None:
    scenario = load_scenario("paper-4", seed=0)
    method = make_controller(controller, scenario.robot_params(), scenario.sim_config())
    recorded = method.parameters()["mpc"]["kernels"]
    assert recorded == method.solver.options.kernels == resolve_kernels("auto")
    short = type(scenario).model_validate({**scenario.to_yaml_dict(), "duration": 1.0})
    first = run(short, controller, out=tmp_path / "run", plots=False)
    written = yaml.safe_load((tmp_path / "run" / "scenario.yaml").read_text())
    assert written["controller"]["params"]["mpc"]["kernels"] == recorded
    again = run(tmp_path / "run" / "scenario.yaml", plots=False)  # the replay
    np.testing.assert_array_equal(again.trajectory.states, first.trajectory.states)


@needs_numba  # (without numba every replay is numpy)
def test_a_record_from_before_the_kernels_replays_in_numpy(tmp_path) -> None:
    """A ``scenario.yaml`` written before ``MPCConfig.kernels`` existed (every other
    field of the ``mpc`` group, not that one) was run in numpy: its replay is too."""
    scenario = load_scenario("paper-4", seed=0)
    short = type(scenario).model_validate({**scenario.to_yaml_dict(), "duration": 1.0})
    numpy_run = run(
        short, "mpc-clf", out=tmp_path / "old", plots=False, params={"mpc": {"kernels": "numpy"}}
    )
    document = yaml.safe_load((tmp_path / "old" / "scenario.yaml").read_text())
    del document["controller"]["params"]["mpc"]["kernels"]
    del document["record"]  # records of that time had no digest header
    path = tmp_path / "old.yaml"  # outside a run folder: read as written
    path.write_text(yaml.safe_dump(document, sort_keys=False))
    again = run(path, out=tmp_path / "replay", plots=False)
    replayed = yaml.safe_load((tmp_path / "replay" / "scenario.yaml").read_text())
    assert replayed["controller"]["params"]["mpc"]["kernels"] == "numpy"
    np.testing.assert_array_equal(again.trajectory.states, numpy_run.trajectory.states)
    # A hand-written file with a few MPC parameters is no old record: "auto" stays.
    from formula_mpc.run import _replayed

    written = {"mpc": {"clf_curvature": "rows"}, "leader": {}}
    assert _replayed(written) is written
    assert _replayed({"mpc": {"slack_weight": 1.0}}) == {"mpc": {"slack_weight": 1.0}}


def test_a_sweep_does_not_reuse_runs_of_the_other_arithmetic(monkeypatch) -> None:
    """A sweep's task id holds the arithmetic its MPC-CLF runs use, so that installing
    numba does not mix reused numpy runs with new compiled ones; numpy runs keep the ids
    they had before the compiled arithmetic existed."""
    from formula_mpc.experiments.presets import MethodSpec
    from formula_mpc.experiments.sweep import Task

    def task(controller: str, params: dict | None = None) -> Task:
        method = MethodSpec(label=controller, controller=controller, params=params or {})
        return Task("paper-4", method, seed=3, group="team", followers=4, n_robots=5)

    formula, baseline = task("formula"), task("clf-cbf-qp")
    pinned = task("formula", {"mpc": {"kernels": "numpy"}})
    here = formula.task_id
    monkeypatch.setattr(sqp_module, "_kernels_import", lambda: ImportError("no numba"))
    assert formula.task_id != pinned.task_id  # "auto" and "numpy" are other parameters
    without = formula.task_id  # "auto" resolving to numpy: the id of old
    assert (here == without) == (find_spec("numba") is None)
    assert baseline.task_id == task("clf-cbf-qp").task_id
