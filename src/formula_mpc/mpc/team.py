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
or horizon) are solved one by one (:func:`solve_alone`: with
:func:`~formula_mpc.mpc.sqp.solve_sqp`, or as a batch of their own where they can lead
one).

With ``SQPOptions.kernels == "numba"`` the batch runs on the compiled kernels instead
(``compiled.py``; the same iteration, equal to this one up to round-off), and a robot in
a team gets the bits of its compiled solve alone.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from time import perf_counter

import numpy as np
from numpy.typing import NDArray

from formula_mpc.mpc.batch import input_box, qp_buffer, qp_steps, solutions, stacked
from formula_mpc.mpc.model import (
    _operators,
    position_sensitivities,
    project_inputs,
    rollout_sums,
)
from formula_mpc.mpc.problem import (
    HorizonProblem,
    _max,
    _sum,
    all_finite,
    bound_violations,
)
from formula_mpc.mpc.qp import warm_sense
from formula_mpc.mpc.solution import MPCSolution, SolveStatus, WarmStart, fallback_solution
from formula_mpc.mpc.sqp import COST_FLOOR, SQPOptions, _layout_of, solve_sqp

Array = NDArray[np.float64]
Index = NDArray[np.intp]


def _position_sensitivities(
    sums: Array, n: int, dt: float, out: Array, rows: Index | None = None
) -> None:
    """Write the position rows of ``S`` (``model.position_sensitivities``) into ``out``.

    Args:
        sums: ``model.rollout_sums`` of the robots, shape ``(b, 2 H + 1, 4)``.
        n: Horizon ``H``.
        dt: Step [s].
        out: Sensitivities, shape ``(B, H + 1, 4, H, 2)``; the heading and speed rows (the
            template's constants) are left as they are.
        rows: The robots' rows of ``out`` (``None``: all ``B = b`` of them).
    """
    if rows is None:
        position_sensitivities(sums, n, dt, out[:, :, :2])
    else:
        grad = np.empty((sums.shape[0], n + 1, 2, n, 2))
        position_sensitivities(sums, n, dt, grad)
        out[rows, :, :2] = grad


class _Team:
    """The batch's shared data: what every covered problem has in common."""

    def __init__(self, problems: Sequence[HorizonProblem]) -> None:
        first = problems[0]
        assert first.clf is not None
        self.n = first.horizon_steps
        self.dt = first.dt
        self.clf = first.clf
        self.weights_column = first.input_weights[:, None]  # (2, 1), for stacked matmuls
        self.effort_diagonal = first.effort_diagonal
        self.u_lower, self.u_upper = first.u_lower, first.u_upper
        self.layout = _layout_of(first)
        self.x0 = np.array([p.x0 for p in problems])
        self.x_ref = np.array([p.x_ref for p in problems])
        self.v_bounds = np.array([(p.v_lower, p.v_upper) for p in problems])  # (B, 2, H)
        self.v_lower, self.v_upper = self.v_bounds[:, 0], self.v_bounds[:, 1]
        self.u_box = input_box(first.u_lower, first.u_upper, self.n)

    def costs(self, rows: Index, inputs: Array, states: Array) -> tuple[Array, Array, Array]:
        """``problem.cost_parts`` of robots ``rows``: efforts ``(b,)``, slack costs ``(b,)``
        and CLF slacks ``(b, H)`` (the merit is ``effort + 0.0 + slack cost``).

        The dot products of ``cost_parts`` are stacked ``matmul`` calls, which give each
        robot's product bit for bit (a 2-vector or a horizon-long one)."""
        clf = self.clf
        err = states - self.x_ref[rows]
        lyap = (err * err) @ clf.error_weights  # (b, H + 1)
        slack = np.maximum(lyap[:, 1:] - clf.decay * lyap[:, :-1], 0.0)
        squares = _sum(inputs * inputs, 1)  # (b, 2)
        sums = _sum(slack, 1)
        effort = (squares[:, None, :] @ self.weights_column)[:, 0, 0]
        effort *= self.dt
        quadratic = (slack[:, None, :] @ slack[:, :, None])[:, 0, 0]
        slack_cost = clf.slack_weight * sums
        slack_cost += clf.slack_quadratic_weight * quadratic
        return effort, slack_cost, slack

    def qps(
        self,
        rows: Index | None,
        inputs: Array,
        states: Array,
        sens: Array,
        mult: Array,
        mode: str,
    ) -> tuple[Array, Array, Array, Array, Array, Array]:
        """``sqp.build_qp`` for robots ``rows`` (``None``: all; CLF rows, speed rows, no
        CBF rows), each robot's numbers in one row of a buffer as ``build_qp`` lays them
        out (``P``, ``q``, ``A``, ``lower``, ``upper``), so that one sum per robot checks
        them for NaN and inf (``CondensedQP.is_finite``).

        Returns:
            ``(P, q, A, lower, upper, buffer)`` of shapes ``(b, 2H, 2H)``, ``(b, 2H)``,
            ``(b, 2H, 2H)``, ``(b, 4H)``, ``(b, 4H)`` (views) and ``(b, 8 H^2 + 10 H)``.
        """
        n, clf, layout = self.n, self.clf, self.layout
        nu, b = 2 * n, len(inputs)
        P, q, A, bounds, buffer = qp_buffer(b, n)
        lower, upper = bounds[:, 0], bounds[:, 1]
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
        np.multiply(self.effort_diagonal, inputs.reshape(b, -1), out=q)
        # Input box of the step: u_lower - u and u_upper - u in one call.
        np.subtract(self.u_box, inputs.reshape(b, 1, nu), out=bounds[:, :, :nu])
        lower[:, nu : nu + n] = layout.lower[nu : nu + n]
        x_ref = self.x_ref if rows is None else self.x_ref[rows]
        err = states - x_ref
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
        # Speed rows: v_lower - v_k and v_upper - v_k in one call.
        v_bounds = self.v_bounds if rows is None else self.v_bounds[rows]
        np.subtract(v_bounds, states[:, None, 1:, 3], out=bounds[:, :, nu + n :])
        return P, q, A, lower, upper, buffer


def _clip(inputs: Array, box: Array, out: Array) -> None:
    """``np.minimum(np.maximum(inputs, u_lower), u_upper)`` into ``out`` (may be ``inputs``),
    with ``box = _Team.u_box``; ``inputs`` and ``out`` of shape ``(b, H, 2)``, contiguous."""
    if not out.flags.c_contiguous:  # a reshape would copy, and the result not land in out
        raise ValueError("_clip needs a contiguous out")
    flat = out.reshape(len(out), -1)
    np.maximum(inputs.reshape(len(inputs), -1), box[0], out=flat)
    np.minimum(flat, box[1], out=flat)


def _shared_finite(problem: HorizonProblem) -> bool:
    """Whether the data a batch shares with its first problem are finite."""
    clf = problem.clf
    assert clf is not None
    return all_finite(
        problem.u_lower,
        problem.u_upper,
        problem.input_weights,
        problem.tracking_weights,
        clf.error_weights,
        extra=problem.dt + clf.decay,
    )


def _same(a: Array, b: Array) -> bool:
    """``np.array_equal``, at the cost of an identity test for the builders' memoised arrays."""
    return a is b or np.array_equal(a, b)


def _batchable(problem: HorizonProblem, warm: WarmStart | None, first: HorizonProblem) -> bool:
    """Whether ``problem`` can join a batch led by ``first`` (module docstring), apart from
    the finiteness of its own data (checked for the whole batch in :func:`solve_sqp_team`)."""
    clf, lead = problem.clf, first.clf
    n = problem.horizon_steps
    if clf is None or lead is None or problem.cbf is not None:
        return False
    if warm is None or np.shape(warm.inputs) != (n, 2) or n != first.horizon_steps:
        return False
    if problem.tracking_weights is not first.tracking_weights and problem.has_tracking:
        return False
    return (
        problem.dt == first.dt
        and clf.decay == lead.decay
        and clf.slack_weight == lead.slack_weight
        and clf.slack_quadratic_weight == lead.slack_quadratic_weight
        and _same(clf.error_weights, lead.error_weights)
        and _same(problem.input_weights, first.input_weights)
        and _same(problem.u_lower, first.u_lower)
        and _same(problem.u_upper, first.u_upper)
    )


def _own_arrays(problem: HorizonProblem, warm: WarmStart) -> list[Array]:
    """The arrays of a batched problem and its warm start that are its own (not shared)."""
    return [problem.x0, problem.x_ref, problem.v_lower, problem.v_upper, *warm.arrays()]


def solve_sqp_team(
    problems: Sequence[HorizonProblem],
    warms: Sequence[WarmStart | None],
    options: SQPOptions,
) -> list[MPCSolution]:
    """:func:`~formula_mpc.mpc.sqp.solve_sqp` for every robot of a team, batched.

    With ``options.kernels == "numba"`` the batch runs on the compiled kernels
    (:func:`formula_mpc.mpc.compiled.solve_batch`), and so does each problem that cannot
    join it but could lead a batch of its own (:func:`solve_alone`).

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
        if members:
            joins = _batchable(problem, warm, problems[members[0]])
        else:  # the batch's first problem: its shared data decide for the others
            joins = _can_lead(problem, warm)
        if joins:
            members.append(i)
        else:
            out[i] = solve_alone(problem, warm, options)
    own = [_own_arrays(problems[i], warms[i]) for i in members]  # type: ignore[arg-type]
    if own and not all_finite(*(a for arrays in own for a in arrays)):  # rare: find which
        finite = [all_finite(*arrays) for arrays in own]
        for i, ok in zip(list(members), finite, strict=True):
            if not ok:
                members.remove(i)
                out[i] = solve_sqp(problems[i], warms[i], options)
    if len(members) == 1 and options.kernels == "numpy":  # alone is faster in numpy
        out[members[0]] = solve_sqp(problems[members[0]], warms[members[0]], options)
    elif members:
        solve = _solve_batch if options.kernels == "numpy" else _compiled_batch()
        solved = solve([problems[i] for i in members], [warms[i] for i in members], options)
        for i, solution in zip(members, solved, strict=True):
            out[i] = solution
    assert all(s is not None for s in out)
    return out  # type: ignore[return-value]


def solve_alone(
    problem: HorizonProblem, warm: WarmStart | None, options: SQPOptions
) -> MPCSolution:
    """One robot's solve, as :func:`solve_sqp_team` would give it in a team of one: on the
    compiled kernels where ``options.kernels == "numba"`` and the problem could lead a
    batch (warm, plain MPC-CLF, finite), else :func:`~formula_mpc.mpc.sqp.solve_sqp`."""
    if (
        options.kernels == "numba"
        and _can_lead(problem, warm)
        and all_finite(*_own_arrays(problem, warm))  # type: ignore[arg-type]
    ):
        return _compiled_batch()([problem], [warm], options)[0]
    return solve_sqp(problem, warm, options)


def _can_lead(problem: HorizonProblem, warm: WarmStart | None) -> bool:
    """Whether ``problem`` can be a batch's first (its shared data decide for the others)."""
    return (
        _batchable(problem, warm, problem) and not problem.has_tracking and _shared_finite(problem)
    )


def _compiled_batch() -> Callable[
    [list[HorizonProblem], list[WarmStart | None], SQPOptions], list[MPCSolution]
]:
    """:func:`formula_mpc.mpc.compiled.solve_batch`, imported on first use (it imports
    numba)."""
    from formula_mpc.mpc import compiled

    return compiled.solve_batch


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
    nu = 2 * n
    lo, hi = team.u_lower, team.u_upper
    layout = team.layout
    size = len(layout.sense)
    soft = (layout.soft_rho, layout.soft_linear)
    inputs = np.empty((b, n, 2))
    guesses = np.array([warm.inputs for warm in warms], dtype=float)  # type: ignore[union-attr]
    # The warm starts' multipliers and active sets (zero: none), then the QPs'.
    mult = stacked([warm.multipliers for warm in warms], n)  # type: ignore[union-attr]
    duals = stacked([warm.qp_duals for warm in warms], size)  # type: ignore[union-attr]
    # model.project_inputs for the batch: the box, then the speed band where it is left.
    _clip(guesses, team.u_box, inputs)
    speeds = team.x0[:, 3:] + dt * np.add.accumulate(inputs[:, :, 0], axis=1)
    inside = ((speeds >= team.v_lower) & (speeds <= team.v_upper)).all(axis=1)
    for r in np.flatnonzero(~inside):
        p = problems[r]
        inputs[r] = project_inputs(p.x0, guesses[r], lo, hi, p.v_lower, p.v_upper, dt)
    budget = options.max_iterations
    limit = budget + options.transient_iterations

    ops = _operators(n, dt)
    everyone = np.arange(b)
    states, sums = rollout_sums(team.x0, inputs, dt)
    sens5 = np.empty((b, *ops.sens_template.shape))  # (b, H + 1, 4, H, 2)
    sens5[:] = ops.sens_template
    _position_sensitivities(sums, n, dt, sens5)
    sens = sens5.reshape(b, n + 1, 4, nu)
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
        if len(active) == b:  # everyone: no copies
            rows = everyone
            P, q, A, lower, upper, buffer = team.qps(
                None, inputs, states, sens, mult, options.clf_curvature
            )
        else:
            rows = np.array(active, dtype=np.intp)
            P, q, A, lower, upper, buffer = team.qps(
                rows, inputs[rows], states[rows], sens[rows], mult[rows], options.clf_curvature
            )
        finite = np.isfinite(_sum(buffer, 1))  # CondensedQP.is_finite, robot by robot
        sense = warm_sense(layout.sense, duals[rows])  # every robot's flags at once
        moving: list[int] = []  # robots with a step, and their steps and multipliers
        steps = np.empty((len(rows), nu))
        lams = np.empty((len(rows), size))
        qps, counts = (P, q, A, lower, upper), (iterations, qp_iterations)
        tolerance = options.qp_tolerance
        for _, r, z, lam in qp_steps(
            active, qps, finite, sense, soft, tolerance, iteration == 0, counts, fail
        ):
            steps[len(moving)] = z
            lams[len(moving)] = lam
            moving.append(r)
        if not moving:
            break
        idx = np.array(moving, dtype=np.intp)
        lams = lams[: len(moving)]
        new_mult = np.maximum(lams[:, nu : nu + n], 0.0)
        new_mult *= layout.clf_scale
        mult[idx] = new_mult
        duals[idx] = lams
        step = steps[: len(moving)].reshape(-1, n, 2)

        # Line search on the merit, batched over the robots that took a step.
        trial = inputs[idx] + step
        _clip(trial, team.u_box, trial)
        trial_states, trial_sums = rollout_sums(team.x0[idx], trial, dt)
        t_effort, t_slack_cost, t_slack = team.costs(idx, trial, trial_states)
        trial_cost = _merit(t_effort, t_slack_cost)
        merit = cost[idx]  # the iterates' merits
        threshold = merit + 1e-12 * (1.0 + np.abs(merit))
        # The per-robot decisions in Python floats (the same values as the arrays').
        before, after, limits = merit.tolist(), trial_cost.tolist(), threshold.tolist()
        scales, halved = [1.0] * len(moving), [0] * len(moving)  # step fractions, halvings
        if options.line_search and any(a > t for a, t in zip(after, limits, strict=True)):
            alpha = np.ones(len(moving))
            halvings = np.zeros(len(moving), dtype=np.intp)
            while True:
                redo = np.flatnonzero(
                    (trial_cost > threshold) & (halvings < options.max_backtracks)
                )
                if not len(redo):
                    break
                alpha[redo] *= 0.5
                halvings[redo] += 1
                again = alpha[redo, None, None] * step[redo]
                again += inputs[idx[redo]]
                _clip(again, team.u_box, again)
                sub = idx[redo]
                again_states, again_sums = rollout_sums(team.x0[sub], again, dt)
                a_effort, a_slack_cost, a_slack = team.costs(sub, again, again_states)
                trial[redo], trial_states[redo], trial_sums[redo] = again, again_states, again_sums
                t_effort[redo], t_slack_cost[redo], t_slack[redo] = a_effort, a_slack_cost, a_slack
                trial_cost[redo] = _merit(a_effort, a_slack_cost)
            after, scales, halved = trial_cost.tolist(), alpha.tolist(), halvings.tolist()

        still: list[int] = []
        moved: list[int] = []  # rows of the accepted steps in the trial arrays
        largest = _max(np.abs(step).reshape(len(moving), -1), axis=1).tolist()
        for k, r in enumerate(moving):
            if options.line_search:
                backtracks[r] += halved[k]
                if after[k] > limits[k]:
                    # No decrease along the step: keep the iterate; the next QP has the new
                    # multipliers' curvature. Two rejections in a row end the solve.
                    rejected[r] += 1
                    if rejected[r] < 2:
                        still.append(r)
                    continue
            rejected[r] = 0
            decrease = (before[k] - after[k]) / (abs(after[k]) + COST_FLOOR)
            moved.append(k)
            if scales[k] * largest[k] <= options.step_tolerance:
                status[r] = SolveStatus.CONVERGED
                continue
            if iteration + 1 >= budget and decrease < options.transient_decrease:
                continue  # the budget is spent and the iterate no longer moves much
            still.append(r)
        if moved:
            take = idx[moved]
            inputs[take], states[take] = trial[moved], trial_states[moved]
            effort[take], slack_cost[take] = t_effort[moved], t_slack_cost[moved]
            slack[take], cost[take] = t_slack[moved], trial_cost[moved]
            going = [k for k in moved if moving[k] in still]  # accepted and iterating on
            if iteration + 1 < limit and going:
                _position_sensitivities(trial_sums[going], n, dt, sens5, idx[going])
        active = sorted(still)

    elapsed = (perf_counter() - started) / b
    iterates = (inputs, states, slack, effort, slack_cost)
    counts = (status, iterations, qp_iterations, backtracks)
    return solutions(
        problems, warms, iterates, _ends(team, iterates, mult, duals), counts, failed, elapsed
    )


def _ends(
    team: _Team, iterates: tuple[Array, ...], mult: Array, duals: Array
) -> tuple[Array, Array, Array, Array, Array]:
    """The shifted warm starts and the bound violations of a batch's last iterates:
    ``(next inputs, next multipliers, next duals, input violations, speed violations)``
    of shapes ``(B, H, 2)``, ``(B, H)``, ``(B, 4 H)``, ``(B,)``, ``(B,)``."""
    inputs, states = iterates[0], iterates[1]
    n, b = team.n, len(inputs)
    nu = 2 * n
    shift = team.layout.dual_shift
    input_violation, speed_violation = bound_violations(
        inputs, states[:, 1:, 3], team.u_lower, team.u_upper, team.v_lower, team.v_upper
    )
    next_inputs = inputs.reshape(b, -1)[:, shift[:nu]].reshape(b, n, 2)
    next_multipliers = mult[:, shift[1:nu:2] // 2]
    next_duals = duals[:, shift]  # every robot here solved a QP
    return next_inputs, next_multipliers, next_duals, input_violation, speed_violation
