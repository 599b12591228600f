"""MPC-CLF controller (paper eq. 3, SPEC part 3): the distributed formation MPC alone.

Each robot solves its own horizon problem (``formula_mpc.mpc``) from local information:

* nominal trajectory: a leader tracks its straight path
  (``reference.leader_reference_trajectory``); a follower applies paper eq.
  (Eq.nominalstate) along the horizon to the plans its sources broadcast at the previous
  step, shifted by one step and re-anchored on their current states, with the leader's
  planned heading as the formation frame (constant-velocity extrapolation where a plan is
  missing; ``mpc.plans``);
* solve: the fast SQP / real-time iteration from the shifted previous plan (or the
  CasADi + IPOPT reference with ``mpc.solver = "reference"``);
* output: the first input, saturated exactly as the simulator does, and the planned state
  trajectory as ``StepInfo.plan`` for the neighbours.

This method has no safety filter (it is not expected to be safe); FORMULA adds the neural
barrier filter on top of its input.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from formula_mpc.config import (
    LeaderConfig,
    MPCConfig,
    RobotParams,
    SimConfig,
    config_from_dict,
    config_to_dict,
)
from formula_mpc.controllers.base import Observation, RobotSpec, StepInfo, check_param_groups
from formula_mpc.dynamics import Unicycle
from formula_mpc.formation import circular_mean
from formula_mpc.mpc import (
    HorizonSolver,
    WarmStart,
    frame_headings,
    make_solver,
    nominal_trajectory,
    shift_plan,
    solve_clf,
    source_trajectories,
)
from formula_mpc.reference import leader_reference_trajectory

Array = NDArray[np.float64]

_sum = np.add.reduce


def horizon_reference(
    spec: RobotSpec, obs: Observation, steps: int, dt: float, leader: LeaderConfig
) -> Array:
    """Nominal states ``x_hat_0 .. x_hat_H`` of one robot from what it knows.

    Args:
        spec: The robot's static facts (role, slot, sources, goal).
        obs: This step's observation (own state, sources' states and plans, frame).
        steps: Horizon ``H``.
        dt: Control step [s].
        leader: The leader's path-following reference.

    Returns:
        Shape ``(H + 1, 4)``.
    """
    if spec.role == "leader" or not spec.sources:
        goal = spec.goal if spec.goal is not None else obs.state[:2]
        return leader_reference_trajectory(obs.state[:2], spec.start, goal, leader, dt, steps)
    trajectories = source_trajectories(obs.source_states, obs.source_plans, steps, dt)
    headings = frame_headings(_frame_heading(obs), obs.frame_plan, steps)
    return nominal_trajectory(spec.slot, spec.source_slots, trajectories, headings)


def horizon_references(
    specs: Sequence[RobotSpec],
    observations: Sequence[Observation],
    steps: int,
    dt: float,
    leader: LeaderConfig,
) -> list[Array]:
    """:func:`horizon_reference` for every robot of a team, the followers' arithmetic in
    a few batched calls.

    Every follower's sources' plans are shifted in one :func:`~formula_mpc.mpc.shift_plan`
    call, and :func:`~formula_mpc.mpc.nominal_trajectory` (paper eq. Eq.nominalstate)
    runs once on all followers, their sources padded to the largest number (its
    ``counts``). Leaders, and
    followers whose sources broadcast no usable plan, go through
    :func:`horizon_reference` itself.

    Returns:
        One array of shape ``(H + 1, 4)`` per robot, in order.
    """
    out: list[Array | None] = [None] * len(specs)
    batch: list[int] = []
    for i, (spec, obs) in enumerate(zip(specs, observations, strict=True)):
        plans = obs.source_plans
        if (
            spec.role == "leader"
            or not spec.sources
            or plans is None
            or np.shape(plans)[-2] != steps + 1
            or len(plans) != len(obs.source_states)  # (as given: horizon_reference decides)
        ):
            out[i] = horizon_reference(spec, obs, steps, dt, leader)
        else:
            batch.append(i)
    if not batch:
        return out  # type: ignore[return-value]
    # plans.source_trajectories: shift and re-anchor every source's plan at once.
    counts = [len(observations[i].source_states) for i in batch]
    shifted = shift_plan(
        np.concatenate([np.asarray(observations[i].source_plans, dtype=float) for i in batch]),
        dt,
        current=np.concatenate(
            [np.asarray(observations[i].source_states, dtype=float) for i in batch]
        ),
    )
    first = list(itertools.accumulate(counts[:-1], initial=0))  # each one's first row
    if not np.isfinite(_sum(shifted, axis=None)):  # a plan with NaN: that robot alone
        keep = [
            math.isfinite(_sum(shifted[a : a + c], axis=None))
            for a, c in zip(first, counts, strict=True)
        ]
        for i, ok in zip(list(batch), keep, strict=True):
            if not ok:
                out[i] = horizon_reference(specs[i], observations[i], steps, dt, leader)
        first = [a for a, ok in zip(first, keep, strict=True) if ok]
        counts = [c for c, ok in zip(counts, keep, strict=True) if ok]
        batch = [i for i, ok in zip(batch, keep, strict=True) if ok]
    headings = _frame_headings([observations[i] for i in batch], steps)
    # One nominal_trajectory call for all: each robot's sources padded to the most any
    # has (the padding repeats its last source; `counts` makes the call ignore it).
    widest = max(counts)
    number = np.array(counts)
    padded = np.minimum(np.arange(widest), number[:, None] - 1)  # (b, widest)
    nominal = nominal_trajectory(
        np.array([specs[i].slot for i in batch], dtype=float),
        np.array([specs[i].source_slots[row] for i, row in zip(batch, padded, strict=True)]),
        shifted[np.asarray(first)[:, None] + padded],  # (b, widest, H + 1, 4)
        headings,
        counts=number if len(set(counts)) > 1 else None,
    )
    for i, x_hat in zip(batch, nominal, strict=True):
        out[i] = x_hat
    return out  # type: ignore[return-value]


def _frame_headings(followers: Sequence[Observation], steps: int) -> Array:
    """:func:`~formula_mpc.mpc.frame_headings` of every follower, shape ``(b, H + 1)``:
    one batched call for those that received the leader's planned headings."""
    heard = [_frame_heading(o) for o in followers]
    if all(np.shape(o.frame_plan) == (steps + 1,) for o in followers):
        return frame_headings(np.array(heard), np.array([o.frame_plan for o in followers]), steps)
    out = np.empty((len(followers), steps + 1))
    for k, (heading, obs) in enumerate(zip(heard, followers, strict=True)):
        out[k] = frame_headings(heading, obs.frame_plan, steps)
    return out


def _frame_heading(obs: Observation) -> float:
    """The leader's heading relayed to a follower, or its sources' mean heading [rad]."""
    if obs.frame_heading is None:
        return float(circular_mean(obs.source_states[:, 2]))
    return obs.frame_heading


@dataclass(frozen=True)
class MpcState:
    """Per-robot state: the spec and the solver's warm start (the shifted last plan)."""

    spec: RobotSpec
    warm: WarmStart | None = None


@dataclass(frozen=True)
class MpcClf:
    """The MPC-CLF method; ``solver`` is built from ``mpc`` (the reference solver keeps a
    memo of its compiled NLPs, nothing else)."""

    robot: RobotParams
    sim: SimConfig
    mpc: MPCConfig
    leader: LeaderConfig
    solver: HorizonSolver = field(compare=False, repr=False)
    name: str = "mpc-clf"

    def init(self, spec: RobotSpec) -> MpcState:
        """Initial state: no plan yet (the first solve is a cold start)."""
        return MpcState(spec=spec)

    def act(self, obs: Observation, state: MpcState) -> tuple[Array, MpcState, StepInfo]:
        """One robot's step: :meth:`act_team` for a team of one."""
        return self.act_team([obs], [state])[0]

    def act_team(
        self, observations: Sequence[Observation], states: Sequence[MpcState]
    ) -> list[tuple[Array, MpcState, StepInfo]]:
        """Every robot's step: the nominal trajectories (:func:`horizon_references`) and
        the horizon problems from the shifted previous plans, solved in one batch
        (:func:`formula_mpc.mpc.solve_clf`); each applies its plan's first input."""
        dt = self.sim.dt
        references = horizon_references(
            [s.spec for s in states], observations, self.mpc.horizon_steps, dt, self.leader
        )
        own = np.array([o.state for o in observations])
        solutions = solve_clf(
            self.solver, own, references, self.robot, self.mpc, dt, [s.warm for s in states]
        )
        applied = Unicycle(self.robot).saturate(own, np.array([s.u for s in solutions]), dt)
        return [
            (
                u,
                MpcState(spec=s.spec, warm=sol.warm_start),
                StepInfo(u_nominal=sol.u, plan=sol.states, extra=sol.summary()),
            )
            for u, s, sol in zip(applied, states, solutions, strict=True)
        ]

    def parameters(self) -> dict[str, Any]:
        """Every parameter of the method, for ``scenario.yaml``."""
        return {"mpc": config_to_dict(self.mpc), "leader": config_to_dict(self.leader)}


def build(robot: RobotParams, sim: SimConfig, params: dict[str, Any]) -> MpcClf:
    """Registry entry ``mpc-clf``: parameter groups ``mpc`` (``MPCConfig``) and ``leader``."""
    check_param_groups(params, {"mpc", "leader"})
    mpc = config_from_dict(MPCConfig, params.get("mpc"))
    return MpcClf(
        robot=robot,
        sim=sim,
        mpc=mpc,
        leader=config_from_dict(LeaderConfig, params.get("leader")),
        solver=make_solver(mpc),
    )
