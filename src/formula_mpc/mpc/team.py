"""A team's MPC-CLF problems solved in one batch, with the answers of one-by-one solves.

Every robot solves its own horizon problem (distributed MPC); when one computer runs a
whole team (``simulate(..., team_step=True)``), most of a solve's time is Python and numpy
overhead on small arrays (about 50 numpy calls of a few microseconds per SQP iteration),
not arithmetic. :func:`solve_sqp_team` runs :func:`~formula_mpc.mpc.sqp.solve_sqp`'s
iteration for ``B`` robots in lockstep: the rollouts, sensitivities, QP assembly and merit
evaluations are each one numpy call over the batch, the QPs are solved one by one by
daqp, and every robot keeps its own iteration count, line search and stopping rule.

Each robot's plan is that of :func:`~formula_mpc.mpc.sqp.solve_sqp` on its own problem:
the batched calls do, element by element, the arithmetic of the single ones
(``tests/test_mpc_team.py`` compares plans, warm starts and diagnostics bit for bit, in
closed loop and on instances with every iteration setting and with failing QPs).
Problems the batch does not cover (a cold start, MPC-CBF rows, a tracking cost,
non-finite data, or data that differ from the first problem's in their weights, bounds
or horizon) are solved one by one with :func:`~formula_mpc.mpc.sqp.solve_sqp`.
"""

from __future__ import annotations

from collections.abc import Sequence
from time import perf_counter

import numpy as np
from numpy.typing import NDArray

from formula_mpc.mpc.model import _operators, project_inputs
from formula_mpc.mpc.problem import (
    CostParts,
    HorizonProblem,
    _max,
    _sum,
    _zeros,
    all_finite,
    evaluate,
)
from formula_mpc.mpc.solution import MPCSolution, SolveStatus, WarmStart, fallback_solution
from formula_mpc.mpc.sqp import (
    COST_FLOOR,
    CondensedQP,
    SQPOptions,
    _layout_of,
    solve_qp,
    solve_sqp,
)

Array = NDArray[np.float64]
Index = NDArray[np.intp]


def _rollout_sums(x0: Array, inputs: Array, dt: float) -> tuple[Array, Array]:
    """``model.rollout_sums`` over a batch: ``x0`` ``(B, 4)``, ``inputs`` ``(B, H, 2)``.

    Returns:
        ``(states, sums)`` of shapes ``(B, H + 1, 4)`` and ``(B, 2 H + 1, 4)``.
    """
    batch, n = inputs.shape[:2]
    ops = _operators(n, dt)
    fine = ops.to_grid @ inputs  # (B, 2 H + 1, 2)
    fine += x0[:, None, 3:1:-1]
    grid = np.empty((batch, fine.shape[1], 4))
    np.cos(fine[..., 1], out=grid[..., 0])
    np.sin(fine[..., 1], out=grid[..., 1])
    np.multiply(fine[..., :1], grid[..., :2], out=grid[..., 2:])
    sums = ops.simpson @ grid
    states = np.empty((batch, n + 1, 4))
    np.add(sums[:, : n + 1, 2:], x0[:, None, :2], out=states[..., :2])
    states[..., 2:] = fine[:, ::2, ::-1]
    return states, sums


def _sensitivities(sums: Array, n: int, dt: float) -> Array:
    """``model.sensitivities`` over a batch: ``sums`` ``(B, 2 H + 1, 4)`` to ``S`` of shape
    ``(B, H + 1, 4, 2 H)``."""
    ops = _operators(n, dt)
    csum = sums.view(complex)  # (B, 2 H + 1, 2)
    chain = csum[:, : n + 1] * ops.chain_factor
    grad = chain[:, :, None, :] - (chain[:, 1:] - csum[:, n + 1 :] * ops.direct_factor)[:, None]
    grad *= ops.lower
    sens = np.empty((len(sums), *ops.sens_template.shape))
    sens[:] = ops.sens_template
    sens[:, :, 0] = grad.real
    sens[:, :, 1] = grad.imag
    return sens.reshape(len(sums), n + 1, 4, 2 * n)


class _Team:
    """The batch's shared data: what every covered problem has in common."""

    def __init__(self, problems: Sequence[HorizonProblem]) -> None:
        first = problems[0]
        assert first.clf is not None
        self.n = first.horizon_steps
        self.dt = first.dt
        self.clf = first.clf
        self.weights = first.input_weights
        self.effort_diagonal = first.effort_diagonal
        self.u_lower, self.u_upper = first.u_lower, first.u_upper
        self.layout = _layout_of(first)
        self.x0 = np.array([p.x0 for p in problems])
        self.x_ref = np.array([p.x_ref for p in problems])
        self.v_lower = np.array([p.v_lower for p in problems])
        self.v_upper = np.array([p.v_upper for p in problems])

    def costs(self, rows: Index, inputs: Array, states: Array) -> tuple[Array, Array, Array]:
        """``problem.cost_parts`` of robots ``rows``: efforts ``(b,)``, slack costs ``(b,)``
        and CLF slacks ``(b, H)`` (the merit is ``effort + 0.0 + slack cost``)."""
        clf = self.clf
        err = states - self.x_ref[rows]
        lyap = (err * err) @ clf.error_weights  # (b, H + 1)
        slack = np.maximum(lyap[:, 1:] - clf.decay * lyap[:, :-1], 0.0)
        squares = _sum(inputs * inputs, 1)  # (b, 2)
        sums = _sum(slack, 1)
        effort, slack_cost = np.empty(len(rows)), np.empty(len(rows))
        for r in range(len(rows)):  # the dot products of cost_parts, robot by robot
            effort[r] = self.dt * float(squares[r] @ self.weights)
            slack_cost[r] = float(
                clf.slack_weight * sums[r] + clf.slack_quadratic_weight * (slack[r] @ slack[r])
            )
        return effort, slack_cost, slack

    def qps(
        self, rows: Index, inputs: Array, states: Array, sens: Array, mult: Array, mode: str
    ) -> tuple[Array, Array, Array, Array, Array]:
        """``sqp.build_qp`` for robots ``rows`` (CLF rows, speed rows, no CBF rows).

        Returns:
            ``(P, q, A, lower, upper)`` of shapes ``(b, 2H, 2H)``, ``(b, 2H)``,
            ``(b, 2H, 2H)``, ``(b, 4H)``, ``(b, 4H)``.
        """
        n, clf, layout = self.n, self.clf, self.layout
        nu, b = 2 * n, len(rows)
        P = np.empty((b, nu, nu))
        if mode != "none":
            mu = np.maximum(mult, 0.0)
            if mode == "lagrangian":
                mu[:, :-1] -= clf.decay * mu[:, 1:]
                np.maximum(mu, 0.0, out=mu)
            elif mode != "rows":
                raise ValueError(f"unknown CLF curvature mode {mode!r}")
            mu *= 2.0
            root = np.sqrt(mu[:, :, None] * clf.error_weights)  # (b, H, 4)
            weighted = (sens[:, 1:] * root[..., None]).reshape(b, -1, nu)
            np.matmul(weighted.transpose(0, 2, 1), weighted, out=P)
        else:
            P[...] = 0.0
        P.reshape(b, -1)[:, :: nu + 1] += self.effort_diagonal
        q = self.effort_diagonal * inputs.reshape(b, -1)
        size = nu + 2 * n
        lower, upper = np.empty((b, size)), np.empty((b, size))
        lower[:, nu:] = layout.lower[nu:]
        np.subtract(self.u_lower, inputs, out=lower[:, :nu].reshape(b, n, 2))
        np.subtract(self.u_upper, inputs, out=upper[:, :nu].reshape(b, n, 2))
        A = np.empty((b, 2 * n, nu))
        err = states - self.x_ref[rows]
        we = err * clf.error_weights
        lyap = _sum(we * err, axis=2)
        grad = (we[:, :, None, :] @ sens)[:, :, 0]  # (b, H + 1, 2 H)
        jac = A[:, :n]
        np.multiply(grad[:, :-1], clf.decay, out=jac)
        np.subtract(grad[:, 1:], jac, out=jac)
        jac *= 2.0 * layout.clf_scale
        rhs = upper[:, nu : nu + n]
        np.multiply(lyap[:, :-1], clf.decay, out=rhs)
        rhs -= lyap[:, 1:]
        rhs *= layout.clf_scale
        A[:, n:] = sens[:, 1:, 3]
        speed = states[:, 1:, 3]
        np.subtract(self.v_lower[rows], speed, out=lower[:, nu + n :])
        np.subtract(self.v_upper[rows], speed, out=upper[:, nu + n :])
        return P, q, A, lower, upper


def _batchable(problem: HorizonProblem, warm: WarmStart | None, first: HorizonProblem) -> bool:
    """Whether ``problem`` can join a batch led by ``first`` (module docstring)."""
    clf, lead = problem.clf, first.clf
    n = problem.horizon_steps
    if clf is None or lead is None or problem.cbf is not None or problem.has_tracking:
        return False
    if warm is None or np.shape(warm.inputs) != (n, 2) or n != first.horizon_steps:
        return False
    same = (
        problem.dt == first.dt
        and clf.decay == lead.decay
        and clf.slack_weight == lead.slack_weight
        and clf.slack_quadratic_weight == lead.slack_quadratic_weight
        and np.array_equal(clf.error_weights, lead.error_weights)
        and np.array_equal(problem.input_weights, first.input_weights)
        and np.array_equal(problem.u_lower, first.u_lower)
        and np.array_equal(problem.u_upper, first.u_upper)
    )
    return same and problem.is_finite(warm.arrays())


def solve_sqp_team(
    problems: Sequence[HorizonProblem],
    warms: Sequence[WarmStart | None],
    options: SQPOptions,
) -> list[MPCSolution]:
    """:func:`~formula_mpc.mpc.sqp.solve_sqp` for every robot of a team, batched.

    Args:
        problems: One MPC-CLF problem per robot.
        warms: Their warm starts (``None`` for a cold start), in the same order.
        options: Iteration settings, shared by the team.

    Returns:
        One :class:`~formula_mpc.mpc.solution.MPCSolution` per robot, in order. A batched
        robot's ``solve_time`` is the batch's time divided by its size (one whose QP
        failed reports the time from the batch's start to its fallback).
    """
    if len(problems) != len(warms):
        raise ValueError(f"{len(problems)} problems but {len(warms)} warm starts")
    out: list[MPCSolution | None] = [None] * len(problems)
    members: list[int] = []
    for i, (problem, warm) in enumerate(zip(problems, warms, strict=True)):
        lead = problems[members[0]] if members else problem
        if _batchable(problem, warm, lead):
            members.append(i)
        else:
            out[i] = solve_sqp(problem, warm, options)
    if len(members) == 1:
        out[members[0]] = solve_sqp(problems[members[0]], warms[members[0]], options)
    elif members:
        solved = _solve_batch([problems[i] for i in members], [warms[i] for i in members], options)
        for i, solution in zip(members, solved, strict=True):
            out[i] = solution
    assert all(s is not None for s in out)
    return out  # type: ignore[return-value]


def _merit(effort: Array, slack_cost: Array) -> Array:
    """``CostParts.total`` of a batch: ``effort + tracking + slack cost`` (no tracking)."""
    return effort + 0.0 + slack_cost


def _solve_batch(
    problems: list[HorizonProblem], warms: list[WarmStart | None], options: SQPOptions
) -> list[MPCSolution]:
    """The lockstep iteration of :func:`solve_sqp_team` (every problem batchable, warm)."""
    started = perf_counter()
    team = _Team(problems)
    n, dt, b = team.n, team.dt, len(problems)
    lo, hi = team.u_lower, team.u_upper
    layout = team.layout
    inputs = np.empty((b, n, 2))
    mult = np.zeros((b, n))
    duals: list[Array | None] = []
    for r, (p, warm) in enumerate(zip(problems, warms, strict=True)):
        assert warm is not None
        guess = np.asarray(warm.inputs, dtype=float)
        inputs[r] = project_inputs(p.x0, guess, lo, hi, p.v_lower, p.v_upper, dt)
        if warm.multipliers is not None and len(warm.multipliers) == n:
            mult[r] = warm.multipliers
        duals.append(warm.qp_duals)
    budget = options.max_iterations
    limit = budget + options.transient_iterations

    everyone = np.arange(b)
    states, sums = _rollout_sums(team.x0, inputs, dt)
    sens = _sensitivities(sums, n, dt)
    effort, slack_cost, slack = team.costs(everyone, inputs, states)
    cost = _merit(effort, slack_cost)
    status = [SolveStatus.ITERATION_LIMIT] * b
    iterations, qp_iterations, backtracks, rejected = [0] * b, [0] * b, [0] * b, [0] * b
    failed: dict[int, MPCSolution] = {}

    def fail(r: int) -> None:
        failed[r] = fallback_solution(
            problems[r],
            warms[r],
            SolveStatus.SOLVER_FAILED,
            started,
            perf_counter(),
            iterations[r],
        )

    active = list(range(b))
    for iteration in range(limit):
        if not active:
            break
        rows = np.array(active, dtype=np.intp)
        P, q, A, lower, upper = team.qps(
            rows, inputs[rows], states[rows], sens[rows], mult[rows], options.clf_curvature
        )
        finite = np.isfinite(
            _sum(P.reshape(len(rows), -1), 1)
            + _sum(q, 1)
            + _sum(A.reshape(len(rows), -1), 1)
            + _sum(lower, 1)
            + _sum(upper, 1)
        )
        steps: dict[int, Array] = {}
        for k, r in enumerate(active):
            if not finite[k]:
                fail(r)
                continue
            qp = CondensedQP(
                P=P[k],
                q=q[k],
                A=A[k],
                lower=lower[k],
                upper=upper[k],
                sense=layout.sense,
                soft_linear=layout.soft_linear,
                soft_rho=layout.soft_rho,
                clf_rows=slice(0, n),
                has_soft_rows=True,
                clf_scale=layout.clf_scale,
            )
            start = duals[r]
            z, lam, exitflag, qp_iters = solve_qp(qp, options.qp_tolerance, start)
            iterations[r] += 1
            qp_iterations[r] += qp_iters
            if exitflag < 1 or not all_finite(z):
                if iteration == 0:
                    fail(r)
                continue  # a later iteration: keep the iterate (solve_sqp's break)
            mult[r] = np.maximum(lam[2 * n : 3 * n], 0.0)
            mult[r] *= layout.clf_scale
            duals[r] = lam
            steps[r] = z.reshape(n, 2)
        if not steps:
            break

        # Line search on the merit, batched over the robots that took a step.
        moving = list(steps)
        idx = np.array(moving, dtype=np.intp)
        trial = np.empty((len(moving), n, 2))
        for k, r in enumerate(moving):
            np.add(inputs[r], steps[r], out=trial[k])
        np.maximum(trial, lo, out=trial)
        np.minimum(trial, hi, out=trial)
        trial_states, trial_sums = _rollout_sums(team.x0[idx], trial, dt)
        t_effort, t_slack_cost, t_slack = team.costs(idx, trial, trial_states)
        trial_cost = _merit(t_effort, t_slack_cost)
        threshold = cost[idx] + 1e-12 * (1.0 + np.abs(cost[idx]))
        alpha = np.ones(len(moving))
        halvings = np.zeros(len(moving), dtype=np.intp)
        while options.line_search:
            redo = np.flatnonzero((trial_cost > threshold) & (halvings < options.max_backtracks))
            if not len(redo):
                break
            alpha[redo] *= 0.5
            halvings[redo] += 1
            again = np.empty((len(redo), n, 2))
            for j, k in enumerate(redo):
                np.multiply(alpha[k], steps[moving[k]], out=again[j])
                again[j] += inputs[moving[k]]
            np.maximum(again, lo, out=again)
            np.minimum(again, hi, out=again)
            sub = idx[redo]
            again_states, again_sums = _rollout_sums(team.x0[sub], again, dt)
            a_effort, a_slack_cost, a_slack = team.costs(sub, again, again_states)
            trial[redo], trial_states[redo], trial_sums[redo] = again, again_states, again_sums
            t_effort[redo], t_slack_cost[redo], t_slack[redo] = a_effort, a_slack_cost, a_slack
            trial_cost[redo] = _merit(a_effort, a_slack_cost)

        still: list[int] = []
        moved: list[int] = []
        for k, r in enumerate(moving):
            if options.line_search:
                backtracks[r] += int(halvings[k])
                if trial_cost[k] > threshold[k]:
                    # No decrease along the step: keep the iterate; the next QP has the new
                    # multipliers' curvature. Two rejections in a row end the solve.
                    rejected[r] += 1
                    if rejected[r] < 2:
                        still.append(r)
                    continue
            rejected[r] = 0
            decrease = (cost[r] - trial_cost[k]) / (abs(trial_cost[k]) + COST_FLOOR)
            inputs[r], states[r], sums[r] = trial[k], trial_states[k], trial_sums[k]
            effort[r], slack_cost[r], slack[r] = t_effort[k], t_slack_cost[k], t_slack[k]
            cost[r] = trial_cost[k]
            if alpha[k] * float(_max(np.abs(steps[r]), axis=None)) <= options.step_tolerance:
                status[r] = SolveStatus.CONVERGED
                continue
            if iteration + 1 >= budget and decrease < options.transient_decrease:
                continue  # the budget is spent and the iterate no longer moves much
            still.append(r)
            moved.append(r)
        if iteration + 1 < limit and moved:
            take = np.array(moved, dtype=np.intp)
            sens[take] = _sensitivities(sums[take], n, dt)
        active = sorted(still)

    elapsed = (perf_counter() - started) / b
    step_shift = layout.dual_shift[: 2 * n]
    solutions = []
    for r, problem in enumerate(problems):
        if r in failed:
            solutions.append(failed[r])
            continue
        plan = inputs[r].copy()
        parts = CostParts(
            float(effort[r]), 0.0, float(slack_cost[r]), slack[r].copy(), _zeros(n, 0)
        )
        current = evaluate(problem, plan, states[r].copy(), parts)
        lam = duals[r]
        solutions.append(
            MPCSolution(
                u=plan[0].copy(),
                inputs=plan,
                states=current.states,
                status=status[r],
                evaluation=current,
                iterations=iterations[r],
                solve_time=elapsed,
                warm_start=WarmStart(
                    inputs=plan.reshape(-1)[step_shift].reshape(n, 2),
                    multipliers=mult[r][step_shift[1::2] // 2],
                    qp_duals=None if lam is None else lam[layout.dual_shift],
                ),
                info={
                    "qp_iterations": float(qp_iterations[r]),
                    "backtracks": float(backtracks[r]),
                },
            )
        )
    return solutions
