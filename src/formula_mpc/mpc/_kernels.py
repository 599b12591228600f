"""Compiled kernels of the MPC-CLF solve (``compiled.py``), used where numba is installed.

The SQP of :func:`~formula_mpc.mpc.sqp.solve_sqp` and of the team solve
(:func:`~formula_mpc.mpc.team.solve_sqp_team`) spends most of its numpy time in per-call
overhead on small arrays, not in arithmetic. These kernels do the same
arithmetic (the RK4 rollout and its sensitivities, the costs, the QP assembly, the line
search) robot by robot in loops compiled by numba, on the batch's arrays in place,
addressed by an index of rows. They follow the closed forms of ``model.py`` and the
layout of ``team._Team.qps``, but sum in another order, so that their plans equal the
numpy path's up to round-off, not bit for bit (``tests/test_mpc_kernels.py`` bounds the
difference).

Importing this module imports numba: ``sqp.resolve_kernels`` does so (through
``compiled.py``) for a configuration that asks for ``"auto"`` or ``"numba"``.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numba
import numpy as np
from numpy.typing import NDArray

from formula_mpc.mpc.qp import _ACTIVE, _DUAL_START, _LOWER
from formula_mpc.mpc.solution import SolveStatus

Array = NDArray[np.float64]

_jit = numba.njit(cache=True)

NO_CURVATURE, ROW_CURVATURE, LAGRANGIAN_CURVATURE = 0, 1, 2
"""The kernels' codes of ``SQPOptions.clf_curvature`` ``"none"``, ``"rows"`` and
``"lagrangian"``."""


class TeamData(NamedTuple):
    """What a batch's problems hold, for the kernels (``B`` robots, horizon ``H``).

    Attributes:
        x0: Initial states, shape ``(B, 4)``.
        x_ref: CLF reference states ``x_hat_0 .. x_hat_H``, shape ``(B, H + 1, 4)``.
        v_bounds: Speed bounds of ``v_1 .. v_H`` (lower, upper), shape ``(B, 2, H)`` [m/s].
        u_box: Input bounds along the flattened horizon (lower, upper), shape ``(2, 2 H)``.
        error_weights: Diagonal of ``V``'s weight, shape ``(4,)``.
        input_weights: Diagonal of the effort weight, shape ``(2,)``.
        effort_diagonal: The effort's Hessian diagonal ``2 R dt``, shape ``(2 H,)``.
        layout_lower: The QP's lower bounds with the soft rows' ``-inf`` (the layout's),
            shape ``(4 H,)``.
        dt: Step [s].
        decay: CLF decay factor ``1 - beta dt``.
        clf_scale: Factor on the CLF rows in the QP.
        slack_weight: Linear CLF slack price.
        slack_quadratic_weight: Quadratic CLF slack price.
    """

    x0: Array
    x_ref: Array
    v_bounds: Array
    u_box: Array
    error_weights: Array
    input_weights: Array
    effort_diagonal: Array
    layout_lower: Array
    dt: float
    decay: float
    clf_scale: float
    slack_weight: float
    slack_quadratic_weight: float


@_jit
def _rollout(x0, u, dt, states):  # type: ignore[no-untyped-def]
    """One robot's RK4 rollout (``model.rollout``): ``x0 (4,)``, ``u (H, 2)``, into
    ``states (H + 1, 4)``; Simpson's rule on the position, as ``model.py`` derives."""
    px, py, th, v = x0[0], x0[1], x0[2], x0[3]
    states[0, 0], states[0, 1], states[0, 2], states[0, 3] = px, py, th, v
    sixth = dt / 6.0
    for k in range(u.shape[0]):
        a, w = u[k, 0], u[k, 1]
        th_h, v_h = th + 0.5 * dt * w, v + 0.5 * dt * a
        th_e, v_e = th + dt * w, v + dt * a
        px += sixth * (v * math.cos(th) + 4.0 * v_h * math.cos(th_h) + v_e * math.cos(th_e))
        py += sixth * (v * math.sin(th) + 4.0 * v_h * math.sin(th_h) + v_e * math.sin(th_e))
        th, v = th_e, v_e
        states[k + 1, 0], states[k + 1, 1], states[k + 1, 2], states[k + 1, 3] = px, py, th, v


@_jit
def _sensitivities(x0, u, dt, sens):  # type: ignore[no-untyped-def]
    """One robot's condensed Jacobian ``d x_k / d u`` into ``sens (H + 1, 4, 2 H)`` (column
    ``2 j + c`` for component ``c`` of ``u_j``), by the closed form of
    ``model.rollout_with_sensitivities``: for ``j < k``, with ``e = exp(i theta)`` and
    ``z = v e`` on the half-step grid,

        d p_k / d a_j     = dt (G_v[k] - G_v[j+1]) + dt^2/6 (2 e_{j+1/2} + e_{j+1})
        d p_k / d omega_j = i dt (G_p[k] - G_p[j+1]) + i dt^2/6 (2 z_{j+1/2} + z_{j+1})

    where ``G_v[k]`` sums ``dt/6 (e_m + 4 e_{m+1/2} + e_{m+1})`` and ``G_p[k]`` the position
    increments over ``m < k``."""
    n = u.shape[0]
    sixth, sixth2 = dt / 6.0, dt * dt / 6.0
    gv = np.zeros((n + 1, 2))
    gp = np.zeros((n + 1, 2))
    da = np.empty((n, 2))
    dw = np.empty((n, 2))
    th, v = x0[2], x0[3]
    for m in range(n):
        a, w = u[m, 0], u[m, 1]
        th_h, v_h = th + 0.5 * dt * w, v + 0.5 * dt * a
        th_e, v_e = th + dt * w, v + dt * a
        c0, s0 = math.cos(th), math.sin(th)
        ch, sh = math.cos(th_h), math.sin(th_h)
        ce, se = math.cos(th_e), math.sin(th_e)
        gv[m + 1, 0] = gv[m, 0] + sixth * (c0 + 4.0 * ch + ce)
        gv[m + 1, 1] = gv[m, 1] + sixth * (s0 + 4.0 * sh + se)
        gp[m + 1, 0] = gp[m, 0] + sixth * (v * c0 + 4.0 * v_h * ch + v_e * ce)
        gp[m + 1, 1] = gp[m, 1] + sixth * (v * s0 + 4.0 * v_h * sh + v_e * se)
        da[m, 0] = sixth2 * (2.0 * ch + ce)
        da[m, 1] = sixth2 * (2.0 * sh + se)
        dw[m, 0] = -sixth2 * (2.0 * v_h * sh + v_e * se)  # i (x + i y) = -y + i x
        dw[m, 1] = sixth2 * (2.0 * v_h * ch + v_e * ce)
        th, v = th_e, v_e
    for k in range(n + 1):
        for j in range(n):
            a_col, w_col = 2 * j, 2 * j + 1
            if j < k:
                sens[k, 0, a_col] = dt * (gv[k, 0] - gv[j + 1, 0]) + da[j, 0]
                sens[k, 1, a_col] = dt * (gv[k, 1] - gv[j + 1, 1]) + da[j, 1]
                sens[k, 0, w_col] = -dt * (gp[k, 1] - gp[j + 1, 1]) + dw[j, 0]
                sens[k, 1, w_col] = dt * (gp[k, 0] - gp[j + 1, 0]) + dw[j, 1]
                sens[k, 2, a_col], sens[k, 2, w_col] = 0.0, dt
                sens[k, 3, a_col], sens[k, 3, w_col] = dt, 0.0
            else:
                for s in range(4):
                    sens[k, s, a_col] = 0.0
                    sens[k, s, w_col] = 0.0


@_jit
def _cost(data, r, u, states, slack):  # type: ignore[no-untyped-def]
    """Robot ``r``'s ``problem.cost_parts`` at inputs ``u (H, 2)`` with ``states``:
    returns ``(effort, slack cost)``; its CLF slacks into ``slack (H,)``."""
    w, x_ref, decay = data.error_weights, data.x_ref[r], data.decay
    previous = 0.0
    for s in range(4):
        e = states[0, s] - x_ref[0, s]
        previous += w[s] * e * e
    total, squares = 0.0, 0.0
    for k in range(u.shape[0]):
        lyap = 0.0
        for s in range(4):
            e = states[k + 1, s] - x_ref[k + 1, s]
            lyap += w[s] * e * e
        d = max(lyap - decay * previous, 0.0)
        slack[k] = d
        total += d
        squares += d * d
        previous = lyap
    sum_a, sum_w = 0.0, 0.0
    for k in range(u.shape[0]):
        sum_a += u[k, 0] * u[k, 0]
        sum_w += u[k, 1] * u[k, 1]
    effort = (data.input_weights[0] * sum_a + data.input_weights[1] * sum_w) * data.dt
    return effort, data.slack_weight * total + data.slack_quadratic_weight * squares


class Iterates(NamedTuple):
    """The batch's SQP iterates, updated in place by :func:`start` and :func:`advance`.

    Attributes:
        inputs: Plans, shape ``(B, H, 2)``.
        states: Their states, shape ``(B, H + 1, 4)``.
        sens: Their sensitivities, shape ``(B, H + 1, 4, 2 H)``.
        effort: Effort costs, shape ``(B,)``.
        slack_cost: CLF slack costs, shape ``(B,)``.
        slack: CLF slacks, shape ``(B, H)``.
        cost: Merits ``effort + slack cost``, shape ``(B,)``.
        mult: CLF rows' multipliers, shape ``(B, H)``.
        duals: QP multipliers, shape ``(B, 4 H)``.
        status: ``SolveStatus`` values, shape ``(B,)``.
        iterations: SQP iterations, shape ``(B,)``.
        qp_iterations: daqp iterations, shape ``(B,)``.
        backtracks: Line-search halvings, shape ``(B,)``.
        rejected: Rejected steps in a row, shape ``(B,)``.
        active: Whether the robot iterates on, shape ``(B,)``.
    """

    inputs: Array
    states: Array
    sens: Array
    effort: Array
    slack_cost: Array
    slack: Array
    cost: Array
    mult: Array
    duals: Array
    status: NDArray[np.int64]
    iterations: NDArray[np.int64]
    qp_iterations: NDArray[np.int64]
    backtracks: NDArray[np.int64]
    rejected: NDArray[np.int64]
    active: NDArray[np.bool_]

    @classmethod
    def empty(cls, b: int, n: int, mult: Array, duals: Array) -> Iterates:
        """Iterates of ``b`` robots with horizon ``n``, starting from ``mult`` and
        ``duals`` (the other arrays are filled by :func:`start`)."""
        counts = np.zeros((5, b), dtype=np.int64)
        return cls(
            np.empty((b, n, 2)),
            np.empty((b, n + 1, 4)),
            np.empty((b, n + 1, 4, 2 * n)),
            np.empty(b),
            np.empty(b),
            np.empty((b, n)),
            np.empty(b),
            mult,
            duals,
            *counts,
            np.ones(b, dtype=np.bool_),
        )


class Rules(NamedTuple):
    """``SQPOptions``' iteration rules, for :func:`advance`."""

    line_search: bool
    max_backtracks: int
    step_tolerance: float
    transient_decrease: float
    budget: int
    """``max_iterations``."""
    limit: int
    """``max_iterations + transient_iterations``."""
    cost_floor: float
    """``sqp.COST_FLOOR``."""


_CONVERGED, _ITERATION_LIMIT = int(SolveStatus.CONVERGED), int(SolveStatus.ITERATION_LIMIT)
"""The statuses the kernels set (as plain integers: module constants of the kernels)."""


@_jit
def _evaluate(data, r, u, states, slack):  # type: ignore[no-untyped-def]
    """Rollout of robot ``r`` at ``u`` into ``states``, and its merit; returns
    ``(effort, slack cost, merit)``."""
    _rollout(data.x0[r], u, data.dt, states)
    effort, slack_cost = _cost(data, r, u, states, slack)
    return effort, slack_cost, effort + 0.0 + slack_cost


@_jit
def start(data, guesses, it):  # type: ignore[no-untyped-def]
    """Every robot's first iterate: its warm start ``guesses (B, H, 2)`` projected as
    ``model.project_inputs`` projects (the box, then the speed band where it is left),
    with its states, sensitivities and costs."""
    n = guesses.shape[1]
    lower, upper = data.u_box[0], data.u_box[1]
    for r in range(guesses.shape[0]):
        u, v_lower, v_upper = it.inputs[r], data.v_bounds[r, 0], data.v_bounds[r, 1]
        inside = True
        total = 0.0
        for k in range(n):
            for c in range(2):
                u[k, c] = min(max(guesses[r, k, c], lower[c]), upper[c])
            total += u[k, 0]
            speed = data.x0[r, 3] + data.dt * total
            inside = inside and v_lower[k] <= speed <= v_upper[k]
        if not inside:
            v = data.x0[r, 3]
            for k in range(n):
                a = min(max(u[k, 0], (v_lower[k] - v) / data.dt, lower[0]), upper[0])
                a = max(min(a, (v_upper[k] - v) / data.dt), lower[0])
                u[k, 0] = a
                v += a * data.dt
        effort, slack_cost, cost = _evaluate(data, r, u, it.states[r], it.slack[r])
        it.effort[r], it.slack_cost[r], it.cost[r] = effort, slack_cost, cost
        _sensitivities(data.x0[r], u, data.dt, it.sens[r])
        it.status[r] = _ITERATION_LIMIT


@_jit
def build(data, rows, it, mode, base_sense, buffer, sense, finite):  # type: ignore[no-untyped-def]
    """The QPs of robots ``rows``: robot ``rows[t]``'s ``P``, ``q``, ``A``, lower and
    upper bounds into ``buffer[t]`` (``team._Team.qps``'s layout), its warm-started
    daqp sense flags into ``sense[t]`` (``qp.warm_sense`` of its duals) and whether its
    numbers are all finite into ``finite[t]``. ``mode``: the CLF curvature's code."""
    n = it.inputs.shape[1]
    nu = 2 * n
    at_q, at_a = nu * nu, nu * nu + nu
    at_lower = at_a + 2 * n * nu
    at_upper = at_lower + 2 * nu
    w, decay, scale = data.error_weights, data.decay, data.clf_scale
    mu = np.empty(n)
    err = np.empty(4)
    grad = np.empty((n + 1, nu))
    lyap = np.empty(n + 1)
    for t in range(rows.shape[0]):
        r = rows[t]
        out = buffer[t]
        u = it.inputs[r].reshape(nu)
        st, sn, x_ref = it.states[r], it.sens[r], data.x_ref[r]
        # P: the effort plus sum_k 2 mu_k sum_s w_s S[k+1, s]^T S[k+1, s], lower triangle
        # first (S[k+1] is zero beyond the columns of u_k), then mirrored.
        out[:at_q] = 0.0
        if mode != NO_CURVATURE:
            for k in range(n):
                mu[k] = max(it.mult[r, k], 0.0)
            if mode == LAGRANGIAN_CURVATURE:
                for k in range(n - 1):
                    mu[k] = max(mu[k] - decay * max(it.mult[r, k + 1], 0.0), 0.0)
            for k in range(n):
                if mu[k] <= 0.0:
                    continue
                cols = 2 * (k + 1)
                for s in range(4):
                    c = 2.0 * mu[k] * w[s]
                    if c == 0.0:
                        continue
                    row = sn[k + 1, s]
                    for i in range(cols):
                        ci = c * row[i]
                        for j in range(i + 1):
                            out[i * nu + j] += ci * row[j]
            for i in range(nu):
                for j in range(i):
                    out[j * nu + i] = out[i * nu + j]
        for i in range(nu):
            out[i * nu + i] += data.effort_diagonal[i]
            out[at_q + i] = data.effort_diagonal[i] * u[i]
            out[at_lower + i] = data.u_box[0, i] - u[i]
            out[at_upper + i] = data.u_box[1, i] - u[i]
        # CLF rows: V(e_{k+1}) - decay V(e_k), linearised and scaled.
        for k in range(n + 1):
            value = 0.0
            for s in range(4):
                err[s] = st[k, s] - x_ref[k, s]
                value += w[s] * err[s] * err[s]
            lyap[k] = value
            for i in range(nu):
                g = 0.0
                for s in range(4):
                    g += w[s] * err[s] * sn[k, s, i]
                grad[k, i] = g
        for k in range(n):
            base = at_a + k * nu
            for i in range(nu):
                out[base + i] = (grad[k + 1, i] - decay * grad[k, i]) * (2.0 * scale)
            out[at_lower + nu + k] = data.layout_lower[nu + k]
            out[at_upper + nu + k] = (decay * lyap[k] - lyap[k + 1]) * scale
        # Speed rows: v_{k+1} against its bounds.
        for k in range(n):
            base = at_a + (n + k) * nu
            for i in range(nu):
                out[base + i] = sn[k + 1, 3, i]
            out[at_lower + nu + n + k] = data.v_bounds[r, 0, k] - st[k + 1, 3]
            out[at_upper + nu + n + k] = data.v_bounds[r, 1, k] - st[k + 1, 3]
        total = 0.0
        for i in range(out.shape[0]):
            total += out[i]
        finite[t] = math.isfinite(total)
        for i in range(base_sense.shape[0]):
            flag, dual = base_sense[i], it.duals[r, i]
            if dual > _DUAL_START:
                flag |= _ACTIVE
            elif dual < -_DUAL_START:
                flag |= _ACTIVE | _LOWER
            sense[t, i] = flag


@_jit
def advance(data, rows, steps, lams, usable, iteration, rules, it, next_rows):  # type: ignore[no-untyped-def]
    """One SQP iteration's end for robots ``rows``, whose QP steps ``steps[t]`` and
    multipliers ``lams[t]`` daqp gave (``usable[t]``: a solved QP with a finite step):
    the multipliers kept, the merit line search, the step accepted or rejected and the
    robot's stopping rule, as ``sqp.solve_sqp`` (and ``team._solve_batch``) decide. A
    robot without a usable step stops on its iterate (``solve_sqp``'s break).

    Returns:
        How many robots iterate on; their indices, in order, in ``next_rows[:count]``.
    """
    n = it.inputs.shape[1]
    nu = 2 * n
    lower, upper = data.u_box[0], data.u_box[1]
    trial = np.empty((n, 2))
    flat = trial.reshape(nu)
    trial_states = np.empty((n + 1, 4))
    trial_slack = np.empty(n)
    for t in range(rows.shape[0]):
        r = rows[t]
        if not usable[t]:
            it.active[r] = False
            continue
        lam, step = lams[t], steps[t]
        for k in range(n):
            it.mult[r, k] = max(lam[nu + k], 0.0) * data.clf_scale
        it.duals[r, :] = lam
        # The merit line search from the iterate along the step.
        base = it.inputs[r].reshape(nu)
        merit = it.cost[r]
        threshold = merit + 1e-12 * (1.0 + abs(merit))
        alpha, halvings = 1.0, 0
        while True:
            for i in range(nu):
                flat[i] = min(max(base[i] + alpha * step[i], lower[i]), upper[i])
            effort, slack_cost, value = _evaluate(data, r, trial, trial_states, trial_slack)
            if not rules.line_search or not value > threshold or halvings >= rules.max_backtracks:
                break  # (a NaN merit is not above the threshold: kept, as numpy's rule does)
            alpha *= 0.5
            halvings += 1
        if rules.line_search:
            it.backtracks[r] += halvings
            if value > threshold:
                # No decrease along the step: keep the iterate; the next QP has the new
                # multipliers' curvature. Two rejections in a row end the solve.
                it.rejected[r] += 1
                it.active[r] = it.rejected[r] < 2
                continue
        it.rejected[r] = 0
        decrease = (merit - value) / (abs(value) + rules.cost_floor)
        it.inputs[r] = trial
        it.states[r] = trial_states
        it.slack[r] = trial_slack
        it.effort[r], it.slack_cost[r], it.cost[r] = effort, slack_cost, value
        largest = 0.0
        for i in range(nu):
            largest = max(largest, abs(step[i]))
        if alpha * largest <= rules.step_tolerance:
            it.status[r] = _CONVERGED
            it.active[r] = False
        elif iteration + 1 >= rules.budget and decrease < rules.transient_decrease:
            it.active[r] = False  # the budget is spent and the iterate no longer moves much
        else:
            it.active[r] = True
            if iteration + 1 < rules.limit:
                _sensitivities(data.x0[r], trial, data.dt, it.sens[r])
    count = 0
    for r in range(it.active.shape[0]):
        if it.active[r]:
            next_rows[count] = r
            count += 1
    return count


@_jit
def _largest(worst, value):  # type: ignore[no-untyped-def]
    """``np.maximum(worst, value)``: the larger, or NaN if either is NaN (numba's ``max``,
    like Python's, would skip a NaN second argument)."""
    if math.isnan(worst) or math.isnan(value):
        return math.nan
    return max(worst, value)


@_jit
def finish(data, it, shift, next_inputs, next_mult, next_duals, violations):  # type: ignore[no-untyped-def]
    """The outputs of every robot: its plan's warm start for the next step (inputs,
    CLF multipliers and QP duals shifted one step by the layout's index ``shift``, as
    ``team._ends``) and its largest excursions outside the input box and the speed band
    (``problem.bound_violations``) into ``violations[r]``."""
    b, n = it.inputs.shape[0], it.inputs.shape[1]
    nu = 2 * n
    lower, upper = data.u_box[0], data.u_box[1]
    for r in range(b):
        flat, out = it.inputs[r].reshape(nu), next_inputs[r].reshape(nu)
        worst = -np.inf
        for i in range(nu):
            out[i] = flat[shift[i]]
            worst = _largest(worst, _largest(flat[i] - upper[i], lower[i] - flat[i]))
        violations[r, 0] = 0.0 if worst < 0.0 else worst
        for k in range(n):
            next_mult[r, k] = it.mult[r, shift[2 * k + 1] // 2]
        for i in range(shift.shape[0]):
            next_duals[r, i] = it.duals[r, shift[i]]
        worst = -np.inf
        for k in range(n):
            speed = it.states[r, k + 1, 3]
            above, below = speed - data.v_bounds[r, 1, k], data.v_bounds[r, 0, k] - speed
            worst = _largest(worst, _largest(above, below))
        violations[r, 1] = 0.0 if worst < 0.0 else worst
