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
:class:`HorizonProblem`, and :func:`evaluate` scores any input sequence against it.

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
import operator
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from formula_mpc.mpc.model import rollout

Array = NDArray[np.float64]

# Direct ufunc reductions: the ``ndarray.sum``/``max`` methods go through a Python wrapper
# that costs about a microsecond per call, and the solver makes dozens per solve.
_sum = np.add.reduce
_max = np.maximum.reduce
_min = np.minimum.reduce


def all_finite(*arrays: Array, extra: float = 0.0) -> bool:
    """Whether every entry of ``arrays`` (and ``extra``) is finite.

    One sum over all entries: a sum is finite only if all its terms are (NaN and inf
    propagate, and the solver's numbers are far too small to overflow).
    """
    return bool(math.isfinite(_sum(np.concatenate(arrays, axis=None)) + extra))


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
        centers: Circle centres along the horizon, shape ``(H + 1, m, 2)`` [m].
        radii: Keep-out radii ``R_rob + R_j + s + margin``, shape ``(H + 1, m)`` [m].
        decay: ``1 - gamma_j`` per circle, shape ``(m,)`` [1].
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
        return int(self.radii.shape[1])

    @functools.cached_property
    def radii_squared(self) -> Array:
        """``radii ** 2``, shape ``(H + 1, m)`` [m^2]."""
        return self.radii * self.radii


_SHAPED_FIELDS = (
    "x0",
    "x_ref",
    "u_lower",
    "u_upper",
    "v_upper",
    "input_weights",
    "tracking_weights",
)
_shaped_fields = operator.attrgetter(*_SHAPED_FIELDS)
"""The values of ``_SHAPED_FIELDS`` of a problem, in that order."""


@dataclass(frozen=True)
class HorizonProblem:
    """One robot's horizon NLP (see the module docstring).

    Attributes:
        x0: Current state, shape ``(4,)``.
        x_ref: Reference (nominal) states ``x_ref_0 .. x_ref_H`` with unwrapped headings,
            shape ``(H + 1, 4)``.
        dt: Step of the horizon, equal to the simulator's [s].
        u_lower: Lower input bounds ``(a_min, omega_min)``, shape ``(2,)``.
        u_upper: Upper input bounds ``(a_max, omega_max)``, shape ``(2,)``.
        v_lower: Lower bounds of ``v_1 .. v_H``, shape ``(H,)`` [m/s].
        v_upper: Upper bounds of ``v_1 .. v_H``, shape ``(H,)`` [m/s].
        input_weights: Diagonal of ``R``, shape ``(2,)``.
        tracking_weights: Diagonal of ``Q_k`` for ``k = 1..H`` (``dt`` and the terminal
            factor included), shape ``(H, 4)``; zeros for MPC-CLF.
        clf: CLF rows, or ``None``.
        cbf: CBF rows, or ``None``.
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
        n = len(self.v_lower)
        shaped = _shaped_fields(self)
        try:  # the fields are arrays: their shapes without a call per field
            got = tuple([value.shape for value in shaped])
        except AttributeError:  # lists or tuples: np.shape
            got = tuple(np.shape(value) for value in shaped)
        if got != ((4,), (n + 1, 4), (2,), (2,), (n,), (2,), (n, 4)):
            expected = {
                "x0": (4,),
                "x_ref": (n + 1, 4),
                "u_lower": (2,),
                "u_upper": (2,),
                "v_upper": (n,),
                "input_weights": (2,),
                "tracking_weights": (n, 4),
            }
            for name, shape in expected.items():
                if np.shape(getattr(self, name)) != shape:
                    raise ValueError(
                        f"HorizonProblem.{name} must have shape {shape}, got "
                        f"{np.shape(getattr(self, name))}"
                    )
        if self.cbf is not None:
            m = self.cbf.n_circles
            if np.shape(self.cbf.centers) != (n + 1, m, 2) or np.shape(self.cbf.decay) != (m,):
                raise ValueError(
                    f"CbfRows: centers {np.shape(self.cbf.centers)}, radii "
                    f"{np.shape(self.cbf.radii)}, decay {np.shape(self.cbf.decay)} do not "
                    f"match (H + 1, m, 2), (H + 1, m), (m,) with H = {n}"
                )

    @property
    def horizon_steps(self) -> int:
        """Horizon length ``H``."""
        return len(self.v_lower)

    @functools.cached_property
    def effort_diagonal(self) -> Array:
        """Hessian diagonal ``2 R dt`` of the effort over ``u.reshape(-1)``, ``(2 H,)``."""
        out = np.empty((self.horizon_steps, 2))
        out[:] = self.input_weights
        out *= 2.0 * self.dt
        return out.reshape(-1)

    @functools.cached_property
    def has_tracking(self) -> bool:
        """Whether the tracking cost is present (any ``tracking_weights`` non-zero)."""
        return bool(self.tracking_weights.any())

    @functools.cached_property
    def tracking_root(self) -> Array:
        """``sqrt(tracking_weights)``, shape ``(H, 4)``."""
        return np.sqrt(self.tracking_weights)

    @functools.cached_property
    def cbf_candidates(self) -> Array:
        """CBF rows that may bind, shape ``(H, m)`` (bool); see :func:`cbf_rows_that_may_bind`."""
        return cbf_rows_that_may_bind(self)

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


@dataclass(frozen=True)
class Evaluation:
    """An input sequence scored against a :class:`HorizonProblem`.

    Attributes:
        states: Predicted states, shape ``(H + 1, 4)``.
        cost: Objective with the optimal slacks for these inputs (the exact-penalty
            merit) [1].
        effort_cost: ``sum u^T R u dt`` [1].
        tracking_cost: ``sum e^T Q e`` [1].
        clf_slack: Slack each CLF row needs, ``delta_k``, shape ``(H,)``; zeros without
            CLF rows.
        cbf_slack: Slack each CBF row needs, ``sigma_kj``, shape ``(H, m)`` [m^2]; shape
            ``(H, 0)`` without CBF rows.
        input_violation: Largest excursion of an input outside its box [m/s^2, rad/s].
        speed_violation: Largest excursion of a predicted speed outside its band [m/s].
    """

    states: Array
    cost: float
    effort_cost: float
    tracking_cost: float
    clf_slack: Array
    cbf_slack: Array
    input_violation: float
    speed_violation: float

    @property
    def slack_total(self) -> float:
        """Sum of all slacks."""
        cbf = _sum(self.cbf_slack, axis=None) if self.cbf_slack.size else 0.0  # 0.0: an empty sum
        return float(_sum(self.clf_slack, axis=None) + cbf)

    @property
    def slack_max(self) -> float:
        """Largest slack."""
        cbf = _max(self.cbf_slack, axis=None, initial=0.0) if self.cbf_slack.size else 0.0
        return float(max(_max(self.clf_slack, axis=None, initial=0.0), cbf))


def clf_excess(problem: HorizonProblem, states: Array) -> Array:
    """``V(e_{k+1}) - decay V(e_k)`` for ``k = 0..H-1``, shape ``(H,)`` (paper eq. 3)."""
    assert problem.clf is not None
    err = states - problem.x_ref
    lyap = (err * err) @ problem.clf.error_weights
    return lyap[1:] - problem.clf.decay * lyap[:-1]


def cbf_excess(problem: HorizonProblem, states: Array) -> Array:
    """``decay_j h_j(p_k) - h_j(p_{k+1})`` for every step and circle, shape ``(H, m)``."""
    assert problem.cbf is not None
    diff = states[:, None, :2] - problem.cbf.centers
    barrier = _sum(diff * diff, axis=-1) - problem.cbf.radii_squared
    return problem.cbf.decay * barrier[:-1] - barrier[1:]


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
        problem: A problem with CBF rows.

    Returns:
        ``may_bind[k, j]`` for row ``k`` (steps ``k -> k + 1``) of circle ``j``, shape
        ``(H, m)``; all true where the data are not finite.
    """
    cbf = problem.cbf
    assert cbf is not None
    n, dt = problem.horizon_steps, problem.dt
    v_bar = max(
        abs(float(problem.x0[3])),
        -float(_min(problem.v_lower)),
        float(_max(problem.v_upper)),
        float(_max(problem.v_lower)),
        -float(_min(problem.v_upper)),
    )
    gamma = 1.0 - cbf.decay  # (m,)
    centers = cbf.centers
    step = v_bar * dt
    away = centers[:-1] - problem.x0[:2]
    reach = np.hypot(away[..., 0], away[..., 1])  # |p_0 - c_jk|, (H, m)
    reach -= _step_counts(n) * step  # l_k
    moved = centers[1:] - centers[:-1]
    delta = np.hypot(moved[..., 0], moved[..., 1])
    delta += step  # delta_k, (H, m)
    squared = cbf.radii_squared
    g = (gamma * reach - 2.0 * delta) * reach + delta * delta
    g -= squared[1:] - cbf.decay * squared[:-1]
    return ~((reach * gamma >= delta) & (g >= 0.0))


@functools.lru_cache(maxsize=16)
def _step_counts(n: int) -> Array:
    """``0 .. n - 1`` as a column, shape ``(n, 1)`` (memoised, read-only)."""
    counts = np.arange(n, dtype=float)[:, None]
    counts.flags.writeable = False
    return counts


class CostParts(NamedTuple):
    """The objective of an input sequence, term by term, with its optimal slacks."""

    effort: float
    tracking: float
    slack_cost: float
    clf_slack: Array
    cbf_slack: Array

    @property
    def total(self) -> float:
        """The objective (the exact-penalty merit)."""
        return self.effort + self.tracking + self.slack_cost


def cost_parts(problem: HorizonProblem, inputs: Array, states: Array) -> CostParts:
    """Objective terms and optimal slacks of ``inputs`` (shape ``(H, 2)``) with their
    rollout ``states`` (shape ``(H + 1, 4)``)."""
    effort = problem.dt * float(_sum(inputs * inputs, 0) @ problem.input_weights)
    tracking = 0.0
    if problem.has_tracking:
        err = states[1:] - problem.x_ref[1:]
        tracking = float(_sum(err * err * problem.tracking_weights, axis=None))
    slack_cost = 0.0
    clf, cbf = problem.clf, problem.cbf
    if clf is not None:
        clf_slack = np.maximum(clf_excess(problem, states), 0.0)
        slack_cost += float(
            clf.slack_weight * _sum(clf_slack)
            + clf.slack_quadratic_weight * (clf_slack @ clf_slack)
        )
    else:
        clf_slack = _zeros(problem.horizon_steps, None)
    if cbf is not None and cbf.n_circles:
        cbf_slack = np.maximum(cbf_excess(problem, states), 0.0)
        slack_cost += float(
            cbf.slack_weight * _sum(cbf_slack, axis=None)
            + cbf.slack_quadratic_weight * _sum(cbf_slack * cbf_slack, axis=None)
        )
    else:
        cbf_slack = _zeros(problem.horizon_steps, 0)
    return CostParts(effort, tracking, slack_cost, clf_slack, cbf_slack)


@functools.lru_cache(maxsize=16)
def _zeros(n: int, columns: int | None) -> Array:
    """Zeros of shape ``(n,)`` or ``(n, columns)`` (memoised, read-only): absent slacks."""
    zeros = np.zeros(n if columns is None else (n, columns))
    zeros.flags.writeable = False
    return zeros


def merit(problem: HorizonProblem, inputs: Array, states: Array) -> float:
    """Cost of an input sequence with its optimal slacks (the exact-penalty merit).

    Args:
        problem: The horizon problem.
        inputs: Inputs, shape ``(H, 2)``.
        states: Their rollout, shape ``(H + 1, 4)``.
    """
    return cost_parts(problem, inputs, states).total


def bound_violations(
    inputs: Array, speeds: Array, u_lower: Array, u_upper: Array, v_lower: Array, v_upper: Array
) -> tuple[Array, Array]:
    """Largest excursions outside the input box and the speed band, for a batch.

    Args:
        inputs: Inputs, shape ``(B, H, 2)``.
        speeds: Their predicted speeds ``v_1 .. v_H``, shape ``(B, H)`` [m/s].
        u_lower: Lower input bounds, shape ``(2,)``.
        u_upper: Upper input bounds, shape ``(2,)``.
        v_lower: Lower speed bounds, shape ``(B, H)`` or ``(H,)`` [m/s].
        v_upper: Upper speed bounds, shape ``(B, H)`` or ``(H,)`` [m/s].

    Returns:
        ``(input_violation, speed_violation)``, each ``(B,)``, zero where within bounds.
    """
    inputs_out = _max(np.maximum(inputs - u_upper, u_lower - inputs), axis=(1, 2))
    speeds_out = _max(np.maximum(speeds - v_upper, v_lower - speeds), axis=1)
    # Python's max(x, 0.0), element by element (it keeps x when x is -0.0 or NaN).
    return (
        np.where(inputs_out < 0.0, 0.0, inputs_out),
        np.where(speeds_out < 0.0, 0.0, speeds_out),
    )


def evaluate(
    problem: HorizonProblem,
    inputs: Array,
    states: Array | None = None,
    parts: CostParts | None = None,
) -> Evaluation:
    """Score an input sequence: cost with optimal slacks, slacks, hard-bound violations.

    Args:
        problem: The horizon problem.
        inputs: Inputs, shape ``(H, 2)``.
        states: Their rollout, shape ``(H + 1, 4)``, if already computed.
        parts: Their :func:`cost_parts`, if already computed.

    Returns:
        The :class:`Evaluation`.
    """
    if states is None:
        states = rollout(problem.x0, inputs, problem.dt)
    if parts is None:
        parts = cost_parts(problem, inputs, states)
    effort, tracking, slack_cost, clf_slack, cbf_slack = parts
    input_violation, speed_violation = bound_violations(
        inputs[None],
        states[None, 1:, 3],
        problem.u_lower,
        problem.u_upper,
        problem.v_lower,
        problem.v_upper,
    )
    return Evaluation(
        states=states,
        cost=effort + tracking + slack_cost,
        effort_cost=effort,
        tracking_cost=tracking,
        clf_slack=clf_slack,
        cbf_slack=cbf_slack,
        input_violation=float(input_violation[0]),
        speed_violation=float(speed_violation[0]),
    )
