"""The controller interface: what a robot may know, and what it returns.

Every method (FORMULA and the three baselines) is a :class:`Controller`: a frozen object
holding only configuration, with ``init(spec) -> state`` and
``act(obs, state) -> (u, state, info)`` (STYLE.md: init/act with explicit state). The
simulator builds one :class:`Observation` per robot per step from local information only
(SPEC part 3, issue "Local information only"): the robot's own state, the states (and
plans) its graph neighbours communicated, and the obstacles and robots within its
sensing radius.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from formula_mpc.config import BarrierChoice, DeadlockConfig, config_from_dict
from formula_mpc.deadlock import DeadlockState, choose_turn, resolver_step
from formula_mpc.escape import escape_angle
from formula_mpc.safety_filter import FilterResult, FilterStatus, SafetyFilter

Array = NDArray[np.float64]


@dataclass(frozen=True)
class RobotSpec:
    """Static facts a robot knows about itself before the run starts.

    Attributes:
        index: Robot index in the scenario.
        role: ``"leader"`` or ``"follower"``.
        slot: Own slot in the leader's body frame, shape ``(2,)`` [m].
        sources: Robots whose communicated states form the nominal state (graph
            neighbours and, if ``s_i = 1``, the leader); empty for a leader.
        source_slots: Their slots, shape ``(k, 2)`` [m].
        start: Start state, shape ``(4,)``.
        goal: Goal position of a leader, shape ``(2,)`` [m]; ``None`` for a follower.
        radius: Own footprint radius [m].
        dt: Control step [s].
        safety_distance: Required clearance s [m].
    """

    index: int
    role: str
    slot: Array
    sources: tuple[int, ...]
    source_slots: Array
    start: Array
    goal: Array | None
    radius: float
    dt: float
    safety_distance: float


def check_param_groups(params: dict[str, Any], allowed: set[str]) -> None:
    """Reject parameter groups a method does not have, naming the known ones.

    Raises:
        ValueError: for any key of ``params`` outside ``allowed``.
    """
    unknown = sorted(set(params) - allowed)
    if unknown:
        raise ValueError(f"unknown parameter group(s) {unknown}; known: {sorted(allowed)}")


ANALYTIC_BARRIER = BarrierChoice(kind="analytic")
"""The barrier choice of the baselines that filter with the analytic barrier."""


def analytic_barrier_group(params: dict[str, Any]) -> BarrierChoice:
    """The ``barrier`` group of a method whose barrier is the analytic one: absent, or
    exactly :data:`ANALYTIC_BARRIER` (as its runs record it, so that they replay).

    Raises:
        ValueError: for any other barrier.
    """
    choice = config_from_dict(BarrierChoice, params.get("barrier"), base=ANALYTIC_BARRIER)
    if choice != ANALYTIC_BARRIER:
        raise ValueError(
            "this method filters with the analytic barrier only; its barrier group may only "
            f"be {{kind: analytic}}, got {params.get('barrier')!r}"
        )
    return choice


def target_distance(spec: RobotSpec, state: Array, x_hat: Array) -> float:
    """Distance to the goal (a leader) or to the unperturbed nominal position [m].

    Args:
        spec: The robot's static facts (role and goal).
        state: Its state, shape ``(4,)``.
        x_hat: Its nominal state, shape ``(4,)`` (ignored for a leader with a goal).
    """
    target = spec.goal if spec.role == "leader" and spec.goal is not None else x_hat[:2]
    return float(np.linalg.norm(np.asarray(state, dtype=float)[:2] - target))


@dataclass(frozen=True)
class Observation:
    """What robot ``index`` knows at time ``t``; nothing global.

    Attributes:
        t: Time [s].
        state: Own state ``[px, py, theta, v]``, shape ``(4,)``.
        source_states: States communicated by ``RobotSpec.sources`` at this step,
            shape ``(k, 4)``.
        source_plans: Planned state trajectories those robots broadcast at the previous
            step, shape ``(k, H + 1, 4)``, or ``None`` when any of them has none.
        obstacles: Perceived circular obstacles ``[x, y, r]``, shape ``(m, 3)`` [m].
        others: Perceived robots' states, shape ``(q, 4)`` (neighbours as obstacles).
        others_radius: Their footprint radii, shape ``(q,)`` [m].
        frame_heading: The leader's heading, relayed through the graph, that orients the
            formation offsets [rad]; ``None`` for a robot outside any formation.
        frame_plan: The leader's planned headings broadcast at the previous step, shape
            ``(H + 1,)``, or ``None``.
        walls: The workspace walls within the sensing radius, rows ``[nx, ny, offset]``
            (:func:`formula_mpc.safety_filter.wall_planes`), shape ``(w, 3)``.
        others_share: Fraction of each robot-robot barrier condition this robot takes,
            shape ``(q,)``; ``None`` is half of each (every robot cooperating). A robot
            that did not keep its half at this step (its filter was infeasible, or it has
            none) gets ``1`` in the step's second round.
        others_acceleration: Accelerations of the perceived robots known from that round,
            shape ``(q, 2)`` [m/s^2] (zero where unknown), or ``None``.
        source_ages: Steps since each of ``source_states`` was sent, shape ``(k,)``;
            ``None`` when every one is fresh (no communication faults). The states and
            plans are already advanced by their ages (:mod:`formula_mpc.bus`).
        obstacle_velocities: Velocities of the perceived obstacles, shape ``(m, 2)``
            [m/s]; ``None``: all static (a world without moving obstacles).
        others_failed: Which perceived robots have failed (they do not yield), shape
            ``(q,)`` bool; ``None``: none has (:mod:`formula_mpc.fault_injection`).
        sources_failed: Which sources have failed (``source_states`` holds, in their
            place, the nominal state relayed from the robots they followed), shape
            ``(k,)`` bool; ``None``: none has.
    """

    t: float
    state: Array
    source_states: Array
    source_plans: Array | None
    obstacles: Array
    others: Array
    others_radius: Array
    frame_heading: float | None = None
    frame_plan: Array | None = None
    walls: Array = field(default_factory=lambda: np.zeros((0, 3)))
    others_share: Array | None = None
    others_acceleration: Array | None = None
    source_ages: Array | None = None
    obstacle_velocities: Array | None = None
    others_failed: Array | None = None
    sources_failed: Array | None = None


def certify_observations(
    safety_filter: SafetyFilter, observations: Sequence[Observation], u_nominal: Array
) -> list[FilterResult]:
    """``safety_filter.certify`` of each robot's ``u_nominal`` (shape ``(B, 2)``) against
    everything its observation perceives: obstacles (with their velocities), robots (with
    their shares, known accelerations and failures) and walls; one batch."""
    velocities = [o.obstacle_velocities for o in observations]
    return safety_filter.certify(
        np.array([o.state for o in observations], dtype=float).reshape(-1, 4),
        np.asarray(u_nominal, dtype=float).reshape(-1, 2),
        [o.obstacles for o in observations],
        [o.others for o in observations],
        [o.others_radius for o in observations],
        walls=[o.walls for o in observations],
        others_share=[o.others_share for o in observations],
        others_acceleration=[o.others_acceleration for o in observations],
        obstacles_velocity=None if all(v is None for v in velocities) else velocities,
        others_failed=None
        if all(o.others_failed is None for o in observations)
        else [o.others_failed for o in observations],
    )


def guide(spec: RobotSpec, obs: Observation) -> Array | None:
    """Mean position of the robots a follower follows (its sources), shape ``(2,)`` [m];
    ``None`` for a leader or a robot outside any formation (the deadlock resolver's turn,
    :func:`formula_mpc.deadlock.choose_turn`)."""
    if spec.role == "leader" or not spec.sources or len(obs.source_states) == 0:
        return None
    return np.mean(np.asarray(obs.source_states, dtype=float)[:, :2], axis=0)


def yielding_teammates(spec: RobotSpec, obs: Observation) -> Array:
    """States of the robots it hears that yield to it in a deadlock (its sources with a
    higher index: lower priority), shape ``(k, 4)``
    (:func:`formula_mpc.deadlock.choose_turn`)."""
    states = np.asarray(obs.source_states, dtype=float).reshape(-1, 4)
    lower = [k for k, j in enumerate(spec.sources) if j > spec.index]
    return states[lower]


def advance_detector(
    cfg: DeadlockConfig,
    state: DeadlockState,
    spec: RobotSpec,
    obs: Observation,
    x_hat: Array,
    u_nominal: Array,
    u_safe: Array,
    bounds: tuple[Array, Array],
) -> DeadlockState:
    """The deadlock detector's step for a controller, after its safety filter.

    :func:`formula_mpc.deadlock.resolver_step` with this step's signals; when the detector
    fires, the side of the new event comes from :func:`formula_mpc.deadlock.choose_turn`
    (only then: the choice is kept for the whole event). A robot whose previous event was
    a hold (``turn = 0``) that timed out keeps right instead of holding again: the
    teammate it waited for did not yield.

    Args:
        cfg: Detector and resolver settings.
        state: Detector state before this step.
        spec: The robot's static facts.
        obs: This step's observation.
        x_hat: The unperturbed nominal state now, shape ``(4,)`` (``x_hat[0]`` of a
            horizon).
        u_nominal: The nominal input the filter was given, shape ``(2,)``.
        u_safe: The filter's output, shape ``(2,)``.
        bounds: The input box ``(lower, upper)`` the filter used.

    Returns:
        The detector state for the next step.
    """
    if state.active and state.angle is not None:
        return escape_step(cfg, state, spec, obs, x_hat)
    _, new = resolver_step(
        cfg,
        state,
        speed=float(obs.state[3]),
        u_nominal=u_nominal,
        u_safe=u_safe,
        bounds=bounds,
        target_distance=target_distance(spec, obs.state, x_hat),
        dt=spec.dt,
    )
    if new.active and not state.active:
        turn = choose_turn(
            cfg, obs.state, x_hat, obs.others, guide(spec, obs), yielding_teammates(spec, obs)
        )
        if turn == 0 and state.turn == 0 and state.timed_out:
            turn = 1  # its last hold timed out: the teammate did not yield, so keep right
        angle = escape(cfg, spec, obs, x_hat) if cfg.enabled and cfg.escape_failures else None
        if angle is not None:
            turn = 1 if angle >= 0 else -1
        new = replace(new, turn=turn, angle=angle)
    return new


def escape_step(
    cfg: DeadlockConfig, state: DeadlockState, spec: RobotSpec, obs: Observation, x_hat: Array
) -> DeadlockState:
    """One step of an escape in progress (``state.angle`` set): the path is planned again
    from where the robot is; after ``min_active_time`` the escape ends once the way on is
    straight (``escape_release_angle``) or no path leads on, and in any case after
    ``escape_max_time``. Motion alone does not end it: a robot released half-way round a
    blockage would turn straight back into it."""
    active_time = state.active_time + spec.dt
    angle = escape(cfg, spec, obs, x_hat)
    straight = angle is None or abs(angle) <= cfg.escape_release_angle
    tol = 1e-9
    if (straight and active_time >= cfg.min_active_time - tol) or (
        active_time >= cfg.escape_max_time - tol
    ):
        return DeadlockState(events=state.events, turn=state.turn, timed_out=not straight)
    return replace(state, active_time=active_time, angle=state.angle if angle is None else angle)


def knows_failure(obs: Observation) -> bool:
    """The robot perceives a failed robot or one of its sources has failed."""
    return any(
        flags is not None and bool(np.any(flags))
        for flags in (obs.others_failed, obs.sources_failed)
    )


def escape_target(spec: RobotSpec, x_hat: Array) -> Array:
    """Where an escape leads, shape ``(2,)`` [m]: a leader's goal (its nominal is its own
    projection on its path, beside it), a follower's slot ``x_hat[:2]``."""
    if spec.role == "leader" and spec.goal is not None:
        return np.asarray(spec.goal, dtype=float)[:2]
    return np.asarray(x_hat, dtype=float)[:2]


def escape(cfg: DeadlockConfig, spec: RobotSpec, obs: Observation, x_hat: Array) -> float | None:
    """The escape's rotation for a robot that knows of a failure
    (:func:`formula_mpc.escape.escape_angle`, ``DeadlockState.angle``) [rad]; ``None`` for
    one that does not, or when no free path leads on."""
    if not knows_failure(obs):
        return None
    target = escape_target(spec, x_hat)
    others = np.asarray(obs.others, dtype=float).reshape(-1, 4)
    circles = np.concatenate(
        [
            np.asarray(obs.obstacles, dtype=float).reshape(-1, 3),
            np.column_stack([others[:, :2], np.asarray(obs.others_radius, dtype=float)]),
        ]
    )
    return escape_angle(
        obs.state[:2],
        target,
        circles,
        obs.walls,
        spec.radius,
        spec.safety_distance + cfg.escape_margin,
        reach=cfg.escape_reach,
        cell=cfg.escape_cell,
        lookahead=cfg.escape_lookahead,
    )


@dataclass(frozen=True)
class StepInfo:
    """Diagnostics of one ``act`` call.

    Attributes:
        u_nominal: The input before the safety filter, shape ``(2,)``.
        filter_status: Outcome of the safety filter.
        plan: Planned state trajectory to broadcast, shape ``(H + 1, 4)``, or ``None``.
        extra: Scalar diagnostics (CLF slack, solver iterations, ...).
        barrier_fallbacks: Circles the filter's learned barrier left to the analytic one
            (outside its certified domain) at this step.
    """

    u_nominal: Array
    filter_status: FilterStatus = FilterStatus.NONE
    plan: Array | None = None
    extra: dict[str, float] = field(default_factory=dict)
    barrier_fallbacks: int = 0


class Controller(Protocol):
    """A control method: pure configuration plus ``init``/``act``.

    A method may also offer ``act_team(observations, states) -> [(u, state, info), ...]``,
    every robot's step in one batched call (FORMULA, MPC-CLF, MPC-CBF and both CLF+CBF-QP
    variants do, and their ``act`` is ``act_team`` for a team of one); ``simulate`` uses it
    by default.
    """

    name: str

    def init(self, spec: RobotSpec) -> Any:
        """Return the initial per-robot controller state."""
        ...

    def act(self, obs: Observation, state: Any) -> tuple[Array, Any, StepInfo]:
        """Return ``(u, new_state, info)`` with ``u = [a, omega]`` of shape ``(2,)``."""
        ...

    def parameters(self) -> dict[str, Any]:
        """Every parameter value, for ``scenario.yaml``."""
        ...
