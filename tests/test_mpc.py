"""MPC-CLF (paper eq. 3) and MPC-CBF (paper IV-B ii): the math, the solvers' answers.

Known answers with stated tolerances, finite-difference checks of every analytic
derivative, the fast solver against the CasADi + IPOPT reference (skipped with a visible
reason where CasADi is absent), and the failure paths (NaN in, bounded input out).
"""

from __future__ import annotations

import dataclasses
import subprocess
import sys
from typing import NamedTuple

import daqp
import numpy as np
import pytest

from formula_mpc.config import MPCCBFConfig, MPCConfig, RobotParams
from formula_mpc.dynamics import Unicycle, rk4_step
from formula_mpc.formation import formation_error, lyapunov, nominal_state
from formula_mpc.mpc import (
    SolveStatus,
    WarmStart,
    cbf_problem,
    circles_over_horizon,
    clf_problem,
    constant_velocity_plan,
    evaluate,
    frame_headings,
    make_solver,
    nominal_trajectory,
    shift_plan,
    solve_sqp,
    source_trajectories,
    terms,
)
from formula_mpc.mpc import qp as qp_module
from formula_mpc.mpc import sqp as sqp_module
from formula_mpc.mpc.assemble import build_qps, layout_of
from formula_mpc.mpc.model import rollout, rollout_with_sensitivities
from formula_mpc.mpc.problem import HorizonProblem, cbf_excess, clf_excess, stack
from formula_mpc.mpc.qp import QPLayout, solve_dense, warm_sense
from formula_mpc.mpc.solution import shift
from formula_mpc.mpc.sqp import SQPOptions

ROBOT = RobotParams()
DT = 0.05


class OneQP(NamedTuple):
    """One robot's QP of ``sqp.build_qps`` (a batch of one) with its layout."""

    P: np.ndarray
    q: np.ndarray
    A: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    layout: QPLayout

    @property
    def soft_linear(self) -> np.ndarray:
        return self.layout.soft_linear

    @property
    def soft_rho(self) -> np.ndarray:
        return self.layout.soft_rho


def build_qp(
    problem: HorizonProblem, lin: terms.Linearization, mult: np.ndarray, mode: str
) -> OneQP:
    qps = build_qps(
        stack([problem]), terms.Linearization(*(a[None] for a in lin)), mult[None], mode
    )
    return OneQP(qps.P[0], qps.q[0], qps.A[0], qps.lower[0], qps.upper[0], layout_of(problem))


def solve_qp(qp: OneQP, tolerance: float, duals: np.ndarray | None = None):
    sense = warm_sense(qp.layout.sense, duals)
    return solve_dense(qp.P, qp.q, qp.A, qp.lower, qp.upper, sense, qp.layout, tolerance)


def shift_duals(problem: HorizonProblem, duals: np.ndarray) -> np.ndarray:
    return duals[layout_of(problem).dual_shift]


PAPER_V = (1.0, 1.0, 1.0, 1.0)
"""The paper's ``V = e^T e`` (``MPCConfig``'s default), pinned in the tests that compare
the fast solver with IPOPT. ``MPCConfig.formula()`` weighs the heading error 0.1, which
makes the start-up NLP multimodal: there the two settle in different local minima
(``docs/mpc.md``, "Measured") and these tests fail."""

CONVERGED = MPCConfig(max_iterations=100, cold_start_iterations=100, error_weights=PAPER_V)

COST_FLOOR = 1e-4
"""Absolute floor of the relative cost gap's denominator: the cost of a 0.01 m/s^2 input
held over the 1-s horizon; below it cost differences are meaningless."""


def relative_gap(cost: float, reference: float) -> float:
    return (cost - reference) / (abs(reference) + COST_FLOOR)


def moving_reference(speed: float, heading: float, steps: int, start=(0.0, 0.0)) -> np.ndarray:
    return constant_velocity_plan(np.array([*start, heading, speed]), steps, DT)


def random_clf_instance(rng: np.random.Generator, cfg: MPCConfig = CONVERGED):
    heading = rng.uniform(-np.pi, np.pi)
    x_hat = moving_reference(rng.uniform(0.1, 0.4), heading, cfg.horizon_steps)
    x0 = x_hat[0] + np.array([*rng.uniform(-0.4, 0.4, 2), rng.uniform(-0.8, 0.8), 0.0])
    x0[3] = rng.uniform(0.0, 0.5)
    return clf_problem(x0, x_hat, ROBOT, cfg, DT)


def obstacle_instance(rng: np.random.Generator, cfg: MPCCBFConfig):
    n = cfg.horizon_steps
    x_ref = moving_reference(0.3, 0.0, n, start=(0.4, 0.0))
    x0 = np.array([0.0, rng.uniform(-0.1, 0.1), rng.uniform(-0.2, 0.2), rng.uniform(0.1, 0.4)])
    obstacles = np.array([[0.9, rng.uniform(-0.2, 0.2), 0.2]])
    neighbour = constant_velocity_plan(np.array([1.2, 0.6, -np.pi / 2, 0.2]), n, DT)[None]
    centers, radii = circles_over_horizon(
        obstacles, neighbour, [ROBOT.radius], ROBOT.radius, 0.05 + cfg.margin, n
    )
    gammas = np.array([cfg.gamma, cfg.neighbor_gamma])
    return cbf_problem(x0, x_ref, centers, radii, gammas, ROBOT, cfg, DT)


def fd_jacobian(fun, u: np.ndarray, eps: float = 1e-6) -> np.ndarray:
    flat = u.reshape(-1)
    cols = []
    for c in range(flat.size):
        up, um = flat.copy(), flat.copy()
        up[c] += eps
        um[c] -= eps
        cols.append((fun(up.reshape(u.shape)) - fun(um.reshape(u.shape))) / (2 * eps))
    return np.stack(cols, axis=-1)


# --------------------------------------------------------------------------- model


def test_rollout_is_the_simulators_rk4():
    rng = np.random.default_rng(0)
    x0 = np.array([0.3, -0.2, 2.9, 0.3])
    inputs = rng.normal(size=(20, 2))
    x, expected = x0.copy(), [x0]
    for u in inputs:
        x = rk4_step(x, u, DT)
        expected.append(x)
    np.testing.assert_allclose(rollout(x0, inputs, DT), np.array(expected), atol=1e-12)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_sensitivities_match_finite_differences(seed):
    rng = np.random.default_rng(seed)
    x0 = np.array([*rng.normal(size=2), rng.uniform(-np.pi, np.pi), rng.uniform(0, 0.5)])
    inputs = rng.normal(size=(12, 2))
    states, sens = rollout_with_sensitivities(x0, inputs, DT)
    np.testing.assert_array_equal(states, rollout(x0, inputs, DT))
    numeric = fd_jacobian(lambda u: rollout(x0, u, DT), inputs)
    np.testing.assert_allclose(sens, numeric, atol=1e-8)


def test_row_and_objective_jacobians_match_finite_differences():
    rng = np.random.default_rng(3)
    clf = random_clf_instance(rng, MPCConfig(horizon_steps=8))
    cbf = obstacle_instance(rng, MPCCBFConfig(horizon_steps=8))
    inputs = rng.normal(scale=0.5, size=(8, 2))
    # CLF rows: J = d (V_{k+1} - decay V_k) / du.
    jac, rhs = terms.clf_rows(clf, terms.linearize(clf, inputs))
    excess = lambda u: clf_excess(clf, rollout(clf.x0, u, DT))  # noqa: E731
    np.testing.assert_allclose(rhs, -excess(inputs), atol=1e-14)
    np.testing.assert_allclose(jac, fd_jacobian(excess, inputs), atol=1e-7)
    # CBF rows: J = d (decay h_k - h_{k+1}) / du, step-major rows.
    jac, rhs = terms.cbf_rows(cbf, terms.linearize(cbf, inputs))
    excess = lambda u: cbf_excess(cbf, rollout(cbf.x0, u, DT)).reshape(-1)  # noqa: E731
    np.testing.assert_allclose(rhs, -excess(inputs), atol=1e-14)
    np.testing.assert_allclose(jac, fd_jacobian(excess, inputs), atol=1e-7)
    # Tracking objective: q = gradient of sum e^T Q e.
    tracking = lambda u: evaluate(cbf, u).tracking_cost  # noqa: E731
    _, grad = terms.tracking_objective(cbf, terms.linearize(cbf, inputs))
    np.testing.assert_allclose(grad, fd_jacobian(tracking, inputs), atol=1e-7)
    # Speed rows are exact: v_k = v_0 + dt sum_{j<k} a_j.
    rows, _, _ = terms.speed_rows(clf, terms.linearize(clf, inputs))
    speeds = lambda u: rollout(clf.x0, u, DT)[1:, 3]  # noqa: E731
    np.testing.assert_allclose(rows, fd_jacobian(speeds, inputs), atol=1e-9)


# ---------------------------------------------------------------- known answers


def test_tracking_without_active_constraints_matches_closed_form():
    """H = 1, heading and speed tracked (linear in u under RK4): a 2-variable QP by hand."""
    cfg = MPCCBFConfig(
        horizon_steps=1,
        position_weight=0.0,
        heading_weight=2.0,
        speed_weight=3.0,
        terminal_weight=1.0,
        input_weights=(1.0, 0.5),
    )
    x0 = np.array([0.0, 0.0, 0.1, 0.2])
    x_ref = np.array([[0.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.3, 0.25]])
    problem = cbf_problem(
        x0, x_ref, np.zeros((2, 0, 2)), np.zeros((2, 0)), np.zeros(0), ROBOT, cfg, DT
    )
    # min dt (r_a a^2 + r_w w^2) + dt q_v (v0 + a dt - v1)^2 + dt q_t (t0 + w dt - t1)^2
    a = cfg.speed_weight * DT * (0.25 - 0.2) / (cfg.input_weights[0] + cfg.speed_weight * DT**2)
    w = cfg.heading_weight * DT * (0.3 - 0.1) / (cfg.input_weights[1] + cfg.heading_weight * DT**2)
    assert abs(a) < ROBOT.a_max and abs(w) < ROBOT.omega_max  # interior optimum
    fast = solve_sqp(problem, None, SQPOptions.from_config(cfg))
    np.testing.assert_allclose(fast.u, [a, w], atol=1e-9)
    pytest.importorskip("casadi", reason="the reference solver needs CasADi (dev extra)")
    reference = make_solver(cfg, "reference").solve(problem, None)
    np.testing.assert_allclose(reference.u, [a, w], atol=1e-7)


def test_active_clf_row_matches_closed_form():
    """H = 1, heading error only, W = diag(0, 0, 1, 0): the least turn that meets eq. (3)."""
    cfg = dataclasses.replace(CONVERGED, horizon_steps=1, error_weights=(0.0, 0.0, 1.0, 0.0))
    e0 = 0.3
    x0 = np.array([0.0, 0.0, e0, 0.0])
    x_hat = np.zeros((2, 4))
    # (e0 + w dt)^2 <= (1 - beta dt) e0^2 with the smallest |w|, a = 0, no slack.
    omega = -e0 * (1.0 - np.sqrt(1.0 - cfg.beta * DT)) / DT
    problem = clf_problem(x0, x_hat, ROBOT, cfg, DT)
    fast = solve_sqp(problem, None, SQPOptions.from_config(cfg))
    np.testing.assert_allclose(fast.u, [0.0, omega], atol=1e-7)
    assert fast.slack_max < 1e-9


# ------------------------------------------------------------ fast vs reference


@pytest.mark.parametrize("seed", range(6))
def test_fast_matches_reference_on_random_clf_instances(seed):
    pytest.importorskip("casadi", reason="the reference solver needs CasADi (dev extra)")
    problem = random_clf_instance(np.random.default_rng(10 + seed))
    fast = solve_sqp(problem, None, SQPOptions.from_config(CONVERGED))
    reference = make_solver(CONVERGED, "reference").solve(problem, None)
    assert fast.status == SolveStatus.CONVERGED and reference.ok
    assert abs(relative_gap(fast.cost, reference.cost)) < 1e-6
    for sol in (fast, reference):
        assert sol.evaluation.input_violation <= 1e-9
        assert sol.evaluation.speed_violation <= 1e-6


@pytest.mark.parametrize("seed", range(4))
def test_fast_matches_reference_on_random_cbf_instances(seed):
    pytest.importorskip("casadi", reason="the reference solver needs CasADi (dev extra)")
    cfg = MPCCBFConfig(max_iterations=100, cold_start_iterations=100)
    problem = obstacle_instance(np.random.default_rng(20 + seed), cfg)
    fast = solve_sqp(problem, None, SQPOptions.from_config(cfg))
    reference = make_solver(cfg, "reference").solve(problem, None)
    assert fast.ok and reference.ok
    assert abs(relative_gap(fast.cost, reference.cost)) < 1e-6
    assert fast.evaluation.speed_violation <= 1e-6


def closed_loop_instances(cfg: MPCConfig, steps: int, seed: int = 0):
    """A leader on a straight path and two followers, the MPC in the loop; yields each
    robot's problem and warm start before its solve."""
    from formula_mpc.config import LeaderConfig
    from formula_mpc.reference import leader_reference_trajectory

    n = cfg.horizon_steps
    rng = np.random.default_rng(seed)
    slots = np.array([[0.0, 0.0], [-0.6, 0.5], [-0.6, -0.5]])
    x = np.zeros((3, 4))
    x[1:, :2] = slots[1:] + rng.uniform(-0.3, 0.3, (2, 2))
    x[1:, 2] = rng.uniform(-0.5, 0.5, 2)
    solver, dyn = make_solver(cfg), Unicycle(ROBOT)
    plans: list = [None] * 3
    warm: list = [None] * 3
    for _ in range(steps):
        u = np.zeros((3, 2))
        new_plans: list = [None] * 3
        for i in range(3):
            if i == 0:
                x_hat = leader_reference_trajectory(x[0, :2], [0, 0], [5, 0], LeaderConfig(), DT, n)
            else:
                traj = source_trajectories(
                    x[:1], None if plans[0] is None else plans[0][None], n, DT
                )
                headings = frame_headings(x[0, 2], None if plans[0] is None else plans[0][:, 2], n)
                x_hat = nominal_trajectory(slots[i], slots[:1], traj, headings)
            problem = clf_problem(
                x[i], x_hat, ROBOT, cfg, DT, None if warm[i] is None else warm[i].inputs
            )
            yield problem, warm[i]
            sol = solver.solve(problem, warm[i])
            warm[i], new_plans[i], u[i] = sol.warm_start, sol.states, sol.u
        x = dyn.step(x, u, DT)
        plans = new_plans


def test_real_time_iteration_tracks_the_reference_in_closed_loop():
    """RTI (one SQP step from the shifted plan) against IPOPT on the same problems."""
    pytest.importorskip("casadi", reason="the reference solver needs CasADi (dev extra)")
    cfg = MPCConfig(error_weights=PAPER_V)
    fast, reference = make_solver(cfg), make_solver(cfg, "reference")
    gaps, violations = [], []
    for problem, warm in closed_loop_instances(cfg, steps=40):
        if warm is None:
            continue
        sol = fast.solve(problem, warm)
        gaps.append(relative_gap(sol.cost, reference.solve(problem, None).cost))
        violations.append(max(sol.evaluation.input_violation, sol.evaluation.speed_violation))
    assert np.median(gaps) < 1e-3
    assert max(violations) <= 1e-6


def test_plain_gauss_newton_is_worse_than_with_clf_curvature():
    """SPEC "Solver notes": dropping the CLF rows' curvature ruins the RTI's cost."""
    medians = {}
    for mode in ("lagrangian", "none"):
        cfg = MPCConfig(clf_curvature=mode, error_weights=PAPER_V)
        opts = SQPOptions.from_config(CONVERGED)
        fast = make_solver(cfg)
        gaps = [
            relative_gap(fast.solve(p, w).cost, solve_sqp(p, w, opts).cost)
            for p, w in closed_loop_instances(cfg, steps=25)
            if w is not None
        ]
        medians[mode] = np.median(gaps)
    assert medians["lagrangian"] < 1e-3 < medians["none"]


# ------------------------------------------------------------- CLF condition


def test_clf_condition_holds_on_the_first_step_when_its_slack_is_zero():
    """Zero slack on row 0 means V(e_1) <= (1 - beta dt) V(e_0) for the simulated step."""
    cfg = MPCConfig()
    checked = 0
    dyn = Unicycle(ROBOT)
    for problem, warm in closed_loop_instances(cfg, steps=40, seed=1):
        sol = make_solver(cfg).solve(problem, warm)
        if sol.evaluation.clf_slack[0] > 0.0:
            continue
        x1 = dyn.step(problem.x0, sol.u, DT)
        w = np.sqrt(np.asarray(cfg.error_weights))  # V = e^T W e, W diagonal
        v0 = lyapunov(w * formation_error(problem.x0, problem.x_ref[0]))
        v1 = lyapunov(w * formation_error(x1, problem.x_ref[1]))
        assert v1 <= (1.0 - cfg.beta * DT) * v0 + 1e-10
        checked += 1
    assert checked > 10


# ----------------------------------------------------------- failure paths


def assert_bounded(u: np.ndarray) -> None:
    assert u.shape == (2,) and np.isfinite(u).all()
    assert ROBOT.a_min <= u[0] <= ROBOT.a_max and ROBOT.omega_min <= u[1] <= ROBOT.omega_max


@pytest.mark.parametrize("solver", ["fast", "reference"])
def test_non_finite_data_returns_a_status_and_a_bounded_input(solver):
    if solver == "reference":
        pytest.importorskip("casadi", reason="the reference solver needs CasADi (dev extra)")
    mpc = make_solver(MPCConfig(), solver)
    x_hat = moving_reference(0.3, 0.0, 20)
    bad_ref = x_hat.copy()
    bad_ref[5, 1] = np.nan
    sol = mpc.solve(
        clf_problem(np.array([0.0, 0.1, 0.0, 0.3]), bad_ref, ROBOT, MPCConfig(), DT), None
    )
    assert sol.status == SolveStatus.INVALID_INPUT and not sol.ok
    assert_bounded(sol.u)
    assert sol.u[0] < 0  # braking from 0.3 m/s
    sol = mpc.solve(
        clf_problem(np.array([0.0, np.inf, 0.0, np.nan]), x_hat, ROBOT, MPCConfig(), DT), None
    )
    assert sol.status == SolveStatus.INVALID_INPUT
    assert_bounded(sol.u)
    warm = WarmStart(inputs=np.full((20, 2), np.nan))
    problem = clf_problem(np.array([0.0, 0.1, 0.0, 0.3]), x_hat, ROBOT, MPCConfig(), DT)
    single_start = make_solver(MPCConfig(restart_cost=None), solver)
    sol = single_start.solve(problem, warm)
    assert sol.status == SolveStatus.INVALID_INPUT
    assert_bounded(sol.u)
    sol = mpc.solve(problem, warm)  # the default fast solver starts again from zero inputs
    assert_bounded(sol.u)
    if solver == "fast":
        assert sol.ok and sol.info["restarted"] == 1.0
        assert np.isfinite(sol.inputs).all()
    else:
        assert sol.status == SolveStatus.INVALID_INPUT


def test_clf_infeasible_without_slack_returns_a_bounded_plan_with_slack():
    """At rest with a pure lateral error V cannot decrease at rate beta: the slack binds."""
    x_hat = moving_reference(0.0, 0.0, 20)
    x0 = np.array([0.0, 0.5, 0.0, 0.0])
    sol = make_solver(MPCConfig()).solve(clf_problem(x0, x_hat, ROBOT, MPCConfig(), DT), None)
    assert sol.ok and sol.slack_max > 1e-3
    assert_bounded(sol.u)
    assert sol.evaluation.input_violation == 0.0 and sol.evaluation.speed_violation < 1e-9


def test_speed_above_the_band_is_driven_back_without_nan():
    x_hat = moving_reference(0.3, 0.0, 20)
    x0 = np.array([0.0, 0.0, 0.0, ROBOT.v_max + 0.2])
    sol = make_solver(MPCConfig()).solve(clf_problem(x0, x_hat, ROBOT, MPCConfig(), DT), None)
    assert sol.ok
    assert_bounded(sol.u)
    np.testing.assert_allclose(sol.u[0], ROBOT.a_min)


def test_qp_failure_falls_back_to_the_warm_start(monkeypatch):
    problem = random_clf_instance(np.random.default_rng(5), MPCConfig())
    warm = WarmStart(inputs=np.tile([[0.5, 3.0]], (20, 1)))  # omega outside the box
    monkeypatch.setattr(
        sqp_module, "solve_dense", lambda *args: (np.zeros(40), np.zeros(100), -1, 0)
    )
    sol = solve_sqp(problem, warm, SQPOptions.from_config(MPCConfig()))
    assert sol.status == SolveStatus.SOLVER_FAILED
    assert_bounded(sol.u)
    assert sol.u[1] == ROBOT.omega_max


# ------------------------------------------------------------ QP back-end


def test_daqp_soft_rows_equal_explicit_slack_variables():
    """The QP with soft rows has the answer of the QP with explicit penalised slacks."""
    x0 = np.array([0.0, 0.5, 0.0, 0.05])  # crawling beside a resting slot: the slack binds
    problem = clf_problem(x0, moving_reference(0.0, 0.0, 20), ROBOT, MPCConfig(), DT)
    lin = terms.linearize(problem, np.zeros((20, 2)))
    qp = build_qp(problem, lin, np.full(20, 50.0), "lagrangian")
    z, lam, flag, _ = solve_qp(qp, 1e-9)
    assert flag >= 1
    n, clf, soft = 20, problem.clf, slice(40, 60)
    # The QP's CLF rows are the rows of terms.clf_rows scaled by sigma = w1, their slack
    # priced w1 / sigma and w2 / sigma^2: the same penalty w1 delta + w2 delta^2 per row.
    jac, rhs = terms.clf_rows(problem, lin)
    sigma = clf.slack_weight
    np.testing.assert_allclose(qp.A[:n], sigma * jac, rtol=1e-15)
    np.testing.assert_allclose(qp.upper[soft], sigma * rhs, rtol=1e-15)
    w1, w2 = qp.soft_linear[soft], 0.5 / qp.soft_rho[soft]
    np.testing.assert_allclose(w1 * sigma, clf.slack_weight)
    np.testing.assert_allclose(w2 * sigma**2, clf.slack_quadratic_weight)
    assert (qp.A[:n] @ z - qp.upper[soft]).max() > 1e-3  # some rows need slack here
    # Explicit form: variables (du, s), rows A du - s <= b, s >= 0.
    P = np.zeros((3 * n, 3 * n))
    P[: 2 * n, : 2 * n] = qp.P
    P[2 * n :, 2 * n :] = np.diag(2.0 * w2)
    q = np.concatenate([qp.q, w1])
    A = np.zeros((2 * n, 3 * n))
    A[:, : 2 * n] = qp.A
    A[:n, 2 * n :] = -np.eye(n)
    upper = np.concatenate([qp.upper[: 2 * n], np.full(n, 1e30), qp.upper[2 * n :]])
    lower = np.concatenate([qp.lower[: 2 * n], np.zeros(n), qp.lower[2 * n :]])
    x, _, flag2, info = daqp.solve(
        P, q, A, upper, lower, np.zeros(5 * n, dtype=np.int32), primal_tol=1e-12
    )
    assert flag2 == 1
    np.testing.assert_allclose(z, x[: 2 * n], atol=1e-7)
    np.testing.assert_allclose(lam[2 * n : 3 * n], info["lam"][3 * n : 4 * n], atol=1e-6)
    # The answer satisfies the hard rows and bounds.
    assert (qp.A[n:] @ z <= qp.upper[3 * n :] + 1e-9).all()
    assert (qp.lower[: 2 * n] - 1e-9 <= z).all() and (z <= qp.upper[: 2 * n] + 1e-9).all()


def test_dual_warm_start_gives_the_same_answer():
    problems = [p for p, w in closed_loop_instances(MPCConfig(), steps=12) if w is not None]
    first, second = problems[-6], problems[-3]  # consecutive steps of one robot
    zero = np.zeros((20, 2))
    qp1 = build_qp(first, terms.linearize(first, zero), np.full(20, 10.0), "lagrangian")
    qp2 = build_qp(second, terms.linearize(second, zero), np.full(20, 10.0), "lagrangian")
    cold = solve_qp(qp2, 1e-9)
    warm = solve_qp(qp2, 1e-9, shift_duals(second, solve_qp(qp1, 1e-9)[1]))
    np.testing.assert_allclose(warm[0], cold[0], atol=1e-8)


def test_a_reused_daqp_workspace_answers_as_a_fresh_one_across_layouts():
    """QPs of one size but two slack weightings (two soft-weight arrays) share a cached
    daqp workspace; solved in turn there, each gets a fresh model's answer."""
    x0 = np.array([0.0, 0.5, 0.0, 0.05])  # the CLF rows' slacks bind
    qps = []
    for weight in (1e3, 1e2):
        cfg = MPCConfig(slack_weight=weight)
        problem = clf_problem(x0, moving_reference(0.0, 0.0, 20), ROBOT, cfg, DT)
        lin = terms.linearize(problem, np.zeros((20, 2)))
        qps.append(build_qp(problem, lin, np.full(20, 50.0), "lagrangian"))
    assert qps[0].soft_rho is not qps[1].soft_rho
    assert not np.array_equal(qps[0].soft_rho, qps[1].soft_rho)
    fresh = []
    for qp in qps:
        qp_module._models.by_size = {}  # a new workspace for each
        fresh.append(solve_qp(qp, 1e-9))
    qp_module._models.by_size = {}
    for qp, want in [(qps[0], fresh[0]), (qps[1], fresh[1])] * 3:  # alternating, one model
        got = solve_qp(qp, 1e-9)
        np.testing.assert_array_equal(got[0], want[0])
        np.testing.assert_array_equal(got[1], want[1])
        assert got[2:] == want[2:]
    assert len(qp_module._models.by_size) == 1


# --------------------------------------------------------------- MPC-CBF


def test_mpc_cbf_keeps_the_safety_distance_in_closed_loop():
    cfg = MPCCBFConfig()
    n, s = cfg.horizon_steps, 0.05
    obstacles = np.array([[1.2, 0.25, 0.25]])  # blocks the straight path (keep-out 0.42 m)
    x, warm = np.array([0.0, 0.0, 0.0, 0.3]), None
    solver, dyn = make_solver(cfg), Unicycle(ROBOT)
    clearance = []
    for step in range(120):
        x_ref = moving_reference(0.3, 0.0, n, start=(0.3 * step * DT + 0.3, 0.0))
        centers, radii = circles_over_horizon(
            obstacles, np.zeros((0, n + 1, 4)), [], ROBOT.radius, s + cfg.margin, n
        )
        problem = cbf_problem(
            x,
            x_ref,
            centers,
            radii,
            [cfg.gamma],
            ROBOT,
            cfg,
            DT,
            None if warm is None else warm.inputs,
        )
        sol = solver.solve(problem, warm)
        assert sol.ok
        x, warm = dyn.step(x, sol.u, DT), sol.warm_start
        clearance.append(np.linalg.norm(x[:2] - obstacles[0, :2]) - 0.25 - ROBOT.radius)
    assert min(clearance) >= s
    assert x[0] > 2.0  # it went round, not only stopped


# ------------------------------------------------------------ plans, state


def test_shift_plan_and_constant_velocity_fallback():
    plan = constant_velocity_plan(np.array([0.0, 0.0, np.pi / 2, 0.4]), 10, DT)
    step = np.array([0.0, 0.4 * DT, 0.0, 0.0])
    np.testing.assert_allclose(shift_plan(plan, DT), plan + step, atol=1e-12)
    moved = shift_plan(plan, DT, current=np.array([0.1, 0.02, np.pi / 2, 0.4]))
    np.testing.assert_allclose(moved[0], [0.1, 0.02, np.pi / 2, 0.4])
    traj = source_trajectories(np.array([[1.0, 0.0, 0.0, 0.2]]), None, 10, DT)
    np.testing.assert_allclose(traj[0, -1], [1.0 + 0.2 * 10 * DT, 0.0, 0.0, 0.2])


def test_frame_headings_of_a_batch_are_each_robots_and_ignore_a_broken_plan():
    rng = np.random.default_rng(4)
    n = 20
    heard = rng.uniform(-np.pi, np.pi, size=6)
    plans = np.cumsum(rng.normal(scale=0.05, size=(6, n + 1)), axis=1) + heard[:, None]
    plans[2, 9] = np.nan  # row 2's plan is unusable: its frame is held at its heading
    batch = frame_headings(heard, plans, n)
    assert batch.shape == (6, n + 1)
    for k in range(6):
        np.testing.assert_array_equal(batch[k], frame_headings(float(heard[k]), plans[k], n))
    np.testing.assert_array_equal(batch[2], np.full(n + 1, heard[2]))
    # The shifted plan is re-anchored on the heading heard now; its last heading is held.
    np.testing.assert_allclose(batch[0, :-1] - heard[0], plans[0, 1:] - plans[0, 1], atol=1e-15)
    assert batch[0, 0] == heard[0]
    assert batch[0, -1] == batch[0, -2]


def test_nominal_trajectory_is_the_nominal_state_at_every_step():
    rng = np.random.default_rng(2)
    trajs = rng.normal(size=(2, 11, 4))
    slots = np.array([[0.0, 0.0], [-0.5, 0.5]])
    headings = rng.normal(size=11)
    out = nominal_trajectory(np.array([-0.5, -0.5]), slots, trajs, headings)
    for k in range(11):
        np.testing.assert_allclose(
            out[k], nominal_state([-0.5, -0.5], slots, trajs[:, k], headings[k])
        )


def test_nominal_trajectory_of_a_padded_batch_gives_each_robot_its_own():
    rng = np.random.default_rng(3)
    counts = np.array([1, 3, 2, 3])
    trajs = rng.normal(size=(4, 3, 11, 4))
    slots = rng.normal(size=(4, 3, 2))
    own = rng.normal(size=(4, 2))
    headings = rng.normal(size=(4, 11))
    trajs[0, 1:] = np.nan  # padding: whatever it holds is ignored
    trajs[2, 2:] = np.inf
    slots[0, 1:] = -np.inf
    slots[2, 2:] = 7.0
    batch = nominal_trajectory(own, slots, trajs, headings, counts=counts)
    for r, c in enumerate(counts):
        alone = nominal_trajectory(own[r], slots[r, :c], trajs[r, :c], headings[r])
        np.testing.assert_allclose(batch[r], alone, rtol=0, atol=1e-12)
    for bad in (np.array([0, 1, 2, 3]), np.array([1, 2]), np.array([1.0, 2.0, 1.5, 3.0])):
        with pytest.raises(ValueError, match="counts"):
            nominal_trajectory(own, slots, trajs, headings, counts=bad)


def test_warm_start_shift_repeats_the_last_step():
    inputs = np.arange(10.0).reshape(5, 2)
    warm = shift(inputs, np.arange(5.0))
    np.testing.assert_array_equal(warm.inputs, [[2, 3], [4, 5], [6, 7], [8, 9], [8, 9]])
    np.testing.assert_array_equal(warm.multipliers, [1, 2, 3, 4, 4])


def test_solves_are_deterministic():
    problem = random_clf_instance(np.random.default_rng(4), MPCConfig())
    a = make_solver(MPCConfig()).solve(problem, None)
    b = make_solver(MPCConfig()).solve(problem, None)
    np.testing.assert_array_equal(a.inputs, b.inputs)


def test_configs_validate_and_presets():
    assert MPCConfig.rti().max_iterations == 1
    assert MPCConfig.converged().max_iterations > 1
    assert MPCConfig.reference().solver == "reference"
    with pytest.raises(ValueError, match="clf_curvature"):
        MPCConfig(clf_curvature="exact")
    with pytest.raises(ValueError, match="gamma"):
        MPCCBFConfig(gamma=0.0)
    with pytest.raises(ValueError, match="solver"):
        make_solver(MPCConfig(), "osqp")


def test_casadi_is_not_imported_on_the_run_time_path():
    code = (
        "import sys, formula_mpc.mpc as m; from formula_mpc.config import MPCConfig; "
        "m.make_solver(MPCConfig()); print('casadi' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


# ------------------------------------------------- controllers (not yet registered)


@pytest.mark.parametrize("method", ["mpc_clf", "mpc_cbf"])
def test_controller_sketches_follow_the_protocol(method):
    import importlib

    from formula_mpc.config import SimConfig
    from formula_mpc.controllers.base import Observation, RobotSpec

    module = importlib.import_module(f"formula_mpc.controllers.{method}")
    controller = module.build(ROBOT, SimConfig(), {"mpc": {"horizon_steps": 10}})
    assert controller.parameters()["mpc"]["horizon_steps"] == 10
    with pytest.raises(ValueError, match="unknown parameter"):
        module.build(ROBOT, SimConfig(), {"filter": {}})
    spec = RobotSpec(
        index=1,
        role="follower",
        slot=np.array([-0.5, 0.4]),
        sources=(0,),
        source_slots=np.zeros((1, 2)),
        start=np.zeros(4),
        goal=None,
        radius=ROBOT.radius,
        dt=DT,
        safety_distance=0.05,
    )
    state = controller.init(spec)
    x, leader = np.array([-0.6, 0.3, 0.2, 0.0]), np.array([0.0, 0.0, 0.0, 0.3])
    plan = None
    for k in range(5):
        obs = Observation(
            t=k * DT,
            state=x,
            source_states=leader[None],
            source_plans=None if plan is None else plan[None],
            obstacles=np.array([[1.0, 1.0, 0.2]]),
            others=leader[None],
            others_radius=np.array([ROBOT.radius]),
            frame_heading=0.0,
            frame_plan=None if plan is None else plan[:, 2],
        )
        u, state, info = controller.act(obs, state)
        assert u.shape == (2,) and np.isfinite(u).all()
        assert info.plan.shape == (11, 4) and state.warm is not None
        x = Unicycle(ROBOT).step(x, u, DT)
        plan = constant_velocity_plan(leader, 10, DT)
        leader = Unicycle(ROBOT).step(leader, np.zeros(2), DT)
