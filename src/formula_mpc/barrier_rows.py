"""Second-order barrier rows of the safety filter, sound for the unicycle (SPEC part 5).

A barrier on position has relative degree two for ``u = [a, omega]``: ``L_g h = 0``, so
the paper's first-order condition cannot constrain the input (SPEC: "Relative degree").
For every perceived circle the filter (:mod:`formula_mpc.safety_filter`) enforces the
exponential CBF condition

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
A neighbouring robot moves too: the row uses the relative position and velocity, and each
of the two robots takes half of the condition (``share = 1/2``), so that together they
satisfy it whenever both can (reciprocal barrier certificates).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]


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


__all__ = ["cbf_rows", "pair_rows", "wall_gaps", "wall_planes"]
