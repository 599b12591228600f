"""Every default constant of formula-mpc, in one place.

The paper does not give dt, horizon, beta, alpha, bounds, radii, s or sigma (SPEC.md,
"Unknown constants"). The values below are chosen for small indoor differential-drive
robots (TurtleBot3-class: 0.1 m radius, 0.5 m/s top speed) and are written into every
run's ``scenario.yaml``. Configurations are frozen dataclasses: build a variant with
``dataclasses.replace(cfg, field=value)``.

Physical fields carry their unit in brackets at the end of the docstring.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields, replace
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
class BarrierChoice:
    """Which position barrier FORMULA's safety filter uses."""

    kind: str = "neural"
    """``"neural"`` (the learned barrier, paper III-B) or ``"analytic"`` (ablation)."""
    weights: str | None = None
    """Weights file of the neural barrier; ``None`` is the shipped default."""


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
class APFConfig:
    """Artificial potential field baseline (paper IV-B i); no safety filter."""

    influence_distance: float = 0.5
    """Obstacles and robots repel only when their clearance beyond s is below this [m]."""
    repulsion_gain: float = 0.05
    """Repulsive velocity = gain (1/rho - 1/rho_0) away from the circle, rho the clearance
    beyond s [m^2/s]."""
    min_clearance: float = 1e-3
    """Clearance used in place of smaller (or negative) ones, keeping the field finite [m]."""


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


def config_from_dict(cls: type[T], data: dict[str, Any] | None, base: T | None = None) -> T:
    """Build a config dataclass from a dict, rejecting unknown keys with a clear message.

    Args:
        cls: The config class.
        data: Field overrides.
        base: A preset to override instead of the class defaults.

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
    if base is not None:
        return replace(base, **data)  # type: ignore[type-var]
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
    transient_iterations: int = 3
    """Extra SQP iterations allowed while the last step still cut the cost by at least
    ``transient_decrease`` (start-up and other fast transients); 0 is the pure RTI [1]."""
    transient_decrease: float = 0.1
    """Relative cost decrease ``(J_old - J_new) / (|J_new| + 1e-4)`` above which a
    warm-started solve keeps iterating (up to ``transient_iterations``) [1]."""
    cold_start_iterations: int = 20
    """SQP iterations of a solve without a warm start (the first step of a run) [1]."""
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
        if self.transient_iterations < 0:
            raise ValueError("transient_iterations must be >= 0")
        if self.solver not in ("fast", "reference"):
            raise ValueError(f"solver must be 'fast' or 'reference', got {self.solver!r}")
        if self.clf_curvature not in ("lagrangian", "rows", "none"):
            raise ValueError(
                f"clf_curvature must be 'lagrangian', 'rows' or 'none', got {self.clf_curvature!r}"
            )

    @classmethod
    def rti(cls) -> MPCConfig:
        """Pure real-time iteration: exactly one SQP step per control step."""
        return cls(transient_iterations=0)

    @classmethod
    def converged(cls) -> MPCConfig:
        """SQP iterated to convergence at every control step."""
        return cls(max_iterations=50, transient_iterations=0)

    @classmethod
    def reference(cls) -> MPCConfig:
        """The same problem solved by CasADi + IPOPT to tight tolerance (needs casadi)."""
        return cls(solver="reference")

    @classmethod
    def formula(cls) -> MPCConfig:
        """FORMULA's MPC-CLF: heading error weighted 0.1 in ``V``.

        With the paper's ``V = e^T e`` a unicycle beside its slot cannot turn towards it
        without raising ``V``, so behind a safety filter the followers settle 0.03-0.24 m
        off their slots (paper-4, seed 1). A heading weight of 0.1 lets them turn and
        settle: the average formation error over seeds 0-4 drops from 0.129 m (CLF+CBF-QP)
        to 0.090 m on paper-4 (seeds 0-4; 20-seed results in docs/results.md).
        """
        return cls(error_weights=(1.0, 1.0, 0.1, 1.0))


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
        if self.transient_iterations < 0:
            raise ValueError("transient_iterations must be >= 0")
        if self.solver not in ("fast", "reference"):
            raise ValueError(f"solver must be 'fast' or 'reference', got {self.solver!r}")


__all__ += ["MPCCBFConfig", "MPCConfig"]


@dataclass(frozen=True)
class TrainConfig:
    """Two-stage training of the neural CBF (paper III-B and IV-C; docs/neural_cbf.md).

    The network learns ``h(p, c, r) ~ ||p - c||^2 - (R_rob + r + clearance)^2`` with
    ``clearance = safety_distance + filter.margin + target_margin``: the analytic barrier
    of the CLF+CBF-QP baseline plus an optional extra conservative margin. The exponential
    CBF rates ``alpha1, alpha2``, the filter margin and the input weights come from
    ``filter`` so that training enforces the condition the run-time filter enforces.
    ``small()`` is a seconds-long preset for tests; the defaults train the shipped weights.
    """

    seed: int = 0
    """Seed of the weight initialisation, the stage-1 samples and the batch order [1]."""
    workspace: tuple[float, float, float, float] = (0.0, 10.0, 0.0, 4.5)
    """``(x_min, x_max, y_min, y_max)`` of the sampled positions and obstacle centres [m]."""
    workspace_padding: float = 0.5
    """Circle centres and uniform positions are drawn from the workspace grown by this on
    every side, so that obstacles at the walls are interior points of the training data [m]."""
    obstacle_radius_range: tuple[float, float] = (0.05, 0.45)
    """Range of sampled circle radii: the scenario generators' 0.15-0.35 m obstacles and
    neighbours (circles of the robot radius, 0.1 m, SPEC) with a margin on both sides [m]."""
    position_scale: float = 2.0
    """``L`` of the fixed input map: relative positions enter as ``(p - c) / L``, and the
    network output is multiplied by ``L^2`` so that ``h`` is in m^2 [m]."""
    centre_feature_scale: float = 0.1
    """The circle centre enters the network as this times its position scaled to [-1, 1]
    over the workspace: small, so that the network starts out nearly translation invariant,
    like the analytic barrier; the input map stays invertible [1]."""
    robot: RobotParams = RobotParams()
    """Robot radius and input bounds (the input box of the differentiable projection)."""
    safety_distance: float = 0.05
    """Required surface clearance s, as in :class:`SimConfig` [m]."""
    dt: float = 0.05
    """Control step, for the speed-aware input box [s]."""
    filter: BarrierFilterConfig = BarrierFilterConfig()
    """Exponential-CBF rates, filter margin and input weights of the run-time filter."""
    target_margin: float = 0.01
    """Extra clearance of the training target beyond ``s + filter.margin``: the derivative
    and control terms pull the learned zero level set 0.5-2 cm inwards, and this margin
    keeps it clear of the false-safe limit ``s`` (docs/neural_cbf.md) [m]."""
    gamma: float = 1.0e-3
    """Hinge margin of paper eq. (lcbf) [m^2, and m^2/s^2 in the derivative term]."""
    sigma: float = 0.02
    """Weight of ``||u_check - u_hat||_W^2`` against the CBF loss [s^4]."""
    regression_weight: float = 1.0
    """Stage-1 weight of the regression term ``E[(h - h_true)^2]`` [1/m^2]."""
    stage2_regression_weight: float = 1.0
    """Stage-2 weight of the regression term; 0 is the paper's "same loss", which lets the
    zero level set drift 1-2 cm inwards and the shape away from the analytic barrier
    (docs/neural_cbf.md) [1/m^2]."""
    learning_rate: float = 1.0e-3
    """Adam step size at the start of each stage (paper: 1e-3) [1]."""
    final_learning_rate: float = 1.0e-5
    """Adam step size at the end of each stage, reached by cosine decay; equal to
    ``learning_rate`` for the paper's constant rate (which leaves a noise floor of about
    1 cm on the zero level set, docs/neural_cbf.md) [1]."""
    batch_size: int = 512
    """Mini-batch size of both stages [1]."""
    stage1_steps: int = 20_000
    """Adam steps of stage 1 [1]."""
    stage1_samples: int = 400_000
    """Size of the stage-1 sample pool [1]."""
    boundary_fraction: float = 0.5
    """Fraction of stage-1 samples placed near the zero level set of ``h_true`` [1]."""
    local_fraction: float = 0.3
    """Fraction of stage-1 samples uniform over the disc of surface distance
    ``local_range`` around the circle; the rest are uniform over the workspace [1]."""
    local_range: float = 1.5
    """Surface distance of the local disc: the sensing radius, beyond which the filter
    never evaluates the barrier [m]."""
    regression_range: float | None = 1.5
    """The regression term covers pairs within this surface distance (``None``: all);
    beyond it only the hinge terms act, as only the sign of ``h`` matters there [m]."""
    boundary_band: float = 0.3
    """Near-boundary samples lie within this surface distance of the boundary [m]."""
    stage2_steps: int = 10_000
    """Adam steps of stage 2 [1]."""
    stage2_scenarios: tuple[str, ...] = ("paper-2", "paper-4", "paper-8")
    """Scenarios whose CLF+CBF-QP closed-loop runs give the stage-2 data."""
    stage2_seeds: tuple[int, ...] = (0, 1, 2, 3)
    """Layout seeds of the stage-2 training runs [1]."""
    heldout_seeds: tuple[int, ...] = (100, 101)
    """Layout seeds of the held-out runs used only for validation [1]."""
    max_duration: float | None = None
    """Cap on the simulated time of each closed-loop run; ``None`` keeps the scenario's [s]."""
    stage2_band: float = 0.5
    """Stage 2 keeps (robot, circle) pairs whose surface distance is within this of the
    barrier's boundary [m]."""
    stage2_jitter: float = 0.05
    """Standard deviation of the position jitter of stage 2's augmented copies, which
    supply unsafe samples near the visited states [m]."""
    stage2_replay_fraction: float = 0.25
    """Fraction of each stage-2 batch drawn from the stage-1 pool (against forgetting) [1]."""
    heldout_samples: int = 100_000
    """Uniform held-out samples (separate seed) for the validation report [1]."""
    grid_spacing: float = 0.02
    """Spacing of the validation grid over the workspace [m]."""
    grid_radii: tuple[float, ...] = (0.1, 0.15, 0.25, 0.35)
    """Circle radii of the validation grid and the level-set figure: a neighbour (the robot
    radius) and the generators' smallest, middle and largest obstacles [m]."""
    grid_centres: tuple[tuple[float, float], ...] = ((5.0, 2.25), (1.0, 1.0), (9.2, 3.8))
    """Obstacle centres of the validation grid (middle, near a corner, near a wall) [m]."""
    threads: int = 1
    """Torch intra-op threads during training (fixed for bit-for-bit reproducibility) [1]."""

    def __post_init__(self) -> None:
        x0, x1, y0, y1 = self.workspace
        if not (x0 < x1 and y0 < y1):
            raise ValueError(
                f"workspace must be (x_min, x_max, y_min, y_max), got {self.workspace}"
            )
        r0, r1 = self.obstacle_radius_range
        if not 0 < r0 < r1:
            raise ValueError(f"obstacle_radius_range must be 0 < lo < hi, got {(r0, r1)}")
        if not 0 < self.final_learning_rate <= self.learning_rate:
            raise ValueError("0 < final_learning_rate <= learning_rate is required")
        if not (self.position_scale > 0 and self.gamma > 0 and self.dt > 0):
            raise ValueError("position_scale, gamma and dt must be positive")
        if min(self.sigma, self.regression_weight, self.stage2_regression_weight) < 0:
            raise ValueError("sigma and the regression weights must be >= 0")
        if min(self.safety_distance, self.target_margin, self.workspace_padding) < 0:
            raise ValueError("safety_distance, target_margin and workspace_padding must be >= 0")
        if not self.centre_feature_scale > 0:
            raise ValueError(f"centre_feature_scale must be > 0, got {self.centre_feature_scale}")
        if self.batch_size < 2 or min(self.stage1_steps, self.stage2_steps) < 0:
            raise ValueError("batch_size >= 2 and non-negative step counts are required")
        if self.stage1_samples < self.batch_size:
            raise ValueError("stage1_samples must be at least batch_size")
        if self.boundary_fraction + self.local_fraction > 1:
            raise ValueError("boundary_fraction + local_fraction must be <= 1")
        for name in ("boundary_fraction", "local_fraction", "stage2_replay_fraction"):
            if not 0 <= getattr(self, name) <= 1:
                raise ValueError(f"{name} must lie in [0, 1], got {getattr(self, name)}")
        if not (self.grid_spacing > 0 and self.grid_radii and self.grid_centres):
            raise ValueError("grid_spacing > 0 and at least one grid radius and centre required")
        if self.threads < 1:
            raise ValueError(f"threads must be >= 1, got {self.threads}")

    @property
    def clearance(self) -> float:
        """Surface clearance of the training target ``s + filter.margin + target_margin`` [m]."""
        return self.safety_distance + self.filter.margin + self.target_margin

    @classmethod
    def paper(cls) -> TrainConfig:
        """The default configuration: trains the shipped weights."""
        return cls()

    @classmethod
    def small(cls) -> TrainConfig:
        """A seconds-long configuration for tests (fewer steps, one short run per stage)."""
        return cls(
            stage1_steps=1500,
            stage1_samples=50_000,
            stage2_steps=150,
            stage2_scenarios=("paper-2",),
            stage2_seeds=(0,),
            heldout_seeds=(100,),
            max_duration=6.0,
            heldout_samples=20_000,
            grid_spacing=0.05,
            grid_centres=((5.0, 2.25),),
        )

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TrainConfig:
        """Rebuild a config from :func:`config_to_dict` output (e.g. a weights sidecar).

        Raises:
            ValueError: for an unknown field.
        """
        data = dict(data)
        if "robot" in data:
            data["robot"] = config_from_dict(RobotParams, data["robot"])
        if "filter" in data:
            data["filter"] = config_from_dict(BarrierFilterConfig, data["filter"])
        for key in (
            "workspace",
            "obstacle_radius_range",
            "stage2_scenarios",
            "stage2_seeds",
            "heldout_seeds",
            "grid_radii",
        ):
            if key in data:
                data[key] = tuple(data[key])
        if "grid_centres" in data:
            data["grid_centres"] = tuple(tuple(c) for c in data["grid_centres"])
        return config_from_dict(cls, data)


__all__ += ["TrainConfig"]


@dataclass(frozen=True)
class DeadlockConfig:
    """Event-triggered deadlock detector and resolver (paper III-C; docs/deadlock.md).

    A robot is *stalled* at a step when it is slower than ``speed_threshold``, its safety
    filter materially changes its nominal input (cuts the acceleration by more than
    ``accel_cut_threshold`` or changes the turn rate by more than ``turn_change_threshold``,
    both against the nominal input clipped to the input box), and it is farther than
    ``distance_threshold`` from its slot (follower) or goal (leader). The detector fires
    once a stall has lasted ``stall_window``. While it is active, a controller with
    ``enabled`` rotates the position part of ``x_hat - x`` clockwise (to the robot's right)
    by ``turn_angle``, or counter-clockwise for a follower stalled by obstacles alone whose
    sources lie to its left (``follow_sources``). It releases after at least
    ``min_active_time`` once the robot has moved at ``release_speed`` or more for
    ``release_window`` (or is near its target), and in any case after ``max_active_time``.
    """

    enabled: bool = True
    """Whether a controller applies the perturbation; the detector runs either way, and
    ``False`` is the ablation without the resolver."""
    speed_threshold: float = 0.08
    """A robot slower than this may be stalled (about a quarter of the leader's cruise
    speed) [m/s]."""
    stall_window: float = 1.0
    """How long the stall condition must hold before the detector fires [s]."""
    accel_cut_threshold: float = 0.1
    """The filter materially changes the nominal input when it cuts the commanded
    acceleration by more than this (or changes the turn rate by more than
    ``turn_change_threshold``) [m/s^2]."""
    turn_change_threshold: float = 0.5
    """The filter materially changes the nominal input when it changes the commanded turn
    rate by more than this (or cuts the acceleration by more than
    ``accel_cut_threshold``) [rad/s]."""
    distance_threshold: float = 0.3
    """A robot farther than this from its slot (follower) or goal (leader) still has a high
    CLF cost [m]."""
    turn_angle: float = 2.0943951023931953
    """Clockwise rotation of the position part of ``x_hat - x``, the same for every robot
    ("keep right"), in (0, pi); 2 pi/3 sends a stalled robot to its right and a little
    back [rad]."""
    rotate_heading: bool = True
    """Also turn the nominal heading clockwise by ``turn_angle``, so the perturbed nominal
    is the nominal rotated rigidly about the robot."""
    min_active_time: float = 2.0
    """The resolver stays active at least this long once it fires [s]."""
    release_speed: float = 0.12
    """The conflict has cleared once the robot has moved at least this fast for
    ``release_window``; above ``speed_threshold`` (hysteresis) [m/s]."""
    release_window: float = 0.5
    """How long the robot must keep ``release_speed`` without a break to clear [s]."""
    max_active_time: float = 8.0
    """The resolver releases after this long even if the conflict persists; a new stall
    window must then pass before it fires again [s]."""
    follow_sources: bool = True
    """A follower stalled by obstacles alone (no other robot within ``crowd_radius``)
    turns towards the side of the robots it follows instead of to its right: their path
    is free, e.g. through a doorway it was pushed away from. ``False``: every robot always
    keeps right."""
    crowd_radius: float = 0.6
    """A robot with another robot's centre closer than this is in a robot-robot conflict
    and keeps right whatever ``follow_sources`` says (about two robot diameters plus both
    safety distances and margins, 0.54 m for the default robot) [m]."""

    def __post_init__(self) -> None:
        positive = (
            "crowd_radius",
            "speed_threshold",
            "stall_window",
            "accel_cut_threshold",
            "turn_change_threshold",
            "distance_threshold",
            "release_window",
            "max_active_time",
        )
        for name in positive:
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        if not 0 < self.turn_angle < 3.141592653589793:
            raise ValueError(f"turn_angle must lie in (0, pi), got {self.turn_angle}")
        if not self.release_speed >= self.speed_threshold:
            raise ValueError("release_speed must be at least speed_threshold (hysteresis)")
        if not 0 <= self.min_active_time <= self.max_active_time:
            raise ValueError("0 <= min_active_time <= max_active_time is required")


__all__ += ["DeadlockConfig"]
