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
``transient_decrease`` or more; larger ``max_iterations`` converge the SQP. With
``restart_cost`` set, :func:`with_restart` tries a costly or failed warm-started solve
again from a cold start and keeps the cheaper plan.

Soft rows enter the QP scaled by their linear slack price (``_row_scale``) and daqp runs
with a tight dual tolerance (``qp._DUAL_TOL``), so that its tolerances are tolerances on the
cost; CBF rows that provably cannot bind (``problem.cbf_rows_that_may_bind``) stay out
of the QP, their multipliers carried as zeros in the full layout.

Inputs are checked for NaN and inf before the QP is built or called (some QP solvers
silently ignore NaN rows); a failed or skipped solve returns the fallback plan of
``solution.py``, never NaN.
"""

from __future__ import annotations

import dataclasses
import functools
import importlib
from dataclasses import dataclass
from time import perf_counter
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from formula_mpc.config import MPCCBFConfig, MPCConfig
from formula_mpc.mpc import terms
from formula_mpc.mpc.model import project_inputs, rollout_sums
from formula_mpc.mpc.problem import (
    HorizonProblem,
    _max,
    _sum,
    _zeros,
    all_finite,
    cost_parts,
    evaluate,
)
from formula_mpc.mpc.qp import _SOFT, CondensedQP, solve_qp
from formula_mpc.mpc.solution import (
    MPCSolution,
    SolveStatus,
    WarmStart,
    fallback_solution,
)

Array = NDArray[np.float64]

_NO_MULTIPLIERS = functools.partial(_zeros, columns=None)
"""Zero CLF multipliers of a solve without them, shape ``(H,)`` (read-only)."""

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
        restart_cost: Cost above which a warm-started solve is tried again from a cold
            start (:func:`with_restart`), or ``None`` for never.
        kernels: ``"numpy"`` or ``"numba"`` (``MPCConfig.kernels`` resolved): how
            :func:`~formula_mpc.mpc.team.solve_sqp_team` computes a batch (or a robot
            alone, through ``FastSolver``); :func:`solve_sqp` is the numpy path.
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
    restart_cost: float | None = None
    kernels: str = "numpy"

    def __post_init__(self) -> None:
        if self.kernels not in ("numpy", "numba"):
            raise ValueError(f"kernels must be 'numpy' or 'numba', got {self.kernels!r}")

    @classmethod
    def from_config(cls, cfg: MPCConfig | MPCCBFConfig) -> SQPOptions:
        """Take the solver fields of a method's configuration.

        Raises:
            ImportError: for ``kernels="numba"`` without numba installed.
        """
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
            restart_cost=getattr(cfg, "restart_cost", None),
            kernels=resolve_kernels(getattr(cfg, "kernels", "numpy")),
        )


def with_kernels_resolved(cfg: MPCConfig) -> MPCConfig:
    """``cfg`` with ``kernels`` made concrete (:func:`resolve_kernels`) where the fast
    solver uses it, so that a run's ``scenario.yaml`` records the arithmetic it used."""
    if cfg.solver != "fast":
        return cfg
    return dataclasses.replace(cfg, kernels=resolve_kernels(cfg.kernels))


def resolve_kernels(choice: str) -> str:
    """``MPCConfig.kernels`` made concrete: ``"auto"`` is ``"numba"`` where the compiled
    kernels import (numba installed, and working with this numpy), else ``"numpy"``.

    Raises:
        ImportError: for ``"numba"`` where they do not.
    """
    if choice == "numpy":
        return choice
    failure = _kernels_import()
    if choice == "auto":
        return "numba" if failure is None else "numpy"
    if failure is not None:
        raise ImportError(
            f"kernels='numba' needs numba: pip install 'formula-mpc[fast]' (or "
            f"kernels='numpy'); importing it failed: {failure}"
        )
    return choice


def _kernels_import() -> Exception | None:
    """Import the compiled kernels; the error if that fails, else ``None``. Not only
    ImportError: a broken llvmlite raises OSError, and numba's ``cache=True`` raises
    RuntimeError where it finds no writable cache directory."""
    try:
        importlib.import_module("formula_mpc.mpc.compiled")
    except Exception as exc:  # any failure means: use numpy
        return exc
    return None


class _Layout(NamedTuple):
    """Constant data of one QP structure (memoised by :func:`_layout`; never mutated).

    Attributes:
        sense: daqp constraint types, shape ``(n + r,)``.
        soft_linear: Linear slack weights, shape ``(n + r,)``.
        soft_rho: Reciprocal quadratic slack weights, shape ``(n + r,)``.
        lower: Lower bounds with the soft rows' ``-inf`` filled in, shape ``(n + r,)``.
        dual_shift: Index that shifts the QP multipliers one horizon step (block by
            block, the last step repeated), shape ``(n + r,)``.
    """

    sense: NDArray[np.int32]
    soft_linear: Array
    soft_rho: Array
    lower: Array
    dual_shift: NDArray[np.intp]
    clf_scale: float
    cbf_scale: float


def _row_scale(w1: float) -> float:
    """Factor on a soft row family in the QP (see :func:`build_qp`)."""
    return w1 if w1 > 0 else 1.0


def _step_shift(n: int, width: int, start: int) -> list[int]:
    """Indices that shift a block of ``n`` steps of ``width`` entries by one step."""
    return [start + min(i + width, n * width - width + i % width) for i in range(n * width)]


@functools.lru_cache(maxsize=64)
def _layout(
    n: int,
    n_clf: int,
    n_cbf: int,
    clf_weights: tuple[float, float],
    cbf_weights: tuple[float, float],
) -> _Layout:
    """The constant arrays of a QP with ``n`` steps, ``n_clf`` CLF rows and ``n_cbf`` CBF
    rows (``(w1, w2)`` slack weights of each family); bounds, CLF, CBF, speed rows."""
    nu = 2 * n
    size = nu + n_clf + n_cbf + n
    sense = np.zeros(size, dtype=np.int32)
    soft_linear = np.zeros(size)
    soft_rho = np.ones(size)
    lower = np.empty(size)
    start = nu
    for count, (w1, w2) in ((n_clf, clf_weights), (n_cbf, cbf_weights)):
        # Rows scaled by sigma: the slack sigma s costs (w1 / sigma) + (w2 / sigma^2).
        rows, scale = slice(start, start + count), _row_scale(w1)
        sense[rows] = _SOFT
        soft_linear[rows] = w1 / scale
        soft_rho[rows] = 0.5 * scale * scale / w2 if count else 1.0
        lower[rows] = -_INF
        start += count
    shift = _step_shift(n, 2, 0)
    start = nu
    for count in (n_clf, n_cbf, n):
        if count:
            shift += _step_shift(n, count // n, start)
        start += count
    dual_shift = np.array(shift, dtype=np.intp)
    for array in (sense, soft_linear, soft_rho, lower, dual_shift):
        array.flags.writeable = False  # shared by every QP of the structure (memoised)
    return _Layout(
        sense,
        soft_linear,
        soft_rho,
        lower,
        dual_shift,
        _row_scale(clf_weights[0]),
        _row_scale(cbf_weights[0]),
    )


def _layout_of(problem: HorizonProblem, n_cbf: int | None = None) -> _Layout:
    """The layout of ``problem``'s QP: all its CBF rows, or ``n_cbf`` of them."""
    n = problem.horizon_steps
    clf, cbf = problem.clf, problem.cbf
    m = cbf.n_circles if cbf is not None else 0
    return _layout(
        n,
        n if clf is not None else 0,
        n * m if n_cbf is None else n_cbf,
        (clf.slack_weight, clf.slack_quadratic_weight) if clf is not None else (0.0, 1.0),
        (cbf.slack_weight, cbf.slack_quadratic_weight) if m else (0.0, 1.0),  # type: ignore[union-attr]
    )


def build_qp(
    problem: HorizonProblem,
    lin: terms.Linearization,
    multipliers: Array | None,
    clf_curvature: str,
) -> CondensedQP:
    """Stack the linearised terms into one dense QP in the input step ``du``.

    CBF rows that cannot bind (``problem.cbf_candidates``, a sound test) are left out;
    ``CondensedQP.full_index`` then maps the QP's constraints to the full layout (bounds,
    CLF rows, all ``H m`` CBF rows, speed rows) in which multipliers are carried.

    The arithmetic is that of the functions of ``terms.py`` (the CLF rows' factor ``2``
    and the row scale applied as one product, which is exact: ``2 x`` is), written into
    one buffer that holds ``P``, ``q``, ``A`` and the bounds, so that one sum checks
    them all for NaN and inf (:meth:`CondensedQP.is_finite`).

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
    keep = None
    n_cbf = n * m
    if m:
        candidates = problem.cbf_candidates.reshape(-1)
        n_cbf = int(np.count_nonzero(candidates))
        if n_cbf < n * m:
            keep = np.flatnonzero(candidates)
    layout = _layout_of(problem, n_cbf)
    rows = n_clf + n_cbf + n
    size = nu + rows

    # One buffer: P (nu, nu), q (nu,), A (rows, nu), lower and upper (size,).
    buffer = np.empty(nu * nu + nu + rows * nu + 2 * size)
    P = buffer[: nu * nu].reshape(nu, nu)
    at = nu * nu
    q = buffer[at : at + nu]
    at += nu
    A = buffer[at : at + rows * nu].reshape(rows, nu)
    at += rows * nu
    lower, upper = buffer[at : at + size], buffer[at + size :]

    sens = lin.sens
    if clf is not None and clf_curvature != "none" and multipliers is not None:
        terms.clf_curvature_into(P, problem, sens, multipliers, clf_curvature)
    else:
        P[...] = 0.0
    effort_diag = problem.effort_diagonal
    P.ravel()[:: nu + 1] += effort_diag
    np.multiply(effort_diag, lin.inputs.reshape(-1), out=q)
    if problem.has_tracking:
        p_track, q_track = terms.tracking_objective(problem, lin)
        P += p_track
        q += q_track
    lower[nu:] = layout.lower[nu:]
    np.subtract(problem.u_lower, lin.inputs, out=lower[:nu].reshape(n, 2))
    np.subtract(problem.u_upper, lin.inputs, out=upper[:nu].reshape(n, 2))
    row = 0
    if clf is not None:
        # terms.clf_rows, scaled: J = 2 (grad V_{k+1} - decay grad V_k), b = decay V_k - V_{k+1}.
        we = lin.err * clf.error_weights  # (H + 1, 4)
        lyap = _sum(we * lin.err, axis=1)
        grad = (we[:, None, :] @ sens)[:, 0]  # d V_k / d u / 2, (H + 1, 2 H)
        jac = A[:n]
        np.multiply(grad[:-1], clf.decay, out=jac)
        np.subtract(grad[1:], jac, out=jac)
        jac *= 2.0 * layout.clf_scale
        rhs = upper[nu : nu + n]
        np.multiply(lyap[:-1], clf.decay, out=rhs)
        rhs -= lyap[1:]
        rhs *= layout.clf_scale
        row = n
    if n_cbf:
        jac, rhs = terms.cbf_rows(problem, lin, keep)
        np.multiply(jac, layout.cbf_scale, out=A[row : row + n_cbf])
        np.multiply(rhs, layout.cbf_scale, out=upper[nu + row : nu + row + n_cbf])
        row += n_cbf
    # terms.speed_rows: v_lower - v_k <= S^v_k du <= v_upper - v_k.
    A[row:] = sens[1:, 3]
    speed = lin.states[1:, 3]
    np.subtract(problem.v_lower, speed, out=lower[nu + row :])
    np.subtract(problem.v_upper, speed, out=upper[nu + row :])
    full_index = None
    if keep is not None:
        base = nu + n_clf
        full_index = np.concatenate([np.arange(base), base + keep, base + n * m + np.arange(n)])
    return CondensedQP(
        P=P,
        q=q,
        A=A,
        lower=lower,
        upper=upper,
        sense=layout.sense,
        soft_linear=layout.soft_linear,
        soft_rho=layout.soft_rho,
        clf_rows=slice(0, n_clf),
        has_soft_rows=row > 0,
        full_index=full_index,
        clf_scale=layout.clf_scale,
        buffer=buffer,
    )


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
    return duals[_layout_of(problem).dual_shift]


def solve_sqp(problem: HorizonProblem, warm: WarmStart | None, options: SQPOptions) -> MPCSolution:
    """Solve the horizon problem by SQP (real-time iteration with ``max_iterations = 1``).

    ``team._solve_batch`` runs this same iteration for a batch of robots, and
    ``compiled.solve_batch`` with ``_kernels.advance`` on compiled loops: a change here
    must be made there too (``tests/test_mpc_team.py`` compares the first bit for bit,
    ``tests/test_mpc_kernels.py`` the second to round-off).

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
    if not problem.is_finite(() if warm is None else warm.arrays()):
        return fallback_solution(problem, None, SolveStatus.INVALID_INPUT, started, perf_counter())

    guess = np.zeros((n, 2)) if warm is None else np.asarray(warm.inputs, dtype=float)
    lo, hi = problem.u_lower, problem.u_upper
    inputs = project_inputs(problem.x0, guess, lo, hi, problem.v_lower, problem.v_upper, problem.dt)
    multipliers = None
    if problem.clf is not None:
        multipliers = _NO_MULTIPLIERS(n)
        if warm is not None and warm.multipliers is not None and len(warm.multipliers) == n:
            multipliers = np.asarray(warm.multipliers, dtype=float)
    budget = options.cold_start_iterations if warm is None else options.max_iterations
    limit = budget + (0 if warm is None else options.transient_iterations)
    duals = None if warm is None else warm.qp_duals

    layout = _layout_of(problem)
    full_size = len(layout.sense)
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
        qp_duals = duals
        if qp.full_index is not None and duals is not None and len(duals) == full_size:
            qp_duals = duals[qp.full_index]
        z, lam, exitflag, qp_iters = solve_qp(qp, options.qp_tolerance, qp_duals)
        iterations += 1
        qp_iterations += qp_iters
        if exitflag < 1 or not all_finite(z):
            if iteration == 0:
                return fallback_solution(
                    problem, warm, SolveStatus.SOLVER_FAILED, started, perf_counter(), iterations
                )
            break
        step = z.reshape(n, 2)
        if problem.clf is not None:  # the CLF rows' own multipliers: unscale
            multipliers = np.maximum(lam[2 * n : 2 * n + qp.clf_rows.stop], 0.0)
            multipliers *= qp.clf_scale
        if qp.full_index is not None:
            duals = np.zeros(full_size)
            duals[qp.full_index] = lam
        else:
            duals = lam

        # Backtracking on the merit: accept the first of 1, 1/2, 1/4, .. that decreases it.
        alpha = 1.0
        trial_inputs = inputs + step
        np.maximum(trial_inputs, lo, out=trial_inputs)
        np.minimum(trial_inputs, hi, out=trial_inputs)
        trial_states, trial_sums = rollout_sums(problem.x0, trial_inputs, problem.dt)
        trial_parts = cost_parts(problem, trial_inputs, trial_states)
        trial_cost = trial_parts.total
        if options.line_search:
            threshold = cost + 1e-12 * (1.0 + abs(cost))
            halvings = 0
            while trial_cost > threshold and halvings < options.max_backtracks:
                alpha *= 0.5
                halvings += 1
                trial_inputs = alpha * step
                trial_inputs += inputs
                np.maximum(trial_inputs, lo, out=trial_inputs)
                np.minimum(trial_inputs, hi, out=trial_inputs)
                trial_states, trial_sums = rollout_sums(problem.x0, trial_inputs, problem.dt)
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
        sums = trial_sums
        if alpha * float(_max(np.abs(step), axis=None)) <= options.step_tolerance:
            status = SolveStatus.CONVERGED
            break
        if iteration + 1 >= budget and decrease < options.transient_decrease:
            break  # the budget is spent and the iterate no longer moves much
        if iteration + 1 < limit:
            lin = terms.linearize(problem, inputs, (states, sums))

    current = evaluate(problem, inputs, states, parts)
    step_shift = layout.dual_shift[: 2 * n]
    return MPCSolution(
        u=inputs[0].copy(),
        inputs=inputs,
        states=current.states,
        status=status,
        evaluation=current,
        iterations=iterations,
        solve_time=perf_counter() - started,
        warm_start=WarmStart(
            inputs=inputs.reshape(-1)[step_shift].reshape(n, 2),
            multipliers=None if multipliers is None else multipliers[step_shift[1::2] // 2],
            qp_duals=None if duals is None else duals[layout.dual_shift],
        ),
        info={"qp_iterations": float(qp_iterations), "backtracks": float(backtracks)},
    )


def with_restart(
    problem: HorizonProblem, warm: WarmStart | None, first: MPCSolution, options: SQPOptions
) -> MPCSolution:
    """``first``, the solve of ``problem`` from ``warm``, or a solve from a cold start where
    that one is cheaper or ``first`` failed.

    The cold start (zero inputs, ``cold_start_iterations``) is tried only where
    ``options.restart_cost`` is set, ``warm`` is given and ``first`` failed or ended with
    a cost above ``restart_cost`` (a problem with NaN or inf, which no start can solve,
    is not tried again; a warm start with them is replaced by the cold start). It is a
    second start for transients: from rest, or after a large change of the nominal
    trajectory, the NLP can have several local minima, and a warm start stays on the one
    its previous plan was on.

    Args:
        problem: The horizon problem.
        warm: The warm start ``first`` was solved from, or ``None``.
        first: :func:`solve_sqp`'s solution of ``problem`` from ``warm``.
        options: Iteration settings (``restart_cost`` among them).

    Returns:
        The cold start's solution where it succeeded and ``first`` failed or cost more,
        else ``first``. Where the cold start was tried, ``iterations``, ``solve_time`` and
        the ``info`` counters ``qp_iterations`` and ``backtracks`` are those of both
        solves, and ``info["restarted"]`` is 1 if the cold start's plan was kept, 0 if
        not; otherwise ``first`` is returned as it is.
    """
    limit = options.restart_cost
    if limit is None or warm is None or (first.ok and not first.cost > limit):
        return first
    if first.status == SolveStatus.INVALID_INPUT and not problem.is_finite():
        return first
    cold = solve_sqp(problem, None, options)
    taken = cold.ok and (not first.ok or cold.cost < first.cost)
    kept = cold if taken else first
    info = dict(kept.info)
    for key in ("qp_iterations", "backtracks"):
        info[key] = first.info.get(key, 0.0) + cold.info.get(key, 0.0)
    info["restarted"] = float(taken)
    return dataclasses.replace(
        kept,
        iterations=first.iterations + cold.iterations,
        solve_time=first.solve_time + cold.solve_time,
        info=info,
    )
