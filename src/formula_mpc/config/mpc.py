"""Settings of the MPC-CLF (paper eq. 3) and of the MPC-CBF baseline."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

MAX_HORIZON_STEPS = 200
"""Longest MPC horizon accepted [steps]: 10 s at the default 0.05 s, beyond any use here,
and the QP's memory (quadratic in the horizon) stays a few MB per robot."""
MAX_ITERATIONS = 1000
"""Most SQP iterations per solve accepted (the defaults use 1-50) [1]."""
MAX_REFERENCE_ITERATIONS = 100_000
"""Most IPOPT iterations per solve accepted for the reference solver [1]."""


def check_solver_limits(cfg: Any) -> None:
    """Bounds shared by both MPC configurations: the horizon, the iteration limits and the
    tolerances, so that no setting asks for unbounded memory or time, and the weight
    tuples hold finite numbers.

    Raises:
        ValueError: naming the class, the field and the value.
    """
    name = type(cfg).__name__
    if not 1 <= cfg.horizon_steps <= MAX_HORIZON_STEPS:
        raise ValueError(
            f"{name}.horizon_steps must lie in [1, {MAX_HORIZON_STEPS}], got {cfg.horizon_steps}"
        )
    for field in ("max_iterations", "cold_start_iterations"):
        if not 1 <= getattr(cfg, field) <= MAX_ITERATIONS:
            raise ValueError(
                f"{name}.{field} must lie in [1, {MAX_ITERATIONS}], got {getattr(cfg, field)}"
            )
    if not 1 <= cfg.reference_max_iterations <= MAX_REFERENCE_ITERATIONS:
        raise ValueError(
            f"{name}.reference_max_iterations must lie in [1, {MAX_REFERENCE_ITERATIONS}], "
            f"got {cfg.reference_max_iterations}"
        )
    for field in ("step_tolerance", "qp_tolerance", "reference_tolerance"):
        value = getattr(cfg, field)
        if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
            raise ValueError(f"{name}.{field} must be finite and positive, got {value!r}")
    for field in ("error_weights", "input_weights"):
        values = getattr(cfg, field, None)
        if values is None:
            continue
        if not all(
            isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)
            for v in values
        ):
            raise ValueError(f"{name}.{field} must hold finite numbers, got {list(values)!r}")


@dataclass(frozen=True)
class MPCConfig:
    """Distributed MPC-CLF of paper eq. (3), one problem per robot (SPEC part 3).

    The horizon problem, discretised with the simulator's RK4 step ``dt``::

        min  sum_k ||u_k||^2 dt + sum_k (slack_weight delta_k + slack_quadratic_weight delta_k^2)
        s.t. V(e_{k+1}) <= (1 - beta dt) V(e_k) + delta_k,  delta_k >= 0,   k = 0..H-1
             v_min <= v_k <= v_max (k = 1..H),  u_min <= u_k <= u_max,

    with ``e_k = x_k - x_hat_k`` (heading wrapped) and ``V(e) = e^T diag(error_weights) e``.
    See ``docs/mpc.md``.
    """

    horizon_steps: int = 20
    """Number of steps ``H`` of the prediction horizon (``H dt`` = 1 s at dt = 0.05 s) [1]."""
    beta: float = 2.0
    """Exponential decrease rate of the CLF, ``V_dot + beta V <= 0`` [1/s]."""
    error_weights: tuple[float, float, float, float] = (1.0, 1.0, 1.0, 1.0)
    """Diagonal of the CLF weight in ``V = e^T W e`` for ``(px, py, theta, v)`` errors; the
    paper's ``V = e^T e`` is all ones (``MPCConfig.formula()`` lowers the heading weight)
    [1/m^2, 1/m^2, 1/rad^2, s^2/m^2]."""
    input_weights: tuple[float, float] = (1.0, 1.0)
    """Diagonal of the effort weight in ``sum_k u_k^T R u_k dt``; the paper's ``||u||^2``
    is all ones [s^4/m^2, s^2/rad^2]."""
    slack_weight: float = 1.0e3
    """Linear penalty on each CLF slack ``delta_k`` (exact-penalty weight) [1]."""
    slack_quadratic_weight: float = 10.0
    """Quadratic penalty on each CLF slack; keeps the QP strictly convex [1]."""
    max_iterations: int = 1
    """SQP iterations per warm-started solve: 1 is the real-time iteration (RTI), more
    runs SQP towards convergence [1]."""
    transient_iterations: int = 10
    """Extra SQP iterations allowed while the last step still cut the cost by at least
    ``transient_decrease`` (start-up, arrival and other transients, where one iteration per
    step lags the optimum); 0 is the pure RTI [1]."""
    transient_decrease: float = 1.0e-3
    """Relative cost decrease ``(J_old - J_new) / (|J_new| + 1e-4)`` above which a
    warm-started solve keeps iterating (up to ``transient_iterations``) [1]."""
    cold_start_iterations: int = 30
    """SQP iterations of a solve without a warm start (the first step of a run, and the
    cold restarts) [1]."""
    restart_cost: float | None = 1.0e-2
    """If set, a warm-started solve of the fast solver (the reference ignores it) that
    fails or ends with a cost above this is solved again from a cold start (zero inputs,
    ``cold_start_iterations``), and the cold plan is kept where it is cheaper or the
    first solve failed: a second start for transients, where the NLP can have several
    local minima and the warm start stays on its previous one. The cruise costs about
    1e-5, the start-up 3e-2 to 0.2; ``None`` never restarts (docs/mpc.md, "Cold
    restarts") [1]."""
    line_search: bool = True
    """Backtrack on the exact-penalty merit function when a full SQP step does not decrease
    it."""
    max_backtracks: int = 4
    """Step halvings the line search tries before it rejects the step [1]."""
    clf_curvature: str = "lagrangian"
    """CLF curvature in the condensed SQP Hessian: ``"lagrangian"`` (the rows' Lagrangian
    Gauss-Newton Hessian, negative coefficients clipped), ``"rows"`` (each row's
    ``mu_k 2 G^T W G``) or ``"none"`` (plain Gauss-Newton, unusable: SPEC "Solver notes")."""
    step_tolerance: float = 1.0e-7
    """SQP stops when the largest input step is below this [m/s^2, rad/s]."""
    qp_tolerance: float = 1.0e-9
    """Primal feasibility tolerance of the daqp QP solver [1]."""
    solver: str = "fast"
    """``"fast"`` (condensed SQP/RTI with daqp) or ``"reference"`` (CasADi + IPOPT)."""
    reference_tolerance: float = 1.0e-10
    """IPOPT convergence tolerance of the reference solver [1]."""
    reference_max_iterations: int = 500
    """IPOPT iteration limit of the reference solver [1]."""

    def __post_init__(self) -> None:
        check_solver_limits(self)
        if not self.beta >= 0:
            raise ValueError(f"beta must be >= 0, got {self.beta}")
        if len(self.error_weights) != 4 or min(self.error_weights) < 0:
            raise ValueError("error_weights needs four non-negative entries")
        if len(self.input_weights) != 2 or min(self.input_weights) <= 0:
            raise ValueError("input_weights needs two positive entries")
        if not (self.slack_weight >= 0 and self.slack_quadratic_weight > 0):
            raise ValueError("slack_weight >= 0 and slack_quadratic_weight > 0 are required")
        if self.max_iterations < 1 or self.cold_start_iterations < 1:
            raise ValueError("max_iterations and cold_start_iterations must be >= 1")
        if self.transient_iterations < 0:
            raise ValueError("transient_iterations must be >= 0")
        if self.restart_cost is not None and not self.restart_cost >= 0:
            raise ValueError(f"restart_cost must be None or >= 0, got {self.restart_cost}")
        if self.solver not in ("fast", "reference"):
            raise ValueError(f"solver must be 'fast' or 'reference', got {self.solver!r}")
        if self.clf_curvature not in ("lagrangian", "rows", "none"):
            raise ValueError(
                f"clf_curvature must be 'lagrangian', 'rows' or 'none', got {self.clf_curvature!r}"
            )

    @classmethod
    def rti(cls) -> MPCConfig:
        """Pure real-time iteration: exactly one SQP step per control step, no restarts."""
        return cls(transient_iterations=0, restart_cost=None)

    @classmethod
    def converged(cls) -> MPCConfig:
        """SQP iterated to convergence at every control step, from the warm start only."""
        return cls(max_iterations=50, transient_iterations=0, restart_cost=None)

    @classmethod
    def reference(cls) -> MPCConfig:
        """The same problem solved by CasADi + IPOPT to tight tolerance (needs casadi)."""
        return cls(solver="reference")

    @classmethod
    def filtered(cls) -> MPCConfig:
        """Solver settings for an MPC whose input a safety filter changes (FORMULA's).

        The real-time iteration with up to 3 transient iterations (while a step still cuts
        the cost by 10 %), 20 cold-start iterations and no restarts: the filter changes the
        applied input at most steps, so the warm start is rarely on the plan's minimum and
        a plan polished further is not what the robot does. Behind FORMULA's filter this
        matches the closed loop with IPOPT (formation error +0.25 % over 20 seeds of
        ``paper-4``, ``benchmarks/bench_mpc.py``); the MPC-CLF defaults there cost 3.4x
        the CPU and end 11 % higher (seeds 0-4).
        """
        return cls(
            transient_iterations=3,
            transient_decrease=0.1,
            cold_start_iterations=20,
            restart_cost=None,
        )

    @classmethod
    def formula(cls) -> MPCConfig:
        """FORMULA's MPC-CLF: heading error weighted 0.1 in ``V``, the solver settings of
        :meth:`filtered`.

        With the paper's ``V = e^T e`` a unicycle beside its slot cannot turn towards it
        without raising ``V``, so behind a safety filter the followers settle 0.03-0.24 m
        off their slots (paper-4, seed 1). A heading weight of 0.1 lets them turn and
        settle: the average formation error over seeds 0-4 drops from 0.129 m (CLF+CBF-QP)
        to 0.090 m on paper-4 (seeds 0-4; 20-seed results in docs/results.md).
        """
        return dataclasses.replace(cls.filtered(), error_weights=(1.0, 1.0, 0.1, 1.0))


@dataclass(frozen=True)
class MPCCBFConfig:
    """MPC-CBF baseline (paper IV-B ii): tracking MPC with discrete-time CBF rows.

    The horizon problem, discretised with the simulator's RK4 step ``dt``::

        min  sum_k (e_{k+1}^T Q e_{k+1} + u_k^T R u_k) dt  (last stage times terminal_weight)
             + sum_kj (slack_weight sigma_kj + slack_quadratic_weight sigma_kj^2)
        s.t. h_j(x_{k+1}) >= (1 - gamma_j) h_j(x_k) - sigma_kj,  sigma_kj >= 0,
             v_min <= v_k <= v_max,  u_min <= u_k <= u_max,

    with ``h_j = ||p - c_j||^2 - (R_rob + R_j + s + margin)^2`` for every perceived obstacle
    and neighbour ``j`` (neighbours move along their broadcast plans). See ``docs/mpc.md``.
    """

    horizon_steps: int = 20
    """Number of steps ``H`` of the prediction horizon [1]."""
    position_weight: float = 10.0
    """Weight of the squared position error in the stage cost [1/(m^2 s)]."""
    heading_weight: float = 1.0
    """Weight of the squared heading error in the stage cost [1/(rad^2 s)]."""
    speed_weight: float = 1.0
    """Weight of the squared speed error in the stage cost [s/m^2]."""
    terminal_weight: float = 5.0
    """Multiplier of the last stage's tracking cost [1]."""
    input_weights: tuple[float, float] = (1.0, 0.1)
    """Diagonal of the effort weight ``R`` for ``(a, omega)`` [s^3/m^2, s/rad^2]."""
    gamma: float = 0.2
    """Per-step decay of the discrete CBF for obstacles, ``h_{k+1} >= (1 - gamma) h_k``;
    ``gamma / dt`` is the equivalent continuous rate [1]."""
    neighbor_gamma: float = 0.1
    """Per-step CBF decay for neighbours, smaller than ``gamma`` because both robots of a
    pair react (each takes about half the responsibility) [1]."""
    margin: float = 0.02
    """Clearance kept beyond the safety distance s in every barrier [m]."""
    slack_weight: float = 1.0e4
    """Linear penalty on each CBF row's slack ``sigma_kj`` [1/m^2]."""
    slack_quadratic_weight: float = 1.0e4
    """Quadratic penalty on each CBF row's slack [1/m^4]."""
    max_iterations: int = 1
    """SQP iterations per warm-started solve (1 = real-time iteration) [1]."""
    transient_iterations: int = 3
    """Extra SQP iterations allowed while the last step still cut the cost by at least
    ``transient_decrease``; 0 is the pure RTI [1]."""
    transient_decrease: float = 0.1
    """Relative cost decrease above which a warm-started solve keeps iterating [1]."""
    cold_start_iterations: int = 20
    """SQP iterations of a solve without a warm start [1]."""
    line_search: bool = True
    """Backtrack on the exact-penalty merit function."""
    max_backtracks: int = 4
    """Step halvings the line search tries before it rejects the step [1]."""
    step_tolerance: float = 1.0e-7
    """SQP stops when the largest input step is below this [m/s^2, rad/s]."""
    qp_tolerance: float = 1.0e-9
    """Primal feasibility tolerance of the daqp QP solver [1]."""
    solver: str = "fast"
    """``"fast"`` (condensed SQP/RTI with daqp) or ``"reference"`` (CasADi + IPOPT)."""
    reference_tolerance: float = 1.0e-10
    """IPOPT convergence tolerance of the reference solver [1]."""
    reference_max_iterations: int = 500
    """IPOPT iteration limit of the reference solver [1]."""

    def __post_init__(self) -> None:
        check_solver_limits(self)
        for name in ("gamma", "neighbor_gamma"):
            if not 0 < getattr(self, name) <= 1:
                raise ValueError(f"{name} must lie in (0, 1], got {getattr(self, name)}")
        if min(self.position_weight, self.heading_weight, self.speed_weight) < 0:
            raise ValueError("tracking weights must be non-negative")
        if len(self.input_weights) != 2 or min(self.input_weights) <= 0:
            raise ValueError("input_weights needs two positive entries")
        if not (self.slack_weight >= 0 and self.slack_quadratic_weight > 0):
            raise ValueError("slack_weight >= 0 and slack_quadratic_weight > 0 are required")
        if self.max_iterations < 1 or self.cold_start_iterations < 1:
            raise ValueError("max_iterations and cold_start_iterations must be >= 1")
        if self.transient_iterations < 0:
            raise ValueError("transient_iterations must be >= 0")
        if self.solver not in ("fast", "reference"):
            raise ValueError(f"solver must be 'fast' or 'reference', got {self.solver!r}")
