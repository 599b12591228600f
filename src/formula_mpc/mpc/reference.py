"""Reference solver: the same horizon NLP written with CasADi and solved by IPOPT.

The NLP is :class:`~formula_mpc.mpc.problem.HorizonProblem` term for term: the same RK4
discretisation (written here as the generic four-stage scheme on ``f(x) + g(x) u``, an
independent check of the closed form in ``model.py``), the same cost, CLF/CBF rows with
explicit slacks, speed rows and input bounds. It is built once per problem structure
(horizon, row families, number of circles) with ``nlpsol`` over SX expressions, every
number of the problem passed as a parameter, and solved to a tight tolerance (``1e-10``)
from a primal-dual warm start. CasADi is imported lazily: it belongs to the ``dev`` extra,
not to the run-time path.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from time import perf_counter
from typing import Any

import numpy as np
from numpy.typing import NDArray

from formula_mpc.config import MPCCBFConfig, MPCConfig
from formula_mpc.mpc.evaluation import evaluate
from formula_mpc.mpc.model import project_inputs
from formula_mpc.mpc.problem import HorizonProblem, cbf_excess, clf_excess
from formula_mpc.mpc.solution import (
    MPCSolution,
    SolveStatus,
    WarmStart,
    fallback_solution,
    shift,
)

Array = NDArray[np.float64]

_SUCCESS = {
    "Solve_Succeeded": SolveStatus.CONVERGED,
    "Solved_To_Acceptable_Level": SolveStatus.CONVERGED,
    "Maximum_Iterations_Exceeded": SolveStatus.ITERATION_LIMIT,
    "Maximum_CpuTime_Exceeded": SolveStatus.ITERATION_LIMIT,
}


def import_casadi() -> Any:
    try:
        import casadi
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise ImportError(
            "solver='reference' needs CasADi: pip install 'formula-mpc[dev]' (casadi>=3.6)"
        ) from exc
    return casadi


@dataclass(frozen=True)
class _Structure:
    horizon: int
    clf: bool
    tracking: bool
    circles: int


@dataclass
class _Compiled:
    cold: Any
    warm: Any
    n_slack: int
    n_soft: int


def _parameters(problem: HorizonProblem) -> Array:
    """Every number of ``problem`` in the order ``_build`` reads them."""
    parts = [
        problem.x0,
        problem.x_ref.reshape(-1),
        [problem.dt],
        problem.input_weights,
        problem.tracking_weights.reshape(-1),
    ]
    if problem.clf is not None:
        clf = problem.clf
        parts += [clf.error_weights, [clf.decay, clf.slack_weight, clf.slack_quadratic_weight]]
    if problem.cbf is not None and problem.cbf.n_circles:
        cbf = problem.cbf
        parts += [
            cbf.centers.reshape(-1),
            cbf.radii.reshape(-1),
            cbf.decay,
            [cbf.slack_weight, cbf.slack_quadratic_weight],
        ]
    return np.concatenate([np.asarray(p, dtype=float).reshape(-1) for p in parts])


def _structure(problem: HorizonProblem) -> _Structure:
    m = problem.cbf.n_circles if problem.cbf is not None else 0
    return _Structure(problem.horizon_steps, problem.clf is not None, problem.has_tracking, m)


def _build(
    structure: _Structure, tolerance: float, max_iterations: int, warm_mu: float
) -> _Compiled:
    """The NLP in multiple-shooting form (states as variables, RK4 as equality rows).

    Variables ``w = (u_0..u_{H-1}, x_1..x_H, delta, sigma)``; rows ``g = (RK4 defects,
    CLF rows, CBF rows)``. Eliminating the states gives exactly the condensed problem of
    ``problem.py``; keeping them makes IPOPT's derivatives sparse and cheap.
    """
    ca = import_casadi()
    n, m = structure.horizon, structure.circles
    n_slack = n * structure.clf + n * m
    w = ca.SX.sym("w", 2 * n + 4 * n + n_slack)
    count = 4 + 4 * (n + 1) + 1 + 2 + 4 * n
    count += 7 if structure.clf else 0
    count += (n + 1) * m * 3 + m + 2 if m else 0
    p = ca.SX.sym("p", count)
    read = iter(range(count))

    def take(k: int) -> Any:
        idx = [next(read) for _ in range(k)]
        return ca.vertcat(*[p[i] for i in idx])

    x0, x_ref, dt = take(4), ca.reshape(take(4 * (n + 1)), 4, n + 1), take(1)
    input_weights, tracking_weights = take(2), ca.reshape(take(4 * n), 4, n)
    u = ca.reshape(w[: 2 * n], 2, n)
    x_var = ca.reshape(w[2 * n : 6 * n], 4, n)
    states = [x0] + [x_var[:, k] for k in range(n)]

    def xdot(x: Any, uk: Any) -> Any:  # paper eq. (1): f(x) + g(x) u
        return ca.vertcat(x[3] * ca.cos(x[2]), x[3] * ca.sin(x[2]), uk[1], uk[0])

    defects = []
    for k in range(n):
        x = states[k]
        k1 = xdot(x, u[:, k])
        k2 = xdot(x + dt / 2 * k1, u[:, k])
        k3 = xdot(x + dt / 2 * k2, u[:, k])
        k4 = xdot(x + dt * k3, u[:, k])
        defects.append(states[k + 1] - (x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)))

    cost = 0
    for k in range(n):
        cost += dt * ca.dot(input_weights, u[:, k] ** 2)
        if structure.tracking:
            e = states[k + 1] - x_ref[:, k + 1]
            cost += ca.dot(tracking_weights[:, k], e**2)
    rows = []
    col = 6 * n
    if structure.clf:
        error_weights, decay, w1, w2 = take(4), take(1), take(1), take(1)
        delta = w[col : col + n]
        col += n
        lyap = [ca.dot(error_weights, (states[k] - x_ref[:, k]) ** 2) for k in range(n + 1)]
        rows += [lyap[k + 1] - decay * lyap[k] - delta[k] for k in range(n)]
        cost += w1 * ca.sum1(delta) + w2 * ca.sumsqr(delta)
    if m:
        centers = ca.reshape(take((n + 1) * m * 2), 2, (n + 1) * m)
        radii, cbf_decay, w1, w2 = take((n + 1) * m), take(m), take(1), take(1)
        sigma = w[col : col + n * m]
        col += n * m

        def barrier(k: int, j: int) -> Any:
            c = centers[:, k * m + j]
            return ca.sumsqr(states[k][:2] - c) - radii[k * m + j] ** 2

        rows += [
            cbf_decay[j] * barrier(k, j) - barrier(k + 1, j) - sigma[k * m + j]
            for k in range(n)
            for j in range(m)
        ]
        cost += w1 * ca.sum1(sigma) + w2 * ca.sumsqr(sigma)
    nlp = {"x": w, "p": p, "f": cost, "g": ca.vertcat(*defects, *rows)}
    base = {
        "ipopt.tol": tolerance,
        "ipopt.max_iter": max_iterations,
        "ipopt.print_level": 0,
        "ipopt.sb": "yes",
        "print_time": False,
    }
    warm_opts = {
        **base,
        "ipopt.warm_start_init_point": "yes",
        "ipopt.warm_start_bound_push": 1e-9,
        "ipopt.warm_start_bound_frac": 1e-9,
        "ipopt.warm_start_slack_bound_push": 1e-9,
        "ipopt.warm_start_slack_bound_frac": 1e-9,
        "ipopt.warm_start_mult_bound_push": 1e-9,
        "ipopt.mu_init": warm_mu,
    }
    return _Compiled(
        cold=ca.nlpsol("mpc_cold", "ipopt", nlp, base),
        warm=ca.nlpsol("mpc_warm", "ipopt", nlp, warm_opts),
        n_slack=n_slack,
        n_soft=len(rows),
    )


def _optimal_slacks(problem: HorizonProblem, states: Array) -> list[Array]:
    out = []
    if problem.clf is not None:
        out.append(np.maximum(clf_excess(problem, states), 0.0))
    if problem.cbf is not None and problem.cbf.n_circles:
        out.append(np.maximum(cbf_excess(problem, states), 0.0).reshape(-1))
    return out


def _shift_duals(duals: dict[str, Any], problem: HorizonProblem) -> dict[str, Array]:
    """Shift IPOPT's multipliers by one step, block by block."""
    n = problem.horizon_steps

    def shifted(values: Array, blocks: list[int]) -> Array:
        out, start = [], 0
        for per_step in blocks:
            block = values[start : start + n * per_step]
            out.append(np.concatenate([block[per_step:], block[len(block) - per_step :]]))
            start += n * per_step
        return np.concatenate(out)

    families = [1] * (problem.clf is not None)
    m = problem.cbf.n_circles if problem.cbf is not None else 0
    var_blocks = [2, 4, *families, *([m] if m else [])]
    row_blocks = [4, *families, *([m] if m else [])]
    return {
        "lam_x0": shifted(np.asarray(duals["lam_x"]).ravel(), var_blocks),
        "lam_g0": shifted(np.asarray(duals["lam_g"]).ravel(), row_blocks),
    }


@dataclass
class ReferenceSolver:
    """CasADi + IPOPT solver of :class:`HorizonProblem`, compiled once per structure.

    Attributes:
        tolerance: IPOPT ``tol`` [1].
        max_iterations: IPOPT ``max_iter`` [1].
        warm_mu: IPOPT's initial barrier parameter ``mu_init`` on a primal-dual warm
            start [1].
    """

    tolerance: float = 1.0e-10
    max_iterations: int = 500
    warm_mu: float = 1.0e-6
    _compiled: dict[_Structure, _Compiled] = field(default_factory=dict, repr=False)

    @classmethod
    def from_config(cls, cfg: MPCConfig | MPCCBFConfig) -> ReferenceSolver:
        """Take the reference tolerance and iteration limit of a configuration."""
        return cls(tolerance=cfg.reference_tolerance, max_iterations=cfg.reference_max_iterations)

    def solve_batch(
        self, problems: Sequence[HorizonProblem], warms: Sequence[WarmStart | None]
    ) -> list[MPCSolution]:
        """Each robot's problem by IPOPT, one after the other."""
        return [self.solve(p, w) for p, w in zip(problems, warms, strict=True)]

    def solve(self, problem: HorizonProblem, warm: WarmStart | None) -> MPCSolution:
        """Solve ``problem`` from ``warm`` (the shifted previous plan and IPOPT's duals).

        Returns:
            The :class:`~formula_mpc.mpc.solution.MPCSolution`, scored by the same
            :func:`~formula_mpc.mpc.problem.evaluate` as the fast solver.
        """
        started = perf_counter()
        n = problem.horizon_steps
        if not problem.is_finite() or (warm is not None and not warm.is_finite()):
            return fallback_solution(
                problem, None, SolveStatus.INVALID_INPUT, started, perf_counter()
            )
        structure = _structure(problem)
        if structure not in self._compiled:
            self._compiled[structure] = _build(
                structure, self.tolerance, self.max_iterations, self.warm_mu
            )
        compiled = self._compiled[structure]

        guess = np.zeros((n, 2)) if warm is None else np.asarray(warm.inputs, dtype=float)
        guess = project_inputs(
            problem.x0,
            guess,
            problem.u_lower,
            problem.u_upper,
            problem.v_lower,
            problem.v_upper,
            problem.dt,
        )
        states = evaluate(problem, guess).states
        w0 = np.concatenate(
            [guess.reshape(-1), states[1:].reshape(-1), *_optimal_slacks(problem, states)]
        )
        x_lo = np.full((n, 4), -np.inf)
        x_hi = np.full((n, 4), np.inf)
        x_lo[:, 3], x_hi[:, 3] = problem.v_lower, problem.v_upper
        lbx = np.concatenate(
            [np.tile(problem.u_lower, n), x_lo.reshape(-1), np.zeros(compiled.n_slack)]
        )
        ubx = np.concatenate(
            [np.tile(problem.u_upper, n), x_hi.reshape(-1), np.full(compiled.n_slack, np.inf)]
        )
        lbg = np.concatenate([np.zeros(4 * n), np.full(compiled.n_soft, -np.inf)])
        ubg = np.zeros(4 * n + compiled.n_soft)
        args = {"x0": w0, "p": _parameters(problem), "lbx": lbx, "ubx": ubx, "lbg": lbg, "ubg": ubg}
        duals = warm.reference if warm is not None else None
        if duals is not None and len(duals.get("lam_g0", ())) == len(lbg):
            solver = compiled.warm
            args.update(lam_x0=duals["lam_x0"], lam_g0=duals["lam_g0"])
        else:
            solver = compiled.cold
        result = solver(**args)
        stats = solver.stats()
        status = _SUCCESS.get(stats.get("return_status", ""), SolveStatus.SOLVER_FAILED)
        iterations = int(stats.get("iter_count", 0))
        w_opt = np.asarray(result["x"]).ravel()
        if status == SolveStatus.SOLVER_FAILED or not np.isfinite(w_opt).all():
            return fallback_solution(
                problem, warm, SolveStatus.SOLVER_FAILED, started, perf_counter(), iterations
            )
        inputs = np.clip(w_opt[: 2 * n].reshape(n, 2), problem.u_lower, problem.u_upper)
        evaluation = evaluate(problem, inputs)
        lam_g = np.asarray(result["lam_g"]).ravel()
        multipliers = np.maximum(lam_g[4 * n : 5 * n], 0.0) if problem.clf is not None else None
        next_warm = shift(inputs, multipliers)
        next_warm = WarmStart(
            inputs=next_warm.inputs,
            multipliers=next_warm.multipliers,
            reference=_shift_duals(result, problem),
        )
        return MPCSolution(
            u=inputs[0].copy(),
            inputs=inputs,
            states=evaluation.states,
            status=status,
            evaluation=evaluation,
            iterations=iterations,
            solve_time=perf_counter() - started,
            warm_start=next_warm,
            info={"ipopt_cost": float(result["f"])},
        )
