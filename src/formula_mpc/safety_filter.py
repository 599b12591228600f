"""QP safety filter with second-order barrier rows, sound for the unicycle (SPEC part 5).

A barrier on position has relative degree two for ``u = [a, omega]``: ``L_g h = 0``, so
the paper's first-order condition cannot constrain the input (SPEC: "Relative degree").
For every perceived circle the filter enforces the exponential CBF condition

    h_ddot + (alpha1 + alpha2) h_dot + alpha1 alpha2 h >= 0,

which keeps ``psi1 = h_dot + alpha1 h >= 0`` and ``h >= 0`` forward invariant. With the
robot's velocity ``p_dot = v c`` (``c = [cos theta, sin theta]``, ``c_perp`` its left
normal) and ``p_ddot = a c + v omega c_perp``, each row is linear in ``u``::

    [grad h . c,  v grad h . c_perp] u >= -share (p_rel_dot^T H p_rel_dot + k1 h_dot + k0 h)

with ``k1 = alpha1 + alpha2``, ``k0 = alpha1 alpha2``, ``H`` the barrier's Hessian and
``p_rel_dot`` the velocity relative to the circle. A static obstacle has ``share = 1``.
A neighbouring robot moves too: the row uses the relative position and velocity, and each
of the two robots takes half of the condition (``share = 1/2``), so that together they
satisfy it whenever both can (reciprocal barrier certificates).

The filter solves ``min (u - u_ref)^T W (u - u_ref)`` subject to these rows and the input
box, with daqp. If the rows cannot all hold inside the box, it solves the same QP with a
penalised slack on every row (always feasible) and reports ``FilterStatus.INFEASIBLE``;
it never returns NaN and never leaves the box.
"""

from __future__ import annotations

from dataclasses import dataclass

import daqp
import numpy as np
from numpy.typing import NDArray

from formula_mpc.barriers.base import Barrier
from formula_mpc.config import BarrierFilterConfig
from formula_mpc.controllers.base import FilterStatus
from formula_mpc.dynamics import Unicycle

Array = NDArray[np.float64]

NEIGHBOUR_SHARE = 0.5
"""Fraction of a robot-robot barrier condition each robot of the pair enforces."""

_ROW_TOL = 1e-7  # accepted violation of a row by a QP answer, relative to the row scale
_DAQP_OPTIMAL = (1, 2)  # daqp exit flags: optimal, optimal with soft constraints


@dataclass(frozen=True)
class FilterResult:
    """Outcome of :meth:`SafetyFilter.certify`.

    Attributes:
        u: Certified input ``[a, omega]``, shape ``(2,)``, inside the input box.
        status: Whether the filter was inactive, active or infeasible.
        max_violation: Largest ``b - A u`` over the barrier rows (``<= 0`` when every
            row holds) [barrier units / s^2].
        n_rows: Number of barrier rows.
    """

    u: Array
    status: FilterStatus
    max_violation: float
    n_rows: int


def cbf_rows(
    state: Array,
    h: Array,
    grad: Array,
    hess: Array,
    other_velocity: Array,
    share: Array,
    alpha1: float,
    alpha2: float,
) -> tuple[Array, Array]:
    """Exponential-CBF rows ``A u >= b`` for one robot against ``m`` circles.

    Args:
        state: The robot's state ``[px, py, theta, v]``, shape ``(4,)``.
        h: Barrier values, shape ``(m,)``.
        grad: Barrier gradients in position, shape ``(m, 2)``.
        hess: Barrier Hessians in position, shape ``(m, 2, 2)``.
        other_velocity: Velocity of each circle, shape ``(m, 2)`` [m/s]; zero for an
            obstacle.
        share: Fraction of the condition this robot enforces, shape ``(m,)``.
        alpha1: First-layer rate [1/s].
        alpha2: Second-layer rate [1/s].

    Returns:
        ``A`` of shape ``(m, 2)`` and ``b`` of shape ``(m,)``.
    """
    theta, v = state[2], state[3]
    heading = np.array([np.cos(theta), np.sin(theta)])
    normal = np.array([-np.sin(theta), np.cos(theta)])
    rel_velocity = v * heading - other_velocity  # (m, 2)
    h_dot = np.einsum("mi,mi->m", grad, rel_velocity)
    curvature = np.einsum("mi,mij,mj->m", rel_velocity, hess, rel_velocity)
    A = np.stack([grad @ heading, v * (grad @ normal)], axis=-1)
    b = -share * (curvature + (alpha1 + alpha2) * h_dot + alpha1 * alpha2 * h)
    return A, b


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
    braking = np.clip(np.array([lower[0], 0.0]), lower, upper)
    if not (np.all(np.isfinite(A)) and np.all(np.isfinite(b)) and np.all(np.isfinite(u_ref))):
        return braking, FilterStatus.INFEASIBLE, float("inf")
    u_box = np.clip(u_ref, lower, upper)
    scale = 1.0 + np.abs(b) + np.abs(A).sum(axis=1)
    if len(b) == 0 or np.all(A @ u_box - b >= -_ROW_TOL * scale):
        status = FilterStatus.INACTIVE if np.allclose(u_box, u_ref) else FilterStatus.ACTIVE
        return u_box, status, _violation(A, b, u_box)
    H = 2.0 * np.diag(weights)
    f = -2.0 * weights * u_ref
    blower = np.concatenate([lower, b])
    bupper = np.concatenate([upper, np.full(len(b), np.inf)])
    u, _, flag, _ = daqp.solve(H, f, A, bupper, blower)
    u = np.asarray(u, dtype=float)
    if (
        flag in _DAQP_OPTIMAL
        and np.all(np.isfinite(u))
        and np.all(A @ u - b >= -_ROW_TOL * scale)
        and np.all(u >= lower - 1e-9)
        and np.all(u <= upper + 1e-9)
    ):
        return np.clip(u, lower, upper), FilterStatus.ACTIVE, _violation(A, b, u)
    u = _project_with_slack(u_ref, A, b, lower, upper, weights, slack_weight)
    if u is None:
        return braking, FilterStatus.INFEASIBLE, _violation(A, b, braking)
    return u, FilterStatus.INFEASIBLE, _violation(A, b, u)


def _project_with_slack(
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


def _violation(A: Array, b: Array, u: Array) -> float:
    return float(np.max(b - A @ u)) if len(b) else -np.inf


@dataclass(frozen=True)
class SafetyFilter:
    """Certifies one robot's input against the circles it perceives.

    Attributes:
        barrier: Position barrier (analytic or neural).
        dynamics: The robot model, for the input box.
        config: Barrier rates, slack weight and input weights.
        dt: Control step, for the speed-aware input box [s].
    """

    barrier: Barrier
    dynamics: Unicycle
    config: BarrierFilterConfig
    dt: float

    def rows(
        self, state: Array, obstacles: Array, others: Array, others_radius: Array
    ) -> tuple[Array, Array]:
        """Barrier rows for obstacles ``(m, 3)`` and robots ``(q, 4)`` of radii ``(q,)``."""
        obstacles = np.asarray(obstacles, dtype=float).reshape(-1, 3)
        others = np.asarray(others, dtype=float).reshape(-1, 4)
        robot_circles = np.column_stack([others[:, :2], np.asarray(others_radius, dtype=float)])
        circles = np.vstack([obstacles, robot_circles])
        if len(circles) == 0:
            return np.zeros((0, 2)), np.zeros(0)
        values = self.barrier.evaluate(np.broadcast_to(state[:2], (len(circles), 2)), circles)
        other_velocity = np.zeros((len(circles), 2))
        other_velocity[len(obstacles) :] = others[:, 3:4] * np.column_stack(
            [np.cos(others[:, 2]), np.sin(others[:, 2])]
        )
        share = np.ones(len(circles))
        share[len(obstacles) :] = NEIGHBOUR_SHARE
        return cbf_rows(
            state,
            values.h,
            values.grad,
            values.hess,
            other_velocity,
            share,
            self.config.alpha1,
            self.config.alpha2,
        )

    def certify(
        self,
        state: Array,
        u_ref: Array,
        obstacles: Array,
        others: Array,
        others_radius: Array,
    ) -> FilterResult:
        """Closest admissible input to ``u_ref`` that satisfies every barrier row.

        Args:
            state: The robot's state, shape ``(4,)``.
            u_ref: Nominal input ``[a, omega]``, shape ``(2,)``.
            obstacles: Perceived obstacles ``[x, y, r]``, shape ``(m, 3)`` [m].
            others: Perceived robots' states, shape ``(q, 4)``.
            others_radius: Their radii, shape ``(q,)`` [m].

        Returns:
            The certified input and the filter status; never raises on infeasibility.
        """
        state = np.asarray(state, dtype=float)
        A, b = self.rows(state, obstacles, others, others_radius)
        lower, upper = self.dynamics.input_bounds(state, self.dt)
        weights = np.array([1.0, self.config.input_weight_omega])
        u, status, violation = project(
            np.asarray(u_ref, dtype=float), A, b, lower, upper, weights, self.config.slack_weight
        )
        return FilterResult(u=u, status=status, max_violation=violation, n_rows=len(b))
