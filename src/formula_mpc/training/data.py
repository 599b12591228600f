"""Training and validation samples: uniform over the workspace, and closed-loop pairs.

A sample is one (robot state, circle, nominal input) pair with its analytic label
``h_true = ||p - c||^2 - (R_rob + r + clearance)^2`` (``clearance`` from
:attr:`TrainConfig.clearance`). Stage 1 draws pairs over the workspace, a fraction of
them in a band around the zero level set; stage 2 takes the pairs that robots of the
analytic CLF+CBF-QP controller perceived in closed-loop runs of our simulator (a
neighbour is a circle of the robot radius moving with its velocity, SPEC), keeps those
near the boundary and adds jittered copies, which supply unsafe samples next to the
visited states. Everything is numpy and a function of explicit seeds.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, fields

import numpy as np
from numpy.typing import NDArray

from formula_mpc.barriers import BarrierValues, DistanceBarrier
from formula_mpc.config import TrainConfig
from formula_mpc.controllers import make_controller
from formula_mpc.dynamics import Unicycle
from formula_mpc.safety_filter import NEIGHBOUR_SHARE, pair_rows
from formula_mpc.scenarios import Scenario, load_scenario
from formula_mpc.simulate import Trajectory, perceive, simulate

Array = NDArray[np.float64]

BASELINE = "clf-cbf-qp"
"""The controller whose closed-loop runs give the stage-2 data (paper IV-C)."""


@dataclass(frozen=True)
class PairData:
    """``n`` training pairs; the field meanings are those of :class:`training.loss.Batch`.

    Attributes:
        positions: ``(n, 2)`` [m].
        circles: ``(n, 3)`` [m].
        heading: ``(n,)`` [rad].
        speed: ``(n,)`` [m/s].
        other_velocity: ``(n, 2)`` [m/s].
        share: ``(n,)``; 1 for an obstacle, 1/2 for a neighbour.
        u_hat: Nominal inputs, ``(n, 2)`` [m/s^2, rad/s].
        u_applied: Applied inputs (closed-loop data; ``u_hat`` for sampled pairs), ``(n, 2)``.
        lower: Input box lower corners, ``(n, 2)``.
        upper: Input box upper corners, ``(n, 2)``.
        h_true: Analytic barrier at the training clearance, ``(n,)`` [m^2].
        feasible: 1 where some input in the box meets the analytic barrier's exponential
            CBF row, else 0, ``(n,)``; the derivative term uses only feasible safe pairs.
        regress: 1 where the surface distance is within ``regression_range``, ``(n,)``.
    """

    positions: Array
    circles: Array
    heading: Array
    speed: Array
    other_velocity: Array
    share: Array
    u_hat: Array
    u_applied: Array
    lower: Array
    upper: Array
    h_true: Array
    feasible: Array
    regress: Array

    def __len__(self) -> int:
        return len(self.h_true)

    def take(self, index: NDArray[np.int64] | NDArray[np.bool_]) -> PairData:
        """The pairs at ``index`` (integer or boolean)."""
        return PairData(**{f.name: getattr(self, f.name)[index] for f in fields(self)})

    def fingerprint(self) -> str:
        """Hex sha256 of every field's float64 bytes, in field order (for the sidecar)."""
        digest = hashlib.sha256()
        for f in fields(self):
            digest.update(np.ascontiguousarray(getattr(self, f.name), dtype="<f8").tobytes())
        return digest.hexdigest()

    @staticmethod
    def concat(parts: list[PairData]) -> PairData:
        """All pairs of ``parts`` in order."""
        return PairData(
            **{
                f.name: np.concatenate([getattr(p, f.name) for p in parts])
                for f in fields(PairData)
            }
        )


def analytic_h(positions: Array, circles: Array, robot_radius: float, clearance: float) -> Array:
    """``||p - c||^2 - (R_rob + r + clearance)^2``, shape ``(n,)`` [m^2]."""
    diff = positions - circles[:, :2]
    reach = robot_radius + circles[:, 2] + clearance
    return np.einsum("ni,ni->n", diff, diff) - reach**2


def cbf_rows_batch(
    values: BarrierValues,
    heading: Array,
    speed: Array,
    other_velocity: Array,
    share: Array,
    alpha1: float,
    alpha2: float,
) -> tuple[Array, Array]:
    """Exponential-CBF rows ``A u >= b`` of ``n`` pairs: the filter's own
    :func:`~formula_mpc.safety_filter.pair_rows` (adaptive ``alpha1`` included).

    Args:
        values: Barrier values and derivatives of the pairs.
        heading: Robot headings, ``(n,)`` [rad].
        speed: Robot speeds, ``(n,)`` [m/s].
        other_velocity: Circle velocities, ``(n, 2)`` [m/s].
        share: Fraction of the condition each robot enforces, ``(n,)``.
        alpha1: First-layer rate [1/s].
        alpha2: Second-layer rate [1/s].

    Returns:
        ``A`` of shape ``(n, 2)`` and ``b`` of shape ``(n,)``.
    """
    return pair_rows(
        np.cos(heading),
        np.sin(heading),
        speed,
        values.h,
        values.grad,
        values.hess,
        other_velocity,
        share,
        alpha1,
        alpha2,
    )


def best_margin(A: Array, b: Array, lower: Array, upper: Array) -> Array:
    """``max over the box of A u - b`` per row, shape ``(n,)`` (``< 0``: row infeasible)."""
    return np.maximum(A * lower, A * upper).sum(axis=1) - b


def surface_gap(positions: Array, circles: Array, robot_radius: float) -> Array:
    """Surface-to-surface distance of each pair, shape ``(n,)`` [m]."""
    return np.linalg.norm(positions - circles[:, :2], axis=1) - robot_radius - circles[:, 2]


def _pairs(
    config: TrainConfig,
    positions: Array,
    circles: Array,
    states: Array,
    other_velocity: Array,
    share: Array,
    u_hat: Array,
    u_applied: Array,
) -> PairData:
    lower, upper = Unicycle(config.robot).input_bounds(states, config.dt)
    analytic = DistanceBarrier(config.robot.radius, config.clearance).evaluate(positions, circles)
    A, b = cbf_rows_batch(
        analytic,
        states[:, 2],
        states[:, 3],
        other_velocity,
        share,
        config.filter.alpha1,
        config.filter.alpha2,
    )
    return PairData(
        positions=positions,
        circles=circles,
        heading=states[:, 2].copy(),
        speed=states[:, 3].copy(),
        other_velocity=other_velocity,
        share=share,
        u_hat=u_hat,
        u_applied=u_applied,
        lower=lower,
        upper=upper,
        h_true=analytic.h,
        feasible=(best_margin(A, b, lower, upper) >= 0).astype(float),
        regress=np.ones(len(positions))
        if config.regression_range is None
        else (
            surface_gap(positions, circles, config.robot.radius) <= config.regression_range
        ).astype(float),
    )


def uniform_pairs(config: TrainConfig, n: int, rng: np.random.Generator) -> PairData:
    """Stage-1 samples: circles over the workspace, robots around them, some near the
    boundary.

    Circle centres are uniform over ``workspace``, radii uniform over
    ``obstacle_radius_range``. Robot positions: a fraction ``boundary_fraction`` at a
    uniform angle around the circle and a surface distance uniform within
    ``boundary_band`` of the target clearance; the rest at a centre distance uniform up to
    a surface distance of ``max_gap + sample_overshoot``. Uniform in distance, not in area:
    the certificate covers the ``(gap, radius)`` rectangle from the circle's centre out,
    and area-uniform samples leave the circle's interior nearly empty (a network free
    to call it safe).
    Headings are uniform, speeds uniform in ``[v_min, v_max]``, nominal inputs uniform in
    the input bounds; circles are static.

    Args:
        config: Workspace, radii, band, reach, robot.
        n: Number of samples.
        rng: Source of randomness.

    Returns:
        ``n`` pairs in random order.
    """
    x0, x1, y0, y1 = config.workspace
    robot = config.robot
    centres = rng.uniform((x0, y0), (x1, y1), size=(n, 2))
    radii = rng.uniform(*config.obstacle_radius_range, size=n)
    circles = np.column_stack([centres, radii])
    near = rng.random(n) < config.boundary_fraction
    angle = rng.uniform(-np.pi, np.pi, size=n)
    offset = rng.uniform(-config.boundary_band, config.boundary_band, size=n)
    outer = robot.radius + radii + config.max_gap + config.sample_overshoot
    reach = np.where(
        near,
        np.maximum(robot.radius + radii + config.clearance + offset, 0.0),
        outer * rng.random(n),
    )
    positions = centres + reach[:, None] * np.column_stack([np.cos(angle), np.sin(angle)])
    states = np.column_stack(
        [
            positions,
            rng.uniform(-np.pi, np.pi, size=n),
            rng.uniform(robot.v_min, robot.v_max, size=n),
        ]
    )
    u_hat = rng.uniform((robot.a_min, robot.omega_min), (robot.a_max, robot.omega_max), (n, 2))
    return _pairs(config, positions, circles, states, np.zeros((n, 2)), np.ones(n), u_hat, u_hat)


def closed_loop_pairs(
    config: TrainConfig, seeds: tuple[int, ...], scenarios: tuple[str, ...] | None = None
) -> PairData:
    """Every (robot, perceived circle) pair of CLF+CBF-QP closed-loop runs.

    Args:
        config: Robot, step, training clearance and ``max_duration``.
        seeds: Layout seeds; every scenario runs once per seed.
        scenarios: Scenario names; ``config.stage2_scenarios`` when ``None``.

    Returns:
        One pair per step, robot and perceived obstacle or neighbour, with the recorded
        nominal input as ``u_hat`` and the applied input as ``u_applied``.

    Raises:
        ValueError: when a scenario's robot radius differs from ``config.robot.radius``.
    """
    parts = []
    for name in config.stage2_scenarios if scenarios is None else scenarios:
        for seed in seeds:
            scenario = load_scenario(name, seed=seed)
            if config.max_duration is not None and scenario.duration > config.max_duration:
                scenario = scenario.model_copy(update={"duration": config.max_duration})
            robot, sim = scenario.robot_params(), scenario.sim_config()
            if robot.radius != config.robot.radius:
                raise ValueError(
                    f"{name}: robot radius {robot.radius} m differs from the training "
                    f"radius {config.robot.radius} m"
                )
            trajectory = simulate(scenario, make_controller(BASELINE, robot, sim))
            parts.append(_trajectory_pairs(config, scenario, trajectory))
    return PairData.concat(parts)


def _trajectory_pairs(config: TrainConfig, scenario: Scenario, trajectory: Trajectory) -> PairData:
    obstacles = scenario.obstacle_array()
    sim = scenario.sim_config()
    radius = config.robot.radius
    rows: dict[str, list[Array]] = {k: [] for k in ("pos", "circ", "state", "vel", "share")}
    rows |= {"u_hat": [], "u_applied": []}
    for k in range(trajectory.n_steps):
        states = trajectory.states[k]
        for i in range(len(states)):
            seen, others, others_radius = perceive(i, states, radius, obstacles, sim.sensing_radius)
            m = len(seen) + len(others)
            if m == 0:
                continue
            rows["circ"].append(np.vstack([seen, np.column_stack([others[:, :2], others_radius])]))
            velocity = np.zeros((m, 2))
            velocity[len(seen) :] = others[:, 3:4] * np.column_stack(
                [np.cos(others[:, 2]), np.sin(others[:, 2])]
            )
            rows["vel"].append(velocity)
            share = np.ones(m)
            share[len(seen) :] = NEIGHBOUR_SHARE
            rows["share"].append(share)
            rows["state"].append(np.broadcast_to(states[i], (m, 4)))
            rows["u_hat"].append(np.broadcast_to(trajectory.nominal_inputs[k, i], (m, 2)))
            rows["u_applied"].append(np.broadcast_to(trajectory.inputs[k, i], (m, 2)))
    if not rows["circ"]:
        return uniform_pairs(config, 0, np.random.default_rng(0))
    states = np.concatenate(rows["state"])
    return _pairs(
        config,
        states[:, :2].copy(),
        np.concatenate(rows["circ"]),
        states,
        np.concatenate(rows["vel"]),
        np.concatenate(rows["share"]),
        np.concatenate(rows["u_hat"]),
        np.concatenate(rows["u_applied"]),
    )


def stage2_pool(config: TrainConfig, visited: PairData, rng: np.random.Generator) -> PairData:
    """Visited pairs near the boundary plus one jittered copy of each.

    Keeps pairs whose surface distance lies within ``stage2_band`` of the training
    clearance, and adds a copy of each with the position moved by isotropic Gaussian noise
    of standard deviation ``stage2_jitter`` (relabelled; some fall in the unsafe set).
    """
    gap = surface_gap(visited.positions, visited.circles, config.robot.radius)
    near = visited.take(np.abs(gap - config.clearance) <= config.stage2_band)
    jittered = near.positions + rng.normal(0.0, config.stage2_jitter, size=near.positions.shape)
    copy = _pairs(
        config,
        jittered,
        near.circles,
        np.column_stack([jittered, near.heading, near.speed]),
        near.other_velocity,
        near.share,
        near.u_hat,
        near.u_applied,
    )
    return PairData.concat([near, copy])


__all__ = [
    "BASELINE",
    "PairData",
    "analytic_h",
    "best_margin",
    "cbf_rows_batch",
    "closed_loop_pairs",
    "stage2_pool",
    "surface_gap",
    "uniform_pairs",
]
