"""Interval arithmetic through the learned barrier's network: bounds of ``h`` and of its
slopes over boxes of ``(q, r)`` (``q = ||p - c||^2``, ``r`` the circle's radius), the
building block of the certificate (:mod:`formula_mpc.barriers.certificate`).

The first affine layer is bounded exactly, every later affine layer in centre-radius form,
and SiLU and its slope by their exact ranges on an interval (their extremes are the
constants below). All functions are elementwise over a batch of ``n`` boxes.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from formula_mpc.barriers.neural import NeuralBarrier, silu, silu_derivatives

Array = NDArray[np.float64]

SILU_ARGMIN = -1.278464542761074
"""Where ``silu`` has its minimum (``1 + a (1 - s(a)) = 0``)."""
SILU_MIN = -0.27846454276107385
"""``silu(SILU_ARGMIN)``."""
SILU_SLOPE_ARGMAX = 2.3993572805154675
"""Where ``silu'`` has its maximum; its minimum is at the negative of it."""
SILU_SLOPE_MAX = 1.0998393201288668
"""``silu'(SILU_SLOPE_ARGMAX)``."""
SILU_SLOPE_MIN = -0.09983932012886691
"""``silu'(-SILU_SLOPE_ARGMAX)``."""


def silu_interval(lower: Array, upper: Array) -> tuple[Array, Array]:
    """The exact range of ``silu`` over each interval ``[lower, upper]`` (elementwise)."""
    at_lower, at_upper = silu(lower), silu(upper)
    low = np.where(
        upper <= SILU_ARGMIN, at_upper, np.where(lower >= SILU_ARGMIN, at_lower, SILU_MIN)
    )
    return low, np.maximum(at_lower, at_upper)


def silu_slope_interval(lower: Array, upper: Array) -> tuple[Array, Array]:
    """The exact range of ``silu'`` over each interval ``[lower, upper]`` (elementwise):
    ``silu'`` falls, rises and falls again, with its extremes at ``-+SILU_SLOPE_ARGMAX``."""
    _, at_lower, _ = silu_derivatives(lower)
    _, at_upper, _ = silu_derivatives(upper)
    low = np.minimum(at_lower, at_upper)
    high = np.maximum(at_lower, at_upper)
    low = np.where(
        (lower <= -SILU_SLOPE_ARGMAX) & (upper >= -SILU_SLOPE_ARGMAX), SILU_SLOPE_MIN, low
    )
    high = np.where(
        (lower <= SILU_SLOPE_ARGMAX) & (upper >= SILU_SLOPE_ARGMAX), SILU_SLOPE_MAX, high
    )
    return low, high


def _product(a: tuple[Array, Array], b: tuple[Array, Array]) -> tuple[Array, Array]:
    """The interval product ``a * b`` (elementwise)."""
    corners = np.stack([a[0] * b[0], a[0] * b[1], a[1] * b[0], a[1] * b[1]])
    return corners.min(axis=0), corners.max(axis=0)


def _affine(interval: tuple[Array, Array], weight: Array) -> tuple[Array, Array]:
    """``interval @ weight`` in centre-radius form (``weight`` of shape ``(k, m)`` or
    ``(k,)``)."""
    mid = 0.5 * (interval[0] + interval[1]) @ weight
    spread = 0.5 * (interval[1] - interval[0]) @ np.abs(weight)
    return mid - spread, mid + spread


def slope_bounds(
    barrier: NeuralBarrier, q: tuple[Array, Array], r: tuple[Array, Array]
) -> tuple[tuple[Array, Array], tuple[Array, Array]]:
    """Bounds of ``dh/dq`` and ``dh/dr`` over boxes of ``(q, r)`` (forward-mode interval
    arithmetic through the network).

    Returns:
        ``((h_q_lo, h_q_hi), (h_r_lo, h_r_hi))``, each array of shape ``(n,)``.
    """
    a1 = _first_layer(barrier, q, r)
    slope1 = silu_slope_interval(*a1)
    a2 = _affine(silu_interval(*a1), barrier.w2.T)
    a2 = (a2[0] + barrier.b2, a2[1] + barrier.b2)
    slope2 = silu_slope_interval(*a2)
    out = []
    for weight in (barrier.w_q, barrier.w_r):
        scaled = slope1[0] * weight, slope1[1] * weight  # d(silu(a1))/dq, bounds unordered
        first = np.minimum(*scaled), np.maximum(*scaled)
        second = _product(slope2, _affine(first, barrier.w2.T))
        out.append(_affine(second, barrier.w3))
    return out[0], out[1]


def _first_layer(
    barrier: NeuralBarrier, q: tuple[Array, Array], r: tuple[Array, Array]
) -> tuple[Array, Array]:
    """The exact range of the first layer's pre-activation ``w_q q + w_r r + b1`` over
    boxes, each ``(n, 64)``."""
    q_mid, q_rad = 0.5 * (q[0] + q[1]), 0.5 * (q[1] - q[0])
    r_mid, r_rad = 0.5 * (r[0] + r[1]), 0.5 * (r[1] - r[0])
    centre = np.multiply.outer(q_mid, barrier.w_q) + np.multiply.outer(r_mid, barrier.w_r)
    centre += barrier.b1
    radius = np.multiply.outer(q_rad, np.abs(barrier.w_q))
    radius += np.multiply.outer(r_rad, np.abs(barrier.w_r))
    return centre - radius, centre + radius


def interval_bounds(
    barrier: NeuralBarrier, q: tuple[Array, Array], r: tuple[Array, Array]
) -> tuple[Array, Array]:
    """Lower and upper bounds of ``h`` over boxes of ``(q, r)``.

    Args:
        barrier: The network.
        q: ``(q_lo, q_hi)`` per box, each shape ``(n,)`` [m^2].
        r: ``(r_lo, r_hi)`` per box, each shape ``(n,)`` [m].

    Returns:
        ``(h_lo, h_hi)``, each shape ``(n,)`` [m^2].
    """
    a2 = _affine(silu_interval(*_first_layer(barrier, q, r)), barrier.w2.T)
    a2 = (a2[0] + barrier.b2, a2[1] + barrier.b2)
    low, high = _affine(silu_interval(*a2), barrier.w3)
    return low + barrier.b3, high + barrier.b3


def box_bounds(
    barrier: NeuralBarrier, q: tuple[Array, Array], r: tuple[Array, Array]
) -> tuple[Array, Array]:
    """Bounds of ``h`` over boxes of ``(q, r)``, tightened by monotonicity.

    Where the slope bounds prove ``h`` monotone in ``q`` (and in ``r``), its extremes over
    the box lie on the box's edges (corners): the bounds there replace the interval bounds
    of the whole box, which are then exact at the corners. Away from the zero level set
    the plain interval bounds settle the box anyway.

    Returns:
        ``(h_lo, h_hi)``, each shape ``(n,)`` [m^2].
    """
    low, high = interval_bounds(barrier, q, r)
    (hq_lo, hq_hi), (hr_lo, hr_hi) = slope_bounds(barrier, q, r)
    up_q, down_q = hq_lo > 0.0, hq_hi < 0.0
    up_r, down_r = hr_lo > 0.0, hr_hi < 0.0
    in_q = up_q | down_q
    if not in_q.any():
        return low, high
    # Along q the extremes sit at q_lo / q_hi: bound h on those two edges (r free).
    q_min = np.where(up_q, q[0], q[1])
    q_max = np.where(up_q, q[1], q[0])
    r_both = up_r | down_r
    r_min = np.where(up_r, r[0], r[1])
    r_max = np.where(up_r, r[1], r[0])
    edge_low, _ = interval_bounds(
        barrier, (q_min, q_min), (np.where(r_both, r_min, r[0]), np.where(r_both, r_min, r[1]))
    )
    _, edge_high = interval_bounds(
        barrier, (q_max, q_max), (np.where(r_both, r_max, r[0]), np.where(r_both, r_max, r[1]))
    )
    return np.where(in_q, np.maximum(low, edge_low), low), np.where(
        in_q, np.minimum(high, edge_high), high
    )


__all__ = [
    "SILU_ARGMIN",
    "SILU_MIN",
    "SILU_SLOPE_ARGMAX",
    "SILU_SLOPE_MAX",
    "SILU_SLOPE_MIN",
    "box_bounds",
    "interval_bounds",
    "silu_interval",
    "silu_slope_interval",
    "slope_bounds",
]
