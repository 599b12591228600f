"""CLF+CBF-QP with the event-triggered deadlock resolver (paper III-C on the analytic baseline).

The same nominal-state -> nominal-input -> safety-filter pipeline as
:mod:`formula_mpc.controllers.clf_cbf_qp`, with the resolver of :mod:`formula_mpc.deadlock`
between the nominal state and the nominal input. Each step:

1. the nominal state ``x_hat`` and its velocity ``p_hat_dot`` from local information;
2. if the detector was active after the previous step (and ``deadlock.enabled``):
   ``x_tilde = perturb_nominal(x, x_hat)`` and ``R(-phi) p_hat_dot`` replace them;
3. the CLF nominal input from them, then the unchanged analytic CBF filter;
4. :func:`formula_mpc.controllers.base.advance_detector` with the speed, the nominal and filtered
   inputs and the distance to the *unperturbed* slot (follower) or goal (leader).

The filter is the same object with the same rows whether the resolver is active or not:
safety is never relaxed. ``extra["resolver_active"]`` records the flag applied at each
step. This module shows the integration point the FORMULA controller uses; it is not a
paper baseline.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from formula_mpc.config import (
    BarrierFilterConfig,
    ClfConfig,
    DeadlockConfig,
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
    advance_detector,
    analytic_barrier_group,
    certify_observations,
    check_param_groups,
)
from formula_mpc.controllers.clf_cbf_qp import analytic_filter, clf_input, nominal_target
from formula_mpc.deadlock import (
    DeadlockState,
    perturb_nominal,
    perturb_velocity,
)
from formula_mpc.safety_filter import SafetyFilter

Array = NDArray[np.float64]


@dataclass(frozen=True)
class ResolvingState:
    """Per-robot state: the static spec and the detector state."""

    spec: RobotSpec
    deadlock: DeadlockState


@dataclass(frozen=True)
class ClfCbfQpDr:
    """The CLF+CBF-QP baseline with the deadlock resolver on its nominal state."""

    robot: RobotParams
    sim: SimConfig
    clf: ClfConfig
    leader: LeaderConfig
    safety: BarrierFilterConfig
    deadlock: DeadlockConfig
    safety_filter: SafetyFilter = field(compare=False, repr=False)
    name: str = "clf-cbf-qp-dr"

    def init(self, spec: RobotSpec) -> ResolvingState:
        """Initial state: the spec and an inactive detector."""
        return ResolvingState(spec=spec, deadlock=DeadlockState())

    def act(
        self, obs: Observation, state: ResolvingState
    ) -> tuple[Array, ResolvingState, StepInfo]:
        """One robot's step: :meth:`act_team` for a team of one."""
        return self.act_team([obs], [state])[0]

    def act_team(
        self, observations: Sequence[Observation], states: Sequence[ResolvingState]
    ) -> list[tuple[Array, ResolvingState, StepInfo]]:
        """Every robot's nominal state (perturbed while resolving) and CLF input, then the
        analytic CBF filter on the whole team in one batch, then each robot's detector."""
        targets, nominal = [], []
        for obs, state in zip(observations, states, strict=True):
            x_hat, p_hat_dot = nominal_target(state.spec, obs, self.leader)
            x_ref, v_ref = x_hat, p_hat_dot
            if self.deadlock.enabled and state.deadlock.active:
                d = state.deadlock
                x_ref = perturb_nominal(self.deadlock, obs.state, x_hat, d.turn, d.angle)
                v_ref = perturb_velocity(self.deadlock, p_hat_dot, d.turn, d.angle)
            targets.append(x_hat)
            nominal.append(clf_input(obs.state, x_ref, v_ref, self.robot, self.clf))
        results = certify_observations(
            self.safety_filter, observations, np.array([u for u, _, _ in nominal])
        )
        out = []
        for obs, state, x_hat, (u_nominal, V, delta), result in zip(
            observations, states, targets, nominal, results, strict=True
        ):
            detector = advance_detector(
                self.deadlock,
                state.deadlock,
                state.spec,
                obs,
                x_hat,
                u_nominal,
                result.u,
                result.bounds,
            )
            extra = {
                "clf_value": V,
                "clf_slack": delta,
                "filter_violation": result.max_violation,
                "resolver_active": float(self.deadlock.enabled and state.deadlock.active),
                "deadlock_detected": float(state.deadlock.active),
            }
            info = StepInfo(u_nominal=u_nominal, filter_status=result.status, extra=extra)
            out.append((result.u, ResolvingState(spec=state.spec, deadlock=detector), info))
        return out

    def parameters(self) -> dict[str, Any]:
        """Every parameter of the method, for ``scenario.yaml``."""
        return {
            "clf": config_to_dict(self.clf),
            "leader": config_to_dict(self.leader),
            "safety": config_to_dict(self.safety),
            "deadlock": config_to_dict(self.deadlock),
            "barrier": config_to_dict(ANALYTIC_BARRIER),
        }


def build(robot: RobotParams, sim: SimConfig, params: dict[str, Any]) -> ClfCbfQpDr:
    """Build the method (a registry entry such as ``clf-cbf-qp-dr``; registered by the lead).

    Raises:
        ValueError: for an unknown parameter group or field.
    """
    allowed = {"clf", "leader", "safety", "deadlock", "barrier"}
    check_param_groups(params, allowed)
    analytic_barrier_group(params)
    safety = config_from_dict(BarrierFilterConfig, params.get("safety"))
    return ClfCbfQpDr(
        robot=robot,
        sim=sim,
        clf=config_from_dict(ClfConfig, params.get("clf")),
        leader=config_from_dict(LeaderConfig, params.get("leader")),
        safety=safety,
        deadlock=config_from_dict(DeadlockConfig, params.get("deadlock")),
        safety_filter=analytic_filter(robot, sim, safety),
    )
