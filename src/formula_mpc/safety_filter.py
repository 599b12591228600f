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

import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass

import daqp
import numpy as np
from numpy.typing import NDArray

from formula_mpc.barriers.base import Barrier
from formula_mpc.config import BarrierFilterConfig, RobotParams
from formula_mpc.controllers.base import FilterStatus
from formula_mpc.dynamics import Unicycle

Array = NDArray[np.float64]

NEIGHBOUR_SHARE = 0.5
"""Fraction of a robot-robot barrier condition each robot of the pair enforces."""

_ROW_TOL = 1e-7  # accepted violation of a row by a QP answer, relative to the row scale
_DAQP_OPTIMAL = (1, 2)  # daqp exit flags: optimal, optimal with soft constraints
_sum = np.add.reduce  # ufunc reductions without the ndarray-method wrappers
_min = np.minimum.reduce


@dataclass(frozen=True)
class FilterResult:
    """Outcome of :meth:`SafetyFilter.certify`.

    Attributes:
        u: Certified input ``[a, omega]``, shape ``(2,)``, inside the input box.
        status: Whether the filter was inactive, active or infeasible.
        max_violation: Largest ``b - A u`` over the barrier rows (``<= 0`` when every
            row holds) [barrier units / s^2].
        n_rows: Number of barrier rows.
        bounds: The input box ``(lower, upper)`` it certified against, each ``(2,)``
            (``Unicycle.input_bounds`` at the state), e.g. for the deadlock detector.
    """

    u: Array
    status: FilterStatus
    max_violation: float
    n_rows: int
    bounds: tuple[Array, Array]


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
    theta, v = float(state[2]), float(state[3])
    return pair_rows(
        math.cos(theta), math.sin(theta), v, h, grad, hess, other_velocity, share, alpha1, alpha2
    )


def pair_rows(
    cos: Array | float,
    sin: Array | float,
    v: Array | float,
    h: Array,
    grad: Array,
    hess: Array,
    other_velocity: Array,
    share: Array,
    alpha1: float,
    alpha2: float,
) -> tuple[Array, Array]:
    """:func:`cbf_rows` for ``m`` (robot, circle) pairs, each with its robot's heading
    cosine and sine and its speed (scalars for one robot, or shape ``(m,)``); the same
    arithmetic, element by element, whichever robots the pairs belong to."""
    # rel = v c - other_velocity, (m, 2); written element-wise, a few ufunc calls in all.
    rel = np.negative(other_velocity)
    rel[:, 0] += v * cos
    rel[:, 1] += v * sin
    gx, gy = grad[:, 0], grad[:, 1]
    rx, ry = rel[:, 0], rel[:, 1]
    h_dot = gx * rx + gy * ry
    # rel^T H rel, summed in einsum's order ((r_i H_ij) r_j over i, then j).
    hr = hess @ rel[:, :, None]  # (m, 2, 1)
    curvature = rx * hr[:, 0, 0] + ry * hr[:, 1, 0]
    A = np.empty((len(h), 2))
    np.add(gx * cos, gy * sin, out=A[:, 0])
    np.multiply(gy * cos - gx * sin, v, out=A[:, 1])
    b = (alpha1 + alpha2) * h_dot
    b += curvature
    b += (alpha1 * alpha2) * h
    b *= -share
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
    if not (_all_finite(A) and _all_finite(b) and _all_finite(u_ref)):
        return _braking(lower, upper), FilterStatus.INFEASIBLE, float("inf")
    u_box = np.minimum(np.maximum(u_ref, lower), upper)  # np.clip's result, without its wrapper
    if len(b) == 0:
        return u_box, _reference_status(u_box, u_ref), -np.inf
    scale = _row_scale(A, b)
    residual = _residual(A, b, u_box[0], u_box[1])
    if _min(residual - scale) >= 0.0:  # every row within its tolerance
        return u_box, _reference_status(u_box, u_ref), float(-_min(residual))
    H = 2.0 * np.diag(weights)
    f = -2.0 * weights * u_ref
    blower = np.concatenate([lower, b])
    bupper = np.concatenate([upper, np.full(len(b), np.inf)])
    u, _, flag, _ = daqp.solve(H, f, A, bupper, blower)
    u = np.asarray(u, dtype=float)
    if flag in _DAQP_OPTIMAL and math.isfinite(float(u[0]) + float(u[1])):
        residual = _residual(A, b, u[0], u[1])
        if (
            _min(residual - scale) >= 0.0
            and float(u[0]) >= float(lower[0]) - 1e-9
            and float(u[1]) >= float(lower[1]) - 1e-9
            and float(u[0]) <= float(upper[0]) + 1e-9
            and float(u[1]) <= float(upper[1]) + 1e-9
        ):
            return np.clip(u, lower, upper), FilterStatus.ACTIVE, float(-_min(residual))
    u = _project_with_slack(u_ref, A, b, lower, upper, weights, slack_weight)
    if u is None:
        braking = _braking(lower, upper)
        return braking, FilterStatus.INFEASIBLE, _violation(A, b, braking)
    return u, FilterStatus.INFEASIBLE, _violation(A, b, u)


def _all_finite(values: Array) -> bool:
    return bool(np.isfinite(values).all())


def _row_scale(A: Array, b: Array) -> Array:
    """Each row's accepted residual, ``-1e-7 (1 + |b| + |A|_1)`` (negative), shape ``(m,)``."""
    scale = np.abs(b)
    scale += 1.0
    scale += _sum(np.abs(A), axis=1)
    scale *= -_ROW_TOL
    return scale


def _residual(A: Array, b: Array, a: Array | float, omega: Array | float) -> Array:
    """``A u - b`` for ``u = (a, omega)``, written out element-wise (so that one robot's and
    a team's rows, each with its own robot's input, give the same bits), shape ``(m,)``."""
    residual = A[:, 0] * a
    residual += A[:, 1] * omega
    residual -= b
    return residual


def _braking(lower: Array, upper: Array) -> Array:
    """Full braking with zero turn rate, inside the box, shape ``(2,)``."""
    return np.clip(np.array([lower[0], 0.0]), lower, upper)


def _reference_status(u_box: Array, u_ref: Array) -> FilterStatus:
    """``INACTIVE`` where ``u_box`` is ``np.allclose`` to ``u_ref``, else ``ACTIVE``.

    ``np.allclose``'s test with its default tolerances, on the two floats.
    """
    for got, want in ((float(u_box[0]), float(u_ref[0])), (float(u_box[1]), float(u_ref[1]))):
        if not abs(got - want) <= 1e-8 + 1e-5 * abs(want):  # np.allclose's default tolerances
            return FilterStatus.ACTIVE
    return FilterStatus.INACTIVE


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


def input_box(state: Array, robot: RobotParams, dt: float) -> tuple[Array, Array]:
    """``Unicycle(robot).input_bounds(state, dt)`` for one state, in Python floats.

    The same arithmetic (``solution.saturate`` does the same), at a fraction of the
    cost; a non-finite speed or step goes through ``Unicycle.input_bounds`` itself.

    Returns:
        ``(lower, upper)``, each of shape ``(2,)`` [m/s^2, rad/s].
    """
    v = float(state[3])
    if not (math.isfinite(v) and dt > 0):
        return Unicycle(robot).input_bounds(state, dt)
    a_lo = min(max(robot.a_min, (robot.v_min - v) / dt), robot.a_max)
    a_hi = min(robot.a_max, (robot.v_max - v) / dt)
    a_hi = max(a_hi, max(a_lo, robot.a_min))
    return np.array((a_lo, float(robot.omega_min))), np.array((a_hi, float(robot.omega_max)))


def perceived_circles(
    obstacles: Array, others: Array, others_radius: Array
) -> tuple[Array, Array, Array]:
    """The circles one robot's barrier rows are built for: its perceived obstacles, then
    the robots it perceives as circles of their radii.

    Args:
        obstacles: Obstacles ``[x, y, r]``, shape ``(m, 3)`` [m].
        others: Robots' states, shape ``(q, 4)``.
        others_radius: Their radii, shape ``(q,)`` [m].

    Returns:
        ``(circles, velocity, share)`` of shapes ``(m + q, 3)``, ``(m + q, 2)`` [m/s]
        (zero for obstacles) and ``(m + q,)`` (1 for obstacles, :data:`NEIGHBOUR_SHARE`
        for robots).

    ``_team_circles`` builds the same arrays for a whole team in one pass; the two must
    stay in step (``tests/test_safety_filter.py`` compares a team with its robots alone).
    """
    obstacles = np.asarray(obstacles, dtype=float).reshape(-1, 3)
    others = np.asarray(others, dtype=float).reshape(-1, 4)
    m, count = len(obstacles), len(obstacles) + len(others)
    circles = np.empty((count, 3))  # written in place
    circles[:m] = obstacles
    circles[m:, :2] = others[:, :2]
    circles[m:, 2] = others_radius
    velocity = np.zeros((count, 2))
    if count > m:
        np.cos(others[:, 2], out=velocity[m:, 0])
        np.sin(others[:, 2], out=velocity[m:, 1])
        velocity[m:] *= others[:, 3:4]
    share = np.ones(count)
    share[m:] = NEIGHBOUR_SHARE
    return circles, velocity, share


def _per_robot(radius: Array | float, count: int) -> Array:
    """``radius`` as ``count`` radii (``count`` of them in any shape, or one for all), as
    ``perceived_circles`` assigns them."""
    radius = np.asarray(radius, dtype=float)
    return radius.reshape(-1) if radius.size == count else np.broadcast_to(radius, count)


def _team_circles(
    obstacles: Sequence[Array], others: Sequence[Array], others_radius: Sequence[Array]
) -> tuple[Array, Array, Array, Array]:
    """:func:`perceived_circles` of every robot of a team, concatenated robot by robot.

    Returns:
        ``(circles, velocity, share, sizes)``: the robots' circles, velocities and shares
        one after the other (shapes ``(P, 3)``, ``(P, 2)``, ``(P,)``) and each robot's
        number of circles, shape ``(B,)``.
    """
    seen = [np.asarray(o, dtype=float).reshape(-1, 3) for o in obstacles]
    heard = [np.asarray(o, dtype=float).reshape(-1, 4) for o in others]
    counts = np.array([[len(o), len(q)] for o, q in zip(seen, heard, strict=True)], dtype=np.intp)
    counts = counts.reshape(-1, 2)
    sizes = counts.sum(axis=1)
    total = int(sizes.sum())
    circles, velocity, share = np.empty((total, 3)), np.zeros((total, 2)), np.ones(total)
    if total:
        # Each robot's rows: its obstacles, then the robots it perceives.
        robot_rows = np.repeat(np.tile([False, True], len(counts)), counts.reshape(-1))
        circles[~robot_rows] = np.concatenate(seen)
        if robot_rows.any():
            states = np.concatenate(heard)
            circles[robot_rows, :2] = states[:, :2]
            circles[robot_rows, 2] = np.concatenate(
                [_per_robot(r, len(q)) for r, q in zip(others_radius, heard, strict=True)]
            )
            moving = np.empty((len(states), 2))
            np.cos(states[:, 2], out=moving[:, 0])
            np.sin(states[:, 2], out=moving[:, 1])
            moving *= states[:, 3:4]
            velocity[robot_rows] = moving
            share[robot_rows] = NEIGHBOUR_SHARE
    return circles, velocity, share, sizes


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
        """Barrier rows for obstacles ``(m, 3)`` and robots ``(q, 4)`` of radii ``(q,)``.

        Returns:
            ``A`` of shape ``(m + q, 2)`` and ``b`` of shape ``(m + q,)``: obstacles
            first, then robots (see :func:`cbf_rows`).
        """
        circles, other_velocity, share = perceived_circles(obstacles, others, others_radius)
        if len(circles) == 0:
            return np.zeros((0, 2)), np.zeros(0)
        values = self.barrier.evaluate(np.broadcast_to(state[:2], (len(circles), 2)), circles)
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
        lower, upper = input_box(state, self.dynamics.params, self.dt)
        u, status, violation = project(
            np.asarray(u_ref, dtype=float),
            A,
            b,
            lower,
            upper,
            self._weights,
            self.config.slack_weight,
        )
        return FilterResult(
            u=u, status=status, max_violation=violation, n_rows=len(b), bounds=(lower, upper)
        )

    def certify_team(
        self,
        states: Array,
        u_refs: Array,
        obstacles: Sequence[Array],
        others: Sequence[Array],
        others_radius: Sequence[Array],
    ) -> list[FilterResult]:
        """:meth:`certify` for ``B`` robots, their barrier rows built in one batch.

        The barrier is evaluated once for every (robot, circle) pair of the team and the
        rows of :func:`pair_rows` are built for all pairs at once; each robot's QP is then
        solved on its own. The rows' arithmetic is that of :meth:`certify`, element by
        element, so a barrier whose values do not depend on the batch (the analytic one)
        gives :meth:`certify`'s answers bit for bit; the neural barrier's matrix
        products round differently for other batch sizes (``tests/test_safety_filter.py``
        checks both).

        Args:
            states: The robots' states, shape ``(B, 4)``.
            u_refs: Their nominal inputs, shape ``(B, 2)``.
            obstacles: Per robot, the obstacles it perceives, shape ``(m_i, 3)`` [m].
            others: Per robot, the robots it perceives, shape ``(q_i, 4)``.
            others_radius: Their radii, shape ``(q_i,)`` [m].

        Returns:
            One :class:`FilterResult` per robot, in order.
        """
        states = np.asarray(states, dtype=float).reshape(-1, 4)
        u_refs = np.asarray(u_refs, dtype=float).reshape(-1, 2)
        count = len(states)
        if not (len(u_refs) == len(obstacles) == len(others) == len(others_radius) == count):
            raise ValueError(
                f"certify_team needs one entry per robot: {count} states, {len(u_refs)} "
                f"inputs, {len(obstacles)} obstacle sets, {len(others)} neighbour sets, "
                f"{len(others_radius)} radius sets"
            )
        circles, other_velocity, share, sizes = _team_circles(obstacles, others, others_radius)
        ends = np.cumsum(sizes)
        if count and ends[-1]:
            owner = np.repeat(np.arange(count), sizes)
            values = self.barrier.evaluate(states[owner, :2], circles)
            # Each robot's cosine and sine as cbf_rows takes them (math, not numpy).
            turns = np.array([(math.cos(t), math.sin(t)) for t in states[:, 2].tolist()])
            A, b = pair_rows(
                turns[owner, 0],
                turns[owner, 1],
                states[owner, 3],
                values.h,
                values.grad,
                values.hess,
                other_velocity,
                share,
                self.config.alpha1,
                self.config.alpha2,
            )
        else:
            A, b = np.zeros((0, 2)), np.zeros(0)
        boxes = [input_box(state, self.dynamics.params, self.dt) for state in states]
        screened = self._screen(u_refs, boxes, A, b, ends - sizes, sizes)
        results = []
        for i, (lower, upper) in enumerate(boxes):
            start, stop = int(ends[i] - sizes[i]), int(ends[i])
            answer = screened[i]
            if answer is None:  # a row binds (or something is not finite): the QP
                answer = project(
                    u_refs[i],
                    A[start:stop],
                    b[start:stop],
                    lower,
                    upper,
                    self._weights,
                    self.config.slack_weight,
                )
            u, status, violation = answer
            results.append(
                FilterResult(
                    u=u,
                    status=status,
                    max_violation=violation,
                    n_rows=stop - start,
                    bounds=(lower, upper),
                )
            )
        return results

    @staticmethod
    def _screen(
        u_refs: Array,
        boxes: Sequence[tuple[Array, Array]],
        A: Array,
        b: Array,
        starts: Array,
        sizes: Array,
    ) -> list[tuple[Array, FilterStatus, float] | None]:
        """:func:`project`'s answer for every robot whose rows its boxed nominal input
        already satisfies (most robots at most steps), for the team at once; ``None`` for
        the others. The arithmetic of :func:`project`, element by element.

        Args:
            u_refs: Nominal inputs, shape ``(B, 2)``.
            boxes: Each robot's input box ``(lower, upper)``.
            A: All robots' rows, shape ``(P, 2)``, robot by robot.
            b: Their bounds, shape ``(P,)``.
            starts: Each robot's first row, shape ``(B,)``.
            sizes: Its number of rows, shape ``(B,)``.
        """
        lower = np.array([box[0] for box in boxes]).reshape(-1, 2)
        upper = np.array([box[1] for box in boxes]).reshape(-1, 2)
        u_box = np.minimum(np.maximum(u_refs, lower), upper)
        finite = np.isfinite(u_refs).all(axis=1).tolist()
        out: list[tuple[Array, FilterStatus, float] | None] = [None] * len(u_refs)
        with_rows = np.flatnonzero(sizes)
        if len(with_rows):
            owner = np.repeat(np.arange(len(u_refs)), sizes)
            with np.errstate(invalid="ignore", over="ignore"):  # non-finite rows: project's
                residual = _residual(A, b, u_box[owner, 0], u_box[owner, 1])
                margin = residual - _row_scale(A, b)
            first = starts[with_rows]
            worst = np.full(len(u_refs), np.nan)  # min margin; NaN: no verdict
            worst[with_rows] = np.minimum.reduceat(margin, first)
            # Every margin finite (a row with NaN or inf goes to project for its verdict).
            bounded = np.zeros(len(u_refs), dtype=bool)
            bounded[with_rows] = np.maximum.reduceat(np.abs(margin), first) < np.inf
            lowest = np.zeros(len(u_refs))
            lowest[with_rows] = np.minimum.reduceat(residual, first)
            passes = ((worst >= 0.0) & bounded).tolist()
            for i in with_rows.tolist():
                if finite[i] and passes[i]:
                    u = u_box[i]
                    out[i] = (u, _reference_status(u, u_refs[i]), float(-lowest[i]))
        for i in np.flatnonzero(sizes == 0).tolist():
            if finite[i]:
                out[i] = (u_box[i], _reference_status(u_box[i], u_refs[i]), -np.inf)
        return out

    @functools.cached_property
    def _weights(self) -> Array:
        """Diagonal of the input weight ``W``, ``(1, input_weight_omega)``, shape ``(2,)``."""
        weights = np.array([1.0, self.config.input_weight_omega])
        weights.flags.writeable = False
        return weights
