"""The dense QP of one SQP iteration, and its solution with daqp.

:class:`CondensedQP` holds the QP that ``sqp.build_qp`` stacks; :func:`solve_qp` solves it
with daqp, warm-starting the active set from a similar QP's multipliers, and
:func:`solve_dense` is the daqp call itself on plain arrays (the team solve,
``team.py``, calls it directly). Each thread keeps one daqp workspace per QP structure.
"""

from __future__ import annotations

import math
import threading
from typing import NamedTuple

import daqp
import numpy as np
from numpy.typing import NDArray

from formula_mpc.mpc.problem import _sum, all_finite

Array = NDArray[np.float64]

_DUAL_TOL = 1.0e-15
"""daqp's dual feasibility tolerance. Its default, ``1e-12``, is absolute and too loose for
these QPs: in steady state the objective's gradient is ``1e-9`` to ``1e-6`` and daqp then
stops at ``du = 0`` where a descent step exists (the plan keeps a CLF slack that a small
input would remove; in closed loop that cost ``paper-4`` 40 % in formation error)."""


_SOFT = 8
"""daqp's sense flag of a soft constraint."""


class CondensedQP(NamedTuple):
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
        full_index: Position of each constraint in the full layout (every CBF row),
            shape ``(n + r,)``, or ``None`` when no row was pruned.
        clf_scale: Factor on the CLF rows (``_row_scale``).
        buffer: The one array that ``P``, ``q``, ``A``, ``lower`` and ``upper`` are views
            of (``build_qp``), or ``None``.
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
    full_index: NDArray[np.intp] | None = None
    clf_scale: float = 1.0
    buffer: Array | None = None

    def is_finite(self) -> bool:
        """Whether every entry is finite (bounds may be daqp's +-1e30)."""
        if self.buffer is not None:  # P, q, A, lower, upper are views of it (build_qp)
            return math.isfinite(_sum(self.buffer))
        return all_finite(self.P, self.q, self.A, self.lower, self.upper)


_ACTIVE, _LOWER = 1, 2
"""daqp's sense flags of a constraint in the initial active set, and at its lower bound."""

_DUAL_START = 1.0e-12
"""A multiplier beyond this puts its constraint in the initial active set (the threshold
of daqp's own ``dual_start``)."""

_models = threading.local()
"""Per thread, one daqp model per QP structure and tolerance ``(n, n + r, soft rows,
primal tolerance)``, reused through ``Model.update`` (``Model.setup`` allocates a new
workspace on every call), with the soft weights it holds (daqp 0.11 keeps them through
``update``; ``tests/test_mpc.py`` checks alternating layouts against fresh models). The
soft-row flag is part of the key: daqp 0.11 can corrupt its heap when a model set up
without soft rows is updated with some."""


class _Workspace:
    """A daqp model and the soft-weight arrays last given to it (``Model.update`` keeps
    them: set again only when a QP brings other ones)."""

    __slots__ = ("model", "soft")

    def __init__(self, tolerance: float) -> None:
        self.model = daqp.Model()
        self.model.settings = {"primal_tol": tolerance, "dual_tol": _DUAL_TOL}
        self.soft: tuple[Array, Array] | None = None


def _workspace(size: tuple[int, int, bool], tolerance: float) -> tuple[_Workspace, bool]:
    """The thread's daqp workspace for QPs of ``size``, and whether it is new (not set up)."""
    cache = getattr(_models, "by_size", None)
    if cache is None:
        cache = _models.by_size = {}
    key = (*size, tolerance)
    workspace = cache.get(key)
    if workspace is not None:
        return workspace, False
    if len(cache) >= 64:  # MPC-CBF sizes vary with its rows: keep the cache small
        cache.clear()
    workspace = cache[key] = _Workspace(tolerance)
    return workspace, True


def warm_sense(sense: Array, duals: Array | None) -> Array:
    """daqp's sense flags with a warm-start active set: ``sense`` with the constraints
    whose multiplier in ``duals`` exceeds ``1e-12`` marked active (at the upper bound), and
    those below ``-1e-12`` active at the lower bound (what daqp's ``dual_start`` does).

    ``duals`` may carry leading batch dimensions (one row of flags per robot, shape
    ``(..., n + r)``); ``duals`` of another length than ``sense`` are ignored. Returns a new
    array (``sense``, the layout's, stays as it is)."""
    if duals is None or np.shape(duals)[-1:] != sense.shape:
        return sense.copy()
    out = np.empty(np.shape(duals), dtype=sense.dtype)
    out[...] = sense
    out[duals > _DUAL_START] |= _ACTIVE
    out[duals < -_DUAL_START] |= _ACTIVE | _LOWER
    return out


def solve_dense(
    P: Array,
    q: Array,
    A: Array,
    lower: Array,
    upper: Array,
    sense: Array,
    soft: tuple[Array, Array] | None,
    tolerance: float,
) -> tuple[Array, Array, int, int]:
    """Solve ``min 1/2 z^T P z + q^T z`` s.t. ``lower <= [z; A z] <= upper`` with daqp.

    Args:
        P: Hessian, shape ``(n, n)``, positive definite.
        q: Gradient, shape ``(n,)``.
        A: Rows, shape ``(r, n)``.
        lower: Lower bounds of ``[z; A z]``, shape ``(n + r,)``.
        upper: Upper bounds, shape ``(n + r,)``.
        sense: daqp's sense flags, shape ``(n + r,)`` (see :func:`warm_sense`); daqp may
            write into it.
        soft: ``(rho, linear)``, the soft rows' reciprocal quadratic and linear weights,
            each ``(n + r,)``, or ``None`` without soft rows. They are compared by
            identity with the weights the workspace holds, so they must not be changed in
            place (the layout's arrays are memoised and read-only).
        tolerance: daqp's primal feasibility tolerance.

    Returns:
        ``(z, lam, exitflag, iterations)`` as :func:`solve_qp`.
    """
    workspace, new = _workspace((len(q), len(upper), soft is not None), tolerance)
    model = workspace.model
    if new:
        flag = model.setup(P, q, A, upper, lower, sense)[0]
    else:
        flag = model.update(P, q, A, upper, lower, sense)
    if flag < 0:
        _models.by_size.clear()  # a failed set-up leaves the model unusable
        return np.full(len(q), np.nan), np.zeros(len(upper)), -100, 0
    held = workspace.soft
    if soft is not None and (held is None or held[0] is not soft[0] or held[1] is not soft[1]):
        # daqp wants writable buffers; the layout's constant arrays are passed as copies.
        model.soft_weights(rho_u=soft[0].copy(), w_u=soft[1].copy())
        workspace.soft = soft
    z, _, exitflag, info = model.solve()
    return np.asarray(z), np.asarray(info["lam"]), int(exitflag), int(info["iterations"])


def solve_qp(
    qp: CondensedQP, tolerance: float, duals: Array | None = None
) -> tuple[Array, Array, int, int]:
    """Solve a :class:`CondensedQP` with daqp.

    Args:
        qp: The QP.
        tolerance: daqp's primal feasibility tolerance.
        duals: Multipliers of a similar QP, shape ``(n + r,)``, whose signs give daqp its
            initial active set (a warm start: typically one iteration instead of ~40):
            above ``1e-12`` marks an active upper bound, below ``-1e-12`` an active lower
            one (what daqp's ``dual_start`` does).

    Returns:
        ``(z, lam, exitflag, iterations)``: primal step ``(n,)``, multipliers ``(n + r,)``
        (positive for an active upper bound), daqp's exit flag (1 optimal, 2 optimal with
        soft rows relaxed, negative on failure) and its iteration count.
    """
    return solve_dense(
        qp.P,
        qp.q,
        qp.A,
        qp.lower,
        qp.upper,
        warm_sense(qp.sense, duals),
        (qp.soft_rho, qp.soft_linear) if qp.has_soft_rows else None,
        tolerance,
    )
