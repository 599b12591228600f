"""Artificial potential field baseline (paper IV-B i; Zhou et al. 2018).

Each robot is attracted to its formation slot (the leader to its path) and repelled by the
obstacles and robots it perceives; the sum is a desired planar velocity that the unicycle
tracks with the same velocity-tracking law as the CLF baseline
(:func:`formula_mpc.controllers.clf_cbf_qp.clf_input`), within the same input bounds.
There is no safety filter: that is the point of this baseline.

Repulsion from a circle at clearance ``rho`` beyond the safety distance (surface to
surface, minus ``s``) is the classical field ``k (1/rho - 1/rho_0)`` along the direction
away from the circle, for ``rho < rho_0``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from formula_mpc.config import (
    APFConfig,
    ClfConfig,
    LeaderConfig,
    RobotParams,
    SimConfig,
    config_from_dict,
    config_to_dict,
)
from formula_mpc.controllers.base import Observation, StepInfo, check_param_groups
from formula_mpc.controllers.clf_cbf_qp import ClfState, clf_input, nominal_target
from formula_mpc.dynamics import Unicycle

Array = NDArray[np.float64]


def repulsion(
    position: Array,
    circles: Array,
    robot_radius: float,
    safety_distance: float,
    cfg: APFConfig,
) -> Array:
    """Sum of repulsive velocities from ``circles`` ``(m, 3)`` at ``position`` ``(2,)`` [m/s]."""
    if len(circles) == 0:
        return np.zeros(2)
    offset = position - circles[:, :2]
    centre = np.linalg.norm(offset, axis=1)
    away = offset / np.maximum(centre, 1e-9)[:, None]
    rho = centre - circles[:, 2] - robot_radius - safety_distance
    rho = np.maximum(rho, cfg.min_clearance)
    rho0 = cfg.influence_distance
    magnitude = np.where(rho < rho0, cfg.repulsion_gain * (1.0 / rho - 1.0 / rho0), 0.0)
    return (magnitude[:, None] * away).sum(axis=0)


@dataclass(frozen=True)
class APF:
    """The APF baseline."""

    robot: RobotParams
    sim: SimConfig
    apf: APFConfig
    clf: ClfConfig
    leader: LeaderConfig
    name: str = "apf"

    def init(self, spec: Any) -> ClfState:
        """Initial state: remember the spec."""
        return ClfState(spec=spec)

    def act(self, obs: Observation, state: ClfState) -> tuple[Array, ClfState, StepInfo]:
        """Attraction to the slot plus repulsion, tracked by the unicycle."""
        x_hat, p_hat_dot = nominal_target(state.spec, obs, self.leader)
        circles = np.vstack(
            [obs.obstacles.reshape(-1, 3), np.column_stack([obs.others[:, :2], obs.others_radius])]
        )
        push = repulsion(
            obs.state[:2], circles, self.robot.radius, self.sim.safety_distance, self.apf
        )
        u_nominal, V, _ = clf_input(obs.state, x_hat, p_hat_dot, self.robot, self.clf, push=push)
        u = Unicycle(self.robot).saturate(obs.state, u_nominal, self.sim.dt)
        extra = {"repulsion_speed": float(np.linalg.norm(push)), "clf_value": V}
        return u, state, StepInfo(u_nominal=u_nominal, extra=extra)

    def parameters(self) -> dict[str, Any]:
        """Every parameter of the method, for ``scenario.yaml``."""
        return {
            "apf": config_to_dict(self.apf),
            "clf": config_to_dict(self.clf),
            "leader": config_to_dict(self.leader),
        }


def build(robot: RobotParams, sim: SimConfig, params: dict[str, Any]) -> APF:
    """Registry entry ``apf``."""
    check_param_groups(params, {"apf", "clf", "leader"})
    return APF(
        robot=robot,
        sim=sim,
        apf=config_from_dict(APFConfig, params.get("apf")),
        clf=config_from_dict(ClfConfig, params.get("clf")),
        leader=config_from_dict(LeaderConfig, params.get("leader")),
    )
