"""Every default constant of formula-mpc, in one place.

The paper does not give dt, horizon, beta, alpha, bounds, radii, s or sigma (SPEC.md,
"Unknown constants"). The values below are chosen for small indoor differential-drive
robots (TurtleBot3-class: 0.1 m radius, 0.5 m/s top speed) and are written into every
run's ``scenario.yaml``. Configurations are frozen dataclasses: build a variant with
``dataclasses.replace(cfg, field=value)``.

Physical fields carry their unit in brackets at the end of the docstring.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields
from typing import Any, TypeVar

T = TypeVar("T")


@dataclass(frozen=True)
class RobotParams:
    """Geometry and actuation limits of one unicycle robot (SPEC part 1)."""

    radius: float = 0.1
    """Footprint radius [m]."""
    v_min: float = 0.0
    """Lowest forward speed; 0 means the robot does not reverse [m/s]."""
    v_max: float = 0.5
    """Highest forward speed [m/s]."""
    a_min: float = -1.0
    """Strongest braking acceleration [m/s^2]."""
    a_max: float = 1.0
    """Strongest forward acceleration [m/s^2]."""
    omega_min: float = -2.0
    """Fastest clockwise turn rate [rad/s]."""
    omega_max: float = 2.0
    """Fastest counter-clockwise turn rate [rad/s]."""

    def __post_init__(self) -> None:
        if not self.radius > 0:
            raise ValueError(f"radius must be positive, got {self.radius}")
        for lo, hi in (("v_min", "v_max"), ("a_min", "a_max"), ("omega_min", "omega_max")):
            if not getattr(self, lo) < getattr(self, hi):
                raise ValueError(f"{lo} must be below {hi}")
        if not self.a_min < 0 < self.a_max:
            raise ValueError("a_min < 0 < a_max is required (the robot must be able to brake)")
        if not self.omega_min < 0 < self.omega_max:
            raise ValueError("omega_min < 0 < omega_max is required")
        if not self.v_min <= 0 < self.v_max:
            raise ValueError("v_min <= 0 < v_max is required (the robot must be able to stop)")


@dataclass(frozen=True)
class BarrierFilterConfig:
    """Safety filter: second-order (exponential) CBF rows in a small QP (SPEC part 5).

    For a position barrier h(p) the filter enforces
    ``h_ddot + (alpha1 + alpha2) h_dot + alpha1 alpha2 h >= 0``, which keeps
    ``psi1 = h_dot + alpha1 h >= 0`` and so ``h >= 0`` forward invariant.
    """

    alpha1: float = 2.0
    """Rate of the first barrier layer, psi1 = h_dot + alpha1 h [1/s]."""
    alpha2: float = 4.0
    """Rate of the second barrier layer [1/s]."""
    margin: float = 0.02
    """Extra clearance the filter keeps beyond the safety distance s, absorbing the
    error of applying a continuous-time condition with a zero-order hold [m]."""
    slack_weight: float = 1.0e4
    """Penalty on each barrier row's slack when the hard QP is infeasible [1]."""
    input_weight_omega: float = 0.001
    """Weight of the turn-rate deviation relative to the acceleration deviation in
    ``||u - u_ref||^2``; much cheaper than braking, so the filter steers around an
    obstacle while the robot still has speed to turn with, instead of stopping [m^2/s^2]."""


@dataclass(frozen=True)
class ClfConfig:
    """CLF formation controller of the CLF+CBF-QP baseline (paper IV-B iii)."""

    position_gain: float = 1.0
    """Desired planar velocity = slot velocity + position_gain * position error [1/s]."""
    heading_weight: float = 1.0
    """Weight of the squared heading error in V relative to the squared speed error
    [m^2/s^2/rad^2]."""
    beta: float = 4.0
    """Exponential decrease rate of V in the CLF condition V_dot + beta V <= delta [1/s]."""
    slack_weight: float = 10.0
    """Penalty on the CLF slack delta relative to ||u||^2 [1]."""
    omega_weight: float = 0.1
    """Weight of omega^2 relative to a^2 in the CLF-QP cost [m^2/s^2]."""
    turnaround_distance: float = 0.3
    """A robot less than this far past its slot stops instead of turning around [m]."""
    min_planar_speed: float = 0.05
    """Below this desired planar speed the desired heading blends into the nominal heading [m/s]."""


@dataclass(frozen=True)
class LeaderConfig:
    """Reference the leader tracks: a carrot on its straight path from start to goal."""

    cruise_speed: float = 0.3
    """Speed of the leader's reference along its path [m/s]."""
    lookahead: float = 0.4
    """Distance of the carrot ahead of the leader's projection onto its path [m]."""
    slow_radius: float = 0.6
    """The reference speed ramps down linearly inside this distance to the goal [m]."""


@dataclass(frozen=True)
class SimConfig:
    """Simulation settings that every scenario can override."""

    dt: float = 0.05
    """Control and integration step [s]."""
    duration: float = 40.0
    """Simulated time [s]."""
    goal_tolerance: float = 0.15
    """A robot has reached its goal within this distance [m]."""
    safety_distance: float = 0.05
    """Minimum surface-to-surface clearance s between robots and obstacles [m]."""
    sensing_radius: float = 1.5
    """Obstacles and robots whose surface is within this distance are perceived [m]."""


def config_to_dict(cfg: Any) -> dict[str, Any]:
    """Return a dataclass config as a plain dict (for YAML output)."""
    return asdict(cfg)


def config_from_dict(cls: type[T], data: dict[str, Any] | None) -> T:
    """Build a config dataclass from a dict, rejecting unknown keys with a clear message.

    Raises:
        ValueError: if ``data`` names a field that ``cls`` does not have.
    """
    data = dict(data or {})
    known = {f.name for f in fields(cls)}  # type: ignore[arg-type]
    unknown = sorted(set(data) - known)
    if unknown:
        raise ValueError(
            f"unknown {cls.__name__} field(s) {unknown}; known fields: {sorted(known)}"
        )
    return cls(**data)


__all__ = [
    "BarrierFilterConfig",
    "ClfConfig",
    "LeaderConfig",
    "RobotParams",
    "SimConfig",
    "config_from_dict",
    "config_to_dict",
]


@dataclass(frozen=True)
class MPCConfig:
    """Distributed MPC-CLF of paper eq. (3), one problem per robot (SPEC part 3).

    The horizon problem, discretised with the simulator's RK4 step ``dt``::

        min  sum_k ||u_k||^2 dt + sum_k (slack_weight delta_k + slack_quadratic_weight delta_k^2)
        s.t. V(e_{k+1}) <= (1 - beta dt) V(e_k) + delta_k,  delta_k >= 0,   k = 0..H-1
             v_min <= v_k <= v_max (k = 1..H),  u_min <= u_k <= u_max,

    with ``e_k = x_k - x_hat_k`` (heading wrapped) and ``V(e) = e^T diag(error_weights) e``
    (``e^T e`` by default, as in the paper). See ``docs/mpc.md``.
    """

    horizon_steps: int = 20
    """Number of steps ``H`` of the prediction horizon (``H dt`` = 1 s at dt = 0.05 s) [1]."""
    beta: float = 2.0
    """Exponential decrease rate of the CLF, ``V_dot + beta V <= 0`` [1/s]."""
    error_weights: tuple[float, float, float, float] = (1.0, 1.0, 1.0, 1.0)
    """Diagonal of the CLF weight in ``V = e^T W e`` for ``(px, py, theta, v)`` errors; the
    paper's ``V = e^T e`` is all ones [1/m^2, 1/m^2, 1/rad^2, s^2/m^2]."""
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
    cold_start_iterations: int = 20
    """SQP iterations of a solve without a warm start (the first step of a run) [1]."""
    line_search: bool = True
    """Backtrack on the exact-penalty merit function when a full SQP step does not decrease
    it."""
    max_backtracks: int = 4
    """Step halvings the line search tries before it rejects the step [1]."""
    clf_curvature: bool = True
    """Add the CLF rows' Gauss-Newton curvature ``sum_k mu_k 2 G^T W G`` to the condensed
    Hessian (SPEC "Solver notes": plain Gauss-Newton without it is unusable)."""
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
        if self.horizon_steps < 1:
            raise ValueError(f"horizon_steps must be >= 1, got {self.horizon_steps}")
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
        if self.solver not in ("fast", "reference"):
            raise ValueError(f"solver must be 'fast' or 'reference', got {self.solver!r}")

    @classmethod
    def rti(cls) -> MPCConfig:
        """Real-time iteration: one SQP step per control step (the default)."""
        return cls()

    @classmethod
    def converged(cls) -> MPCConfig:
        """SQP iterated to convergence at every control step."""
        return cls(max_iterations=50)

    @classmethod
    def reference(cls) -> MPCConfig:
        """The same problem solved by CasADi + IPOPT to tight tolerance (needs casadi)."""
        return cls(solver="reference")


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
        if self.horizon_steps < 1:
            raise ValueError(f"horizon_steps must be >= 1, got {self.horizon_steps}")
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
        if self.solver not in ("fast", "reference"):
            raise ValueError(f"solver must be 'fast' or 'reference', got {self.solver!r}")


__all__ += ["MPCCBFConfig", "MPCConfig"]
