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
``p_rel_dot`` the velocity relative to the circle. An obstacle has ``share = 1``.

**Moving obstacles.** For a circle moving at ``v_o``, ``h(p - p_o(t))`` has ``h_dot =
grad h . (p_dot - v_o)`` and, with ``v_o`` constant over the step, ``h_ddot = p_rel_dot^T H
p_rel_dot + grad h . p_ddot``: the rows above with ``p_rel_dot = v c - v_o``, for the
analytic and the learned barrier alike (both are functions of ``p - c``). An obstacle whose
velocity may change, by at most ``a_o`` in norm (``BarrierFilterConfig.obstacle_acceleration``),
adds the worst case ``|grad h| a_o`` to ``b`` on each row of an obstacle that moves
(docs/faults.md, "Moving obstacles"). The rows only see the input's instant effect, and a
stopped unicycle cannot turn away in that view (``omega`` enters with the factor ``v``):
each moving circle is therefore grown by ``BarrierFilterConfig.obstacle_lookahead`` times
its speed, the distance it covers while the robot turns and drives off, so that the robot
yields while it still has speed to steer with; the unsafe-start check uses the true radius.
A robot that is at rest all the same gets an evasive reference (:mod:`formula_mpc.evasion`,
``BarrierFilterConfig.evasion_horizon``) in place of its nominal input, which the rows then
certify like any other.
A neighbouring robot moves too: the row uses the relative position and velocity, and each
of the two robots takes half of the condition (``share = 1/2``), so that together they
satisfy it whenever both can (reciprocal barrier certificates).

**Responsibility.** The split is sound only while both robots keep their half. A robot
whose own QP was infeasible, or that runs no filter, does not: then its neighbour takes
the whole condition (``share = 1``) with the other robot's known acceleration
``a_other`` in the row, ``b = -(p_rel_dot^T H p_rel_dot + k1 h_dot + k0 h) + grad h .
a_other`` (the world passes both on in a second round of the step,
:func:`formula_mpc.simulate.simulate`).

**Initial conditions.** The exponential CBF keeps ``h >= 0`` only if ``psi1 = h_dot +
alpha1 h >= 0`` holds already; a robot that starts (or finds itself) moving fast towards
a circle violates it while ``h > 0``. For such a row the filter raises ``alpha1`` to
``-h_dot / h``, the least rate with ``psi1 >= 0``: ``h`` then still cannot reach zero
while the rows hold, and a state that no admissible input can keep safe shows up as an
infeasible QP at once, not as an unsafe step reported feasible.

**Unsafe starts.** A robot that begins a step already closer than ``s`` to something it
perceives (or across a wall) is outside every safe set; the filter still returns its best
input, but reports ``INFEASIBLE``: no step that starts unsafe is recorded as feasible.

**Walls.** The workspace's edges enter as linear barriers ``h = offset - n . p - R -
margin`` (outward normal ``n``; :func:`wall_planes`), with the same rows (``H = 0``),
for the walls within the sensing radius.

The filter solves ``min (u - u_ref)^T W (u - u_ref)`` subject to these rows and the input
box, with daqp. If the rows cannot all hold inside the box, it solves the same QP with a
penalised slack on every row (always feasible) and reports ``FilterStatus.INFEASIBLE``;
it never returns NaN and never leaves the box.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass, replace
from enum import IntEnum

import daqp
import numpy as np
from numpy.typing import NDArray

from formula_mpc.barriers.base import Barrier
from formula_mpc.config import BarrierFilterConfig
from formula_mpc.dynamics import Unicycle
from formula_mpc.evasion import evasive_references, surroundings

Array = NDArray[np.float64]

NEIGHBOUR_SHARE = 0.5
"""Fraction of a robot-robot barrier condition each robot of the pair enforces."""

_SAFETY_TOL = 1e-9  # round-off allowed against s, as in the metrics [m]
_ROW_TOL = 1e-7  # accepted violation of a row by a QP answer, relative to the row scale
_DAQP_OPTIMAL = (1, 2)  # daqp exit flags: optimal, optimal with soft constraints
_sum = np.add.reduce  # ufunc reductions without the ndarray-method wrappers
_min = np.minimum.reduce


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
        fallbacks: Circles the barrier left to the analytic barrier (outside a learned
            barrier's certified domain).
    """

    u: Array
    status: FilterStatus
    max_violation: float
    n_rows: int
    bounds: tuple[Array, Array]
    fallbacks: int = 0


def cbf_rows(
    state: Array,
    h: Array,
    grad: Array,
    hess: Array,
    other_velocity: Array,
    share: Array,
    alpha1: float,
    alpha2: float,
    other_acceleration: Array | None = None,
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
        alpha1: First-layer rate [1/s] (raised per row where ``psi1 < 0``, module
            docstring).
        alpha2: Second-layer rate [1/s].
        other_acceleration: Known acceleration of each circle, shape ``(m, 2)`` [m/s^2]
            (a neighbour whose whole condition this robot takes); ``None``: zero.

    Returns:
        ``A`` of shape ``(m, 2)`` and ``b`` of shape ``(m,)``.
    """
    theta, v = float(state[2]), float(state[3])
    return pair_rows(
        math.cos(theta),
        math.sin(theta),
        v,
        h,
        grad,
        hess,
        other_velocity,
        share,
        alpha1,
        alpha2,
        other_acceleration,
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
    other_acceleration: Array | None = None,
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
    # alpha1 per row: raised to -h_dot / h where psi1 = h_dot + alpha1 h < 0 and h > 0.
    with np.errstate(divide="ignore", invalid="ignore"):
        rate = np.where((h > 0.0) & (h_dot + alpha1 * h < 0.0), -h_dot / h, alpha1)
    b = (rate + alpha2) * h_dot
    b += curvature
    b += (rate * alpha2) * h
    b *= -share
    if other_acceleration is not None:
        b += gx * other_acceleration[:, 0] + gy * other_acceleration[:, 1]
    return A, b


def wall_planes(x_min: float, x_max: float, y_min: float, y_max: float) -> Array:
    """The walls of an axis-aligned workspace as rows ``[nx, ny, offset]``, shape ``(4, 3)``:
    a point ``p`` is inside when ``n . p <= offset`` for every row (``n`` the outward
    normal) [1, 1, m]."""
    return np.array(
        [[-1.0, 0.0, -x_min], [1.0, 0.0, x_max], [0.0, -1.0, -y_min], [0.0, 1.0, y_max]]
    )


def wall_gaps(position: Array, walls: Array, radius: float) -> Array:
    """Distance from a footprint of ``radius`` at ``position`` to each wall, shape ``(w,)``
    (negative: across it) [m]."""
    walls = np.asarray(walls, dtype=float).reshape(-1, 3)
    return walls[:, 2] - walls[:, :2] @ np.asarray(position, dtype=float)[:2] - radius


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
    """``A u - b`` for ``u = (a, omega)``, each row with its own input (``a`` and ``omega``
    scalars or one per row), shape ``(m,)``."""
    residual = A[:, 0] * a
    residual += A[:, 1] * omega
    residual -= b
    return residual


def _braking(lower: Array, upper: Array) -> Array:
    """Full braking with zero turn rate, inside the box, shape ``(2,)``."""
    return np.clip(np.array([lower[0], 0.0]), lower, upper)


def _reference_status(u_box: Array, u_ref: Array) -> FilterStatus:
    """``INACTIVE`` where ``u_box`` is ``np.allclose`` to ``u_ref``, else ``ACTIVE``."""
    return FilterStatus.INACTIVE if np.allclose(u_box, u_ref) else FilterStatus.ACTIVE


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


def _per_robot(values: Array | float | None, count: int, default: float, width: int = 0) -> Array:
    """``values`` for ``count`` robots (``count`` of them in any shape, or one for all, or
    ``None`` for ``default``), shape ``(count,)`` or ``(count, width)``."""
    shape = (count, width) if width else (count,)
    if values is None:
        return np.full(shape, default)
    values = np.asarray(values, dtype=float)
    if values.size == math.prod(shape):
        return values.reshape(shape)
    return np.broadcast_to(values, shape)


@dataclass(frozen=True)
class _Pairs:
    """Every (robot, circle or wall) pair of a team, robot by robot (each robot's
    obstacles, then the robots it perceives, then its walls).

    Attributes:
        owner: The robot of each pair, shape ``(P,)``.
        h, grad, hess: Barrier values and derivatives, ``(P,)``, ``(P, 2)``, ``(P, 2, 2)``.
        velocity: Velocity of the circle, ``(P, 2)`` [m/s] (zero for obstacles and walls).
        acceleration: Its known acceleration, ``(P, 2)`` [m/s^2], or ``None`` (all zero).
        share: Fraction of the condition the robot enforces, ``(P,)``.
        fallback: Pairs on the analytic fallback of a learned barrier, ``(P,)``.
        unsafe: Pairs already closer than the safety distance (a wall: crossed), ``(P,)``.
        sizes: Pairs per robot, ``(B,)``.
        kind: Each pair's kind: 0 obstacle, 1 robot, 2 wall, ``(P,)``.
    """

    owner: NDArray[np.intp]
    h: Array
    grad: Array
    hess: Array
    velocity: Array
    acceleration: Array | None
    share: Array
    fallback: NDArray[np.bool_]
    unsafe: NDArray[np.bool_]
    sizes: NDArray[np.intp]
    kind: NDArray[np.intp]


@dataclass(frozen=True)
class SafetyFilter:
    """Certifies robots' inputs against the circles and walls they perceive.

    Attributes:
        barrier: Position barrier (analytic or learned).
        dynamics: The robot model, for the input box.
        config: Barrier rates, margin, slack weight and input weights.
        dt: Control step, for the speed-aware input box [s].
        safety_distance: The safety distance ``s`` [m]. When set, a robot that starts its
            step closer than ``s`` to a circle it perceives, or across a wall, is reported
            ``INFEASIBLE`` whatever its QP: the barrier's guarantee holds only from a safe
            state, and the run's records must not call the step safe.
    """

    barrier: Barrier
    dynamics: Unicycle
    config: BarrierFilterConfig
    dt: float
    safety_distance: float | None = None

    def certify_one(
        self,
        state: Array,
        u_ref: Array,
        obstacles: Array,
        others: Array,
        others_radius: Array | float,
        *,
        walls: Array | None = None,
        others_share: Array | None = None,
        others_acceleration: Array | None = None,
        obstacles_velocity: Array | None = None,
    ) -> FilterResult:
        """:meth:`certify` for one robot (a batch of one): ``state`` ``(4,)``, ``u_ref``
        ``(2,)``, and what it perceives, each as one entry of :meth:`certify`'s lists."""
        return self.certify(
            np.asarray(state, dtype=float).reshape(1, 4),
            np.asarray(u_ref, dtype=float).reshape(1, 2),
            [obstacles],
            [others],
            [others_radius],
            walls=None if walls is None else [walls],
            others_share=None if others_share is None else [others_share],
            others_acceleration=None if others_acceleration is None else [others_acceleration],
            obstacles_velocity=None if obstacles_velocity is None else [obstacles_velocity],
        )[0]

    def certify(
        self,
        states: Array,
        u_refs: Array,
        obstacles: Sequence[Array],
        others: Sequence[Array],
        others_radius: Sequence[Array | float],
        *,
        walls: Sequence[Array | None] | None = None,
        others_share: Sequence[Array | None] | None = None,
        others_acceleration: Sequence[Array | None] | None = None,
        obstacles_velocity: Sequence[Array | None] | None = None,
    ) -> list[FilterResult]:
        """Closest admissible inputs to ``u_refs`` that satisfy every barrier row, for
        ``B`` robots (a robot alone is a batch of one). Given ``obstacles_velocity``, a
        robot whose nominal input would bring it too close to a moving obstacle is
        projected from an evasive reference instead (:mod:`formula_mpc.evasion`; off with
        ``config.evasion_horizon = 0``), and its result is then ``ACTIVE`` even where no
        row binds.

        The barrier is evaluated once for every (robot, circle) pair of the batch and the
        rows of :func:`pair_rows` are built for all pairs at once; each robot's QP is then
        solved on its own. Never raises on infeasibility.

        Args:
            states: The robots' states, shape ``(B, 4)``.
            u_refs: Their nominal inputs, shape ``(B, 2)``.
            obstacles: Per robot, the obstacles it perceives, shape ``(m_i, 3)`` [m].
            others: Per robot, the robots it perceives, shape ``(q_i, 4)``.
            others_radius: Their radii, shape ``(q_i,)`` [m].
            walls: Per robot, its perceived walls (or ``None``); ``None``: no walls.
            others_share: Per robot, the fraction of each robot-robot condition it takes,
                shape ``(q_i,)`` (or ``None``: :data:`NEIGHBOUR_SHARE` for every robot).
            others_acceleration: Per robot, the known accelerations of the robots it
                perceives, shape ``(q_i, 2)`` [m/s^2], entering the rows whose whole
                condition it takes (or ``None``: zero).
            obstacles_velocity: Per robot, the velocities of the obstacles it perceives,
                shape ``(m_i, 2)`` [m/s] (or ``None``: static); ``None``: all static.

        Returns:
            One :class:`FilterResult` per robot, in order.
        """
        states = np.asarray(states, dtype=float).reshape(-1, 4)
        u_refs = np.asarray(u_refs, dtype=float).reshape(-1, 2)
        count = len(states)
        optional = [
            g
            for g in (walls, others_share, others_acceleration, obstacles_velocity)
            if g is not None
        ]
        sizes_given = {len(u_refs), len(obstacles), len(others), len(others_radius)}
        if sizes_given | {len(g) for g in optional} != {count}:
            raise ValueError(
                f"certify needs one entry per robot: {count} states, {len(u_refs)} "
                f"inputs, {len(obstacles)} obstacle sets, {len(others)} neighbour sets, "
                f"{len(others_radius)} radius sets"
            )
        references = u_refs
        if obstacles_velocity is not None and self.config.evasion_horizon > 0.0:
            references = self._evasive(
                states, u_refs, obstacles, obstacles_velocity, others, others_radius, walls
            )
        reserve = None
        if obstacles_velocity is not None and self.config.obstacle_lookahead > 0.0:
            obstacles, reserve = self._inflated(obstacles, obstacles_velocity)
        pairs = self._pairs(
            states,
            obstacles,
            others,
            others_radius,
            walls,
            others_share,
            others_acceleration,
            reserve,
        )
        if obstacles_velocity is not None:
            pairs = self._moving_obstacles(pairs, obstacles_velocity)
        ends = np.cumsum(pairs.sizes)
        if len(pairs.h):
            # Each robot's cosine and sine as cbf_rows takes them (math, not numpy).
            turns = np.array([(math.cos(t), math.sin(t)) for t in states[:, 2].tolist()])
            A, b = pair_rows(
                turns[pairs.owner, 0],
                turns[pairs.owner, 1],
                states[pairs.owner, 3],
                pairs.h,
                pairs.grad,
                pairs.hess,
                pairs.velocity,
                pairs.share,
                self.config.alpha1,
                self.config.alpha2,
                pairs.acceleration,
            )
        else:
            A, b = np.zeros((0, 2)), np.zeros(0)
        fallbacks = np.bincount(pairs.owner[pairs.fallback], minlength=count)
        unsafe_start = np.bincount(pairs.owner[pairs.unsafe], minlength=count) > 0
        lowers, uppers = self.dynamics.input_bounds(states, self.dt)
        boxes = list(zip(lowers, uppers, strict=True))
        screened = self._screen(references, boxes, A, b, ends - pairs.sizes, pairs.sizes)
        results = []
        for i, (lower, upper) in enumerate(boxes):
            start, stop = int(ends[i] - pairs.sizes[i]), int(ends[i])
            answer = screened[i]
            if answer is None:  # a row binds (or something is not finite): the QP
                answer = project(
                    references[i],
                    A[start:stop],
                    b[start:stop],
                    lower,
                    upper,
                    self._weights,
                    self.config.slack_weight,
                )
            u, status, violation = answer
            if status == FilterStatus.INACTIVE and references is not u_refs:
                status = _reference_status(u, u_refs[i])
            if unsafe_start[i]:
                status = FilterStatus.INFEASIBLE
            results.append(
                FilterResult(
                    u=u,
                    status=status,
                    max_violation=violation,
                    n_rows=stop - start,
                    bounds=(lower, upper),
                    fallbacks=int(fallbacks[i]),
                )
            )
        return results

    def _pairs(
        self,
        states: Array,
        obstacles: Sequence[Array],
        others: Sequence[Array],
        others_radius: Sequence[Array | float],
        walls: Sequence[Array | None] | None,
        others_share: Sequence[Array | None] | None,
        others_acceleration: Sequence[Array | None] | None,
        reserve: Sequence[Array] | None = None,
    ) -> _Pairs:
        """Every pair of the team with its barrier values, robot by robot (``reserve``:
        per robot, the radius each obstacle was inflated by, left out of the unsafe-start
        check)."""
        count = len(states)
        seen = [np.asarray(o, dtype=float).reshape(-1, 3) for o in obstacles]
        heard = [np.asarray(o, dtype=float).reshape(-1, 4) for o in others]
        fences = [
            np.zeros((0, 3)) if walls is None or w is None else np.asarray(w, float).reshape(-1, 3)
            for w in (walls if walls is not None else [None] * count)
        ]
        n_seen = np.array([len(o) for o in seen], dtype=np.intp).reshape(-1)
        n_heard = np.array([len(q) for q in heard], dtype=np.intp).reshape(-1)
        n_walls = np.array([len(w) for w in fences], dtype=np.intp).reshape(-1)
        # Kinds per robot in order: obstacles (0), robots (1), walls (2).
        kinds = np.tile(np.arange(3), count)
        owner = np.repeat(
            np.repeat(np.arange(count), 3), np.column_stack([n_seen, n_heard, n_walls]).ravel()
        )
        kind = np.repeat(kinds, np.column_stack([n_seen, n_heard, n_walls]).ravel())
        total = len(owner)
        h, grad = np.zeros(total), np.zeros((total, 2))
        hess = np.zeros((total, 2, 2))
        velocity, share = np.zeros((total, 2)), np.ones(total)
        fallback = np.zeros(total, dtype=bool)
        unsafe = np.zeros(total, dtype=bool)
        acceleration = None
        circle = kind < 2
        if circle.any():
            circles = np.empty((int(circle.sum()), 3))
            robot_rows = kind[circle] == 1
            circles[~robot_rows] = np.concatenate(seen)
            if robot_rows.any():
                moving = np.concatenate(heard)
                circles[robot_rows, :2] = moving[:, :2]
                circles[robot_rows, 2] = np.concatenate(
                    [_per_robot(r, len(q), 0.0) for r, q in zip(others_radius, heard, strict=True)]
                )
                speed = np.empty((len(moving), 2))
                np.cos(moving[:, 2], out=speed[:, 0])
                np.sin(moving[:, 2], out=speed[:, 1])
                speed *= moving[:, 3:4]
                at = np.flatnonzero(circle)[robot_rows]
                velocity[at] = speed
                shares = others_share if others_share is not None else [None] * count
                share[at] = np.concatenate(
                    [
                        _per_robot(x, len(q), NEIGHBOUR_SHARE)
                        for x, q in zip(shares, heard, strict=True)
                    ]
                )
                if others_acceleration is not None:
                    acceleration = np.zeros((total, 2))
                    acceleration[at] = np.concatenate(
                        [
                            _per_robot(x, len(q), 0.0, width=2)
                            for x, q in zip(others_acceleration, heard, strict=True)
                        ]
                    )
            at_robot = states[owner[circle], :2]
            values = self.barrier.evaluate(at_robot, circles)
            h[circle], grad[circle], hess[circle] = values.h, values.grad, values.hess
            if self.safety_distance is not None:
                centre = np.hypot(at_robot[:, 0] - circles[:, 0], at_robot[:, 1] - circles[:, 1])
                surface = centre - self.dynamics.params.radius - circles[:, 2]
                if reserve is not None:
                    surface[~robot_rows] += np.concatenate(reserve)
                unsafe[circle] = surface < self.safety_distance - _SAFETY_TOL
            if values.fallback is not None:
                fallback[circle] = values.fallback
        wall = kind == 2
        if wall.any():
            planes = np.concatenate(fences)
            gaps = planes[:, 2] - np.einsum("ij,ij->i", planes[:, :2], states[owner[wall], :2])
            h[wall] = gaps - (self.dynamics.params.radius + self.config.margin)
            grad[wall] = -planes[:, :2]
            if self.safety_distance is not None:
                unsafe[wall] = gaps - self.dynamics.params.radius < -_SAFETY_TOL
        return _Pairs(
            owner,
            h,
            grad,
            hess,
            velocity,
            acceleration,
            share,
            fallback,
            unsafe,
            n_seen + n_heard + n_walls,
            kind,
        )

    def _evasive(
        self,
        states: Array,
        u_refs: Array,
        obstacles: Sequence[Array],
        velocities: Sequence[Array | None],
        others: Sequence[Array],
        others_radius: Sequence[Array | float],
        walls: Sequence[Array | None] | None,
    ) -> Array:
        """``u_refs`` with the evasive input of every robot that a moving obstacle it
        perceives would come too close to (:mod:`formula_mpc.evasion`), shape ``(B, 2)``."""
        count = len(states)
        seen = []
        for i in range(count):
            circles = np.asarray(obstacles[i], dtype=float).reshape(-1, 3)
            v = velocities[i]
            v = np.zeros((len(circles), 2)) if v is None else np.asarray(v, float).reshape(-1, 2)
            w = None if walls is None else walls[i]
            seen.append(surroundings(circles, v, others[i], others_radius[i], w))
        references, _ = evasive_references(
            states,
            u_refs,
            seen,
            self.dynamics.params,
            0.0 if self.safety_distance is None else self.safety_distance,
            self.config.margin,
            self.config.obstacle_lookahead,
            self.config.evasion_horizon,
            self.config.evasion_headings,
        )
        return references

    def _inflated(
        self, obstacles: Sequence[Array], velocities: Sequence[Array | None]
    ) -> tuple[list[Array], list[Array]]:
        """Each moving obstacle's circle grown by ``obstacle_lookahead`` times its speed
        (module docstring), and the growth per obstacle, per robot."""
        grown, reserve = [], []
        for circles, velocity in zip(obstacles, velocities, strict=True):
            circles = np.asarray(circles, dtype=float).reshape(-1, 3)
            extra = np.zeros(len(circles))
            if velocity is not None and len(circles):
                v = np.asarray(velocity, dtype=float).reshape(-1, 2)
                if len(v) == len(circles):
                    extra = self.config.obstacle_lookahead * np.hypot(v[:, 0], v[:, 1])
                    circles = circles.copy()
                    circles[:, 2] += extra
            grown.append(circles)
            reserve.append(extra)
        return grown, reserve

    def _moving_obstacles(self, pairs: _Pairs, velocities: Sequence[Array | None]) -> _Pairs:
        """``pairs`` with each obstacle row's velocity, and the acceleration margin
        ``|grad h| a_o`` of a moving one as its worst-case acceleration, along ``grad h``
        (towards the robot; module docstring: ``b += grad h . a`` with ``a = a_o grad h /
        |grad h|``)."""
        n_seen = [len(np.reshape(v, (-1, 2))) if v is not None else None for v in velocities]
        rows = np.flatnonzero(pairs.kind == 0)
        if len(rows) == 0:
            return pairs
        counts = np.bincount(pairs.owner[rows], minlength=len(velocities))
        blocks = []
        for i, v in enumerate(velocities):
            if v is None:
                blocks.append(np.zeros((int(counts[i]), 2)))
                continue
            if n_seen[i] != counts[i]:
                raise ValueError(
                    f"certify: robot {i} has {counts[i]} obstacles and {n_seen[i]} obstacle "
                    "velocities"
                )
            blocks.append(np.asarray(v, dtype=float).reshape(-1, 2))
        speeds = np.concatenate(blocks)
        velocity = pairs.velocity.copy()
        velocity[rows] = speeds
        acceleration = pairs.acceleration
        bound = self.config.obstacle_acceleration
        moving = np.any(speeds != 0.0, axis=1)
        if bound > 0.0 and moving.any():
            acceleration = np.zeros_like(velocity) if acceleration is None else acceleration.copy()
            at = rows[moving]
            grad = pairs.grad[at]
            norm = np.hypot(grad[:, 0], grad[:, 1])
            with np.errstate(invalid="ignore", divide="ignore"):
                acceleration[at] = np.where(norm[:, None] > 0, bound * grad / norm[:, None], 0.0)
        return replace(pairs, velocity=velocity, acceleration=acceleration)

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
