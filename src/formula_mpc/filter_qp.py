"""The safety filter's QP: the closest admissible input to a reference under linear rows.

:func:`project` solves ``min (u - u_ref)^T W (u - u_ref)`` subject to ``A u >= b`` and the
input box with daqp. If the rows cannot all hold inside the box, it solves the same QP with
a penalised slack on every row (always feasible) and reports
:attr:`FilterStatus.INFEASIBLE`; it never returns NaN and never leaves the box.
"""

from __future__ import annotations

import math
from enum import IntEnum

import daqp
import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]

ROW_TOL = 1e-7
"""Accepted violation of a row by a QP answer, relative to the row's scale [1]."""
_DAQP_OPTIMAL = (1, 2)  # daqp exit flags: optimal, optimal with soft constraints
_min = np.minimum.reduce  # ufunc reductions without the ndarray-method wrappers
_sum = np.add.reduce


class FilterStatus(IntEnum):
    """Outcome of the safety filter at one step, as recorded in ``trajectory.csv``."""

    NONE = 0
    """The method has no safety filter (APF, unfiltered MPC-CLF)."""
    INACTIVE = 1
    """The filter returned the nominal input unchanged."""
    ACTIVE = 2
    """The filter changed the nominal input and every barrier row holds."""
    INFEASIBLE = 3
    """The barrier rows could not all hold within the input bounds (the input is the
    penalised-slack compromise), or the step started from an unsafe state; counted in
    ``filter_infeasible``."""


COOPERATING = frozenset({FilterStatus.INACTIVE, FilterStatus.ACTIVE})
"""Statuses of a robot that kept its half of every robot-robot condition."""


def project(
    u_ref: Array,
    A: Array,
    b: Array,
    lower: Array,
    upper: Array,
    weights: Array,
    slack_weight: float,
) -> tuple[Array, FilterStatus, float]:
    """``argmin (u - u_ref)^T W (u - u_ref)`` s.t. ``A u >= b``, ``lower <= u <= upper``.

    Falls back to penalised slacks when the rows are infeasible in the box, and to full
    braking with zero turn rate if the inputs are not finite or the solver fails twice.

    Args:
        u_ref: Reference input, shape ``(2,)``.
        A: Row matrix, shape ``(m, 2)``.
        b: Row bounds, shape ``(m,)``.
        lower: Input box lower corner, shape ``(2,)``.
        upper: Input box upper corner, shape ``(2,)``.
        weights: Diagonal of ``W``, shape ``(2,)``.
        slack_weight: Penalty on each squared slack.

    Returns:
        ``(u, status, max_violation)`` with ``u`` always finite and inside the box.
    """
    if not (all_finite(A) and all_finite(b) and all_finite(u_ref)):
        return braking(lower, upper), FilterStatus.INFEASIBLE, float("inf")
    u_box = np.minimum(np.maximum(u_ref, lower), upper)  # np.clip's result, without its wrapper
    if len(b) == 0:
        return u_box, reference_status(u_box, u_ref), -np.inf
    scale = row_scale(A, b)
    residual = row_residual(A, b, u_box[0], u_box[1])
    if _min(residual - scale) >= 0.0:  # every row within its tolerance
        return u_box, reference_status(u_box, u_ref), float(-_min(residual))
    H = 2.0 * np.diag(weights)
    f = -2.0 * weights * u_ref
    blower = np.concatenate([lower, b])
    bupper = np.concatenate([upper, np.full(len(b), np.inf)])
    u, _, flag, _ = daqp.solve(H, f, A, bupper, blower)
    u = np.asarray(u, dtype=float)
    if flag in _DAQP_OPTIMAL and math.isfinite(float(u[0]) + float(u[1])):
        residual = row_residual(A, b, u[0], u[1])
        if (
            _min(residual - scale) >= 0.0
            and float(u[0]) >= float(lower[0]) - 1e-9
            and float(u[1]) >= float(lower[1]) - 1e-9
            and float(u[0]) <= float(upper[0]) + 1e-9
            and float(u[1]) <= float(upper[1]) + 1e-9
        ):
            return np.clip(u, lower, upper), FilterStatus.ACTIVE, float(-_min(residual))
    u = project_with_slack(u_ref, A, b, lower, upper, weights, slack_weight)
    if u is None:
        stop = braking(lower, upper)
        return stop, FilterStatus.INFEASIBLE, violation(A, b, stop)
    return u, FilterStatus.INFEASIBLE, violation(A, b, u)


def all_finite(values: Array) -> bool:
    return bool(np.isfinite(values).all())


def row_scale(A: Array, b: Array) -> Array:
    """Each row's accepted residual, ``-1e-7 (1 + |b| + |A|_1)`` (negative), shape ``(m,)``."""
    scale = np.abs(b)
    scale += 1.0
    scale += _sum(np.abs(A), axis=1)
    scale *= -ROW_TOL
    return scale


def row_residual(A: Array, b: Array, a: Array | float, omega: Array | float) -> Array:
    """``A u - b`` for ``u = (a, omega)``, each row with its own input (``a`` and ``omega``
    scalars or one per row), shape ``(m,)``."""
    residual = A[:, 0] * a
    residual += A[:, 1] * omega
    residual -= b
    return residual


def braking(lower: Array, upper: Array) -> Array:
    """Full braking with zero turn rate, inside the box, shape ``(2,)``."""
    return np.clip(np.array([lower[0], 0.0]), lower, upper)


def reference_status(u_box: Array, u_ref: Array) -> FilterStatus:
    """``INACTIVE`` where ``u_box`` is ``np.allclose`` to ``u_ref`` (its default
    tolerances, entry by entry; non-finite entries must be equal), else ``ACTIVE``.
    Written out for the two entries of an input: ``np.allclose`` costs tens of
    microseconds a call."""
    box = np.asarray(u_box, dtype=float).reshape(-1).tolist()
    ref = np.asarray(u_ref, dtype=float).reshape(-1).tolist()
    for a, r in zip(box, ref, strict=True):
        if math.isfinite(a) and math.isfinite(r):
            if abs(a - r) > 1e-8 + 1e-5 * abs(r):
                return FilterStatus.ACTIVE
        elif a != r:
            return FilterStatus.ACTIVE
    return FilterStatus.INACTIVE


def project_with_slack(
    u_ref: Array,
    A: Array,
    b: Array,
    lower: Array,
    upper: Array,
    weights: Array,
    slack_weight: float,
) -> Array | None:
    m = len(b)
    H = np.diag(np.concatenate([2.0 * weights, np.full(m, 2.0 * slack_weight)]))
    f = np.concatenate([-2.0 * weights * u_ref, np.zeros(m)])
    rows = np.hstack([A, np.eye(m)])
    blower = np.concatenate([lower, np.zeros(m), b])
    bupper = np.concatenate([upper, np.full(m, np.inf), np.full(m, np.inf)])
    z, _, flag, _ = daqp.solve(H, f, rows, bupper, blower)
    z = np.asarray(z, dtype=float)
    if flag not in _DAQP_OPTIMAL or not np.all(np.isfinite(z)):
        return None
    return np.clip(z[:2], lower, upper)


def violation(A: Array, b: Array, u: Array) -> float:
    return float(np.max(b - A @ u)) if len(b) else -np.inf


__all__ = [
    "COOPERATING",
    "ROW_TOL",
    "FilterStatus",
    "all_finite",
    "braking",
    "project",
    "project_with_slack",
    "reference_status",
    "row_residual",
    "row_scale",
    "violation",
]
