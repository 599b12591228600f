"""Linearised terms of the horizon problem, as plain data (objective ``(P, q)``, rows ``(A, b)``).

Every function linearises one part of :class:`~formula_mpc.mpc.problem.HorizonProblem`
around an input sequence ``u`` in the condensed step ``du`` (the states are eliminated
through the sensitivities ``S[k] = d x_k / d u`` of ``model.py``). ``sqp.py`` stacks them
into one dense QP; nothing here knows the solver.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from formula_mpc.mpc.model import rollout_sums, sensitivities
from formula_mpc.mpc.problem import HorizonProblem

Array = NDArray[np.float64]


class Linearization(NamedTuple):
    """Rollout of ``u`` and its sensitivities.

    Attributes:
        inputs: The linearisation point ``u``, shape ``(H, 2)``.
        states: ``x_0 .. x_H``, shape ``(H + 1, 4)``.
        sens: ``S[k] = d x_k / d u``, shape ``(H + 1, 4, 2 H)``.
        err: ``x_k - x_ref_k``, shape ``(H + 1, 4)``.
    """

    inputs: Array
    states: Array
    sens: Array
    err: Array


def linearize(
    problem: HorizonProblem, inputs: Array, rolled: tuple[Array, Array] | None = None
) -> Linearization:
    """Roll ``inputs`` out and differentiate (analytic RK4 sensitivities).

    Args:
        problem: The horizon problem.
        inputs: The linearisation point, shape ``(H, 2)``.
        rolled: ``model.rollout_sums(x0, inputs, dt)`` if already computed (the line
            search's accepted trial): the rollout is then not repeated.
    """
    if rolled is None:
        rolled = rollout_sums(problem.x0, inputs, problem.dt)
    states, sums = rolled
    sens = sensitivities(sums, len(inputs), problem.dt)
    return Linearization(inputs=inputs, states=states, sens=sens, err=states - problem.x_ref)


def effort_objective(problem: HorizonProblem, lin: Linearization) -> tuple[Array, Array]:
    """``sum_k (u_k + du_k)^T R (u_k + du_k) dt`` as ``(diag(P), q)``, each ``(2 H,)``."""
    r = problem.effort_diagonal
    return r, r * lin.inputs.reshape(-1)


def tracking_objective(problem: HorizonProblem, lin: Linearization) -> tuple[Array, Array]:
    """Gauss-Newton model of ``sum_{k>=1} e_k^T Q_k e_k``: ``P = 2 S^T Q S``, ``q = 2 S^T Q e``.

    Returns:
        ``(P, q)`` of shapes ``(2 H, 2 H)`` and ``(2 H,)``.
    """
    root = problem.tracking_root  # sqrt(Q_k), (H, 4)
    weighted = (lin.sens[1:] * root[:, :, None]).reshape(-1, lin.sens.shape[-1])
    residual = (lin.err[1:] * root).reshape(-1)
    return 2.0 * weighted.T @ weighted, 2.0 * weighted.T @ residual


def clf_rows(problem: HorizonProblem, lin: Linearization) -> tuple[Array, Array]:
    """Linearised CLF rows (paper eq. 3): ``J_k du - delta_k <= -(V_{k+1} - decay V_k)``.

    ``J_k = 2 e_{k+1}^T W S_{k+1} - decay 2 e_k^T W S_k`` (``S_0 = 0``).

    Returns:
        ``(J, b)``: row Jacobians ``(H, 2 H)`` and right-hand sides ``(H,)``.
    """
    clf = problem.clf
    assert clf is not None
    we = lin.err * clf.error_weights  # (H + 1, 4)
    lyap = np.add.reduce(we * lin.err, axis=1)
    grad = (we[:, None, :] @ lin.sens)[:, 0]  # d V_k / d u / 2, (H + 1, 2 H)
    jac = grad[1:] - clf.decay * grad[:-1]
    jac *= 2.0
    return jac, clf.decay * lyap[:-1] - lyap[1:]


def clf_curvature(
    problem: HorizonProblem, lin: Linearization, multipliers: Array, mode: str = "lagrangian"
) -> Array:
    """Gauss-Newton curvature of the CLF rows for the SQP Hessian, shape ``(2 H, 2 H)``.

    The CLF rows are almost always slack-active with large multipliers ``mu_k``, so their
    curvature must enter the Hessian (SPEC "Solver notes"). With the multipliers of the
    previous QP, the rows' Lagrangian ``sum_k mu_k (V_{k+1} - decay V_k)`` collects on each
    ``V_m`` the coefficient ``c_m = mu_{m-1} - decay mu_m`` (``c_H = mu_{H-1}``), and the
    Gauss-Newton Hessian of ``V_m`` is ``2 S_m^T W S_m``. Modes:

    * ``"lagrangian"``: ``sum_m max(c_m, 0) 2 S_m^T W S_m``, the Lagrangian's Gauss-Newton
      Hessian with negative coefficients clipped so that the QP stays convex;
    * ``"rows"``: ``sum_k mu_k 2 S_{k+1}^T W S_{k+1}``, every row's positive part (the
      SPEC's form). It overestimates the curvature about ``1 / (beta dt)``-fold where
      consecutive rows are active, which damps the steps: measured cost gaps of a few
      percent against about 1e-5 for ``"lagrangian"`` (``benchmarks/bench_mpc.py``).

    Args:
        problem: The horizon problem (with CLF rows).
        lin: Linearisation.
        multipliers: CLF-row multipliers ``mu_0 .. mu_{H-1}``, shape ``(H,)``.
        mode: ``"lagrangian"`` or ``"rows"``.
    """
    n_u = lin.sens.shape[-1]
    out = np.empty((n_u, n_u))
    clf_curvature_into(out, problem, lin.sens, multipliers, mode)
    return out


def clf_curvature_into(
    out: Array, problem: HorizonProblem, sens: Array, multipliers: Array, mode: str
) -> None:
    """:func:`clf_curvature` written into ``out`` (``(2 H, 2 H)``, e.g. a view of the QP's
    buffer); ``sens`` is the linearisation's ``(H + 1, 4, 2 H)`` sensitivity tensor."""
    clf = problem.clf
    assert clf is not None
    mu = np.maximum(multipliers, 0.0)
    if mode == "lagrangian":
        mu[:-1] -= clf.decay * mu[1:]
        np.maximum(mu, 0.0, out=mu)
    elif mode != "rows":
        raise ValueError(f"unknown CLF curvature mode {mode!r}")
    mu *= 2.0
    root = np.sqrt(np.multiply.outer(mu, clf.error_weights))  # (H, 4), rows m = 1..H
    weighted = (sens[1:] * root[:, :, None]).reshape(-1, sens.shape[-1])
    np.matmul(weighted.T, weighted, out=out)


def cbf_rows(
    problem: HorizonProblem, lin: Linearization, rows: Array | None = None
) -> tuple[Array, Array]:
    """Linearised discrete CBF rows: ``J_kj du - sigma_kj <= h_j(p_{k+1}) - decay_j h_j(p_k)``.

    With ``h_j(p) = ||p - c_j||^2 - r_j^2`` and ``grad h_j = 2 (p - c_j)``,
    ``J_kj = -(grad h_j(p_{k+1}) S^p_{k+1} - decay_j grad h_j(p_k) S^p_k)``. Rows are ordered
    step-major (row ``k m + j``).

    Args:
        problem: The horizon problem (with CBF rows).
        lin: Linearisation.
        rows: Indices ``k m + j`` of the rows wanted (``problem.cbf_candidates``
            flattened), or ``None`` for all ``H m``.

    Returns:
        ``(J, b)``: row Jacobians ``(r, 2 H)`` and right-hand sides ``(r,)``.
    """
    cbf = problem.cbf
    assert cbf is not None
    diff = lin.states[:, None, :2] - cbf.centers  # (H + 1, m, 2)
    barrier = np.add.reduce(diff * diff, axis=-1) - cbf.radii_squared  # (H + 1, m)
    grad = diff @ lin.sens[:, :2]  # grad h / 2 along the horizon, (H + 1, m, 2 H)
    jac = cbf.decay[:, None] * grad[:-1] - grad[1:]
    jac *= 2.0
    rhs = barrier[1:] - cbf.decay * barrier[:-1]
    jac, rhs = jac.reshape(-1, jac.shape[-1]), rhs.reshape(-1)
    if rows is None:
        return jac, rhs
    return jac[rows], rhs[rows]


def speed_rows(problem: HorizonProblem, lin: Linearization) -> tuple[Array, Array, Array]:
    """Speed band ``v_lower - v_k <= S^v_k du <= v_upper - v_k`` for ``k = 1..H`` (exact).

    Returns:
        ``(J, lower, upper)`` of shapes ``(H, 2 H)``, ``(H,)``, ``(H,)``.
    """
    v = lin.states[1:, 3]
    return lin.sens[1:, 3], problem.v_lower - v, problem.v_upper - v


def input_box(problem: HorizonProblem, lin: Linearization) -> tuple[Array, Array]:
    """Simple bounds of the step: ``u_lower - u <= du <= u_upper - u``, each ``(2 H,)``."""
    return (problem.u_lower - lin.inputs).reshape(-1), (problem.u_upper - lin.inputs).reshape(-1)
