"""The dense QP of one SQP iteration, and its solution with daqp.

:class:`QPLayout` holds the constant data of one QP structure (constraint types, soft-row
weights, multiplier shift); :func:`solve_dense` solves one robot's QP with daqp,
warm-starting the active set from a similar QP's multipliers. Each thread keeps one daqp
workspace per QP size.
"""

from __future__ import annotations

import functools
import threading
from typing import NamedTuple

import daqp
import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]

DUAL_TOL = 1.0e-15
"""daqp's dual feasibility tolerance. Its default, ``1e-12``, is absolute and too loose for
these QPs: in steady state the objective's gradient is ``1e-9`` to ``1e-6`` and daqp then
stops at ``du = 0`` where a descent step exists (the plan keeps a CLF slack that a small
input would remove)."""

INF = 1.0e30
"""daqp's infinite bound."""

_SOFT = 8
"""daqp's sense flag of a soft constraint."""

_ACTIVE, _LOWER = 1, 2
"""daqp's sense flags of a constraint in the initial active set, and at its lower bound."""

_DUAL_START = 1.0e-12
"""A multiplier beyond this puts its constraint in the initial active set (the threshold
of daqp's own ``dual_start``)."""


def row_scale(w1: float) -> float:
    """Factor on a soft row family in the QP: its linear slack price, so that daqp's
    tolerances are tolerances on the cost (1 where the price is 0)."""
    return w1 if w1 > 0 else 1.0


class QPLayout(NamedTuple):
    """Constant data of one QP structure: ``2 H`` variables, then ``n_clf`` CLF rows,
    ``n_cbf`` CBF rows and ``H`` speed rows (memoised by :func:`layout`; read-only).

    Attributes:
        n: Horizon ``H``.
        n_clf: CLF rows.
        n_cbf: CBF rows.
        sense: daqp constraint types, shape ``(2 H + r,)``.
        soft_linear: Linear slack weights, shape ``(2 H + r,)``.
        soft_rho: Reciprocal quadratic slack weights, shape ``(2 H + r,)``.
        lower: Lower bounds with the soft rows' ``-inf`` filled in, shape ``(2 H + r,)``.
        dual_shift: Index that shifts the QP multipliers one horizon step (block by
            block, the last step repeated), shape ``(2 H + r,)``.
        clf_scale: Factor on the CLF rows (:func:`row_scale`).
        cbf_scale: Factor on the CBF rows.
        key: The numbers the layout is made from (what :func:`layout` was called with).
    """

    n: int
    n_clf: int
    n_cbf: int
    sense: NDArray[np.int32]
    soft_linear: Array
    soft_rho: Array
    lower: Array
    dual_shift: NDArray[np.intp]
    clf_scale: float
    cbf_scale: float
    key: tuple

    @property
    def size(self) -> int:
        """Variables plus rows."""
        return len(self.sense)

    @property
    def has_soft_rows(self) -> bool:
        """Whether any row is soft."""
        return self.n_clf + self.n_cbf > 0


def _step_shift(n: int, width: int, start: int) -> list[int]:
    """Indices that shift a block of ``n`` steps of ``width`` entries by one step."""
    return [start + min(i + width, n * width - width + i % width) for i in range(n * width)]


@functools.lru_cache(maxsize=64)
def layout(
    n: int,
    n_clf: int,
    n_cbf: int,
    clf_weights: tuple[float, float],
    cbf_weights: tuple[float, float],
) -> QPLayout:
    """The :class:`QPLayout` of ``n`` steps, ``n_clf`` CLF rows and ``n_cbf`` CBF rows, with
    each soft family's ``(w1, w2)`` slack weights."""
    nu = 2 * n
    size = nu + n_clf + n_cbf + n
    sense = np.zeros(size, dtype=np.int32)
    soft_linear = np.zeros(size)
    soft_rho = np.ones(size)
    lower = np.empty(size)
    start = nu
    for count, (w1, w2) in ((n_clf, clf_weights), (n_cbf, cbf_weights)):
        # Rows scaled by sigma: the slack sigma s costs (w1 / sigma) + (w2 / sigma^2).
        rows, scale = slice(start, start + count), row_scale(w1)
        sense[rows] = _SOFT
        soft_linear[rows] = w1 / scale
        soft_rho[rows] = 0.5 * scale * scale / w2 if count else 1.0
        lower[rows] = -INF
        start += count
    shift = _step_shift(n, 2, 0)
    start = nu
    for count in (n_clf, n_cbf, n):
        if count:
            shift += _step_shift(n, count // n, start)
        start += count
    dual_shift = np.array(shift, dtype=np.intp)
    for array in (sense, soft_linear, soft_rho, lower, dual_shift):
        array.flags.writeable = False  # shared by every QP of the structure
    return QPLayout(
        n,
        n_clf,
        n_cbf,
        sense,
        soft_linear,
        soft_rho,
        lower,
        dual_shift,
        row_scale(clf_weights[0]),
        row_scale(cbf_weights[0]),
        (n, n_clf, n_cbf, clf_weights, cbf_weights),
    )


def warm_sense(sense: Array, duals: Array | None) -> NDArray[np.int32]:
    """daqp's sense flags with a warm-start active set: ``sense`` with the constraints
    whose multiplier in ``duals`` exceeds ``1e-12`` marked active (at the upper bound), and
    those below ``-1e-12`` active at the lower bound (what daqp's ``dual_start`` does).

    ``duals`` may carry leading batch dimensions (one row of flags per robot); returns a
    new array."""
    if duals is None:
        return sense.copy()
    out = np.empty(np.shape(duals), dtype=sense.dtype)
    out[...] = sense
    out[duals > _DUAL_START] |= _ACTIVE
    out[duals < -_DUAL_START] |= _ACTIVE | _LOWER
    return out


_models = threading.local()
"""Per thread, one daqp workspace per QP size and tolerance, reused through
``Model.update`` (``Model.setup`` allocates a new workspace on every call). The soft-row
flag is part of the key: a model set up without soft rows is never updated with some."""


class _Workspace:
    """A daqp model and the :attr:`QPLayout.key` of the soft weights it holds
    (``Model.update`` keeps them: they are set again only for another layout)."""

    __slots__ = ("model", "soft")

    def __init__(self, tolerance: float) -> None:
        self.model = daqp.Model()
        self.model.settings = {"primal_tol": tolerance, "dual_tol": DUAL_TOL}
        self.soft: tuple | None = None


def _workspace(key: tuple[int, int, bool, float]) -> tuple[_Workspace, bool]:
    """The thread's daqp workspace for QPs of ``key``, and whether it is new (not set up)."""
    cache = getattr(_models, "by_size", None)
    if cache is None:
        cache = _models.by_size = {}
    workspace = cache.get(key)
    if workspace is not None:
        return workspace, False
    if len(cache) >= 64:  # MPC-CBF sizes vary with its rows: keep the cache small
        cache.clear()
    workspace = cache[key] = _Workspace(key[3])
    return workspace, True


def solve_dense(
    P: Array,
    q: Array,
    A: Array,
    lower: Array,
    upper: Array,
    sense: NDArray[np.int32],
    qp_layout: QPLayout,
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
        qp_layout: The QP's layout (its soft rows' weights).
        tolerance: daqp's primal feasibility tolerance.

    Returns:
        ``(z, lam, exitflag, iterations)``: primal step ``(n,)``, multipliers ``(n + r,)``
        (positive for an active upper bound), daqp's exit flag (1 optimal, 2 optimal with
        soft rows relaxed, negative on failure) and its iteration count.
    """
    workspace, new = _workspace((len(q), len(upper), qp_layout.has_soft_rows, tolerance))
    model = workspace.model
    P, q, A = np.ascontiguousarray(P), np.ascontiguousarray(q), np.ascontiguousarray(A)
    lower, upper = np.ascontiguousarray(lower), np.ascontiguousarray(upper)
    if new:
        flag = model.setup(P, q, A, upper, lower, sense)[0]
    else:
        flag = model.update(P, q, A, upper, lower, sense)
    if flag < 0:
        _models.by_size.clear()  # a failed set-up leaves the model unusable
        return np.full(len(q), np.nan), np.zeros(len(upper)), -100, 0
    if qp_layout.has_soft_rows and workspace.soft != qp_layout.key:
        # daqp wants writable buffers: copies of the layout's.
        model.soft_weights(rho_u=qp_layout.soft_rho.copy(), w_u=qp_layout.soft_linear.copy())
        workspace.soft = qp_layout.key
    z, _, exitflag, info = model.solve()
    return np.asarray(z), np.asarray(info["lam"]), int(exitflag), int(info["iterations"])
