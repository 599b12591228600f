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
* ``avg_min_distance`` / ``min_distance``: mean / minimum of ``d_min`` [m].
* ``collisions``: number of states with ``d_min < 0`` (overlapping footprints).
* ``goal_reached``: every robot with a goal ends within the goal tolerance of it.
* ``filter_infeasible``: number of (step, robot) pairs whose filter was infeasible.
* ``control_time_ms_median`` / ``_p95``: per robot and step, the time of one ``act`` call.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from formula_mpc.controllers.base import FilterStatus
from formula_mpc.formation import Formation, formation_error

if TYPE_CHECKING:
    from formula_mpc.scenarios import Scenario
    from formula_mpc.simulate import Trajectory

Array = NDArray[np.float64]

SAFETY_TOLERANCE = 1e-9
"""Float round-off allowed when comparing a clearance with s [m]."""


def clearances(states: Array, radius: float, obstacles: Array) -> tuple[Array, Array]:
    """Surface-to-surface distances at every recorded state.

    Args:
        states: Shape ``(T + 1, N, 4)``.
        radius: Robot radius [m].
        obstacles: ``[x, y, r]``, shape ``(M, 3)`` [m].

    Returns:
        ``(robot_robot, robot_obstacle)`` of shapes ``(T + 1, P)`` for the ``P`` unordered
        robot pairs and ``(T + 1, N, M)`` [m].
    """
    p = states[..., :2]
    rows, cols = np.triu_indices(states.shape[1], k=1)
    robot_robot = np.linalg.norm(p[:, rows] - p[:, cols], axis=-1) - 2.0 * radius
    obstacles = np.asarray(obstacles, dtype=float).reshape(-1, 3)
    centre = np.linalg.norm(p[:, :, None, :] - obstacles[None, None, :, :2], axis=-1)
    robot_obstacle = centre - radius - obstacles[:, 2]
    return robot_robot, robot_obstacle


def min_clearance(states: Array, radius: float, obstacles: Array) -> Array:
    """``d_min(k)``, shape ``(T + 1,)``; ``+inf`` where nothing can be hit [m]."""
    robot_robot, robot_obstacle = clearances(states, radius, obstacles)
    flat = np.concatenate(
        [robot_robot.reshape(len(states), -1), robot_obstacle.reshape(len(states), -1)], axis=1
    )
    return flat.min(axis=1) if flat.shape[1] else np.full(len(states), np.inf)


def formation_errors(states: Array, formation: Formation | None) -> Array:
    """Formation error of every follower at every state, shape ``(T + 1, F, 4)``."""
    if formation is None or not formation.followers:
        return np.zeros((len(states), 0, 4))
    followers = list(formation.followers)
    nominal = formation.nominal_states(states)
    return formation_error(states[:, followers], nominal[:, followers])


def _finite_or_none(value: float) -> float | None:
    return float(value) if np.isfinite(value) else None


def compute_metrics(trajectory: Trajectory, scenario: Scenario) -> dict[str, Any]:
    """Every metric of ``metrics.json`` from a trajectory and its scenario.

    Only quantities stored in ``trajectory.csv`` and ``scenario.yaml`` are used, so the
    metrics of a run can be recomputed from its files.
    """
    sim = scenario.sim_config()
    radius = scenario.robot_params().radius
    s = sim.safety_distance
    d_min = min_clearance(trajectory.states, radius, scenario.obstacle_array())
    safe = d_min >= s - SAFETY_TOLERANCE

    infeasible = trajectory.filter_status == int(FilterStatus.INFEASIBLE)
    feasible_state = np.ones(len(d_min), dtype=bool)
    feasible_state[1:] = ~infeasible.any(axis=1)

    errors = formation_errors(trajectory.states, scenario.formation())
    position_error = np.linalg.norm(errors[..., :2], axis=-1)
    state_error = np.linalg.norm(errors, axis=-1)

    goals = scenario.goals()
    final = trajectory.states[-1]
    goal_reached = all(
        g is None or float(np.linalg.norm(final[i, :2] - g)) <= sim.goal_tolerance
        for i, g in enumerate(goals)
    )
    control_ms = trajectory.control_time.ravel() * 1e3
    return {
        "safety_rate": float(safe.mean()),
        "safety_rate_feasible": float(safe[feasible_state].mean()),
        "unsafe_feasible_steps": int((~safe & feasible_state).sum()),
        "avg_formation_error": float(position_error.mean()) if position_error.size else None,
        "avg_formation_error_state": float(state_error.mean()) if state_error.size else None,
        "max_formation_error": float(position_error.max()) if position_error.size else None,
        "avg_min_distance": _finite_or_none(float(d_min.mean())),
        "min_distance": _finite_or_none(float(d_min.min())),
        "collisions": int((d_min < 0.0).sum()),
        "goal_reached": bool(goal_reached),
        "steps": int(trajectory.n_steps),
        "duration_s": float(trajectory.n_steps * sim.dt),
        "filter_infeasible": int(infeasible.sum()),
        "filter_active_fraction": float(
            (trajectory.filter_status == int(FilterStatus.ACTIVE)).mean()
        )
        if trajectory.filter_status.size
        else 0.0,
        "control_time_ms_median": float(np.median(control_ms)) if control_ms.size else 0.0,
        "control_time_ms_p95": float(np.percentile(control_ms, 95)) if control_ms.size else 0.0,
    }
