"""What a horizon solve returns, the warm start it hands on, and the fallback input."""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import IntEnum
from typing import Any

import numpy as np
from numpy.typing import NDArray

from formula_mpc.mpc.evaluation import Evaluation, evaluate
from formula_mpc.mpc.model import project_inputs
from formula_mpc.mpc.problem import HorizonProblem, all_finite

Array = NDArray[np.float64]


class SolveStatus(IntEnum):
    """Outcome of one horizon solve."""

    CONVERGED = 0
    """The SQP step (or IPOPT's KKT error) fell below its tolerance."""
    ITERATION_LIMIT = 1
    """The iteration budget ran out on a usable iterate; the normal outcome of the
    real-time iteration (one SQP step per control step)."""
    SOLVER_FAILED = 2
    """The QP (or NLP) solver failed; the input is the fallback (warm start or braking)."""
    INVALID_INPUT = 3
    """The problem or the warm start holds NaN or inf; the input is the fallback and no
    solver was called."""


@dataclass(frozen=True)
class WarmStart:
    """Explicit solver state carried from one control step to the next.

    Attributes:
        inputs: Initial guess of ``u_0 .. u_{H-1}``, shape ``(H, 2)``.
        multipliers: Multipliers of the soft rows (CLF or CBF) at the guess, shape
            ``(H,)`` or ``(H * m,)``; they weight the CLF curvature in the SQP Hessian.
        qp_duals: The last QP's multipliers, shifted, to warm-start daqp's active set,
            or ``None``.
        reference: The reference solver's own primal-dual guess (opaque), or ``None``.
    """

    inputs: Array
    multipliers: Array | None = None
    qp_duals: Array | None = None
    reference: dict[str, Any] | None = None

    def arrays(self) -> tuple[Array, ...]:
        """The guess's numbers: inputs, and multipliers and QP duals where present."""
        return tuple(a for a in (self.inputs, self.multipliers, self.qp_duals) if a is not None)

    def is_finite(self) -> bool:
        """Whether the guess holds only finite numbers."""
        return all_finite(*self.arrays())


@dataclass(frozen=True)
class MPCSolution:
    """Result of one horizon solve.

    Attributes:
        u: The input to apply now, ``u_0``, shape ``(2,)`` [m/s^2, rad/s]; always finite
            and inside the input box.
        inputs: The planned inputs, shape ``(H, 2)``.
        states: The planned states ``x_0 .. x_H`` to broadcast, shape ``(H + 1, 4)``
            (NaN only if the robot's own state is not finite).
        status: Outcome.
        evaluation: Cost, slacks and bound violations of ``inputs`` against the problem.
        iterations: SQP (or IPOPT) iterations spent.
        solve_time: Wall time of the solve, from problem to result [s].
        warm_start: The shifted plan to start the next control step from.
        info: Extra solver diagnostics (scalars).
    """

    u: Array
    inputs: Array
    states: Array
    status: SolveStatus
    evaluation: Evaluation
    iterations: int
    solve_time: float
    warm_start: WarmStart
    info: dict[str, float] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        """Whether the solver produced the plan (``CONVERGED`` or ``ITERATION_LIMIT``)."""
        return self.status in (SolveStatus.CONVERGED, SolveStatus.ITERATION_LIMIT)

    @property
    def cost(self) -> float:
        """Objective of the plan with its optimal slacks."""
        return self.evaluation.cost

    @property
    def slack_total(self) -> float:
        """Sum of the slacks the plan needs."""
        return self.evaluation.slack_total

    @property
    def slack_max(self) -> float:
        """Largest slack the plan needs."""
        return self.evaluation.slack_max

    def summary(self) -> dict[str, float]:
        """Scalars for logging: cost, slack, iterations, status, solve time [ms]."""
        return {
            "cost": self.cost,
            "slack_total": self.slack_total,
            "slack_max": self.slack_max,
            "iterations": float(self.iterations),
            "status": float(self.status),
            "solve_time_ms": 1e3 * self.solve_time,
            **self.info,
        }


def shift(inputs: Array, multipliers: Array | None, rows_per_step: int = 1) -> WarmStart:
    """Shift a plan by one step, repeating the last input (and multipliers).

    Args:
        inputs: Planned inputs, shape ``(H, 2)``.
        multipliers: Soft-row multipliers, shape ``(H * rows_per_step,)``, or ``None``.
        rows_per_step: Soft rows per horizon step.

    Returns:
        The :class:`WarmStart` for the next control step.
    """
    shifted = np.concatenate([inputs[1:], inputs[-1:]])
    mult = None
    if multipliers is not None:
        r = rows_per_step
        mult = np.concatenate([multipliers[r:], multipliers[len(multipliers) - r :]])
    return WarmStart(inputs=shifted, multipliers=mult)


def braking_inputs(problem: HorizonProblem) -> Array:
    """Inputs that stop the robot as fast as the bounds allow, no turning; shape ``(H, 2)``.

    With a non-finite own speed the acceleration is ``max(a_min, 0 if v_min < 0)``
    clipped: full braking when the robot cannot reverse, zero otherwise.
    """
    n = problem.horizon_steps
    a_lo, a_hi = float(problem.u_lower[0]), float(problem.u_upper[0])
    out = np.zeros((n, 2))
    out[:, 1] = np.clip(0.0, problem.u_lower[1], problem.u_upper[1])
    v = float(problem.x0[3])
    if not np.isfinite(v) or not np.isfinite(problem.dt) or problem.dt <= 0:
        reversing = bool(np.isfinite(problem.v_lower).all() and problem.v_lower.min() < 0)
        a = 0.0 if reversing else a_lo
        out[:, 0] = float(np.clip(a, a_lo, a_hi)) if np.isfinite(a_lo) else 0.0
        return np.nan_to_num(out, nan=0.0, posinf=0.0, neginf=0.0)
    for k in range(n):
        a = min(max(-v / problem.dt, a_lo), a_hi)
        out[k, 0] = a
        v += a * problem.dt
    return np.nan_to_num(out, nan=0.0, posinf=0.0, neginf=0.0)


def fallback_solution(
    problem: HorizonProblem,
    warm: WarmStart | None,
    status: SolveStatus,
    started: float,
    now: float,
    iterations: int = 0,
) -> MPCSolution:
    """A defined, bounded answer when the solver cannot be trusted.

    The warm start's plan, projected onto the input and speed bounds, when it and the own
    state are finite; otherwise :func:`braking_inputs`.
    """
    finite_state = bool(
        np.isfinite(problem.x0).all()
        and np.isfinite(problem.v_lower).all()
        and np.isfinite(problem.v_upper).all()
    )
    if warm is not None and warm.is_finite() and finite_state and problem.is_finite():
        inputs = project_inputs(
            problem.x0,
            warm.inputs,
            problem.u_lower,
            problem.u_upper,
            problem.v_lower,
            problem.v_upper,
            problem.dt,
        )
    else:
        inputs = braking_inputs(problem)
    with np.errstate(invalid="ignore", over="ignore"):
        evaluation = evaluate(problem, inputs)
    u = inputs[0].copy()
    if not np.isfinite(u).all():  # pragma: no cover - braking_inputs is finite
        u = np.zeros(2)
    return MPCSolution(
        u=u,
        inputs=inputs,
        states=evaluation.states,
        status=status,
        evaluation=evaluation,
        iterations=iterations,
        solve_time=now - started,
        warm_start=shift(inputs, None),
    )
