"""The paper's metrics (IV-D, SPEC part 8) as pure functions of a trajectory.

Distances are surface to surface: centre distance minus both radii. At each recorded
state ``k`` the team's clearance ``d_min(k)`` is the smallest robot-robot or
robot-obstacle distance.

* ``safety_rate``: fraction of recorded states with ``d_min >= s``.
* ``safety_rate_feasible``: the same over the states produced by a step at which every
  robot's safety filter was feasible (plus the initial state).
* ``avg_formation_error``: mean over states and followers of the position part of the
  formation error, ``||p_i - p_hat_i||`` [m]; the full 4-vector norm (paper's ``||e_i||``
  mixing m, rad and m/s) is ``avg_formation_error_state``.
* ``avg_min_distance`` / ``min_distance``: mean / minimum of ``d_min`` [m]. ``d_min`` is
  the team's smallest clearance, a minimum over every pair and obstacle, so it shrinks as
  the team grows even when no robot's surroundings change.
* ``avg_min_distance_robot``: at each state each robot's own clearance ``d_i(k)``, to its
  nearest other robot or obstacle, averaged over states and robots [m]; adding a robot far
  from the others leaves every other ``d_i`` as it was (``None`` for a lone robot without
  obstacles).
* ``collisions``: number of states with ``d_min < 0`` (overlapping footprints), plus
  the number of steps whose swept motion overlaps something between two collision-free
  states (a step that jumps through an obstacle or another robot).
* ``min_distance_swept``: the smallest clearance along every step's motion, at and
  between the recorded states (``<= min_distance``) [m].
* ``collisions_between_states``: the steps of ``collisions`` found only by the swept check.
* ``team_collisions``: ``collisions`` less the contacts of failed robots, after they
  failed, with obstacles and with each other (a robot that drifts on, ``faults.failures``
  with ``mode: drift``, has nothing to steer it): the collisions that a robot under
  control took part in. Equal to ``collisions`` without failures.

The swept check takes each robot's motion from state ``k`` to ``k + 1`` as the straight
segment between its two recorded positions, travelled at constant speed over the step
(:func:`formula_mpc.clearance.swept_clearances`): a robot against a static circle is a
point-to-segment distance, and a pair of robots, or a robot and a moving circle (which the
world moves linearly over each step, :mod:`formula_mpc.obstacle_motion`), is the closest approach of
two points moving linearly in time, both in closed form. A run with moving obstacles is
measured against their recorded positions at every state (``obstacles.csv``).
The unicycle's true path over a step is an arc that leaves its chord by at
most ``L * |dtheta| / 8`` (chord length ``L``, heading change ``dtheta``; under 1 mm at the
default ``dt``), so the check answers for the recorded motion up to that bound whatever
``dt`` is.
* ``goal_reached``: every robot with a goal ends within the goal tolerance of it.
* ``filter_infeasible``: number of (step, robot) pairs whose filter was infeasible;
  ``filter_infeasible_fraction`` divides it by the number of (step, robot) pairs (0.0 when
  there are none).
* ``infeasible_start``: indices of the robots whose filter was infeasible at the first
  step: a start that no admissible input keeps safe (e.g. at speed just in front of an
  obstacle), which the filter reports rather than hides.
* ``barrier_fallbacks``: (step, robot, circle) triples that a learned barrier left to the
  analytic one because they lay outside its certified domain (docs/neural_cbf.md).
* ``barrier_kind`` / ``barrier_sha256`` / ``barrier_uncertified``: which barrier ran
  (``neural`` or ``analytic``; ``None`` without a filter), the sha256 of its weights, and
  whether the network ran without a valid certificate by explicit opt-out.
* ``control_time_ms_median`` / ``_p95``: per robot and step, the time of one ``act`` call.

Deadlock and mission metrics (docs/deadlock.md):

* ``deadlock_events`` / ``time_in_deadlock_s``: the deadlock detector of
  :mod:`formula_mpc.deadlock` (default :class:`~formula_mpc.config.DeadlockConfig`)
  replayed offline on the recorded speeds, nominal and applied inputs and distances to
  slot or goal: how often it fired, summed over robots, and the robot-seconds it was on.
* ``time_to_goal_s``: per robot, the first recorded time at which it arrived (a leader
  within ``goal_tolerance`` of its goal; a follower within ``goal_tolerance`` of its
  nominal position while its leader is at its goal); ``None`` if never.
* ``mission_time_s``: when the last robot arrived, the largest ``time_to_goal_s``
  (:func:`mission_time`) of the robots that never fail; ``None`` if one never did.
* ``workspace_exits``: number of recorded states at which some footprint crosses a wall.
* ``timed_out``: the run ended before its duration without having arrived, which only
  its wall-clock limit does (``formula run --max-wall-time``); the metrics are then those
  of the recorded steps.
* ``success``: no collision (``team_collisions``), no workspace exit by a robot under
  control (where the workspace has walls), and every team arrived within the run:
  each robot outside a formation reached its goal, and each formation had one recorded
  state at which its leader and all its followers had arrived at once. A robot that fails
  during the run (``faults.failures``) is left out of that condition (it still counts in
  collisions and clearances); the followers of a failed robot have arrived at their
  relayed nominal positions (:func:`formula_mpc.faults.nominal_states_with_failures`),
  and the formation errors are those of the robots that never fail.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from formula_mpc.clearance import (
    collision_count,
    min_clearance,
    robot_clearances,
    swept_min_clearance,
)
from formula_mpc.config import DeadlockConfig, config_from_dict
from formula_mpc.controllers.base import FilterStatus
from formula_mpc.deadlock import activations, filter_change, replay
from formula_mpc.dynamics import Unicycle
from formula_mpc.formation import Formation, formation_error

if TYPE_CHECKING:
    from formula_mpc.scenarios import Scenario
    from formula_mpc.simulate import Trajectory

Array = NDArray[np.float64]

SAFETY_TOLERANCE = 1e-9
"""Float round-off allowed when comparing a clearance with s [m]."""


def run_obstacles(trajectory: Trajectory, scenario: Scenario) -> Array:
    """The obstacles a run's clearances are measured against: the recorded ones
    ``(T + 1, M, 3)`` of a run with moving obstacles, else the scenario's ``(M, 3)`` [m]."""
    if trajectory.obstacles is not None:
        return trajectory.obstacles
    return scenario.obstacle_array()


def mission_time(time_to_goal: Any) -> float | None:
    """When the last robot arrived, from a run's ``time_to_goal_s`` [s].

    Args:
        time_to_goal: The per-robot arrival times (``None`` for a robot that never
            arrived), or one number.

    Returns:
        The largest arrival time; ``None`` if a robot never arrived or there is none.
    """
    if isinstance(time_to_goal, int | float) and not isinstance(time_to_goal, bool):
        return float(time_to_goal)
    if not isinstance(time_to_goal, list | tuple) or not time_to_goal:
        return None
    if any(t is None for t in time_to_goal):
        return None
    return float(max(time_to_goal))


def failed_from(scenario: Scenario) -> NDArray[np.int64] | None:
    """Per robot, the step it fails at (:func:`formula_mpc.faults.failure_steps`), or
    ``None`` for a run without failures."""
    if scenario.faults is None or not scenario.faults.failures:
        return None
    from formula_mpc.faults import failure_steps

    return failure_steps(scenario.faults, scenario.names(), scenario.sim_config().dt)


def _nominal_states(states: Array, scenario: Scenario, formation: Formation) -> Array:
    """Followers' nominal states; with failures, failed sources relayed and failed
    robots' rows NaN (:func:`formula_mpc.faults.nominal_states_with_failures`)."""
    failed = failed_from(scenario)
    if failed is None:
        return formation.nominal_states(states)
    from formula_mpc.faults import nominal_states_with_failures

    return nominal_states_with_failures(formation, states, failed)


def formation_errors(
    states: Array, formation: Formation | None, scenario: Scenario | None = None
) -> Array:
    """Formation error of every follower at every state, shape ``(T + 1, F, 4)``; with a
    ``scenario`` that has failures, over the followers that never fail, each against its
    relayed nominal state."""
    if formation is None or not formation.followers:
        return np.zeros((len(states), 0, 4))
    followers = list(formation.followers)
    if scenario is None or failed_from(scenario) is None:
        nominal = formation.nominal_states(states)
    else:
        nominal = _nominal_states(states, scenario, formation)
        followers = [i for i in followers if i not in _ever_failed(scenario)]
    return formation_error(states[:, followers], nominal[:, followers])


def adrift(scenario: Scenario, n_states: int) -> NDArray[np.bool_] | None:
    """Which robots have failed by each recorded state, shape ``(T + 1, N)``: robot ``j``
    from the step after the one it fails at (its motion from there on is the failure's);
    ``None`` for a run without failures."""
    failed = failed_from(scenario)
    if failed is None:
        return None
    return np.arange(n_states)[:, None] > failed[None, :]


def _ever_failed(scenario: Scenario) -> set[int]:
    failed = failed_from(scenario)
    return set() if failed is None else {int(i) for i in np.flatnonzero(failed < 2**62)}


def target_distances(states: Array, scenario: Scenario) -> Array:
    """Distance of every robot to its target at every state, shape ``(T + 1, N)`` [m].

    The target of a robot with a goal (a leader) is its goal; a follower's is its nominal
    position ``p_hat`` (paper eq. (Eq.nominalstate), the unperturbed slot).
    """
    states = np.asarray(states, dtype=float)
    out = np.zeros(states.shape[:2])
    for i, goal in enumerate(scenario.goals()):
        if goal is not None:
            out[:, i] = np.linalg.norm(states[:, i, :2] - goal, axis=-1)
    formation = scenario.formation()
    if formation is not None and formation.followers:
        followers = list(formation.followers)
        nominal = _nominal_states(states, scenario, formation)
        out[:, followers] = np.linalg.norm(
            states[:, followers, :2] - nominal[:, followers, :2], axis=-1
        )
    return out


def arrived(states: Array, scenario: Scenario) -> NDArray[np.bool_]:
    """Whether each robot has arrived at each state, shape ``(T + 1, N)``.

    A robot with a goal has arrived within ``goal_tolerance`` of it; a follower when it is
    within ``goal_tolerance`` of its nominal position while its leader has arrived.
    """
    tolerance = scenario.sim_config().goal_tolerance
    near = target_distances(states, scenario) <= tolerance
    formation = scenario.formation()
    if formation is not None:
        followers = list(formation.followers)
        near[:, followers] &= near[:, [formation.leader]]
    return near


def timed_out(trajectory: Trajectory, scenario: Scenario) -> bool:
    """Whether the run stopped before its duration without every robot having arrived.

    A run ends early on its own only once everything has arrived (``simulate``'s
    ``stop_when_settled``; a robot that fails is not waited for); any other early end is
    its wall-clock limit.
    """
    sim = scenario.sim_config()
    planned = round(sim.duration / sim.dt)  # simulate's step count
    if trajectory.n_steps >= planned:
        return False
    done = arrived(trajectory.states, scenario)[-1]  # whole run: failures count from step 0
    done[sorted(_ever_failed(scenario))] = True
    return not bool(done.all())


def deadlock_flags(
    trajectory: Trajectory, scenario: Scenario, cfg: DeadlockConfig | None = None
) -> NDArray[np.bool_]:
    """The deadlock detector replayed on a recorded run, shape ``(T, N)``.

    Uses only ``trajectory.csv`` data: the speed and target distance at the start of each
    step and the filter's change of the nominal input (against the input box at that
    state). ``flags[k, i]`` is the detector's flag in force during step ``k``, exactly what
    a controller with the same configuration applies (:func:`formula_mpc.deadlock.replay`),
    except in a run with failures once an escape has run
    (:func:`formula_mpc.controllers.base.escape_step` releases by its own rules, which
    need what the robot perceived, not in the record).

    Args:
        trajectory: The recorded run.
        scenario: Its scenario (robot limits, goals, formation).
        cfg: Detector thresholds; default :class:`DeadlockConfig`, the same ruler for every
            method.
    """
    cfg = DeadlockConfig() if cfg is None else cfg
    dt = scenario.sim_config().dt
    before = trajectory.states[:-1]
    lower, upper = Unicycle(scenario.robot_params()).input_bounds(before, dt)
    change = filter_change(trajectory.nominal_inputs, trajectory.inputs, lower, upper)
    distance = target_distances(before, scenario)
    return replay(cfg, before[..., 3], change, distance, dt)


def recorded_deadlock_flags(trajectory: Trajectory, scenario: Scenario) -> NDArray[np.bool_] | None:
    """The deadlock flags the run's own method applied, shape ``(T, N)``.

    :func:`deadlock_flags` with the ``deadlock`` settings recorded in the scenario's
    ``controller.params`` (a run's ``scenario.yaml``); ``None`` for a method without a
    resolver (no ``deadlock`` group) or a scenario without a recorded method.
    """
    recorded = scenario.controller
    if recorded is None or not isinstance(recorded.params.get("deadlock"), dict):
        return None
    return deadlock_flags(
        trajectory, scenario, config_from_dict(DeadlockConfig, recorded.params["deadlock"])
    )


def workspace_exits(
    states: Array, scenario: Scenario, adrift: NDArray[np.bool_] | None = None
) -> int:
    """Number of states at which some robot's footprint crosses a workspace wall; with
    ``adrift`` (shape ``(T + 1, N)``, :func:`adrift`), some robot under control."""
    ws = scenario.workspace
    r = scenario.robot_params().radius
    p = np.asarray(states, dtype=float)[..., :2]
    outside = (
        (p[..., 0] < ws.x_min + r)
        | (p[..., 0] > ws.x_max - r)
        | (p[..., 1] < ws.y_min + r)
        | (p[..., 1] > ws.y_max - r)
    )
    if adrift is not None:
        outside &= ~adrift
    return int(outside.any(axis=1).sum())


def mission_metrics(trajectory: Trajectory, scenario: Scenario) -> dict[str, Any]:
    """``deadlock_events``, ``time_in_deadlock_s``, ``time_to_goal_s``, ``workspace_exits``,
    ``team_collisions`` and ``success`` (module docstring; docs/deadlock.md)."""
    dt = scenario.sim_config().dt
    flags = deadlock_flags(trajectory, scenario)
    arrival = arrived(trajectory.states, scenario)
    time_to_goal: list[float | None] = [
        round(float(trajectory.times[np.argmax(column)]), 9) if column.any() else None
        for column in arrival.T
    ]
    formation = scenario.formation()
    members = set() if formation is None else {formation.leader, *formation.followers}
    failed = _ever_failed(scenario)
    teams_arrived = all(
        time_to_goal[i] is not None
        for i in range(scenario.n_robots)
        if i not in members and i not in failed
    )
    members -= failed
    if members:
        teams_arrived &= bool(arrival[:, sorted(members)].all(axis=1).any())
    out_of_control = adrift(scenario, len(trajectory.states))
    collisions, _ = collision_count(
        trajectory.states,
        scenario.robot_params().radius,
        run_obstacles(trajectory, scenario),
        out_of_control,
    )
    exits_all = workspace_exits(trajectory.states, scenario)
    exits = (
        exits_all
        if out_of_control is None
        else workspace_exits(trajectory.states, scenario, out_of_control)
    )
    return {
        "deadlock_events": int(activations(flags).sum()),
        "time_in_deadlock_s": round(float(flags.sum() * dt), 9),
        "time_to_goal_s": time_to_goal,
        "workspace_exits": exits_all,
        "team_collisions": collisions,
        "success": bool(
            teams_arrived and (exits == 0 or not scenario.workspace.walls) and collisions == 0
        ),
    }


def _finite_or_none(value: float) -> float | None:
    return float(value) if np.isfinite(value) else None


def compute_metrics(
    trajectory: Trajectory, scenario: Scenario, params: dict[str, Any] | None = None
) -> dict[str, Any]:
    """Every metric of ``metrics.json`` from a trajectory and its scenario.

    Only quantities stored in ``trajectory.csv`` and ``scenario.yaml`` are used, so the
    metrics of a run can be recomputed from its files.

    Args:
        trajectory: The recorded run.
        scenario: Its scenario.
        params: The method's parameters as ``scenario.yaml`` records them
            (``controller.params``); their ``barrier`` group names the barrier that ran.
    """
    sim = scenario.sim_config()
    radius = scenario.robot_params().radius
    s = sim.safety_distance
    obstacles = run_obstacles(trajectory, scenario)
    d_min = min_clearance(trajectory.states, radius, obstacles)
    d_robot = robot_clearances(trajectory.states, radius, obstacles)
    d_swept = np.concatenate([d_min, swept_min_clearance(trajectory.states, radius, obstacles)])
    collisions, between = collision_count(trajectory.states, radius, obstacles)
    safe = d_min >= s - SAFETY_TOLERANCE

    infeasible = trajectory.filter_status == int(FilterStatus.INFEASIBLE)
    feasible_state = np.ones(len(d_min), dtype=bool)
    feasible_state[1:] = ~infeasible.any(axis=1)

    errors = formation_errors(trajectory.states, scenario.formation(), scenario)
    position_error = np.linalg.norm(errors[..., :2], axis=-1)
    state_error = np.linalg.norm(errors, axis=-1)

    goals = scenario.goals()
    final = trajectory.states[-1]
    goal_reached = all(
        g is None or float(np.linalg.norm(final[i, :2] - g)) <= sim.goal_tolerance
        for i, g in enumerate(goals)
    )
    control_ms = trajectory.control_time.ravel() * 1e3
    mission = mission_metrics(trajectory, scenario)
    failed = _ever_failed(scenario)
    return {
        "safety_rate": float(safe.mean()),
        "safety_rate_feasible": float(safe[feasible_state].mean()),
        "unsafe_feasible_steps": int((~safe & feasible_state).sum()),
        "avg_formation_error": float(position_error.mean()) if position_error.size else None,
        "avg_formation_error_state": float(state_error.mean()) if state_error.size else None,
        "max_formation_error": float(position_error.max()) if position_error.size else None,
        "avg_min_distance": _finite_or_none(float(d_min.mean())),
        "min_distance": _finite_or_none(float(d_min.min())),
        "collisions": collisions,
        "goal_reached": bool(goal_reached),
        "steps": int(trajectory.n_steps),
        "duration_s": float(trajectory.n_steps * sim.dt),
        "filter_infeasible": int(infeasible.sum()),
        "filter_active_fraction": float(
            (trajectory.filter_status == int(FilterStatus.ACTIVE)).mean()
        )
        if trajectory.filter_status.size
        else 0.0,
        "infeasible_start": infeasible[0].nonzero()[0].tolist() if len(infeasible) else [],
        "barrier_fallbacks": int(trajectory.fallbacks().sum()),
        **barrier_record(params),
        "control_time_ms_median": float(np.median(control_ms)) if control_ms.size else 0.0,
        "control_time_ms_p95": float(np.percentile(control_ms, 95)) if control_ms.size else 0.0,
        **mission,
        "min_distance_swept": _finite_or_none(float(d_swept.min())),
        "collisions_between_states": between,
        "timed_out": timed_out(trajectory, scenario),
        "avg_min_distance_robot": _finite_or_none(float(d_robot.mean())) if d_robot.size else None,
        "filter_infeasible_fraction": float(infeasible.mean()) if infeasible.size else 0.0,
        "mission_time_s": mission_time(
            [t for i, t in enumerate(mission["time_to_goal_s"]) if i not in failed]
        ),
    }


def barrier_record(params: dict[str, Any] | None) -> dict[str, Any]:
    """``barrier_kind``, ``barrier_sha256`` and ``barrier_uncertified`` from a method's
    recorded ``barrier`` parameter group (all ``None`` for a method without a barrier)."""
    group = (params or {}).get("barrier")
    if not isinstance(group, dict):
        return {"barrier_kind": None, "barrier_sha256": None, "barrier_uncertified": None}
    return {
        "barrier_kind": group.get("kind"),
        "barrier_sha256": group.get("sha256"),
        "barrier_uncertified": bool(group.get("allow_uncertified", False)),
    }
