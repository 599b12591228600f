"""MPC-CBF baseline (paper IV-B ii): tracking MPC with discrete-time CBF rows.

The same horizon machinery as MPC-CLF (``formula_mpc.mpc``) with a quadratic
state-tracking cost toward the robot's nominal trajectory (formation slot or leader path,
``mpc_clf.horizon_reference``) and, for every perceived obstacle and robot ``j``, the
discrete CBF rows ``h_j(x_{k+1}) >= (1 - gamma_j) h_j(x_k) - sigma_kj`` with the analytic
barrier ``h_j = ||p - c_j||^2 - (R_rob + R_j + s + margin)^2`` (penalised slack).
Obstacles are static; perceived robots move at constant velocity over the horizon (the
observation carries their states, not their plans) and use the smaller ``neighbor_gamma``
because both robots of a pair react. Safety lives inside the MPC: there is no separate
filter, so ``filter_status`` is ``NONE`` and the CBF slack is reported in ``extra``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from formula_mpc.config import (
    LeaderConfig,
    MPCCBFConfig,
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
    check_param_groups,
)
from formula_mpc.controllers.mpc_clf import MpcState, horizon_reference
from formula_mpc.mpc import (
    HorizonSolver,
    circles_over_horizon,
    constant_velocity_plan,
    make_solver,
    solve_cbf,
)
from formula_mpc.mpc.solution import saturate

Array = NDArray[np.float64]


@dataclass(frozen=True)
class MpcCbf:
    """The MPC-CBF baseline; ``solver`` is built from ``mpc``."""

    robot: RobotParams
    sim: SimConfig
    mpc: MPCCBFConfig
    leader: LeaderConfig
    solver: HorizonSolver = field(compare=False, repr=False)
    name: str = "mpc-cbf"

    def init(self, spec: RobotSpec) -> MpcState:
        """Initial state: no plan yet."""
        return MpcState(spec=spec)

    def act(self, obs: Observation, state: MpcState) -> tuple[Array, MpcState, StepInfo]:
        """Track the nominal trajectory subject to the perceived circles' CBF rows."""
        dt, n = self.sim.dt, self.mpc.horizon_steps
        x_ref = horizon_reference(state.spec, obs, n, dt, self.leader)
        others = constant_velocity_plan(np.asarray(obs.others, dtype=float).reshape(-1, 4), n, dt)
        centers, radii = circles_over_horizon(
            obs.obstacles,
            others,
            obs.others_radius,
            self.robot.radius,
            self.sim.safety_distance + self.mpc.margin,
            n,
        )
        gammas = np.concatenate(
            [
                np.full(len(np.reshape(obs.obstacles, (-1, 3))), self.mpc.gamma),
                np.full(len(others), self.mpc.neighbor_gamma),
            ]
        )
        sol = solve_cbf(
            self.solver,
            obs.state,
            x_ref,
            centers,
            radii,
            gammas,
            self.robot,
            self.mpc,
            dt,
            state.warm,
        )
        u = saturate(obs.state, sol.u, self.robot, dt)
        extra = sol.summary()
        extra["cbf_slack_first_step"] = float(sol.evaluation.cbf_slack[0].max(initial=0.0))
        info = StepInfo(u_nominal=sol.u, plan=sol.states, extra=extra)
        return u, MpcState(spec=state.spec, warm=sol.warm_start), info

    def parameters(self) -> dict[str, Any]:
        """Every parameter of the method, for ``scenario.yaml``."""
        return {
            "mpc": config_to_dict(self.mpc),
            "leader": config_to_dict(self.leader),
            "barrier": config_to_dict(ANALYTIC_BARRIER),
        }


def build(robot: RobotParams, sim: SimConfig, params: dict[str, Any]) -> MpcCbf:
    """Registry entry ``mpc-cbf``: parameter groups ``mpc`` (``MPCCBFConfig``), ``leader``
    and ``barrier`` (the analytic one only)."""
    check_param_groups(params, {"mpc", "leader", "barrier"})
    analytic_barrier_group(params)
    mpc = config_from_dict(MPCCBFConfig, params.get("mpc"))
    return MpcCbf(
        robot=robot,
        sim=sim,
        mpc=mpc,
        leader=config_from_dict(LeaderConfig, params.get("leader")),
        solver=make_solver(mpc),
    )
