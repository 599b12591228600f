"""MPC-CBF baseline (paper IV-B ii): tracking MPC with discrete-time CBF rows.

The same horizon machinery as MPC-CLF (``formula_mpc.mpc``) with a quadratic
state-tracking cost toward the robot's nominal trajectory (formation slot or leader path,
``mpc_clf.horizon_references``) and, for every perceived obstacle and robot ``j``, the
discrete CBF rows ``h_j(x_{k+1}) >= (1 - gamma_j) h_j(x_k) - sigma_kj`` with the analytic
barrier ``h_j = ||p - c_j||^2 - (R_rob + R_j + s + margin)^2`` (penalised slack).
Obstacles are static; perceived robots move at constant velocity over the horizon (the
observation carries their states, not their plans) and use the smaller ``neighbor_gamma``
because both robots of a pair react. Safety lives inside the MPC: there is no separate
filter, so ``filter_status`` is ``NONE`` and the CBF slack is reported in ``extra``.
"""

from __future__ import annotations

from collections.abc import Sequence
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
from formula_mpc.controllers.mpc_clf import MpcState, horizon_references
from formula_mpc.dynamics import Unicycle
from formula_mpc.mpc import (
    HorizonSolver,
    cbf_problems,
    circles_over_horizon,
    constant_velocity_plan,
    make_solver,
)

Array = NDArray[np.float64]


FAR = 1.0e4
"""Distance of the padding circles from their robot [m]."""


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
        """One robot's step: :meth:`act_team` for a team of one."""
        return self.act_team([obs], [state])[0]

    def act_team(
        self, observations: Sequence[Observation], states: Sequence[MpcState]
    ) -> list[tuple[Array, MpcState, StepInfo]]:
        """Every robot tracks its nominal trajectory subject to the CBF rows of the circles
        it perceives; the team's problems solved in one batch (each robot's circles padded
        to the team's largest number with circles :data:`FAR` away, whose rows provably
        cannot bind: ``problem.cbf_rows_that_may_bind`` leaves them out of every QP)."""
        if not observations:
            return []
        dt, n = self.sim.dt, self.mpc.horizon_steps
        circles = [self._circles(obs) for obs in observations]
        widest = max(len(gammas) for _, _, gammas in circles)
        x_refs = horizon_references([s.spec for s in states], observations, n, dt, self.leader)
        own = np.array([o.state for o in observations], dtype=float)
        b = len(observations)
        centers = np.empty((b, n + 1, widest, 2))
        radii = np.zeros((b, n + 1, widest))
        gammas = np.full((b, widest), self.mpc.gamma)
        for r, (obs, (c, k, g)) in enumerate(zip(observations, circles, strict=True)):
            m = len(g)
            centers[r, :, :m], radii[r, :, :m], gammas[r, :m] = c, k, g
            centers[r, :, m:] = np.asarray(obs.state[:2], dtype=float) + FAR
        problems = cbf_problems(
            own,
            x_refs,
            centers,
            radii,
            gammas,
            self.robot,
            self.mpc,
            dt,
            [None if s.warm is None else s.warm.inputs for s in states],
        )
        solutions = self.solver.solve_batch(problems, [s.warm for s in states])
        applied = Unicycle(self.robot).saturate(own, np.array([s.u for s in solutions]), dt)
        out = []
        for u, state, sol in zip(applied, states, solutions, strict=True):
            extra = sol.summary()
            extra["cbf_slack_first_step"] = float(sol.evaluation.cbf_slack[0].max(initial=0.0))
            info = StepInfo(u_nominal=sol.u, plan=sol.states, extra=extra)
            out.append((u, MpcState(spec=state.spec, warm=sol.warm_start), info))
        return out

    def _circles(self, obs: Observation) -> tuple[Array, Array, Array]:
        """The circles a robot perceives along the horizon: centres ``(H + 1, m, 2)``,
        keep-out radii ``(H + 1, m)`` and CBF decays ``(m,)``."""
        n = self.mpc.horizon_steps
        others = constant_velocity_plan(
            np.asarray(obs.others, dtype=float).reshape(-1, 4), n, self.sim.dt
        )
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
        return centers, radii, gammas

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
