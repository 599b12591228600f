"""Linearised terms of the horizon problem, as plain data (objective ``(P, q)``, rows ``(A, b)``).

Every function linearises one part of :class:`~formula_mpc.mpc.problem.HorizonProblem`
around input sequences ``u`` in the condensed step ``du`` (the states are eliminated
through the sensitivities ``S[k] = d x_k / d u`` of ``model.py``), for one robot or a
batch: every array carries the problem's leading dimensions. ``sqp.py`` stacks them into
dense QPs; nothing here knows the solver.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from formula_mpc.mpc.model import rollout_sums, sensitivities
from formula_mpc.mpc.problem import HorizonProblem, barrier_values, lyapunov

Array = NDArray[np.float64]


class Linearization(NamedTuple):
    """Rollouts of ``u`` and their sensitivities.

    Attributes:
        inputs: The linearisation point ``u``, shape ``(..., H, 2)``.
        states: ``x_0 .. x_H``, shape ``(..., H + 1, 4)``.
        sens: ``S[k] = d x_k / d u``, shape ``(..., H + 1, 4, 2 H)``.
        err: ``x_k - x_ref_k``, shape ``(..., H + 1, 4)``.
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
        problem: The horizon problem (one robot, or a batch).
        inputs: The linearisation point, shape ``(..., H, 2)``.
        rolled: ``model.rollout_sums(x0, inputs, dt)`` if already computed (the line
            search's accepted trial): the rollout is then not repeated.
    """
    if rolled is None:
        rolled = rollout_sums(problem.x0, inputs, problem.dt)
    states, sums = rolled
    sens = sensitivities(sums, inputs.shape[-2], problem.dt)
    return Linearization(inputs=inputs, states=states, sens=sens, err=states - problem.x_ref)


def effort_objective(problem: HorizonProblem, lin: Linearization) -> tuple[Array, Array]:
    """``sum_k (u_k + du_k)^T R (u_k + du_k) dt`` as ``(diag(P), q)``: the diagonal
    ``2 R dt`` of shape ``(2 H,)`` and ``q`` of shape ``(..., 2 H)``."""
    diagonal = np.tile(2.0 * problem.dt * np.asarray(problem.input_weights), problem.horizon_steps)
    return diagonal, diagonal * lin.inputs.reshape(*lin.inputs.shape[:-2], -1)


def _gram(weighted: Array) -> Array:
    """``W^T W`` over the last two axes."""
    return np.swapaxes(weighted, -1, -2) @ weighted


def tracking_objective(problem: HorizonProblem, lin: Linearization) -> tuple[Array, Array]:
    """Gauss-Newton model of ``sum_{k>=1} e_k^T Q_k e_k``: ``P = 2 S^T Q S``, ``q = 2 S^T Q e``.

    Returns:
        ``(P, q)`` of shapes ``(..., 2 H, 2 H)`` and ``(..., 2 H)``.
    """
    root = np.sqrt(problem.tracking_weights)  # sqrt(Q_k), (H, 4)
    lead, n_u = lin.sens.shape[:-3], lin.sens.shape[-1]
    weighted = (lin.sens[..., 1:, :, :] * root[:, :, None]).reshape(*lead, -1, n_u)
    residual = (lin.err[..., 1:, :] * root).reshape(*lead, -1)
    return 2.0 * _gram(weighted), 2.0 * (residual[..., None, :] @ weighted)[..., 0, :]


def clf_rows(problem: HorizonProblem, lin: Linearization) -> tuple[Array, Array]:
    """Linearised CLF rows (paper eq. 3): ``J_k du - delta_k <= -(V_{k+1} - decay V_k)``.

    ``J_k = 2 e_{k+1}^T W S_{k+1} - decay 2 e_k^T W S_k`` (``S_0 = 0``).

    Returns:
        ``(J, b)``: row Jacobians ``(..., H, 2 H)`` and right-hand sides ``(..., H)``.
    """
    clf = problem.clf
    assert clf is not None
    lyap = lyapunov(lin.err, clf.error_weights)
    grad = ((lin.err * clf.error_weights)[..., None, :] @ lin.sens)[..., 0, :]  # dV_k/du / 2
    jac = 2.0 * (grad[..., 1:, :] - clf.decay * grad[..., :-1, :])
    return jac, clf.decay * lyap[..., :-1] - lyap[..., 1:]


def clf_curvature(
    problem: HorizonProblem, lin: Linearization, multipliers: Array, mode: str = "lagrangian"
) -> Array:
    """Gauss-Newton curvature of the CLF rows for the SQP Hessian, shape ``(..., 2H, 2H)``.

    The CLF rows are almost always slack-active with large multipliers ``mu_k``, so their
    curvature must enter the Hessian (SPEC "Solver notes"). With the multipliers of the
    previous QP, the rows' Lagrangian ``sum_k mu_k (V_{k+1} - decay V_k)`` collects on each
    ``V_m`` the coefficient ``c_m = mu_{m-1} - decay mu_m`` (``c_H = mu_{H-1}``), and the
    Gauss-Newton Hessian of ``V_m`` is ``2 S_m^T W S_m``. Modes:

    * ``"lagrangian"``: ``sum_m max(c_m, 0) 2 S_m^T W S_m``, the Lagrangian's Gauss-Newton
      Hessian with negative coefficients clipped so that the QP stays convex;
    * ``"rows"``: ``sum_k mu_k 2 S_{k+1}^T W S_{k+1}``, every row's positive part (the
      SPEC's form). It overestimates the curvature about ``1 / (beta dt)``-fold where
      consecutive rows are active, which damps the steps.

    Args:
        problem: The horizon problem (with CLF rows).
        lin: Linearisation.
        multipliers: CLF-row multipliers ``mu_0 .. mu_{H-1}``, shape ``(..., H)``.
        mode: ``"lagrangian"`` or ``"rows"``.
    """
    clf = problem.clf
    assert clf is not None
    mu = np.maximum(multipliers, 0.0)
    if mode == "lagrangian":
        mu[..., :-1] -= clf.decay * mu[..., 1:]
        np.maximum(mu, 0.0, out=mu)
    elif mode != "rows":
        raise ValueError(f"unknown CLF curvature mode {mode!r}")
    root = np.sqrt(2.0 * mu[..., :, None] * clf.error_weights)  # (..., H, 4), rows m = 1..H
    lead, n_u = lin.sens.shape[:-3], lin.sens.shape[-1]
    weighted = (lin.sens[..., 1:, :, :] * root[..., None]).reshape(*lead, -1, n_u)
    return _gram(weighted)


def cbf_rows(problem: HorizonProblem, lin: Linearization) -> tuple[Array, Array]:
    """Linearised discrete CBF rows: ``J_kj du - sigma_kj <= h_j(p_{k+1}) - decay_j h_j(p_k)``.

    With ``h_j(p) = ||p - c_j||^2 - r_j^2`` and ``grad h_j = 2 (p - c_j)``,
    ``J_kj = -(grad h_j(p_{k+1}) S^p_{k+1} - decay_j grad h_j(p_k) S^p_k)``. Rows are ordered
    step-major (row ``k m + j``).

    Returns:
        ``(J, b)``: row Jacobians ``(..., H m, 2 H)`` and right-hand sides ``(..., H m)``.
    """
    cbf = problem.cbf
    assert cbf is not None
    barrier, diff = barrier_values(problem, lin.states)
    grad = diff @ lin.sens[..., :, :2, :]  # grad h / 2 along the horizon, (..., H + 1, m, 2H)
    decay = cbf.decay[..., None, :]  # (..., 1, m)
    jac = 2.0 * (decay[..., None] * grad[..., :-1, :, :] - grad[..., 1:, :, :])
    rhs = barrier[..., 1:, :] - decay * barrier[..., :-1, :]
    lead = rhs.shape[:-2]
    return jac.reshape(*lead, -1, jac.shape[-1]), rhs.reshape(*lead, -1)


def speed_rows(problem: HorizonProblem, lin: Linearization) -> tuple[Array, Array, Array]:
    """Speed band ``v_lower - v_k <= S^v_k du <= v_upper - v_k`` for ``k = 1..H`` (exact).

    Returns:
        ``(J, lower, upper)`` of shapes ``(..., H, 2 H)``, ``(..., H)``, ``(..., H)``.
    """
    v = lin.states[..., 1:, 3]
    return lin.sens[..., 1:, 3, :], problem.v_lower - v, problem.v_upper - v


def input_box(problem: HorizonProblem, lin: Linearization) -> tuple[Array, Array]:
    """Simple bounds of the step: ``u_lower - u <= du <= u_upper - u``, each ``(..., 2 H)``."""
    lead = lin.inputs.shape[:-2]
    return (
        (problem.u_lower - lin.inputs).reshape(*lead, -1),
        (problem.u_upper - lin.inputs).reshape(*lead, -1),
    )
