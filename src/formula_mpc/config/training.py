"""Settings of the neural barrier's training (paper IV-C)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from formula_mpc.barriers.certificate import RESOLUTION_RANGE, Domain
from formula_mpc.config.core import BarrierFilterConfig, RobotParams, config_from_dict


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
    """``(x_min, x_max, y_min, y_max)`` of the sampled circle centres; the barrier depends
    on relative positions only, so this sets where samples lie, not what is learned [m]."""
    obstacle_radius_range: tuple[float, float] = (0.03, 0.55)
    """Range of sampled circle radii: the certified ``domain_radius_range`` with a margin on
    both sides, so its edges are interior points of the data [m]."""
    domain_radius_range: tuple[float, float] = (0.05, 0.5)
    """Circle radii the barrier is certified for: neighbours (circles of the robot radius,
    0.1 m, SPEC) and the generators' 0.15-0.35 m obstacles with room on both sides; larger
    circles go to the analytic barrier at run time [m]."""
    max_gap: float = 2.0
    """Largest surface gap of the certified domain: beyond the default sensing radius
    (1.5 m), where the filter never evaluates the barrier [m]."""
    certify_margin: float = 0.0
    """Clearance beyond ``s`` the certificate must prove at the least; 0 is "never call an
    unsafe point safe". The proved margin is recorded, and the run-time barrier uses it to
    keep the filter's ``s + margin`` exactly (docs/neural_cbf.md) [m]."""
    live_clearance: float = 0.15
    """The certificate also proves that every point with at least this clearance is called
    safe, refusing networks that call everything unsafe [m]."""
    certificate_resolution: float = 5.0e-4
    """Smallest box side of the certificate's partition [m]."""
    position_scale: float = 2.0
    """``L`` of the output scale: the network output is multiplied by ``L^2`` so that ``h``
    is in m^2, the unit of the analytic barrier [m]."""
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
    and control terms pull the learned zero level set inwards, and this margin keeps it at
    or outside the filter's ``s + margin`` (docs/neural_cbf.md) [m]."""
    gamma: float = 1.0e-3
    """Hinge margin of paper eq. (lcbf) [m^2, and m^2/s^2 in the derivative term]."""
    sigma: float = 0.02
    """Weight of ``||u_check - u_hat||_W^2`` against the CBF loss [s^4]."""
    regression_weight: float = 1.0
    """Stage-1 weight of the regression term ``E[(h - h_true)^2]`` [1/m^2]."""
    stage2_regression_weight: float = 1.0
    """Stage-2 weight of the regression term; 0 is the paper's "same loss", which lets the
    zero level set drift inwards and the shape away from the analytic barrier
    (docs/neural_cbf.md) [1/m^2]."""
    learning_rate: float = 1.0e-3
    """Adam step size at the start of each stage (paper: 1e-3) [1]."""
    final_learning_rate: float = 1.0e-5
    """Adam step size at the end of each stage, reached by cosine decay; equal to
    ``learning_rate`` for the paper's constant rate (which leaves a noise floor on the
    zero level set, docs/neural_cbf.md) [1]."""
    batch_size: int = 512
    """Mini-batch size of both stages [1]."""
    stage1_steps: int = 20_000
    """Adam steps of stage 1 [1]."""
    stage1_samples: int = 400_000
    """Size of the stage-1 sample pool [1]."""
    boundary_fraction: float = 0.5
    """Fraction of stage-1 samples placed near the zero level set of ``h_true``; the rest
    are uniform over the disc of surface gap up to ``max_gap + sample_overshoot`` [1]."""
    sample_overshoot: float = 0.25
    """Stage-1 samples reach this far beyond ``max_gap``, so that the domain's edge is an
    interior point of the data [m]."""
    regression_range: float | None = None
    """The regression term covers pairs within this surface distance (``None``: all
    sampled pairs) [m]."""
    boundary_band: float = 0.3
    """Near-boundary samples lie within this surface distance of the boundary [m]."""
    stage2_steps: int = 10_000
    """Adam steps of stage 2 [1]."""
    stage2_scenarios: tuple[str, ...] = ("paper-2", "paper-4", "paper-8")
    """Scenarios whose CLF+CBF-QP closed-loop runs give the stage-2 data."""
    stage2_seeds: tuple[int, ...] = (1000, 1001, 1002, 1003)
    """Layout seeds of the stage-2 training runs, apart from every evaluation preset's
    seeds (which start at 0 and stay below 1000; a test checks it) [1]."""
    heldout_seeds: tuple[int, ...] = (2000, 2001)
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
    grid_radii: tuple[float, ...] = (0.1, 0.15, 0.25, 0.35)
    """Circle radii of the level-set figure's panels: a neighbour (the robot radius) and
    the generators' smallest, middle and largest obstacles [m]."""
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
        d0, d1 = self.domain_radius_range
        if not r0 <= d0 < d1 <= r1:
            raise ValueError(
                f"domain_radius_range {(d0, d1)} must lie inside obstacle_radius_range {(r0, r1)}"
            )
        if not 0 < self.final_learning_rate <= self.learning_rate:
            raise ValueError("0 < final_learning_rate <= learning_rate is required")
        if not (self.position_scale > 0 and self.gamma > 0 and self.dt > 0):
            raise ValueError("position_scale, gamma and dt must be positive")
        if min(self.sigma, self.regression_weight, self.stage2_regression_weight) < 0:
            raise ValueError("sigma and the regression weights must be >= 0")
        if min(self.safety_distance, self.target_margin, self.certify_margin) < 0:
            raise ValueError("safety_distance, target_margin and certify_margin must be >= 0")
        if not (self.max_gap > 0 and self.sample_overshoot >= 0):
            raise ValueError("max_gap must be > 0 and sample_overshoot >= 0")
        low, high = RESOLUTION_RANGE
        if not low <= self.certificate_resolution <= high:
            raise ValueError(f"certificate_resolution must lie in [{low}, {high}] m")
        if self.batch_size < 2 or min(self.stage1_steps, self.stage2_steps) < 0:
            raise ValueError("batch_size >= 2 and non-negative step counts are required")
        if self.stage1_samples < self.batch_size:
            raise ValueError("stage1_samples must be at least batch_size")
        for name in ("boundary_fraction", "stage2_replay_fraction"):
            if not 0 <= getattr(self, name) <= 1:
                raise ValueError(f"{name} must lie in [0, 1], got {getattr(self, name)}")
        if not self.grid_radii:
            raise ValueError("at least one grid radius is required")
        if self.threads < 1:
            raise ValueError(f"threads must be >= 1, got {self.threads}")
        self.domain()  # the certificate's domain must be consistent too

    @property
    def clearance(self) -> float:
        """Surface clearance of the training target ``s + filter.margin + target_margin`` [m]."""
        return self.safety_distance + self.filter.margin + self.target_margin

    def domain(self) -> Domain:
        """The domain the weights are certified for and used on (the sidecar records it)."""
        return Domain(
            robot_radius=self.robot.radius,
            safety_distance=self.safety_distance,
            margin=self.certify_margin,
            radius_range=self.domain_radius_range,
            max_gap=self.max_gap,
            live_clearance=self.live_clearance,
        )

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
            "domain_radius_range",
        ):
            if key in data:
                data[key] = tuple(data[key])
        return config_from_dict(cls, data)
