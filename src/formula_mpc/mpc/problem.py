"""The horizon problem as data: MPC-CLF (paper eq. 3) and the MPC-CBF baseline (IV-B ii).

One robot, horizon ``H``, decision ``u_0 .. u_{H-1}`` and one slack per soft row (per step
for the CLF, per step and circle for the CBF). Both methods are instances of one problem::

    min   sum_k u_k^T R u_k dt + sum_{k=1}^H (x_k - x_ref_k)^T Q_k (x_k - x_ref_k)
          + sum_k (w1 delta_k + w2 delta_k^2) + sum_kj (w1' sigma_kj + w2' sigma_kj^2)
    s.t.  x_{k+1} = RK4(x_k, u_k, dt)                                   (model.py)
          V(e_{k+1}) <= (1 - beta dt) V(e_k) + delta_k,  delta_k >= 0      (CLF rows)
          h_j(p_{k+1}) >= (1 - gamma_j) h_j(p_k) - sigma_kj, sigma_kj >= 0 (CBF rows)
          v_lower_k <= v_k <= v_upper_k (k = 1..H),   u_lower <= u_k <= u_upper.

MPC-CLF (paper eq. 3, SPEC part 3) has ``R = I``, ``Q = 0`` and the CLF rows, with
``e = x - x_hat`` and ``V(e) = e^T W e`` (``W = I`` in the paper); the continuous
``V_dot + beta V <= 0`` becomes the one-step decrease above. MPC-CBF has the tracking cost
and the discrete CBF rows with ``h_j(p) = ||p - c_j||^2 - r_j^2`` for circles ``(c_j, r_j)``
that may move along the horizon. Both solvers (``sqp.py``, ``reference.py``) read the same
:class:`HorizonProblem`, and ``evaluation.evaluate`` scores any input sequence against it.

Batches: :func:`stack` puts ``B`` problems of one structure (:func:`structure`) into one
:class:`HorizonProblem` whose per-robot fields carry a leading batch dimension (``x0`` of
shape ``(B, 4)`` and so on). Every equation of this module and of ``terms.py`` is written
once over such leading dimensions, so that one robot and a batch run the same lines.

Headings: ``x_ref``'s headings are unwrapped at construction so that ``theta_k -
x_ref_k`` equals the wrapped heading error ``wrap(theta_k - theta_hat_k)`` at the warm
start's prediction; the problem is then smooth and both solvers see the same one.

Slacks: for a given input sequence the optimal slacks are
``delta_k = max(0, V(e_{k+1}) - (1 - beta dt) V(e_k))`` (and the like for ``sigma_kj``), so
the cost of any input sequence, with those slacks, is the exact-penalty merit function.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Hashable, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]


def all_finite(*arrays: Array, extra: float = 0.0) -> bool:
    """Whether every entry of ``arrays`` (and ``extra``) is finite.

    One sum over all entries: a sum is finite only if all its terms are (NaN and inf
    propagate, and the solver's numbers are far too small to overflow).
    """
    return bool(math.isfinite(np.concatenate(arrays, axis=None).sum() + extra))


@dataclass(frozen=True)
class ClfRows:
    """Softened CLF decrease rows ``V(e_{k+1}) <= decay V(e_k) + delta_k`` (paper eq. 3).

    Attributes:
        error_weights: Diagonal of ``W`` in ``V = e^T W e``, shape ``(4,)``.
        decay: ``1 - beta dt`` [1].
        slack_weight: Linear penalty ``w1`` on each ``delta_k`` [1].
        slack_quadratic_weight: Quadratic penalty ``w2`` on each ``delta_k`` [1].
    """

    error_weights: Array
    decay: float
    slack_weight: float
    slack_quadratic_weight: float


@dataclass(frozen=True)
class CbfRows:
    """Softened discrete CBF rows ``h_j(p_{k+1}) >= decay_j h_j(p_k) - sigma_kj``.

    Attributes:
        centers: Circle centres along the horizon, shape ``(..., H + 1, m, 2)`` [m].
        radii: Keep-out radii ``R_rob + R_j + s + margin``, shape ``(..., H + 1, m)`` [m].
        decay: ``1 - gamma_j`` per circle, shape ``(..., m)`` [1].
        slack_weight: Linear penalty on each row's slack ``sigma_kj`` [1/m^2].
        slack_quadratic_weight: Quadratic penalty on each ``sigma_kj`` [1/m^4].
    """

    centers: Array
    radii: Array
    decay: Array
    slack_weight: float
    slack_quadratic_weight: float

    @property
    def n_circles(self) -> int:
        """Number of circles ``m``."""
        return int(self.radii.shape[-1])


@dataclass(frozen=True)
class HorizonProblem:
    """One robot's horizon NLP (see the module docstring), or a batch of them (:func:`stack`).

    Attributes:
        x0: Current state, shape ``(4,)`` (``(B, 4)`` for a batch).
        x_ref: Reference (nominal) states ``x_ref_0 .. x_ref_H`` with unwrapped headings,
            shape ``(H + 1, 4)`` (``(B, H + 1, 4)``).
        dt: Step of the horizon, equal to the simulator's [s].
        u_lower: Lower input bounds ``(a_min, omega_min)``, shape ``(2,)``.
        u_upper: Upper input bounds ``(a_max, omega_max)``, shape ``(2,)``.
        v_lower: Lower bounds of ``v_1 .. v_H``, shape ``(H,)`` (``(B, H)``) [m/s].
        v_upper: Upper bounds of ``v_1 .. v_H``, shape ``(H,)`` (``(B, H)``) [m/s].
        input_weights: Diagonal of ``R``, shape ``(2,)``.
        tracking_weights: Diagonal of ``Q_k`` for ``k = 1..H`` (``dt`` and the terminal
            factor included), shape ``(H, 4)``; zeros for MPC-CLF.
        clf: CLF rows, or ``None``.
        cbf: CBF rows (per-robot circles, with the batch dimension), or ``None``.
    """

    x0: Array
    x_ref: Array
    dt: float
    u_lower: Array
    u_upper: Array
    v_lower: Array
    v_upper: Array
    input_weights: Array
    tracking_weights: Array
    clf: ClfRows | None = None
    cbf: CbfRows | None = None

    def __post_init__(self) -> None:
        n = np.shape(self.v_lower)[-1] if np.ndim(self.v_lower) else -1
        lead = np.shape(self.x0)[:-1]
        expected = {
            "x0": (*lead, 4),
            "x_ref": (*lead, n + 1, 4),
            "u_lower": (2,),
            "u_upper": (2,),
            "v_lower": (*lead, n),
            "v_upper": (*lead, n),
            "input_weights": (2,),
            "tracking_weights": (n, 4),
        }
        got = [np.shape(getattr(self, name)) for name in expected]
        if got != list(expected.values()):
            for (name, shape), actual in zip(expected.items(), got, strict=True):
                if actual != shape:
                    raise ValueError(f"HorizonProblem.{name} must have shape {shape}, got {actual}")
        if self.cbf is not None:
            m = self.cbf.n_circles
            if np.shape(self.cbf.centers) != (*lead, n + 1, m, 2) or np.shape(self.cbf.decay) != (
                *lead,
                m,
            ):
                raise ValueError(
                    f"CbfRows: centers {np.shape(self.cbf.centers)}, radii "
                    f"{np.shape(self.cbf.radii)}, decay {np.shape(self.cbf.decay)} do not "
                    f"match (H + 1, m, 2), (H + 1, m), (m,) with H = {n}"
                )

    @property
    def horizon_steps(self) -> int:
        """Horizon length ``H``."""
        return int(np.shape(self.v_lower)[-1])

    @property
    def n_circles(self) -> int:
        """Number of CBF circles ``m`` (0 without CBF rows)."""
        return 0 if self.cbf is None else self.cbf.n_circles

    @functools.cached_property
    def has_tracking(self) -> bool:
        """Whether the tracking cost is present (any ``tracking_weights`` non-zero)."""
        return bool(np.any(self.tracking_weights))

    def is_finite(self, extra: tuple[Array, ...] = ()) -> bool:
        """Whether every number of the problem (and of ``extra``, a warm start's arrays)
        is finite (checked before any QP call); one sum over all of them."""
        arrays = [
            *extra,
            self.x0,
            self.x_ref,
            self.u_lower,
            self.u_upper,
            self.v_lower,
            self.v_upper,
            self.input_weights,
            self.tracking_weights,
        ]
        total = self.dt
        if self.clf is not None:
            arrays.append(self.clf.error_weights)
            total += self.clf.decay
        if self.cbf is not None:
            arrays += [self.cbf.centers, self.cbf.radii, self.cbf.decay]
        return all_finite(*arrays, extra=total)


def structure(problem: HorizonProblem) -> Hashable:
    """What problems must share to be solved as one batch: the horizon, the step, the
    input bounds and weights, the tracking weights, the CLF rows' data and the number of
    circles with their slack weights. Compared by value."""
    clf, cbf = problem.clf, problem.cbf
    return (
        problem.horizon_steps,
        problem.dt,
        np.asarray(problem.u_lower, float).tobytes(),
        np.asarray(problem.u_upper, float).tobytes(),
        np.asarray(problem.input_weights, float).tobytes(),
        np.asarray(problem.tracking_weights, float).tobytes(),
        None
        if clf is None
        else (
            np.asarray(clf.error_weights, float).tobytes(),
            clf.decay,
            clf.slack_weight,
            clf.slack_quadratic_weight,
        ),
        None if cbf is None else (cbf.n_circles, cbf.slack_weight, cbf.slack_quadratic_weight),
    )


def stack(problems: Sequence[HorizonProblem]) -> HorizonProblem:
    """``B`` problems of one :func:`structure` as one batched problem (the first's shared
    data, the per-robot fields stacked along a new leading dimension)."""
    first = problems[0]
    cbf = first.cbf
    if cbf is not None:
        cbf = CbfRows(
            centers=np.array([p.cbf.centers for p in problems]),  # type: ignore[union-attr]
            radii=np.array([p.cbf.radii for p in problems]),  # type: ignore[union-attr]
            decay=np.array([p.cbf.decay for p in problems]),  # type: ignore[union-attr]
            slack_weight=cbf.slack_weight,
            slack_quadratic_weight=cbf.slack_quadratic_weight,
        )
    return HorizonProblem(
        x0=np.array([p.x0 for p in problems], dtype=float),
        x_ref=np.array([p.x_ref for p in problems], dtype=float),
        dt=first.dt,
        u_lower=np.asarray(first.u_lower, dtype=float),
        u_upper=np.asarray(first.u_upper, dtype=float),
        v_lower=np.array([p.v_lower for p in problems], dtype=float),
        v_upper=np.array([p.v_upper for p in problems], dtype=float),
        input_weights=np.asarray(first.input_weights, dtype=float),
        tracking_weights=np.asarray(first.tracking_weights, dtype=float),
        clf=first.clf,
        cbf=cbf,
    )


def take(batch: HorizonProblem, rows: NDArray[np.intp]) -> HorizonProblem:
    """The robots ``rows`` of a batched problem, as a batched problem."""
    cbf = batch.cbf
    if cbf is not None:
        cbf = CbfRows(
            cbf.centers[rows],
            cbf.radii[rows],
            cbf.decay[rows],
            cbf.slack_weight,
            cbf.slack_quadratic_weight,
        )
    return HorizonProblem(
        x0=batch.x0[rows],
        x_ref=batch.x_ref[rows],
        dt=batch.dt,
        u_lower=batch.u_lower,
        u_upper=batch.u_upper,
        v_lower=batch.v_lower[rows],
        v_upper=batch.v_upper[rows],
        input_weights=batch.input_weights,
        tracking_weights=batch.tracking_weights,
        clf=batch.clf,
        cbf=cbf,
    )


def lyapunov(err: Array, weights: Array) -> Array:
    """``V(e_k) = e_k^T W e_k`` along the horizon, shape ``(..., H + 1)``."""
    return (err * err) @ weights


def clf_excess(problem: HorizonProblem, states: Array) -> Array:
    """``V(e_{k+1}) - decay V(e_k)`` for ``k = 0..H-1``, shape ``(..., H)`` (paper eq. 3)."""
    assert problem.clf is not None
    lyap = lyapunov(states - problem.x_ref, problem.clf.error_weights)
    return lyap[..., 1:] - problem.clf.decay * lyap[..., :-1]


def barrier_values(problem: HorizonProblem, states: Array) -> tuple[Array, Array]:
    """``h_j(p_k) = ||p_k - c_jk||^2 - r_jk^2`` and ``p_k - c_jk`` along the horizon, shapes
    ``(..., H + 1, m)`` and ``(..., H + 1, m, 2)``."""
    cbf = problem.cbf
    assert cbf is not None
    diff = states[..., :, None, :2] - cbf.centers
    return (diff * diff).sum(axis=-1) - cbf.radii * cbf.radii, diff


def cbf_excess(problem: HorizonProblem, states: Array) -> Array:
    """``decay_j h_j(p_k) - h_j(p_{k+1})`` for every step and circle, shape ``(..., H, m)``."""
    assert problem.cbf is not None
    barrier = barrier_values(problem, states)[0]
    return problem.cbf.decay[..., None, :] * barrier[..., :-1, :] - barrier[..., 1:, :]


def cbf_rows_that_may_bind(problem: HorizonProblem) -> Array:
    """The CBF rows that some input sequence meeting the hard bounds could violate.

    Every other row holds with zero slack for *every* input sequence inside the input box
    and the speed band, so dropping it from the problem changes neither the optimum nor
    any feasible point's cost: a sound pruning, not a heuristic.

    The bound: with speeds bounded by ``v_bar = max(|v_0|, |v_lower|, |v_upper|)`` the
    robot moves at most ``s = v_bar dt`` per step (RK4's position update is a weighted
    mean of ``v exp(i theta)`` over the step), so its distance to circle ``j`` at step
    ``k``, ``d_k = |p_k - c_jk|``, satisfies ``d_k >= l_k = |p_0 - c_jk| - k s`` and
    ``|d_{k+1} - d_k| <= delta_k = s + |c_j,k+1 - c_jk|`` (the centre's own motion is
    known). Row ``k`` reads ``d_{k+1}^2 - r_{k+1}^2 - (1 - gamma)(d_k^2 - r_k^2) >= 0``;
    its left side is at least ``g(d_k) = gamma d_k^2 - 2 delta_k d_k + delta_k^2 -
    r_{k+1}^2 + (1 - gamma) r_k^2``, which increases for ``d_k >= delta_k / gamma``. So
    the row cannot bind when ``l_k >= delta_k / gamma`` and ``g(l_k) >= 0``. (Far circles
    are not simply redundant: the decay rows limit how fast ``h`` may fall even far away,
    which this test accounts for.)

    Args:
        problem: A problem with CBF rows (one robot, or a batch).

    Returns:
        ``may_bind[..., k, j]`` for row ``k`` (steps ``k -> k + 1``) of circle ``j``, shape
        ``(..., H, m)``; all true where the data are not finite.
    """
    cbf = problem.cbf
    assert cbf is not None
    n, dt = problem.horizon_steps, problem.dt
    v_bar = np.maximum(
        np.abs(problem.x0[..., 3]),
        np.maximum(np.abs(problem.v_lower), np.abs(problem.v_upper)).max(axis=-1),
    )
    decay = cbf.decay[..., None, :]  # (..., 1, m)
    gamma = 1.0 - decay
    centers = cbf.centers
    step = (v_bar * dt)[..., None, None]
    away = centers[..., :-1, :, :] - problem.x0[..., None, None, :2]
    reach = np.hypot(away[..., 0], away[..., 1])  # |p_0 - c_jk|, (..., H, m)
    reach -= np.arange(n, dtype=float)[:, None] * step  # l_k
    moved = centers[..., 1:, :, :] - centers[..., :-1, :, :]
    delta = np.hypot(moved[..., 0], moved[..., 1]) + step  # delta_k, (..., H, m)
    squared = cbf.radii * cbf.radii
    g = (gamma * reach - 2.0 * delta) * reach + delta * delta
    g -= squared[..., 1:, :] - decay * squared[..., :-1, :]
    return ~((reach * gamma >= delta) & (g >= 0.0))
