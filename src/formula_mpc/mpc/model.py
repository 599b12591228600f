"""The unicycle over a horizon: RK4 rollout and its analytic input sensitivities.

The horizon model is the simulator's own discretisation: one classical RK4 step of paper
eq. (1) per control step ``dt`` with the input held (``formula_mpc.dynamics.rk4_step``).
For this robot RK4 has a closed form. Heading and speed are linear in the inputs::

    theta_{k+1} = theta_k + omega_k dt,        v_{k+1} = v_k + a_k dt,

and the RK4 stages evaluate ``v cos(theta)`` at the start, the middle (twice, the stages
``k2 = k3`` coincide) and the end of the step, so the position update is Simpson's rule::

    px_{k+1} = px_k + dt/6 (v_k c(theta_k) + 4 v_{k+1/2} c(theta_{k+1/2}) + v_{k+1} c(theta_{k+1}))

with ``c = cos`` (``sin`` for ``py``), ``theta_{k+1/2} = theta_k + omega_k dt / 2`` and
``v_{k+1/2} = v_k + a_k dt / 2``. This makes the whole rollout and the condensed
sensitivities ``d x_k / d u_j`` a few vectorised cumulative sums, with no loop over the
horizon. Headings are not wrapped here (the horizon problem wants them continuous).
"""

from __future__ import annotations

import functools

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]

_accumulate = np.add.accumulate
"""Cumulative sum without ``np.cumsum``'s Python wrapper (a few microseconds a call)."""


def _grid(x0: Array, inputs: Array, dt: float) -> tuple[Array, Array]:
    """Speed and heading at the RK4 stage times, and the velocity there as complex numbers.

    Speed and heading are piecewise linear in time, so on the half-step grid
    ``t = 0, dt/2, dt, ..`` they are cumulative sums of ``u dt / 2``.

    Returns:
        ``(fine, Y)``: ``fine[2k] = (v_k, theta_k)`` and ``fine[2k + 1] = (v_{k+1/2},
        theta_{k+1/2})``, shape ``(2 H + 1, 2)``; ``Y[0] = v exp(i theta)`` (the planar
        velocity) and ``Y[1] = exp(i theta)`` on that grid, shape ``(2, 2 H + 1)``.
    """
    fine = np.empty((2 * len(inputs) + 1, 2))
    fine[0] = x0[3], x0[2]
    _accumulate(np.repeat(inputs * (0.5 * dt), 2, axis=0), axis=0, out=fine[1:])
    fine[1:] += fine[0]
    grid = np.empty((2, len(fine)), dtype=complex)
    np.exp(1j * fine[:, 1], out=grid[1])
    np.multiply(fine[:, 0], grid[1], out=grid[0])
    return fine, grid


def _simpson(grid: Array, dt: float) -> Array:
    """``dt/6 (y_k + 4 y_{k+1/2} + y_{k+1})`` per step: RK4's position update, shape ``(2, H)``."""
    return (dt / 6.0) * (grid[:, 0:-1:2] + 4.0 * grid[:, 1::2] + grid[:, 2::2])


def _states(x0: Array, fine: Array, increments: Array) -> Array:
    """Stack positions (cumulated complex increments), headings and speeds, ``(H + 1, 4)``."""
    n = len(increments)
    states = np.empty((n + 1, 4))
    states[0, :2] = x0[:2]
    positions = _accumulate(increments)
    positions += complex(x0[0], x0[1])
    states[1:, :2] = positions.view(float).reshape(n, 2)
    states[:, 2:] = fine[::2, ::-1]
    return states


def rollout(x0: Array, inputs: Array, dt: float) -> Array:
    """Predicted states of one robot under an input sequence (RK4, zero-order hold).

    Args:
        x0: Initial state ``[px, py, theta, v]``, shape ``(4,)``.
        inputs: Inputs ``u_0 .. u_{H-1}``, shape ``(H, 2)`` [m/s^2, rad/s].
        dt: Step length [s].

    Returns:
        States ``x_0 .. x_H``, shape ``(H + 1, 4)``; headings continuous (not wrapped).
    """
    fine, grid = _grid(x0, inputs, dt)
    return _states(x0, fine, _simpson(grid[:1], dt)[0])


def rollout_with_sensitivities(x0: Array, inputs: Array, dt: float) -> tuple[Array, Array]:
    """Rollout and the condensed Jacobian ``S[k] = d x_k / d (u_0, .., u_{H-1})``.

    With the position as a complex number ``p = px + i py`` the step-``m`` increment
    ``dp_m`` depends on ``(theta_m, v_m, a_m, omega_m)`` only, with
    ``d dp_m / d theta_m = i dp_m``, and ``theta_m``, ``v_m`` are linear in the earlier
    inputs, so for ``j < k``::

        d p_k / d a_j     = dt sum_{m=j+1}^{k-1} d dp_m / d v_m  + d dp_j / d a_j
        d p_k / d omega_j = dt sum_{m=j+1}^{k-1} i dp_m           + d dp_j / d omega_j

    with ``d dp_m / d v_m = dt/6 (e_m + 4 e_{m+1/2} + e_{m+1})``,
    ``d dp_m / d a_m = dt^2/6 (2 e_{m+1/2} + e_{m+1})`` and
    ``d dp_m / d omega_m = i dt^2/6 (2 z_{m+1/2} + z_{m+1})``, where ``e = exp(i theta)``
    and ``z = v e``.

    Args:
        x0: Initial state, shape ``(4,)``.
        inputs: Inputs, shape ``(H, 2)`` [m/s^2, rad/s].
        dt: Step length [s].

    Returns:
        ``(states, S)``: states of shape ``(H + 1, 4)`` as :func:`rollout`, and ``S`` of
        shape ``(H + 1, 4, 2 H)`` whose column ``2 j + i`` is the derivative with respect to
        component ``i`` of ``u_j`` (the order of ``inputs.reshape(-1)``).
    """
    n = len(inputs)
    fine, grid = _grid(x0, inputs, dt)
    simpson = _simpson(grid, dt)  # [dp_m, d dp_m / d v_m]
    states = _states(x0, fine, simpson[0])
    template, lower, to_a_omega = _structure(n, dt)
    # chain[c, i] = dt sum_{m < i} (d dp_m / d v_m for c = a; i dp_m for c = omega)
    chain = np.zeros((2, n + 1), dtype=complex)
    _accumulate(simpson[::-1] * to_a_omega[:, :1], axis=1, out=chain[:, 1:])
    # direct[c, j] = d dp_j / d u_{j,c}: [dt^2/6 (2 e + e), i dt^2/6 (2 z + z)]
    direct = (2.0 * grid[::-1, 1::2] + grid[::-1, 2::2]) * to_a_omega[:, 1:]
    # grad[c, k, j] = d p_k / d u_{j,c} = (chain[c, k] - chain[c, j + 1] + direct[c, j]) [j < k]
    grad = (chain[:, :, None] - (chain[:, 1:] - direct)[:, None, :]) * lower
    sens = template.copy()
    sens[:, :2] = grad.view(float).reshape(2, n + 1, n, 2).transpose(1, 3, 2, 0)
    return states, sens.reshape(n + 1, 4, 2 * n)


@functools.lru_cache(maxsize=16)
def _structure(n: int, dt: float) -> tuple[Array, Array, Array]:
    """Constant parts of the sensitivities (memoised, read-only).

    Returns:
        ``(template, lower, factors)``: the sensitivity tensor with its heading and speed
        rows ``d theta_k / d omega_j = d v_k / d a_j = dt [j < k]`` filled in, shape
        ``(H + 1, 4, H, 2)``; the mask ``lower[k, j] = [j < k]``, shape ``(H + 1, H)``; and
        the complex factors ``[[dt, dt^2/6], [i dt, i dt^2/6]]`` of the chain and direct
        terms for ``(a, omega)``, shape ``(2, 2)``.
    """
    lower = np.tri(n + 1, n, -1)
    template = np.zeros((n + 1, 4, n, 2))
    template[:, 2, :, 1] = dt * lower
    template[:, 3, :, 0] = dt * lower
    factors = np.array([[dt, dt * dt / 6.0], [1j * dt, 1j * dt * dt / 6.0]])
    for array in (template, lower, factors):
        array.flags.writeable = False
    return template, lower, factors


def project_inputs(
    x0: Array,
    inputs: Array,
    u_lower: Array,
    u_upper: Array,
    v_lower: Array,
    v_upper: Array,
    dt: float,
) -> Array:
    """Clip an input sequence into the input box and the speed band along the horizon.

    The same rule as the simulator's saturation (``Unicycle.input_bounds``), applied step by
    step: ``a_k`` is clipped so that ``v_{k+1} = v_k + a_k dt`` lies in
    ``[v_lower[k], v_upper[k]]``. The result is feasible for the horizon problem's input and
    speed constraints whenever those bands are reachable (see ``speed_band``).

    Args:
        x0: Initial state, shape ``(4,)``.
        inputs: Inputs to project, shape ``(H, 2)``.
        u_lower: Lower input bounds, shape ``(2,)`` [m/s^2, rad/s].
        u_upper: Upper input bounds, shape ``(2,)`` [m/s^2, rad/s].
        v_lower: Lower speed bound of ``v_1 .. v_H``, shape ``(H,)`` [m/s].
        v_upper: Upper speed bound of ``v_1 .. v_H``, shape ``(H,)`` [m/s].
        dt: Step length [s].

    Returns:
        Projected inputs, shape ``(H, 2)``.
    """
    out = np.minimum(np.maximum(inputs, u_lower), u_upper)
    speeds = x0[3] + dt * _accumulate(out[:, 0])
    if (speeds >= v_lower).all() and (speeds <= v_upper).all():
        return out
    a_lo, a_hi = float(u_lower[0]), float(u_upper[0])
    accel = out[:, 0].tolist()
    lo, hi = v_lower.tolist(), v_upper.tolist()
    v = float(x0[3])
    for k, a in enumerate(accel):
        a = min(max(a, (lo[k] - v) / dt, a_lo), a_hi)
        a = max(min(a, (hi[k] - v) / dt), a_lo)
        accel[k] = a
        v += a * dt
    out[:, 0] = accel
    return out


def speed_band(
    v0: float, n: int, v_min: float, v_max: float, a_min: float, a_max: float, dt: float
) -> tuple[Array, Array]:
    """Speed bounds of ``v_1 .. v_H``, relaxed only where they are unreachable from ``v0``.

    From inside ``[v_min, v_max]`` the band is the robot's. A speed outside it (a hand-made
    state) is driven back at full authority, ``v_k`` bounded by ``v0 + a_min k dt`` or
    ``v0 + a_max k dt``, so the horizon problem stays feasible.

    Returns:
        ``(v_lower, v_upper)``, each of shape ``(H,)`` [m/s].
    """
    k = np.arange(1, n + 1) * dt
    v_lower = np.minimum(v_min, v0 + a_max * k)
    v_upper = np.maximum(v_max, v0 + a_min * k)
    return v_lower, v_upper
