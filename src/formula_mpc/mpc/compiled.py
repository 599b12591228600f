"""The MPC-CLF's lockstep SQP on compiled kernels (``MPCConfig.kernels = "numba"``).

:func:`solve_batch` runs the iteration of ``team._solve_batch`` (that is, of
:func:`~formula_mpc.mpc.sqp.solve_sqp`, robot by robot) with its arithmetic and its
per-robot decisions in numba-compiled loops (``_kernels.py``): per SQP iteration, one
kernel builds every active robot's QP, daqp solves them one by one, and one kernel takes
the steps (multipliers, line search, acceptance, stopping rule). What stays in Python is
the loop over iterations, the daqp calls and the outputs. Used for a team and for a robot
alone (``FastSolver.solve``), on the problems ``team.solve_sqp_team`` batches.

The plans equal the numpy path's up to round-off, with the same iteration counts,
statuses and fallbacks on the tested instances (``tests/test_mpc_kernels.py``).
"""

from __future__ import annotations

from time import perf_counter

import numpy as np
from numpy.typing import NDArray

from formula_mpc.mpc import _kernels
from formula_mpc.mpc.batch import input_box, qp_buffer, qp_steps, solutions, stacked
from formula_mpc.mpc.problem import HorizonProblem
from formula_mpc.mpc.solution import MPCSolution, SolveStatus, WarmStart, fallback_solution
from formula_mpc.mpc.sqp import COST_FLOOR, SQPOptions, _Layout, _layout_of

_CURVATURE_MODES = {
    "none": _kernels.NO_CURVATURE,
    "rows": _kernels.ROW_CURVATURE,
    "lagrangian": _kernels.LAGRANGIAN_CURVATURE,
}
"""``SQPOptions.clf_curvature`` as the kernels' codes."""


def solve_batch(
    problems: list[HorizonProblem], warms: list[WarmStart | None], options: SQPOptions
) -> list[MPCSolution]:
    """``team._solve_batch`` on the compiled kernels: every problem batchable and warm
    (``team._batchable``); one :class:`MPCSolution` per problem, in order."""
    started = perf_counter()
    if options.clf_curvature not in _CURVATURE_MODES:
        raise ValueError(f"unknown CLF curvature mode {options.clf_curvature!r}")
    first = problems[0]
    n, b = first.horizon_steps, len(problems)
    layout = _layout_of(first)
    size = len(layout.sense)
    soft = (layout.soft_rho, layout.soft_linear)
    data = _data(problems, layout)
    it = _kernels.Iterates.empty(
        b,
        n,
        stacked([warm.multipliers for warm in warms], n),  # type: ignore[union-attr]
        stacked([warm.qp_duals for warm in warms], size),  # type: ignore[union-attr]
    )
    guesses = np.array([warm.inputs for warm in warms], dtype=float)  # type: ignore[union-attr]
    _kernels.start(data, guesses, it)
    rules = _kernels.Rules(  # typed as the kernels were compiled (a config may hold ints)
        bool(options.line_search),
        int(options.max_backtracks),
        float(options.step_tolerance),
        float(options.transient_decrease),
        int(options.max_iterations),
        int(options.max_iterations + options.transient_iterations),
        float(COST_FLOOR),
    )
    mode = _CURVATURE_MODES[options.clf_curvature]
    tolerance = options.qp_tolerance
    P, q, A, bounds, buffer = qp_buffer(b, n)
    lower, upper = bounds[:, 0], bounds[:, 1]
    sense = np.empty((b, size), dtype=layout.sense.dtype)
    finite = np.empty(b, dtype=np.bool_)
    steps, lams = np.empty((b, 2 * n)), np.empty((b, size))
    usable = np.empty(b, dtype=np.bool_)
    failed: dict[int, MPCSolution] = {}
    iterations, qp_iterations = it.iterations, it.qp_iterations

    def fail(r: int) -> None:
        failed[r] = fallback_solution(
            problems[r],
            warms[r],
            SolveStatus.SOLVER_FAILED,
            started,
            perf_counter(),
            int(iterations[r]),
        )

    rows, count = np.arange(b), b
    for iteration in range(rules.limit):
        if not count:
            break
        active = rows[:count]
        _kernels.build(data, active, it, mode, layout.sense, buffer, sense, finite)
        usable[: len(active)] = False
        qps, counts = (P, q, A, lower, upper), (iterations, qp_iterations)
        for t, _, z, lam in qp_steps(
            active.tolist(), qps, finite, sense, soft, tolerance, iteration == 0, counts, fail
        ):
            steps[t], lams[t], usable[t] = z, lam, True
        rows = np.empty(b, dtype=np.intp)
        count = _kernels.advance(data, active, steps, lams, usable, iteration, rules, it, rows)
    elapsed = (perf_counter() - started) / b
    next_inputs, next_multipliers = np.empty((b, n, 2)), np.empty((b, n))
    next_duals, violations = np.empty((b, size)), np.empty((b, 2))
    _kernels.finish(
        data, it, layout.dual_shift, next_inputs, next_multipliers, next_duals, violations
    )
    input_violation, speed_violation = violations.T
    return solutions(
        problems,
        warms,
        (it.inputs, it.states, it.slack, it.effort, it.slack_cost),
        (next_inputs, next_multipliers, next_duals, input_violation, speed_violation),
        (
            [SolveStatus(s) for s in it.status.tolist()],
            iterations.tolist(),
            qp_iterations.tolist(),
            it.backtracks.tolist(),
        ),
        failed,
        elapsed,
    )


def _data(problems: list[HorizonProblem], layout: _Layout) -> _kernels.TeamData:
    """The batch's data for the kernels (the shared ones from the first problem).

    The per-robot arrays are fresh copies and the shared ones read-only views, whatever
    the problems hold, so that every call has the argument types numba compiled for
    (another writeable flag or layout would compile the kernels again)."""
    first = problems[0]
    clf = first.clf
    assert clf is not None
    return _kernels.TeamData(
        np.array([p.x0 for p in problems], dtype=float),
        np.array([p.x_ref for p in problems], dtype=float),
        np.array([(p.v_lower, p.v_upper) for p in problems], dtype=float),
        input_box(first.u_lower, first.u_upper, first.horizon_steps),
        _frozen(clf.error_weights),
        _frozen(first.input_weights),
        _frozen(first.effort_diagonal),
        layout.lower,
        float(first.dt),
        float(clf.decay),
        float(layout.clf_scale),
        float(clf.slack_weight),
        float(clf.slack_quadratic_weight),
    )


def _frozen(array: NDArray[np.float64]) -> NDArray[np.float64]:
    """A read-only, C-contiguous float view (or copy) of ``array``."""
    view = np.ascontiguousarray(array, dtype=float).view()
    view.flags.writeable = False
    return view


_warm = False
"""Whether :func:`warm_up` has run in this process."""


def warm_up() -> None:
    """Compile every kernel, or load it from numba's cache, once per process, on a small
    problem, so that no solve's time holds it (about 10 s the first time after
    installation, about 0.6 s from the cache). ``make_solver`` calls it."""
    global _warm
    if _warm:
        return
    from formula_mpc.config import MPCConfig, RobotParams
    from formula_mpc.mpc.builders import clf_problem

    cfg = MPCConfig(horizon_steps=3, kernels="numba")
    x_hat = np.zeros((4, 4))
    x_hat[:, 0] = 0.2
    problem = clf_problem(np.array([0.0, 0.0, 0.0, 0.1]), x_hat, RobotParams(), cfg, 0.05)
    solve_batch([problem], [WarmStart(inputs=np.zeros((3, 2)))], SQPOptions.from_config(cfg))
    _warm = True
