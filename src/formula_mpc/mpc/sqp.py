"""Fast solver: condensed SQP / real-time iteration with a dense QP solved by daqp.

Each iteration linearises the horizon problem around the current inputs (analytic RK4
sensitivities, ``model.py``), stacks the terms of ``terms.py`` into one dense QP in the
input step ``du``::

    min  1/2 du^T P du + q^T du + sum (w1 s + w2 s^2) over the soft rows' slacks s
    s.t. u_lower - u <= du <= u_upper - u                          (simple bounds)
         J_clf du - delta <= b_clf,  J_cbf du - sigma <= b_cbf     (soft rows, s >= 0)
         v_lower - v <= S^v du <= v_upper - v                      (speed rows)

and solves it with daqp, whose soft constraints carry exactly this slack penalty (so the
slacks are no QP variables: 40 variables instead of 60 at H = 20, which halves the QP
time), its active set warm-started from the previous step's shifted multipliers. ``P``
holds the effort, the Gauss-Newton tracking model and the CLF rows' curvature weighted by
the previous multipliers (``terms.clf_curvature``; SPEC "Solver notes": without it the
full-step iteration is unusable). A backtracking line search on the exact-penalty merit
(the cost of :func:`~formula_mpc.mpc.problem.evaluate`) keeps every accepted step a
decrease. ``max_iterations = 1`` is the real-time iteration from the shifted previous
plan, with up to ``transient_iterations`` more while a step still cuts the cost by
``transient_decrease`` or more; larger ``max_iterations`` converge the SQP.

Inputs are checked for NaN and inf before the QP is built or called (some QP solvers
silently ignore NaN rows); a failed or skipped solve returns the fallback plan of
``solution.py``, never NaN.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from time import perf_counter

import daqp
import numpy as np
from numpy.typing import NDArray

from formula_mpc.config import MPCCBFConfig, MPCConfig
from formula_mpc.mpc import terms
from formula_mpc.mpc.model import project_inputs, rollout
from formula_mpc.mpc.problem import HorizonProblem, all_finite, cost_parts, evaluate
from formula_mpc.mpc.solution import (
    MPCSolution,
    SolveStatus,
    WarmStart,
    fallback_solution,
    shift,
)

Array = NDArray[np.float64]

_INF = 1.0e30
"""daqp's infinite bound."""

COST_FLOOR = 1.0e-4
"""Absolute floor of relative cost changes: the cost of a 0.01 m/s^2 input held over a
1-s horizon. Below it, differences between plans are immaterial."""


@dataclass(frozen=True)
class SQPOptions:
    """Iteration settings of the fast solver (built from an ``MPCConfig`` or ``MPCCBFConfig``).

    Attributes:
        max_iterations: Iterations of a warm-started solve (1 = real-time iteration).
        transient_iterations: Extra iterations of a warm-started solve while the last
            accepted step still decreased the cost by at least ``transient_decrease``.
        transient_decrease: That relative decrease, ``(J_old - J_new) / (|J_new| +
            COST_FLOOR)``.
        cold_start_iterations: Iterations of a solve without a warm start.
        line_search: Backtrack on the merit function.
        max_backtracks: Step halvings before a step is rejected.
        clf_curvature: CLF curvature in the Hessian: ``"lagrangian"``, ``"rows"`` or
            ``"none"`` (plain Gauss-Newton); see :func:`terms.clf_curvature`.
        step_tolerance: Convergence threshold on the largest input step [m/s^2, rad/s].
        qp_tolerance: daqp primal feasibility tolerance.
    """

    max_iterations: int
    transient_iterations: int
    transient_decrease: float
    cold_start_iterations: int
    line_search: bool
    max_backtracks: int
    clf_curvature: str
    step_tolerance: float
    qp_tolerance: float

    @classmethod
    def from_config(cls, cfg: MPCConfig | MPCCBFConfig) -> SQPOptions:
        """Take the solver fields of a method's configuration."""
        return cls(
            max_iterations=cfg.max_iterations,
            transient_iterations=cfg.transient_iterations,
            transient_decrease=cfg.transient_decrease,
            cold_start_iterations=cfg.cold_start_iterations,
            line_search=cfg.line_search,
            max_backtracks=cfg.max_backtracks,
            clf_curvature=getattr(cfg, "clf_curvature", "none"),
            step_tolerance=cfg.step_tolerance,
            qp_tolerance=cfg.qp_tolerance,
        )


@dataclass(frozen=True)
class CondensedQP:
    """The stacked QP in daqp's layout (simple bounds first in ``lower``/``upper``).

    Soft rows carry their slack penalty ``w1 s + w2 s^2`` as daqp soft constraints (linear
    weight ``w1``, reciprocal quadratic weight ``rho = 1 / (2 w2)``), so the slacks are
    not variables of the QP: ``n = 2 H``.

    Attributes:
        P: Hessian, shape ``(n, n)``.
        q: Gradient, shape ``(n,)``.
        A: Row matrix, shape ``(r, n)``.
        lower: Lower bounds, shape ``(n + r,)``.
        upper: Upper bounds, shape ``(n + r,)``.
        sense: daqp constraint types (0 hard, 8 soft), shape ``(n + r,)``.
        soft_linear: Linear slack weight of each constraint, shape ``(n + r,)``.
        soft_rho: Reciprocal quadratic slack weight of each constraint, shape ``(n + r,)``.
        clf_rows: Slice of the CLF rows in ``A``'s rows.
        has_soft_rows: Whether any row is soft.
    """

    P: Array
    q: Array
    A: Array
    lower: Array
    upper: Array
    sense: NDArray[np.int32]
    soft_linear: Array
    soft_rho: Array
    clf_rows: slice
    has_soft_rows: bool

    def is_finite(self) -> bool:
        """Whether every entry is finite (bounds may be daqp's +-1e30)."""
        return all_finite(self.P, self.q, self.A, self.lower, self.upper)


_SOFT = 8
"""daqp's sense flag of a soft constraint."""


def build_qp(
    problem: HorizonProblem,
    lin: terms.Linearization,
    multipliers: Array | None,
    clf_curvature: str,
) -> CondensedQP:
    """Stack the linearised terms into one dense QP in the input step ``du``.

    Args:
        problem: The horizon problem.
        lin: Linearisation at the current inputs.
        multipliers: Previous CLF-row multipliers, shape ``(H,)``, or ``None``.
        clf_curvature: CLF curvature mode (``"none"`` leaves it out).

    Returns:
        The :class:`CondensedQP`.
    """
    n = problem.horizon_steps
    nu = 2 * n
    clf, cbf = problem.clf, problem.cbf
    m = cbf.n_circles if cbf is not None else 0
    n_clf = n if clf is not None else 0
    n_rows = n_clf + n * m + n
    size = nu + n_rows

    effort_diag, q = terms.effort_objective(problem, lin)
    if clf is not None and clf_curvature != "none" and multipliers is not None:
        P = terms.clf_curvature(problem, lin, multipliers, clf_curvature)
    else:
        P = np.zeros((nu, nu))
    P.ravel()[:: nu + 1] += effort_diag
    if problem.has_tracking:
        p_track, q_track = terms.tracking_objective(problem, lin)
        P += p_track
        q = q + q_track
    A = np.empty((n_rows, nu))
    lower = np.empty(size)
    upper = np.empty(size)
    lower[:nu], upper[:nu] = terms.input_box(problem, lin)
    sense = np.zeros(size, dtype=np.int32)
    soft_linear = np.zeros(size)
    soft_rho = np.ones(size)
    row = 0
    if clf is not None:
        A[:n], upper[nu : nu + n] = terms.clf_rows(problem, lin)
        lower[nu : nu + n] = -_INF
        sense[nu : nu + n] = _SOFT
        soft_linear[nu : nu + n] = clf.slack_weight
        soft_rho[nu : nu + n] = 0.5 / clf.slack_quadratic_weight
        row = n
    if m:
        assert cbf is not None
        rows = slice(row, row + n * m)
        cons = slice(nu + row, nu + row + n * m)
        A[rows], upper[cons] = terms.cbf_rows(problem, lin)
        lower[cons] = -_INF
        sense[cons] = _SOFT
        soft_linear[cons] = cbf.slack_weight
        soft_rho[cons] = 0.5 / cbf.slack_quadratic_weight
        row += n * m
    A[row:], lower[nu + row :], upper[nu + row :] = terms.speed_rows(problem, lin)
    return CondensedQP(
        P=P,
        q=q,
        A=A,
        lower=lower,
        upper=upper,
        sense=sense,
        soft_linear=soft_linear,
        soft_rho=soft_rho,
        clf_rows=slice(0, n_clf),
        has_soft_rows=row > 0,
    )


def solve_qp(
    qp: CondensedQP, tolerance: float, duals: Array | None = None
) -> tuple[Array, Array, int, int]:
    """Solve a :class:`CondensedQP` with daqp.

    Args:
        qp: The QP.
        tolerance: daqp's primal feasibility tolerance.
        duals: Multipliers of a similar QP, shape ``(n + r,)``, whose signs give daqp its
            initial active set (a warm start: typically one iteration instead of ~40).

    Returns:
        ``(z, lam, exitflag, iterations)``: primal step ``(n,)``, multipliers ``(n + r,)``
        (positive for an active upper bound), daqp's exit flag (1 optimal, 2 optimal with
        soft rows relaxed, negative on failure) and its iteration count.
    """
    model = daqp.Model()
    model.settings = {"primal_tol": tolerance}
    if duals is not None and len(duals) == len(qp.upper):
        flag = model.setup(qp.P, qp.q, qp.A, qp.upper, qp.lower, qp.sense, dual_start=duals)
    else:
        flag = model.setup(qp.P, qp.q, qp.A, qp.upper, qp.lower, qp.sense)
    if flag[0] < 0:
        return np.full(len(qp.q), np.nan), np.zeros(len(qp.upper)), -100, 0
    if qp.has_soft_rows:
        model.soft_weights(rho_u=qp.soft_rho, w_u=qp.soft_linear)
    z, _, exitflag, info = model.solve()
    return np.asarray(z), np.asarray(info["lam"]), int(exitflag), int(info["iterations"])


def shift_duals(problem: HorizonProblem, duals: Array | None) -> Array | None:
    """Shift QP multipliers by one horizon step, block by block (bounds, rows).

    Args:
        problem: The horizon problem the multipliers belong to.
        duals: daqp's multipliers, shape ``(2 H + r,)``, or ``None``.

    Returns:
        The shifted multipliers (last step repeated), or ``None``.
    """
    if duals is None:
        return None
    n = problem.horizon_steps
    m = problem.cbf.n_circles if problem.cbf is not None else 0
    per_step = [2, *([1] if problem.clf is not None else []), *([m] if m else []), 1]
    out = np.empty_like(duals)
    start = 0
    for width in per_step:
        block = duals[start : start + n * width]
        out[start : start + n * width - width] = block[width:]
        out[start + n * width - width : start + n * width] = block[n * width - width :]
        start += n * width
    return out


def solve_sqp(problem: HorizonProblem, warm: WarmStart | None, options: SQPOptions) -> MPCSolution:
    """Solve the horizon problem by SQP (real-time iteration with ``max_iterations = 1``).

    Args:
        problem: The horizon problem.
        warm: The previous step's shifted plan, or ``None`` for a cold start (zero inputs,
            ``cold_start_iterations`` iterations).
        options: Iteration settings.

    Returns:
        The :class:`~formula_mpc.mpc.solution.MPCSolution`; ``status`` says whether the
        plan came from the solver or is the fallback.
    """
    started = perf_counter()
    n = problem.horizon_steps
    if warm is not None and np.shape(warm.inputs) != (n, 2):
        raise ValueError(f"warm start inputs must have shape ({n}, 2), got {np.shape(warm.inputs)}")
    if not problem.is_finite() or (warm is not None and not warm.is_finite()):
        return fallback_solution(problem, None, SolveStatus.INVALID_INPUT, started, perf_counter())

    guess = np.zeros((n, 2)) if warm is None else np.asarray(warm.inputs, dtype=float)
    inputs = project_inputs(
        problem.x0,
        guess,
        problem.u_lower,
        problem.u_upper,
        problem.v_lower,
        problem.v_upper,
        problem.dt,
    )
    multipliers = None
    if problem.clf is not None:
        multipliers = np.zeros(n)
        if warm is not None and warm.multipliers is not None and len(warm.multipliers) == n:
            multipliers = np.asarray(warm.multipliers, dtype=float)
    budget = options.cold_start_iterations if warm is None else options.max_iterations
    limit = budget + (0 if warm is None else options.transient_iterations)
    duals = None if warm is None else warm.qp_duals

    lo, hi = problem.u_lower, problem.u_upper
    lin = terms.linearize(problem, inputs)
    states = lin.states
    parts = cost_parts(problem, inputs, states)
    cost = parts.total
    status = SolveStatus.ITERATION_LIMIT
    iterations = qp_iterations = backtracks = rejected = 0
    for iteration in range(limit):
        qp = build_qp(problem, lin, multipliers, options.clf_curvature)
        if not qp.is_finite():
            return fallback_solution(
                problem, warm, SolveStatus.SOLVER_FAILED, started, perf_counter(), iterations
            )
        z, lam, exitflag, qp_iters = solve_qp(qp, options.qp_tolerance, duals)
        iterations += 1
        qp_iterations += qp_iters
        if exitflag < 1 or not all_finite(z):
            if iteration == 0:
                return fallback_solution(
                    problem, warm, SolveStatus.SOLVER_FAILED, started, perf_counter(), iterations
                )
            break
        step = z[: 2 * n].reshape(n, 2)
        if problem.clf is not None:
            multipliers = np.maximum(lam[len(qp.q) : len(qp.q) + qp.clf_rows.stop], 0.0)
        duals = lam

        # Backtracking on the merit: accept the first of 1, 1/2, 1/4, .. that decreases it.
        alpha = 1.0
        trial_inputs = np.minimum(np.maximum(inputs + step, lo), hi)
        trial_states = rollout(problem.x0, trial_inputs, problem.dt)
        trial_parts = cost_parts(problem, trial_inputs, trial_states)
        trial_cost = trial_parts.total
        if options.line_search:
            threshold = cost + 1e-12 * (1.0 + abs(cost))
            halvings = 0
            while trial_cost > threshold and halvings < options.max_backtracks:
                alpha *= 0.5
                halvings += 1
                trial_inputs = np.minimum(np.maximum(inputs + alpha * step, lo), hi)
                trial_states = rollout(problem.x0, trial_inputs, problem.dt)
                trial_parts = cost_parts(problem, trial_inputs, trial_states)
                trial_cost = trial_parts.total
            backtracks += halvings
            if trial_cost > threshold:
                # No decrease along the step: keep the iterate; the next QP has the new
                # multipliers' curvature. Two rejections in a row end the solve.
                rejected += 1
                if rejected == 2:
                    break
                continue
        rejected = 0
        decrease = (cost - trial_cost) / (abs(trial_cost) + COST_FLOOR)
        inputs, states, parts, cost = trial_inputs, trial_states, trial_parts, trial_cost
        if alpha * float(np.abs(step).max(initial=0.0)) <= options.step_tolerance:
            status = SolveStatus.CONVERGED
            break
        if iteration + 1 >= budget and decrease < options.transient_decrease:
            break  # the budget is spent and the iterate no longer moves much
        if iteration + 1 < limit:
            lin = terms.linearize(problem, inputs)

    current = evaluate(problem, inputs, states, parts)
    return MPCSolution(
        u=inputs[0].copy(),
        inputs=inputs,
        states=current.states,
        status=status,
        evaluation=current,
        iterations=iterations,
        solve_time=perf_counter() - started,
        warm_start=replace(shift(inputs, multipliers), qp_duals=shift_duals(problem, duals)),
        info={"qp_iterations": float(qp_iterations), "backtracks": float(backtracks)},
    )
