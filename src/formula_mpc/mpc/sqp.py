"""Fast solver: condensed SQP / real-time iteration over a batch of robots, QPs by daqp.

A single robot is a batch of one: :func:`solve_batch` groups the problems by structure
(:func:`~formula_mpc.mpc.problem.structure`), and runs one iteration for each group in
lockstep. Each iteration linearises every robot's horizon problem around its current
inputs (analytic RK4 sensitivities, ``model.py``), stacks the terms of ``terms.py`` into
one dense QP per robot in the input step ``du`` (:func:`build_qps`, for the batch at
once)::

    min  1/2 du^T P du + q^T du + sum (w1 s + w2 s^2) over the soft rows' slacks s
    s.t. u_lower - u <= du <= u_upper - u                          (simple bounds)
         J_clf du - delta <= b_clf,  J_cbf du - sigma <= b_cbf     (soft rows, s >= 0)
         v_lower - v <= S^v du <= v_upper - v                      (speed rows)

and solves them one by one with daqp, whose soft constraints carry exactly this slack
penalty (so the slacks are no QP variables), its active set warm-started from the previous
step's shifted multipliers. ``P`` holds the effort, the Gauss-Newton tracking model and
the CLF rows' curvature weighted by the previous multipliers (``terms.clf_curvature``;
SPEC "Solver notes": without it the full-step iteration is unusable). A backtracking line
search on the exact-penalty merit (``problem.cost_parts``) keeps every accepted step a
decrease. Every robot keeps its own iteration count, line search and stopping rule.

Iterations: a warm-started solve takes ``max_iterations`` (1: the real-time iteration from
the shifted previous plan) and up to ``transient_iterations`` more while a step still cuts
the cost by ``transient_decrease`` or more; a cold start takes ``cold_start_iterations``.
With ``restart_cost`` set, a costly or failed warm-started solve is tried again from a cold
start and the cheaper plan kept.

Soft rows enter the QP scaled by their linear slack price (``qp.row_scale``) and daqp runs
with a tight dual tolerance (``qp.DUAL_TOL``), so that its tolerances are tolerances on the
cost; CBF rows that provably cannot bind (``problem.cbf_rows_that_may_bind``) stay out of
each robot's QP, their multipliers carried as zeros in the full layout.

Inputs are checked for NaN and inf before a QP is built or called (some QP solvers
silently ignore NaN rows); a failed or skipped solve returns the fallback plan of
``solution.py``, never NaN.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Hashable, Sequence
from dataclasses import dataclass
from time import perf_counter

import numpy as np
from numpy.typing import NDArray

from formula_mpc.config import MPCCBFConfig, MPCConfig
from formula_mpc.mpc import terms
from formula_mpc.mpc.assemble import build_qps, layout_of, pruned
from formula_mpc.mpc.evaluation import cost_parts, evaluations
from formula_mpc.mpc.model import project_inputs, rollout_sums, sensitivities
from formula_mpc.mpc.problem import (
    HorizonProblem,
    cbf_rows_that_may_bind,
    stack,
    structure,
    take,
)
from formula_mpc.mpc.qp import QPLayout, solve_dense, warm_sense
from formula_mpc.mpc.solution import MPCSolution, SolveStatus, WarmStart, fallback_solution

Array = NDArray[np.float64]
Index = NDArray[np.intp]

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
            start, or ``None`` for never.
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

    def __post_init__(self) -> None:
        if self.clf_curvature not in ("lagrangian", "rows", "none"):
            raise ValueError(f"unknown CLF curvature mode {self.clf_curvature!r}")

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
            restart_cost=getattr(cfg, "restart_cost", None),
        )


def _stacked(vectors: Sequence[Array | None], length: int) -> Array:
    """The vectors as rows of a ``(b, length)`` array; ``None`` or another length: zeros."""
    out = np.zeros((len(vectors), length))
    for row, v in zip(out, vectors, strict=True):
        if v is not None and len(v) == length:
            row[:] = v
    return out


def solve_batch(
    problems: Sequence[HorizonProblem], warms: Sequence[WarmStart | None], options: SQPOptions
) -> list[MPCSolution]:
    """Solve every robot's horizon problem by SQP (real-time iteration with
    ``max_iterations = 1``), in lockstep batches of one structure.

    Args:
        problems: One horizon problem per robot.
        warms: Their previous steps' shifted plans, or ``None`` for a cold start (zero
            inputs, ``cold_start_iterations`` iterations).
        options: Iteration settings.

    Returns:
        One :class:`~formula_mpc.mpc.solution.MPCSolution` per robot, in order; ``status``
        says whether the plan came from the solver or is the fallback. A batched robot's
        ``solve_time`` is its batch's time divided by the batch size.

    Raises:
        ValueError: for mismatched lengths or a warm start of the wrong shape.
    """
    if len(problems) != len(warms):
        raise ValueError(f"{len(problems)} problems but {len(warms)} warm starts")
    started = perf_counter()
    out: list[MPCSolution | None] = [None] * len(problems)
    groups: dict[Hashable, list[int]] = {}
    for i, (problem, warm) in enumerate(zip(problems, warms, strict=True)):
        n = problem.horizon_steps
        if warm is not None and np.shape(warm.inputs) != (n, 2):
            raise ValueError(
                f"warm start inputs must have shape ({n}, 2), got {np.shape(warm.inputs)}"
            )
        if not problem.is_finite(() if warm is None else warm.arrays()):
            out[i] = fallback_solution(
                problem, None, SolveStatus.INVALID_INPUT, started, perf_counter()
            )
            continue
        groups.setdefault(structure(problem), []).append(i)
    for members in groups.values():
        solved = _solve_group([problems[i] for i in members], [warms[i] for i in members], options)
        for i, solution in zip(members, solved, strict=True):
            out[i] = solution
    return with_restarts(problems, warms, out, options)  # type: ignore[arg-type]


def solve_sqp(problem: HorizonProblem, warm: WarmStart | None, options: SQPOptions) -> MPCSolution:
    """:func:`solve_batch` for one robot (a batch of one)."""
    return solve_batch([problem], [warm], options)[0]


def with_restarts(
    problems: Sequence[HorizonProblem],
    warms: Sequence[WarmStart | None],
    firsts: Sequence[MPCSolution],
    options: SQPOptions,
) -> list[MPCSolution]:
    """``firsts``, the solves of ``problems`` from ``warms``, each replaced by a solve from
    a cold start where that one failed or cost more than ``options.restart_cost`` (if set)
    and the cold plan succeeded and is cheaper.

    The cold start is a second start for transients: from rest, or after a large change of
    the nominal trajectory, the NLP can have several local minima, and a warm start stays
    on the one its previous plan was on. A problem with NaN or inf, which no start can
    solve, is not tried again. Where the cold start was tried, ``iterations``,
    ``solve_time`` and the ``info`` counters are those of both solves, and
    ``info["restarted"]`` says whether the cold plan was kept.
    """
    limit = options.restart_cost
    out = list(firsts)
    if limit is None:
        return out
    again = [
        i
        for i, (first, warm) in enumerate(zip(out, warms, strict=True))
        if warm is not None
        and (not first.ok or first.cost > limit)
        and not (first.status == SolveStatus.INVALID_INPUT and not problems[i].is_finite())
    ]
    if not again:
        return out
    colds = solve_batch([problems[i] for i in again], [None] * len(again), options)
    for i, cold in zip(again, colds, strict=True):
        first = out[i]
        taken = cold.ok and (not first.ok or cold.cost < first.cost)
        kept = cold if taken else first
        info = dict(kept.info)
        for key in ("qp_iterations", "backtracks"):
            info[key] = first.info.get(key, 0.0) + cold.info.get(key, 0.0)
        info["restarted"] = float(taken)
        out[i] = dataclasses.replace(
            kept,
            iterations=first.iterations + cold.iterations,
            solve_time=first.solve_time + cold.solve_time,
            info=info,
        )
    return out


class _Iterates:
    """The batch's current iterates, linearisation and counters (mutated in place)."""

    def __init__(self, problem: HorizonProblem, inputs: Array) -> None:
        self.inputs = inputs
        self.states, self.sums = rollout_sums(problem.x0, inputs, problem.dt)
        self.sens = sensitivities(self.sums, problem.horizon_steps, problem.dt)
        self.cost = cost_parts(problem, inputs, self.states).total

    def linearization(self, problem: HorizonProblem, rows: Index | None) -> terms.Linearization:
        """The linearisation of robots ``rows`` (``None``: all)."""
        if rows is None:
            inputs, states, sens = self.inputs, self.states, self.sens
        else:
            inputs, states, sens = self.inputs[rows], self.states[rows], self.sens[rows]
        return terms.Linearization(inputs, states, sens, states - problem.x_ref)


def _solve_group(
    problems: list[HorizonProblem], warms: list[WarmStart | None], options: SQPOptions
) -> list[MPCSolution]:
    """The lockstep SQP of :func:`solve_batch` for problems of one structure, all finite."""
    started = perf_counter()
    batch = stack(problems)
    b, n = len(problems), batch.horizon_steps
    nu = 2 * n
    full = layout_of(batch)
    cold = np.array([warm is None for warm in warms])
    budget = np.where(cold, options.cold_start_iterations, options.max_iterations)
    limit = budget + np.where(cold, 0, options.transient_iterations)
    guesses = np.zeros((b, n, 2))
    for r, warm in enumerate(warms):
        if warm is not None:
            guesses[r] = warm.inputs
    lo, hi = batch.u_lower, batch.u_upper
    inputs = project_inputs(batch.x0, guesses, lo, hi, batch.v_lower, batch.v_upper, batch.dt)
    has_clf = batch.clf is not None
    mult = _stacked([None if w is None else w.multipliers for w in warms], n)
    duals = _stacked([None if w is None else w.qp_duals for w in warms], full.size)
    candidates = None
    if full.n_cbf:
        candidates = cbf_rows_that_may_bind(batch).reshape(b, -1)
    pruned_rows = pruned(batch, candidates, full)
    it = _Iterates(batch, inputs)
    status = [SolveStatus.ITERATION_LIMIT] * b
    iterations, qp_iterations, backtracks, rejected = [0] * b, [0] * b, [0] * b, [0] * b
    failed: dict[int, MPCSolution] = {}

    def fail(r: int) -> None:
        """Robot ``r``'s solve failed: its fallback plan."""
        failed[r] = fallback_solution(
            problems[r], warms[r], SolveStatus.SOLVER_FAILED, started, perf_counter(), iterations[r]
        )

    active = np.arange(b)
    for iteration in range(int(limit.max())):
        if not len(active):
            break
        rows = None if len(active) == b else active
        sub = batch if rows is None else take(batch, active)
        lin = it.linearization(sub, rows)
        qps = build_qps(sub, lin, mult[active] if has_clf else None, options.clf_curvature)
        senses = warm_sense(full.sense, duals[active])  # every unpruned robot's flags
        moving, steps, lams = [], [], []
        for t, r in enumerate(active.tolist()):
            if not qps.finite[t]:
                fail(r)
                continue
            qp_layout, index = pruned_rows[r]
            if index is None:
                A, lower, upper, sense = qps.A[t], qps.lower[t], qps.upper[t], senses[t]
            else:
                A = qps.A[t][index[nu:] - nu]
                lower, upper = qps.lower[t][index], qps.upper[t][index]
                sense = warm_sense(qp_layout.sense, duals[r][index])
            z, lam, flag, count = solve_dense(
                qps.P[t], qps.q[t], A, lower, upper, sense, qp_layout, options.qp_tolerance
            )
            iterations[r] += 1
            qp_iterations[r] += count
            if flag < 1 or not np.isfinite(z).all():
                if iteration == 0:
                    fail(r)
                continue  # later: the solve ends on its iterate
            if index is not None:
                lam_full = np.zeros(full.size)
                lam_full[index] = lam
                lam = lam_full
            moving.append(r)
            steps.append(z)
            lams.append(lam)
        if not moving:
            break
        idx = np.array(moving, dtype=np.intp)
        lam_all = np.array(lams)
        duals[idx] = lam_all
        if has_clf:  # the CLF rows' own multipliers, unscaled
            mult[idx] = np.maximum(lam_all[:, nu : nu + n], 0.0) * full.clf_scale
        step = np.array(steps).reshape(-1, n, 2)
        active = _line_search(
            batch, it, idx, step, options, iteration, budget, limit, status, backtracks, rejected
        )

    return _solutions(
        batch,
        problems,
        warms,
        it,
        mult if has_clf else None,
        duals,
        full,
        [
            status,
            iterations,
            qp_iterations,
            backtracks,
        ],
        failed,
        (perf_counter() - started) / b,
    )


def _line_search(
    batch: HorizonProblem,
    it: _Iterates,
    idx: Index,
    step: Array,
    options: SQPOptions,
    iteration: int,
    budget: NDArray[np.int_],
    limit: NDArray[np.int_],
    status: list[SolveStatus],
    backtracks: list[int],
    rejected: list[int],
) -> Index:
    """Backtrack on the merit for the robots ``idx`` that took QP steps ``step`` (shape
    ``(b, H, 2)``), accept the steps that decrease it, relinearise, and apply the stopping
    rules. Returns the robots that iterate on."""
    sub = batch if len(idx) == len(batch.x0) else take(batch, idx)
    lo, hi = batch.u_lower, batch.u_upper
    base = it.inputs[idx]
    alpha = np.ones(len(idx))
    halvings = np.zeros(len(idx), dtype=np.intp)
    trial = np.clip(base + step, lo, hi)
    states, sums = rollout_sums(sub.x0, trial, batch.dt)
    trial_cost = cost_parts(sub, trial, states).total
    merit = it.cost[idx]
    threshold = merit + 1e-12 * (1.0 + np.abs(merit))
    while options.line_search:
        redo = np.flatnonzero((trial_cost > threshold) & (halvings < options.max_backtracks))
        if not len(redo):
            break
        alpha[redo] *= 0.5
        halvings[redo] += 1
        again = np.clip(base[redo] + alpha[redo, None, None] * step[redo], lo, hi)
        part = sub if len(redo) == len(idx) else take(sub, redo)
        again_states, again_sums = rollout_sums(part.x0, again, batch.dt)
        trial[redo], states[redo], sums[redo] = again, again_states, again_sums
        trial_cost[redo] = cost_parts(part, again, again_states).total

    largest = np.abs(step).max(axis=(1, 2)) * alpha
    decrease = (merit - trial_cost) / (np.abs(trial_cost) + COST_FLOOR)
    accepted = trial_cost <= threshold if options.line_search else np.ones(len(idx), bool)
    still: list[int] = []
    for k, r in enumerate(idx.tolist()):
        backtracks[r] += int(halvings[k])
        if not accepted[k]:
            # No decrease along the step: keep the iterate; the next QP has the new
            # multipliers' curvature. Two rejections in a row end the solve.
            rejected[r] += 1
            if rejected[r] < 2 and iteration + 1 < limit[r]:
                still.append(r)
            continue
        rejected[r] = 0
        if largest[k] <= options.step_tolerance:
            status[r] = SolveStatus.CONVERGED
        elif iteration + 1 >= limit[r]:
            pass
        elif iteration + 1 >= budget[r] and decrease[k] < options.transient_decrease:
            pass  # the budget is spent and the iterate no longer moves much
        else:
            still.append(r)
    taken = np.flatnonzero(accepted)
    rows = idx[taken]
    it.inputs[rows], it.states[rows] = trial[taken], states[taken]
    it.sums[rows], it.cost[rows] = sums[taken], trial_cost[taken]
    iterating = set(still)
    going = [k for k in taken.tolist() if int(idx[k]) in iterating]  # relinearise these
    if len(going):
        it.sens[idx[going]] = sensitivities(sums[going], batch.horizon_steps, batch.dt)
    return np.array(sorted(still), dtype=np.intp)


def _solutions(
    batch: HorizonProblem,
    problems: list[HorizonProblem],
    warms: list[WarmStart | None],
    it: _Iterates,
    mult: Array | None,
    duals: Array,
    full: QPLayout,
    counts: list[list],
    failed: dict[int, MPCSolution],
    elapsed: float,
) -> list[MPCSolution]:
    """The batch's :class:`MPCSolution` objects, in order: its plans with their
    diagnostics and shifted warm starts, or the fallback of a robot in ``failed``."""
    status, iterations, qp_iterations, backtracks = counts
    n = batch.horizon_steps
    shift = full.dual_shift
    parts = cost_parts(batch, it.inputs, it.states)
    scored = evaluations(batch, it.inputs, it.states, parts)
    next_inputs = it.inputs.reshape(len(problems), -1)[:, shift[: 2 * n]].reshape(-1, n, 2)
    next_mult = None if mult is None else mult[:, shift[1 : 2 * n : 2] // 2]
    next_duals = duals[:, shift]
    out = []
    for r in range(len(problems)):
        if r in failed:
            out.append(failed[r])
            continue
        plan = it.inputs[r].copy()
        out.append(
            MPCSolution(
                u=plan[0].copy(),
                inputs=plan,
                states=scored[r].states,
                status=status[r],
                evaluation=scored[r],
                iterations=iterations[r],
                solve_time=elapsed,
                warm_start=WarmStart(
                    inputs=next_inputs[r],
                    multipliers=None if next_mult is None else next_mult[r],
                    qp_duals=next_duals[r],
                ),
                info={
                    "qp_iterations": float(qp_iterations[r]),
                    "backtracks": float(backtracks[r]),
                },
            )
        )
    return out
