"""What both lockstep SQPs of a team share (the numpy one, ``team._solve_batch``, and the
compiled one, ``compiled.solve_batch``): the QP buffer and input box, the warm starts'
stacked arrays, the daqp calls of one iteration and the result objects.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Iterator, Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from formula_mpc.mpc import qp
from formula_mpc.mpc.problem import Evaluation, HorizonProblem, _sum, _zeros
from formula_mpc.mpc.solution import MPCSolution, SolveStatus, WarmStart

Array = NDArray[np.float64]


def input_box(u_lower: Array, u_upper: Array, n: int) -> Array:
    """The input box repeated along a horizon of ``n`` steps, shape ``(2, 2 n)``: lower and
    upper bounds of ``inputs.reshape(b, -1)``, so that clips run along the horizon (not
    pairs). Memoised (read-only)."""
    return _input_box(
        (float(u_lower[0]), float(u_lower[1])), (float(u_upper[0]), float(u_upper[1])), n
    )


@functools.lru_cache(maxsize=16)
def _input_box(u_lower: tuple[float, float], u_upper: tuple[float, float], n: int) -> Array:
    box = np.tile(np.array([u_lower, u_upper]), n)
    box.flags.writeable = False
    return box


def qp_buffer(b: int, n: int) -> tuple[Array, Array, Array, Array, Array]:
    """A new buffer for ``b`` QPs of horizon ``n`` and its views, as ``team._Team.qps``
    lays them out (MPC-CLF: CLF and speed rows, no CBF rows).

    Returns:
        ``(P, q, A, bounds, buffer)`` of shapes ``(b, 2n, 2n)``, ``(b, 2n)``,
        ``(b, 2n, 2n)``, ``(b, 2, 4n)`` (lower, upper) and ``(b, 8 n^2 + 10 n)``.
    """
    nu = 2 * n
    size = nu + 2 * n
    buffer = np.empty((b, nu * nu + nu + 2 * n * nu + 2 * size))
    P = buffer[:, : nu * nu].reshape(b, nu, nu)
    q = buffer[:, nu * nu : nu * nu + nu]
    at = nu * nu + nu
    A = buffer[:, at : at + 2 * n * nu].reshape(b, 2 * n, nu)
    bounds = buffer[:, at + 2 * n * nu :].reshape(b, 2, size)
    return P, q, A, bounds, buffer


def stacked(vectors: Sequence[Array | None], length: int) -> Array:
    """The vectors as rows of a ``(b, length)`` array; one that is ``None`` or of another
    length gives a row of zeros."""
    if all(v is not None and len(v) == length for v in vectors):
        return np.array(vectors, dtype=float)
    out = np.zeros((len(vectors), length))
    for row, v in zip(out, vectors, strict=True):
        if v is not None and len(v) == length:
            row[:] = v
    return out


def qp_steps(
    rows: Sequence[int],
    qps: tuple[Array, Array, Array, Array, Array],
    finite: Sequence[bool],
    sense: NDArray[np.int32],
    soft: tuple[Array, Array],
    tolerance: float,
    first_iteration: bool,
    counts: tuple[Any, Any],
    fail: Callable[[int], None],
) -> Iterator[tuple[int, int, Array, Array]]:
    """daqp on each robot's QP of one lockstep SQP iteration, as ``sqp.solve_sqp`` treats
    its own: non-finite QP data fail the robot (``fail(r)``: its fallback); a solved QP
    counts an iteration and daqp's iterations into ``counts`` (two per-robot sequences);
    a failed QP or a non-finite step fails the robot at the first iteration and, later,
    ends its solve on its iterate (it yields nothing).

    Args:
        rows: The robots, one per row ``t`` of the QP arrays.
        qps: ``(P, q, A, lower, upper)``, each with the robots' rows first.
        finite: Whether row ``t``'s QP data are all finite.
        sense: daqp's warm-started sense flags, one row per robot.
        soft: The soft rows' ``(rho, linear)`` weights.
        tolerance: daqp's primal tolerance.
        first_iteration: Whether this is the solve's first iteration.
        counts: ``(iterations, qp_iterations)``, indexed by robot, updated in place.
        fail: Records robot ``r``'s fallback.

    Yields:
        ``(t, r, z, lam)`` for every robot with a usable step ``z`` and multipliers ``lam``.
    """
    P, q, A, lower, upper = qps
    iterations, qp_iterations = counts
    for t, r in enumerate(rows):
        if not finite[t]:
            fail(r)
            continue
        z, lam, exitflag, qp_iters = qp.solve_dense(
            P[t], q[t], A[t], lower[t], upper[t], sense[t], soft, tolerance
        )
        iterations[r] += 1
        qp_iterations[r] += qp_iters
        if exitflag < 1 or not math.isfinite(_sum(z)):  # all_finite(z): one sum
            if first_iteration:
                fail(r)
            continue  # a later iteration: keep the iterate (solve_sqp's break)
        yield t, r, z, lam


def solutions(
    problems: list[HorizonProblem],
    warms: list[WarmStart | None],
    iterates: tuple[Array, ...],
    ends: tuple[Array, Array, Array, Array, Array],
    counts: tuple[Sequence[SolveStatus], Sequence[int], Sequence[int], Sequence[int]],
    failed: dict[int, MPCSolution],
    elapsed: float,
) -> list[MPCSolution]:
    """A batch's :class:`MPCSolution` objects, in order: its plans with their
    diagnostics and shifted warm starts, or the fallback of a robot in ``failed``.

    Args:
        problems: The batch's problems.
        warms: Their warm starts.
        iterates: ``(inputs, states, slack, effort, slack_cost)`` of the last iterates,
            shapes ``(B, H, 2)``, ``(B, H + 1, 4)``, ``(B, H)``, ``(B,)``, ``(B,)``.
        ends: Their shifted warm starts and bound violations (``team._ends``).
        counts: Per robot: statuses, SQP iterations, daqp iterations, halvings.
        failed: Fallback solutions by robot.
        elapsed: Solve time of each robot [s].
    """
    inputs, states, slack, effort, slack_cost = iterates
    next_inputs, next_multipliers, next_duals, input_violation, speed_violation = ends
    status, iterations, qp_iterations, backtracks = counts
    n, b = inputs.shape[1], len(problems)
    # The outputs of every robot at once: plans and copies.
    plans = inputs.copy()
    first = plans[:, 0].copy()
    planned, slacks = states.copy(), slack.copy()
    efforts, slack_costs = effort.tolist(), slack_cost.tolist()
    input_out, speed_out = input_violation.tolist(), speed_violation.tolist()
    no_cbf_slack = _zeros(n, 0)
    solutions = []
    for r in range(b):
        if r in failed:
            solutions.append(failed[r])
            continue
        current = Evaluation(  # problem.evaluate, with the batch's violations
            states=planned[r],
            cost=efforts[r] + 0.0 + slack_costs[r],
            effort_cost=efforts[r],
            tracking_cost=0.0,
            clf_slack=slacks[r],
            cbf_slack=no_cbf_slack,
            input_violation=input_out[r],
            speed_violation=speed_out[r],
        )
        solutions.append(
            MPCSolution(
                u=first[r],
                inputs=plans[r],
                states=planned[r],
                status=status[r],
                evaluation=current,
                iterations=iterations[r],
                solve_time=elapsed,
                warm_start=WarmStart(
                    inputs=next_inputs[r],
                    multipliers=next_multipliers[r],
                    qp_duals=next_duals[r],
                ),
                info={
                    "qp_iterations": float(qp_iterations[r]),
                    "backtracks": float(backtracks[r]),
                },
            )
        )
    return solutions
