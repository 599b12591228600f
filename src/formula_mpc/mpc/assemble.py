"""The QPs of one SQP iteration for a batch: the linearised terms of ``terms.py`` stacked
into one dense QP per robot (:func:`build_qps`), in the layout of ``qp.py``, and the CBF
rows each robot's QP may leave out (:func:`pruned`)."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from formula_mpc.mpc import terms
from formula_mpc.mpc.problem import HorizonProblem
from formula_mpc.mpc.qp import QPLayout, layout

Array = NDArray[np.float64]
Index = NDArray[np.intp]


def layout_of(problem: HorizonProblem, n_cbf: int | None = None) -> QPLayout:
    """The QP layout of ``problem`` (one robot or a batch): all its CBF rows, or ``n_cbf``."""
    n, m = problem.horizon_steps, problem.n_circles
    clf, cbf = problem.clf, problem.cbf
    return layout(
        n,
        n if clf is not None else 0,
        n * m if n_cbf is None else n_cbf,
        (clf.slack_weight, clf.slack_quadratic_weight) if clf is not None else (0.0, 1.0),
        (cbf.slack_weight, cbf.slack_quadratic_weight) if m else (0.0, 1.0),  # type: ignore[union-attr]
    )


class BatchQP(NamedTuple):
    """The QPs of a batch in the full layout (every CBF row), batch dimension first.

    Attributes:
        P: Hessians, shape ``(B, 2H, 2H)``.
        q: Gradients, shape ``(B, 2H)``.
        A: Rows (CLF, CBF, speed), shape ``(B, r, 2H)``.
        lower: Lower bounds of ``[du; A du]``, shape ``(B, 2H + r)``.
        upper: Upper bounds, shape ``(B, 2H + r)``.
        finite: Whether each robot's QP data are all finite, shape ``(B,)``.
    """

    P: Array
    q: Array
    A: Array
    lower: Array
    upper: Array
    finite: NDArray[np.bool_]


def build_qps(
    problem: HorizonProblem, lin: terms.Linearization, multipliers: Array | None, curvature: str
) -> BatchQP:
    """Stack the linearised terms of a batch into one dense QP per robot.

    Args:
        problem: A batched problem (``problem.stack``).
        lin: Its linearisation.
        multipliers: Previous CLF-row multipliers, shape ``(B, H)``, or ``None``.
        curvature: CLF curvature mode (``"none"`` leaves it out).
    """
    full = layout_of(problem)
    b, nu = len(lin.inputs), 2 * problem.horizon_steps
    if problem.clf is not None and curvature != "none" and multipliers is not None:
        P = terms.clf_curvature(problem, lin, multipliers, curvature)
    else:
        P = np.zeros((b, nu, nu))
    diagonal, q = terms.effort_objective(problem, lin)
    P[:, np.arange(nu), np.arange(nu)] += diagonal
    if problem.has_tracking:
        p_track, q_track = terms.tracking_objective(problem, lin)
        P += p_track
        q = q + q_track
    n_clf, n_cbf = full.n_clf, full.n_cbf
    A = np.empty((b, full.size - nu, nu))
    lower, upper = np.empty((b, full.size)), np.empty((b, full.size))
    lower[:, nu:] = full.lower[nu:]  # the soft rows' -inf; the speed rows' are set below
    lower[:, :nu], upper[:, :nu] = terms.input_box(problem, lin)
    if n_clf:
        jac, rhs = terms.clf_rows(problem, lin)
        np.multiply(jac, full.clf_scale, out=A[:, :n_clf])
        np.multiply(rhs, full.clf_scale, out=upper[:, nu : nu + n_clf])
    if n_cbf:
        jac, rhs = terms.cbf_rows(problem, lin)
        np.multiply(jac, full.cbf_scale, out=A[:, n_clf : n_clf + n_cbf])
        np.multiply(rhs, full.cbf_scale, out=upper[:, nu + n_clf : nu + n_clf + n_cbf])
    speed = n_clf + n_cbf
    A[:, speed:], lower[:, nu + speed :], upper[:, nu + speed :] = terms.speed_rows(problem, lin)
    with np.errstate(invalid="ignore", over="ignore"):
        total = P.sum(axis=(1, 2)) + q.sum(axis=1) + A.sum(axis=(1, 2))
        total += lower.sum(axis=1) + upper.sum(axis=1)
    return BatchQP(P, q, A, lower, upper, np.isfinite(total))


class Pruned(NamedTuple):
    """One robot's QP with the CBF rows that cannot bind left out."""

    layout: QPLayout
    index: Index | None  # position of each kept constraint in the full layout; None: all


def pruned(problem: HorizonProblem, candidates: Array | None, full: QPLayout) -> list[Pruned]:
    """Per robot of a batch, its QP's layout and kept constraints (``candidates``:
    ``cbf_rows_that_may_bind`` flattened per robot, or ``None`` without CBF rows)."""
    if candidates is None:
        return [Pruned(full, None)] * len(problem.x0)
    nu, n_clf, n_cbf = 2 * full.n, full.n_clf, full.n_cbf
    out = []
    for keep in candidates:
        if keep.all():
            out.append(Pruned(full, None))
            continue
        kept = np.flatnonzero(keep)
        base = nu + n_clf
        index = np.concatenate(
            [np.arange(base), base + kept, base + n_cbf + np.arange(full.n)]
        ).astype(np.intp)
        out.append(Pruned(layout_of(problem, len(kept)), index))
    return out
