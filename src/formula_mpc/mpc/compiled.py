"""The team solve's lockstep SQP on compiled kernels (``MPCConfig.kernels = "numba"``).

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

import math
from time import perf_counter

import numpy as np

from formula_mpc.mpc import _kernels
from formula_mpc.mpc.problem import HorizonProblem, _sum
from formula_mpc.mpc.qp import solve_dense
from formula_mpc.mpc.solution import MPCSolution, SolveStatus, WarmStart, fallback_solution
from formula_mpc.mpc.sqp import COST_FLOOR, SQPOptions
from formula_mpc.mpc.team import _solutions, _stacked, _Team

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
    team = _Team(problems)
    n, b = team.n, len(problems)
    layout = team.layout
    size = len(layout.sense)
    soft = (layout.soft_rho, layout.soft_linear)
    data = team.kernel_data(_kernels)
    it = _kernels.Iterates.empty(
        b,
        n,
        _stacked([warm.multipliers for warm in warms], n),  # type: ignore[union-attr]
        _stacked([warm.qp_duals for warm in warms], size),  # type: ignore[union-attr]
    )
    guesses = np.array([warm.inputs for warm in warms], dtype=float)  # type: ignore[union-attr]
    _kernels.start(data, guesses, it)
    rules = _kernels.Rules(
        options.line_search,
        options.max_backtracks,
        options.step_tolerance,
        options.transient_decrease,
        options.max_iterations,
        options.max_iterations + options.transient_iterations,
        COST_FLOOR,
    )
    mode = _CURVATURE_MODES[options.clf_curvature]
    P, q, A, bounds, buffer = team.qp_buffer(b)
    lower, upper = bounds[:, 0], bounds[:, 1]
    sense = np.empty((b, size), dtype=layout.sense.dtype)
    finite = np.empty(b, dtype=np.bool_)
    steps, lams = np.empty((b, 2 * n)), np.empty((b, size))
    usable = np.empty(b, dtype=np.bool_)
    failed: dict[int, MPCSolution] = {}
    iterations, qp_iterations = it.iterations, it.qp_iterations
    for iteration in range(rules.limit):
        rows = np.flatnonzero(it.active)
        if not len(rows):
            break
        _kernels.build(data, rows, it, mode, layout.sense, buffer, sense, finite)
        for t, r in enumerate(rows.tolist()):
            usable[t] = False
            if not finite[t]:
                failed[r] = fallback_solution(
                    problems[r],
                    warms[r],
                    SolveStatus.SOLVER_FAILED,
                    started,
                    perf_counter(),
                    int(iterations[r]),
                )
                continue
            z, lam, exitflag, qp_iters = solve_dense(
                P[t], q[t], A[t], lower[t], upper[t], sense[t], soft, options.qp_tolerance
            )
            iterations[r] += 1
            qp_iterations[r] += qp_iters
            if exitflag < 1 or not math.isfinite(_sum(z)):
                if iteration == 0:
                    failed[r] = fallback_solution(
                        problems[r],
                        warms[r],
                        SolveStatus.SOLVER_FAILED,
                        started,
                        perf_counter(),
                        int(iterations[r]),
                    )
                continue  # a later iteration: keep the iterate (solve_sqp's break)
            steps[t], lams[t], usable[t] = z, lam, True
        _kernels.advance(data, rows, steps, lams, usable, iteration, rules, it)
    elapsed = (perf_counter() - started) / b
    return _solutions(
        problems,
        warms,
        team,
        (it.inputs, it.states, it.slack, it.effort, it.slack_cost, it.mult, it.duals),
        (
            [SolveStatus(s) for s in it.status.tolist()],
            iterations.tolist(),
            qp_iterations.tolist(),
            it.backtracks.tolist(),
        ),
        failed,
        elapsed,
    )
