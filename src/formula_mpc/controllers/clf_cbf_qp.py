"""CLF+CBF-QP baseline (paper IV-B iii): a CLF formation controller and a distance CBF.

Nominal input (the CLF part). ``V = ||e||^2`` on the full state cannot be decreased
pointwise by ``u = [a, omega]``: the input does not act on the position error directly
(SPEC: "CLF feasibility"). The CLF is therefore placed on the velocity-tracking error,
the standard construction for a unicycle:

* a desired planar velocity ``w = p_hat_dot + k_p (p_hat - p)`` (slot velocity plus a
  proportional pull to the slot, capped at ``v_max``) that would drive the position error
  to zero exponentially;
* the desired heading ``theta_d = atan2(w)`` and speed ``v_d = |w| cos(theta - theta_d)``;
* ``V = k_theta wrap(theta - theta_d)^2 + (v - v_d)^2`` with the CLF condition
  ``V_dot + beta V <= delta`` (``theta_d, v_d`` held over the step), solved as the QP
  ``min a^2 + w_omega omega^2 + p delta^2``. Its single row gives a closed form.

The CBF part is :class:`formula_mpc.safety_filter.SafetyFilter` with the analytic barrier
``h = ||p - p_obs||^2 - (R_rob + R_obs + s + margin)^2`` for every perceived obstacle and
robot. The method ``clf`` is the same nominal controller with only the input box: an
unfiltered formation controller, used to show that the scenarios are not trivially safe.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from formula_mpc.barriers import DistanceBarrier
from formula_mpc.config import (
    BarrierFilterConfig,
    ClfConfig,
    LeaderConfig,
    RobotParams,
    SimConfig,
    config_from_dict,
    config_to_dict,
)
from formula_mpc.controllers.base import (
    ANALYTIC_BARRIER,
    Observation,
    RobotSpec,
    StepInfo,
    analytic_barrier_group,
    certify_observations,
    check_param_groups,
)
from formula_mpc.dynamics import Unicycle, wrap_angle
from formula_mpc.formation import nominal_state
from formula_mpc.reference import leader_nominal
from formula_mpc.safety_filter import SafetyFilter

Array = NDArray[np.float64]


def nominal_target(spec: RobotSpec, obs: Observation, leader: LeaderConfig) -> tuple[Array, Array]:
    """Nominal state and its planar velocity from local information.

    A follower uses paper eq. (Eq.nominalstate) on its sources' communicated states and
    their mean planar velocity; a leader uses its straight path.

    Returns:
        ``(x_hat, p_hat_dot)`` of shapes ``(4,)`` and ``(2,)``.
    """
    if spec.role == "leader":
        assert spec.goal is not None
        x_hat = leader_nominal(obs.state, spec.start, spec.goal, leader)
        velocity = x_hat[3] * np.array([np.cos(x_hat[2]), np.sin(x_hat[2])])
        return x_hat, velocity
    src = obs.source_states
    assert obs.frame_heading is not None
    x_hat = nominal_state(spec.slot, spec.source_slots, src, obs.frame_heading)
    velocity = (src[:, 3:4] * np.column_stack([np.cos(src[:, 2]), np.sin(src[:, 2])])).mean(0)
    return x_hat, velocity


def clf_input(
    state: Array,
    x_hat: Array,
    p_hat_dot: Array,
    robot: RobotParams,
    cfg: ClfConfig,
    push: Array | None = None,
) -> tuple[Array, float, float]:
    """CLF-QP nominal input (closed form of the one-row QP in the module docstring).

    Args:
        state: Own state, shape ``(4,)``.
        x_hat: Nominal state, shape ``(4,)``.
        p_hat_dot: Velocity of the nominal position, shape ``(2,)`` [m/s].
        robot: Limits (``v_max`` caps the desired speed).
        cfg: Gains, rate and slack weight.
        push: Extra planar velocity added to the desired velocity before the cap, shape
            ``(2,)`` [m/s]; the APF baseline's repulsion.

    Returns:
        ``(u, V, delta)``: the input ``[a, omega]`` before any bound, the CLF value and
        the slack the QP used.
    """
    w = p_hat_dot + cfg.position_gain * (x_hat[:2] - state[:2])
    if push is not None:
        w = w + push
    speed = float(np.linalg.norm(w))
    if speed > robot.v_max:
        w *= robot.v_max / speed
        speed = robot.v_max
    heading = np.array([np.cos(state[2]), np.sin(state[2])])
    slot_distance = float(np.linalg.norm(x_hat[:2] - state[:2]))
    if w @ heading < 0.0 and slot_distance < cfg.turnaround_distance:
        # Slightly past the slot (a leader that overshot its goal, a follower ahead of
        # its slot): a unicycle that cannot reverse would have to U-turn. Stop instead,
        # facing the formation's heading, and let the slot come to the robot.
        theta_d, speed = float(x_hat[2]), 0.0
    else:
        # Below min_planar_speed the desired heading blends into the nominal heading, so
        # a robot at rest on its slot keeps the formation's heading.
        bias = max(cfg.min_planar_speed - speed, 0.0)
        theta_d = np.arctan2(w[1] + bias * np.sin(x_hat[2]), w[0] + bias * np.cos(x_hat[2]))
    e_theta = float(wrap_angle(state[2] - theta_d))
    v_d = float(np.clip(speed * np.cos(e_theta), robot.v_min, robot.v_max))
    e_v = state[3] - v_d
    V = cfg.heading_weight * e_theta**2 + e_v**2
    # Row: L u - delta <= -beta V with L = dV/du; cost a^2 + w_o omega^2 + p delta^2.
    L = np.array([2.0 * e_v, 2.0 * cfg.heading_weight * e_theta])
    w_inv = np.array([1.0, 1.0 / cfg.omega_weight])
    denom = float(L @ (w_inv * L)) + 1.0 / cfg.slack_weight
    if V <= 0.0:
        return np.zeros(2), 0.0, 0.0
    u = -cfg.beta * V * w_inv * L / denom
    delta = cfg.beta * V / (denom * cfg.slack_weight)
    return u, V, delta


@dataclass(frozen=True)
class ClfState:
    """Per-robot state: only the static spec (the method is memoryless)."""

    spec: RobotSpec


@dataclass(frozen=True)
class ClfCbfQp:
    """The CLF+CBF-QP baseline; ``safety=None`` gives the unfiltered ``clf`` method."""

    robot: RobotParams
    sim: SimConfig
    clf: ClfConfig
    leader: LeaderConfig
    safety: BarrierFilterConfig | None
    name: str = "clf-cbf-qp"
    safety_filter: SafetyFilter | None = field(default=None, compare=False, repr=False)
    """The analytic-barrier filter built from ``safety`` (:func:`analytic_filter`)."""

    def init(self, spec: RobotSpec) -> ClfState:
        """Initial state: remember the spec."""
        return ClfState(spec=spec)

    def act(self, obs: Observation, state: ClfState) -> tuple[Array, ClfState, StepInfo]:
        """One robot's step: :meth:`act_team` for a team of one."""
        return self.act_team([obs], [state])[0]

    def act_team(
        self, observations: Sequence[Observation], states: Sequence[ClfState]
    ) -> list[tuple[Array, ClfState, StepInfo]]:
        """Every robot's nominal CLF input, then the analytic CBF filter on the whole team
        in one batch (:func:`~formula_mpc.controllers.base.certify_observations`)."""
        nominal = []
        for obs, state in zip(observations, states, strict=True):
            x_hat, p_hat_dot = nominal_target(state.spec, obs, self.leader)
            nominal.append(clf_input(obs.state, x_hat, p_hat_dot, self.robot, self.clf))
        if self.safety_filter is None:
            unicycle = Unicycle(self.robot)
            return [
                (
                    unicycle.saturate(obs.state, u_nominal, self.sim.dt),
                    state,
                    StepInfo(u_nominal=u_nominal, extra={"clf_value": V, "clf_slack": delta}),
                )
                for obs, state, (u_nominal, V, delta) in zip(
                    observations, states, nominal, strict=True
                )
            ]
        results = certify_observations(
            self.safety_filter, observations, np.array([u for u, _, _ in nominal])
        )
        return [
            (
                result.u,
                state,
                StepInfo(
                    u_nominal=u_nominal,
                    filter_status=result.status,
                    extra={
                        "clf_value": V,
                        "clf_slack": delta,
                        "filter_violation": result.max_violation,
                    },
                ),
            )
            for state, (u_nominal, V, delta), result in zip(states, nominal, results, strict=True)
        ]

    def parameters(self) -> dict[str, Any]:
        """Every parameter of the method, for ``scenario.yaml``."""
        out: dict[str, Any] = {
            "clf": config_to_dict(self.clf),
            "leader": config_to_dict(self.leader),
        }
        if self.safety is not None:
            out["safety"] = config_to_dict(self.safety)
            out["barrier"] = config_to_dict(ANALYTIC_BARRIER)
        return out


def analytic_filter(
    robot: RobotParams, sim: SimConfig, safety: BarrierFilterConfig
) -> SafetyFilter:
    """The baseline's filter: the analytic distance barrier keeping ``safety_distance +
    margin`` of clearance, in the second-order CBF filter (:mod:`formula_mpc.safety_filter`)."""
    barrier = DistanceBarrier(
        robot_radius=robot.radius, clearance=sim.safety_distance + safety.margin
    )
    return SafetyFilter(barrier, Unicycle(robot), safety, sim.dt, sim.safety_distance)


def _build(robot: RobotParams, sim: SimConfig, params: dict[str, Any], filtered: bool) -> ClfCbfQp:
    allowed = {"clf", "leader", "safety", "barrier"} if filtered else {"clf", "leader"}
    check_param_groups(params, allowed)
    if filtered:
        analytic_barrier_group(params)
    safety = config_from_dict(BarrierFilterConfig, params.get("safety")) if filtered else None
    return ClfCbfQp(
        robot=robot,
        sim=sim,
        clf=config_from_dict(ClfConfig, params.get("clf")),
        leader=config_from_dict(LeaderConfig, params.get("leader")),
        safety=safety,
        name="clf-cbf-qp" if filtered else "clf",
        safety_filter=None if safety is None else analytic_filter(robot, sim, safety),
    )


def build(robot: RobotParams, sim: SimConfig, params: dict[str, Any]) -> ClfCbfQp:
    """Registry entry ``clf-cbf-qp``."""
    return _build(robot, sim, params, filtered=True)


def build_unfiltered(robot: RobotParams, sim: SimConfig, params: dict[str, Any]) -> ClfCbfQp:
    """Registry entry ``clf``: the same formation controller without a safety filter."""
    return _build(robot, sim, params, filtered=False)
