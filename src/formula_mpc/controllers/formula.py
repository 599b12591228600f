"""FORMULA (paper III): MPC-CLF nominal input, neural-CBF safety filter, deadlock resolver.

Each step, for each robot, from local information only:

1. the nominal trajectory ``x_hat_0 .. x_hat_H`` from the sources' broadcast plans (a
   follower) or the straight path (a leader), exactly as ``mpc-clf``
   (:func:`formula_mpc.controllers.mpc_clf.horizon_reference`);
2. while the deadlock resolver is active, every nominal state of the horizon is replaced by
   ``x_tilde = T (x_hat - x) + x`` (:func:`formula_mpc.deadlock.perturb_nominal`,
   paper eq. x_tilde), turning right, or towards the robots it follows for a follower
   stalled by obstacles alone (:func:`formula_mpc.deadlock.choose_turn`);
3. the MPC-CLF (paper eq. 3) gives ``u_hat`` and the plan to broadcast;
4. the safety filter projects ``u_hat`` onto the second-order barrier rows of the learned
   barrier for every perceived obstacle and robot (paper IV-C, made sound for the
   unicycle's relative degree two: :mod:`formula_mpc.safety_filter`); the rows are the same
   whether the resolver is active or not, so safety is never relaxed;
5. the detector (:func:`formula_mpc.controllers.base.advance_detector`) decides whether the resolver
   is active at the next step.

``barrier.kind = "analytic"`` swaps the learned barrier for the analytic distance barrier
(an ablation); ``deadlock.enabled = false`` runs without the resolver (``--no-deadlock``).
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from formula_mpc.barriers import Barrier, DistanceBarrier
from formula_mpc.config import (
    BarrierChoice,
    BarrierFilterConfig,
    DeadlockConfig,
    LeaderConfig,
    MPCConfig,
    RobotParams,
    SimConfig,
    config_from_dict,
    config_to_dict,
)
from formula_mpc.controllers.base import (
    Observation,
    RobotSpec,
    StepInfo,
    advance_detector,
    certify_observations,
    check_param_groups,
    escape_target,
    knows_failure,
)
from formula_mpc.controllers.mpc_clf import horizon_references
from formula_mpc.deadlock import DeadlockState, perturb_nominal
from formula_mpc.dynamics import Unicycle
from formula_mpc.escape import approach, escape_heading, turn_in_place
from formula_mpc.mpc import (
    HorizonSolver,
    MPCSolution,
    WarmStart,
    make_solver,
    solve_clf,
)
from formula_mpc.safety_filter import FilterResult, SafetyFilter

Array = NDArray[np.float64]


@dataclass(frozen=True)
class FormulaState:
    """Per-robot state: spec, the MPC warm start, the deadlock detector, and whether the
    robot has known of a failure (:func:`~formula_mpc.controllers.base.knows_failure`, at
    this step or an earlier one)."""

    spec: RobotSpec
    warm: WarmStart | None = None
    deadlock: DeadlockState = field(default_factory=DeadlockState)
    failure_known: bool = False


@dataclass(frozen=True)
class Formula:
    """The FORMULA method (registered as ``formula``)."""

    robot: RobotParams
    sim: SimConfig
    mpc: MPCConfig
    leader: LeaderConfig
    safety: BarrierFilterConfig
    deadlock: DeadlockConfig
    barrier_choice: BarrierChoice
    barrier: Barrier = field(compare=False, repr=False)
    solver: HorizonSolver = field(compare=False, repr=False)
    safety_filter: SafetyFilter = field(compare=False, repr=False)
    name: str = "formula"

    def init(self, spec: RobotSpec) -> FormulaState:
        """Initial state: no plan yet, detector inactive."""
        return FormulaState(spec=spec)

    def act(self, obs: Observation, state: FormulaState) -> tuple[Array, FormulaState, StepInfo]:
        """One robot's step: :meth:`act_team` for a team of one."""
        return self.act_team([obs], [state])[0]

    def act_team(
        self, observations: Sequence[Observation], states: Sequence[FormulaState]
    ) -> list[tuple[Array, FormulaState, StepInfo]]:
        """Every robot's FORMULA step (module docstring): the nominal trajectories
        (``horizon_references``), perturbed while resolving, and the MPCs in one batch
        (:func:`formula_mpc.mpc.solve_clf`); then each robot's filter and detector."""
        dt = self.sim.dt
        x_hats = horizon_references(
            [s.spec for s in states], observations, self.mpc.horizon_steps, dt, self.leader
        )
        x_refs = [
            self._perturbed(o, s, x_hat)
            for o, s, x_hat in zip(observations, states, x_hats, strict=True)
        ]
        solutions = solve_clf(
            self.solver,
            np.array([o.state for o in observations]),
            x_refs,
            self.robot,
            self.mpc,
            dt,
            [s.warm for s in states],
        )
        states = [
            s if s.failure_known or not knows_failure(o) else replace(s, failure_known=True)
            for o, s in zip(observations, states, strict=True)
        ]
        u_nominal = [
            self._aligned(o, s, x_hat, sol.u)
            for o, s, x_hat, sol in zip(observations, states, x_hats, solutions, strict=True)
        ]
        results = certify_observations(self.safety_filter, observations, np.array(u_nominal))
        return [
            self._finish(o, s, x_hat, sol, u, result)
            for o, s, x_hat, sol, u, result in zip(
                observations, states, x_hats, solutions, u_nominal, results, strict=True
            )
        ]

    def _perturbed(self, obs: Observation, state: FormulaState, x_hat: Array) -> Array:
        """The nominal trajectory the MPC tracks: ``x_hat``, turned aside while resolving."""
        if self.deadlock.enabled and state.deadlock.active:
            d = state.deadlock
            return perturb_nominal(self.deadlock, obs.state, x_hat, d.turn, d.angle)
        return x_hat

    def _aligned(self, obs: Observation, state: FormulaState, x_hat: Array, u: Array) -> Array:
        """The nominal input the filter is given: a follower parking drives onto its slot
        (:func:`formula_mpc.escape.approach`); a robot escaping that does not yet face the
        escape's heading turns in place towards it (:func:`formula_mpc.escape.turn_in_place`);
        otherwise the MPC's input ``u``."""
        d = state.deadlock
        target = self._parking(obs, state, x_hat)
        if target is not None:
            robot = self.robot
            return approach(
                obs.state,
                target,
                self.deadlock.park_speed,
                (robot.omega_min, robot.omega_max),
                (robot.a_min, robot.a_max),
                self.sim.dt,
                self.deadlock.escape_align_angle,
            )
        if not (self.deadlock.enabled and d.active and d.angle is not None):
            return u
        return turn_in_place(
            obs.state,
            escape_heading(obs.state, escape_target(state.spec, x_hat[0]), d.angle),
            u,
            (self.robot.omega_min, self.robot.omega_max),
            self.robot.a_min,
            self.sim.dt,
            self.deadlock.escape_align_angle,
        )

    def _parking(self, obs: Observation, state: FormulaState, x_hat: Array) -> Array | None:
        """Where a robot that has known of a failure parks, shape ``(2,)``, or ``None``:
        a slow robot whose target (a leader's goal, a follower's slot) is at rest, farther
        than ``goal_tolerance / 2`` and not farther than ``park_radius``, drives onto it
        (:func:`formula_mpc.escape.approach`)."""
        cfg = self.deadlock
        if not (cfg.enabled and cfg.escape_failures and state.failure_known):
            return None
        target = escape_target(state.spec, x_hat[0])
        still = float(np.max(np.abs(x_hat[:, 3]))) < cfg.speed_threshold / 8
        slow = abs(float(obs.state[3])) < cfg.speed_threshold
        distance = float(np.hypot(*(target - obs.state[:2])))
        near = self.sim.goal_tolerance / 2 < distance <= cfg.park_radius
        return target if still and slow and near else None

    def _finish(
        self,
        obs: Observation,
        state: FormulaState,
        x_hat: Array,
        sol: MPCSolution,
        u_nominal: Array,
        result: FilterResult,
    ) -> tuple[Array, FormulaState, StepInfo]:
        """Step 5 after the filter's ``result`` on the nominal input ``u_nominal`` (the
        MPC's, or an escape's turn in place): the detector."""
        resolving = self.deadlock.enabled and state.deadlock.active
        detector = advance_detector(
            self.deadlock,
            state.deadlock,
            state.spec,
            obs,
            x_hat[0],
            u_nominal,
            result.u,
            result.bounds,
        )
        extra = {
            **sol.summary(),
            "filter_violation": result.max_violation,
            "resolver_active": float(resolving),
        }
        info = StepInfo(
            u_nominal=u_nominal,
            filter_status=result.status,
            plan=sol.states,
            extra=extra,
            barrier_fallbacks=result.fallbacks,
        )
        new_state = FormulaState(
            spec=state.spec,
            warm=sol.warm_start,
            deadlock=detector,
            failure_known=state.failure_known,
        )
        return result.u, new_state, info

    def parameters(self) -> dict[str, Any]:
        """Every parameter of the method, for ``scenario.yaml``."""
        return {
            "mpc": config_to_dict(self.mpc),
            "leader": config_to_dict(self.leader),
            "safety": config_to_dict(self.safety),
            "deadlock": config_to_dict(self.deadlock),
            "barrier": config_to_dict(self.barrier_choice),
        }


def make_barrier(
    choice: BarrierChoice, robot: RobotParams, sim: SimConfig, safety: BarrierFilterConfig
) -> tuple[Barrier, BarrierChoice]:
    """The barrier FORMULA filters with, and the choice as the run records it.

    Both barriers keep the clearance ``s + safety.margin``: the analytic one by
    construction, the learned one through its certificate
    (:class:`formula_mpc.barriers.certified.LearnedBarrier`). The recorded choice holds
    the sha256 of the weights used.

    Raises:
        ValueError: for an unknown kind; ``WeightsError`` / ``CertificateError`` (one line,
            exit 2 on the command line) for unusable or uncertified weights, or weights
            other than a pinned ``sha256``.
    """
    clearance = sim.safety_distance + safety.margin
    if choice.kind == "analytic":
        analytic = replace(choice, sha256=None, allow_uncertified=False)
        return DistanceBarrier(robot.radius, clearance), analytic
    if choice.kind != "neural":
        raise ValueError(f"barrier.kind must be 'neural' or 'analytic', got {choice.kind!r}")
    from formula_mpc.barriers.certificate import CertificateError
    from formula_mpc.barriers.certified import LearnedBarrier, certified_barrier
    from formula_mpc.barriers.neural import NeuralBarrier
    from formula_mpc.barriers.weights_file import WeightsError

    try:
        barrier = certified_barrier(choice.weights, robot.radius, clearance)
    except CertificateError as exc:
        if not choice.allow_uncertified:
            raise
        network = NeuralBarrier.load(choice.weights)
        if abs(network.robot_radius - robot.radius) > 1e-9:
            raise WeightsError(
                f"{network.source}: trained for robot radius {network.robot_radius} m, the "
                f"scenario's robots have {robot.radius} m (barrier.allow_uncertified does not "
                "cover another robot)"
            ) from None
        warnings.warn(
            f"using an uncertified neural barrier (barrier.allow_uncertified): {exc}",
            UserWarning,
            stacklevel=2,
        )
        barrier = LearnedBarrier(network, None, clearance)
    if choice.sha256 is not None and barrier.sha256 != choice.sha256:
        raise WeightsError(
            f"{barrier.network.source}: sha256 {barrier.sha256} differs from the pinned "
            f"barrier.sha256 {choice.sha256} (the run recorded other weights)"
        )
    # The record says what ran: the weights' sha256, and the opt-out only where it was used.
    return barrier, replace(choice, sha256=barrier.sha256, allow_uncertified=not barrier.certified)


def build(robot: RobotParams, sim: SimConfig, params: dict[str, Any]) -> Formula:
    """Registry entry ``formula``: groups ``mpc``, ``leader``, ``safety``, ``deadlock``,
    ``barrier``."""
    allowed = {"mpc", "leader", "safety", "deadlock", "barrier"}
    check_param_groups(params, allowed)
    mpc = config_from_dict(MPCConfig, params.get("mpc"), base=MPCConfig.formula())
    safety = config_from_dict(BarrierFilterConfig, params.get("safety"))
    choice = config_from_dict(BarrierChoice, params.get("barrier"))
    barrier, choice = make_barrier(choice, robot, sim, safety)
    return Formula(
        robot=robot,
        sim=sim,
        mpc=mpc,
        leader=config_from_dict(LeaderConfig, params.get("leader")),
        safety=safety,
        deadlock=config_from_dict(DeadlockConfig, params.get("deadlock")),
        barrier_choice=choice,
        barrier=barrier,
        solver=make_solver(mpc),
        safety_filter=SafetyFilter(barrier, Unicycle(robot), safety, sim.dt, sim.safety_distance),
    )
