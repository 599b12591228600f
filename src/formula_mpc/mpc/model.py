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
sensitivities ``d x_k / d u_j`` a few products with constant matrices, with no loop over
the horizon. Headings are not wrapped here (the horizon problem wants them continuous).
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]

_accumulate = np.add.accumulate
"""Cumulative sum without ``np.cumsum``'s Python wrapper (a few microseconds a call)."""


class _Operators(NamedTuple):
    """Constant linear maps of one horizon (memoised by :func:`_operators`, read-only).

    With ``N = 2 H + 1`` points on the half-step grid ``t_r = r dt / 2``:

    Attributes:
        to_grid: ``T``, shape ``(N, H)``: speed and heading on the grid are
            ``(v_0, theta_0) + T @ u`` (``T[r, j]`` is the time input ``j`` has acted by
            ``t_r``: ``dt`` for ``j < r // 2``, ``dt / 2`` for ``j = (r - 1) / 2``).
        simpson: ``C`` stacked over ``D``, shape ``(2 H + 1, N)``. ``C`` (first ``H + 1``
            rows) sums Simpson's rule ``dt/6 (y_{2m} + 4 y_{2m+1} + y_{2m+2})`` over the
            steps ``m < k``, so ``C @ z`` is ``p_k - p_0``; ``D`` (last ``H`` rows) is
            ``dt^2/6 (2 y_{2j+1} + y_{2j+2})``, the direct effect of ``u_j`` on ``dp_j``.
        sens_template: The sensitivity tensor with its heading and speed rows
            ``d theta_k / d omega_j = d v_k / d a_j = dt [j < k]``, shape
            ``(H + 1, 4, H, 2)``.
        lower: ``[j < k]``, shape ``(H + 1, H)``, complex (a multiplication by it is then
            a plain complex product, with no cast of a real operand per call).
        chain_factor: ``(dt, i dt)``, the chain terms' factors for ``(a, omega)``.
        direct_factor: ``(1, i)``, the direct terms' factors for ``(a, omega)``.
    """

    to_grid: Array
    simpson: Array
    sens_template: Array
    lower: Array
    chain_factor: Array
    direct_factor: Array


@functools.lru_cache(maxsize=16)
def _operators(n: int, dt: float) -> _Operators:
    """The :class:`_Operators` of a horizon of ``n`` steps of ``dt``."""
    points = 2 * n + 1
    rows = np.arange(points)[:, None]
    to_grid = np.clip(rows * (0.5 * dt) - np.arange(n) * dt, 0.0, dt)
    simpson = np.zeros((2 * n + 1, points))
    for k in range(1, n + 1):
        simpson[k] = simpson[k - 1]
        simpson[k, 2 * k - 2 : 2 * k + 1] += (dt / 6.0) * np.array([1.0, 4.0, 1.0])
    for j in range(n):
        simpson[n + 1 + j, 2 * j + 1 : 2 * j + 3] = (dt * dt / 6.0) * np.array([2.0, 1.0])
    lower = np.tri(n + 1, n, -1)
    template = np.zeros((n + 1, 4, n, 2))
    template[:, 2, :, 1] = dt * lower
    template[:, 3, :, 0] = dt * lower
    ops = _Operators(
        to_grid=to_grid,
        simpson=simpson,
        sens_template=template,
        lower=lower.astype(complex),
        chain_factor=np.array([dt, 1j * dt]),
        direct_factor=np.array([1.0, 1j]),
    )
    for array in ops:
        array.flags.writeable = False
    return ops


def _grid(x0: Array, inputs: Array, ops: _Operators) -> tuple[Array, Array]:
    """Speed and heading on the half-step grid, and ``exp(i theta)``, ``v exp(i theta)``.

    Speed and heading are piecewise linear in time, so on the grid ``t = 0, dt/2, dt, ..``
    they are linear in the inputs (``ops.to_grid``).

    Returns:
        ``(fine, grid)``: ``fine[2k] = (v_k, theta_k)`` and ``fine[2k + 1] = (v_{k+1/2},
        theta_{k+1/2})``, shape ``(2 H + 1, 2)``; ``grid`` of shape ``(2 H + 1, 4)`` holds
        ``(cos theta, sin theta, v cos theta, v sin theta)`` on that grid: viewed as
        complex, ``exp(i theta)`` and ``v exp(i theta)`` (the planar velocity).
    """
    fine = ops.to_grid @ inputs
    fine += x0[..., None, 3:1:-1]
    grid = np.empty((*fine.shape[:-1], 4))
    np.cos(fine[..., 1], out=grid[..., 0])
    np.sin(fine[..., 1], out=grid[..., 1])
    np.multiply(fine[..., :1], grid[..., :2], out=grid[..., 2:])
    return fine, grid


def _states(x0: Array, fine: Array, displacement: Array) -> Array:
    """Stack positions ``p_0 + displacement`` (shape ``(..., H + 1, 2)``), headings and
    speeds."""
    states = np.empty((*displacement.shape[:-1], 4))
    np.add(displacement, x0[..., None, :2], out=states[..., :2])
    states[..., 2:] = fine[..., ::2, ::-1]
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
    return rollout_sums(x0, inputs, dt)[0]


def rollout_sums(x0: Array, inputs: Array, dt: float) -> tuple[Array, Array]:
    """:func:`rollout`, and the Simpson sums that :func:`sensitivities` completes.

    ``x0`` ``(..., 4)`` and ``inputs`` ``(..., H, 2)`` may carry leading batch dimensions
    (robots), computed element by element with the arithmetic of one robot.

    Returns:
        ``(states, sums)``: states of shape ``(..., H + 1, 4)``; ``sums = simpson @ grid``
        of shape ``(..., 2 H + 1, 4)`` (see :func:`rollout_with_sensitivities`).
    """
    n = inputs.shape[-2]
    ops = _operators(n, dt)
    fine, grid = _grid(x0, inputs, ops)
    # One product for the rollout and the sensitivities.
    sums = ops.simpson @ grid
    return _states(x0, fine, sums[..., : n + 1, 2:]), sums


def sensitivities(sums: Array, n: int, dt: float) -> Array:
    """The condensed Jacobian ``S`` from the Simpson sums of :func:`rollout_sums`.

    Args:
        sums: ``simpson @ grid``, shape ``(..., 2 H + 1, 4)``.
        n: Horizon ``H``.
        dt: Step length [s].

    Returns:
        ``S``, shape ``(..., H + 1, 4, 2 H)`` (see :func:`rollout_with_sensitivities`).
    """
    lead = sums.shape[:-2]
    sens = np.empty((*lead, n + 1, 4, n, 2))
    sens[...] = _operators(n, dt).sens_template
    position_sensitivities(sums, n, dt, sens[..., :2, :, :])
    return sens.reshape(*lead, n + 1, 4, 2 * n)


def position_sensitivities(sums: Array, n: int, dt: float, out: Array) -> None:
    """Write the position rows of ``S`` (the others are constant: ``sens_template``).

    Args:
        sums: ``simpson @ grid``, shape ``(..., 2 H + 1, 4)`` (leading batch dimensions
            are computed element by element).
        n: Horizon ``H``.
        dt: Step length [s].
        out: Receives ``d p_k / d u_{j,c}``: ``out[..., k, 0, j, c]`` for ``px`` and
            ``out[..., k, 1, j, c]`` for ``py``, shape ``(..., H + 1, 2, H, 2)`` (e.g. the
            first two state rows of a sensitivity tensor ``(..., H + 1, 4, H, 2)``).
    """
    ops = _operators(n, dt)
    # The position as a complex number: sums[:H+1] = (sum_{m<k} d dp_m / d v_m, p_k - p_0);
    # sums[H+1:] = the direct terms.
    csum = sums.view(complex)
    # chain[i, c] = dt sum_{m < i} (d dp_m / d v_m for c = a; i dp_m for c = omega)
    chain = csum[..., : n + 1, :] * ops.chain_factor
    # d p_k / d u_{j,c} = (chain[k, c] - chain[j + 1, c] + direct[j, c]) [j < k]
    direct = chain[..., 1:, :] - csum[..., n + 1 :, :] * ops.direct_factor
    for c in (0, 1):  # one input component at a time: the inner loops run along j
        grad = chain[..., :, None, c] - direct[..., None, :, c]
        grad *= ops.lower
        out[..., 0, :, c] = grad.real
        out[..., 1, :, c] = grad.imag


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
    and ``z = v e``. The sums over steps are the rows of one constant matrix (Simpson's
    rule accumulated, ``_Operators.simpson``) applied to ``(e, z)`` on the grid.

    Args:
        x0: Initial state, shape ``(4,)``.
        inputs: Inputs, shape ``(H, 2)`` [m/s^2, rad/s].
        dt: Step length [s].

    Returns:
        ``(states, S)``: states of shape ``(H + 1, 4)`` as :func:`rollout`, and ``S`` of
        shape ``(H + 1, 4, 2 H)`` whose column ``2 j + i`` is the derivative with respect to
        component ``i`` of ``u_j`` (the order of ``inputs.reshape(-1)``).
    """
    states, sums = rollout_sums(x0, inputs, dt)
    return states, sensitivities(sums, len(inputs), dt)


def project_inputs(
    x0: Array,
    inputs: Array,
    u_lower: Array,
    u_upper: Array,
    v_lower: Array,
    v_upper: Array,
    dt: float,
) -> Array:
    """Clip input sequences into the input box and the speed band along the horizon.

    The same rule as the simulator's saturation (``Unicycle.input_bounds``), applied step by
    step: ``a_k`` is clipped so that ``v_{k+1} = v_k + a_k dt`` lies in
    ``[v_lower[k], v_upper[k]]``. The result is feasible for the horizon problem's input and
    speed constraints whenever those bands are reachable (see ``speed_band``).

    Args:
        x0: Initial states, shape ``(..., 4)``.
        inputs: Inputs to project, shape ``(..., H, 2)``.
        u_lower: Lower input bounds, shape ``(2,)`` [m/s^2, rad/s].
        u_upper: Upper input bounds, shape ``(2,)`` [m/s^2, rad/s].
        v_lower: Lower speed bounds of ``v_1 .. v_H``, shape ``(..., H)`` [m/s].
        v_upper: Upper speed bounds of ``v_1 .. v_H``, shape ``(..., H)`` [m/s].
        dt: Step length [s].

    Returns:
        Projected inputs, shape ``(..., H, 2)``.
    """
    out = np.minimum(np.maximum(inputs, u_lower), u_upper)
    speeds = x0[..., None, 3] + dt * _accumulate(out[..., 0], axis=-1)
    outside = ~((speeds >= v_lower) & (speeds <= v_upper)).all(axis=-1)
    if not outside.any():
        return out
    a_lo, a_hi = float(u_lower[0]), float(u_upper[0])
    n = inputs.shape[-2]
    flat = out.reshape(-1, n, 2)
    starts = np.broadcast_to(x0[..., 3], outside.shape).reshape(-1)
    lowers = np.broadcast_to(v_lower, (*outside.shape, n)).reshape(-1, n)
    uppers = np.broadcast_to(v_upper, (*outside.shape, n)).reshape(-1, n)
    for r in np.flatnonzero(outside.reshape(-1)).tolist():
        v = float(starts[r])
        lo, hi = lowers[r].tolist(), uppers[r].tolist()
        accel = flat[r, :, 0].tolist()
        for k, a in enumerate(accel):
            a = min(max(a, (lo[k] - v) / dt, a_lo), a_hi)
            a = max(min(a, (hi[k] - v) / dt), a_lo)
            accel[k] = a
            v += a * dt
        flat[r, :, 0] = accel
    return flat.reshape(out.shape)


def speed_band(
    v0: float | Array, n: int, v_min: float, v_max: float, a_min: float, a_max: float, dt: float
) -> tuple[Array, Array]:
    """Speed bounds of ``v_1 .. v_H``, relaxed only where they are unreachable from ``v0``.

    From inside ``[v_min, v_max]`` the band is the robot's. A speed outside it (a hand-made
    state) is driven back at full authority, ``v_k`` bounded by ``v0 + a_min k dt`` or
    ``v0 + a_max k dt``, so the horizon problem stays feasible.

    ``v0`` may be an array ``(..., 1)`` of speeds (a batch of robots).

    Returns:
        ``(v_lower, v_upper)``, each of shape ``(H,)`` (``(..., H)`` for a batch) [m/s].
    """
    k = _step_times(n, dt)
    v_lower = np.minimum(v_min, v0 + a_max * k)
    v_upper = np.maximum(v_max, v0 + a_min * k)
    return v_lower, v_upper


@functools.lru_cache(maxsize=16)
def _step_times(n: int, dt: float) -> Array:
    """``(1 .. n) dt``, shape ``(n,)`` (memoised, read-only) [s]."""
    times = np.arange(1, n + 1) * dt
    times.flags.writeable = False
    return times
