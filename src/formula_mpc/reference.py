"""The leader's reference: its straight path from start to goal (paper IV-A).

The leader's nominal state is the point of its path nearest to it, with the path's
heading and a cruise speed that ramps down to zero at the goal. Followers take their
nominal states from the formation (``formation.nominal_state``); the leader takes it from
here, so every method treats leaders and followers alike.

The MPC's horizon reference (:func:`leader_reference_trajectory`) adds a goal capture
(``LeaderConfig.goal_capture``): inside ``slow_radius`` of the goal, a leader off its
path's line heads for the goal (:func:`capture_heading`). A unicycle cannot slide
sideways, so with the path's heading a leader pushed a little off its path near the goal
(by a resolved deadlock, say) would park beside it: turning alone raises the CLF ``V``
and the MPC-CLF asks ``V`` to fall at every step. The CLF+CBF-QP baseline needs no
capture (its desired velocity already points at the goal: ``ClfConfig.position_gain``).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from formula_mpc.config import LeaderConfig
from formula_mpc.dynamics import wrap_angle

Array = NDArray[np.float64]


def _path(start: Array, goal: Array) -> tuple[Array, Array, float]:
    start = np.asarray(start, dtype=float)[:2]
    goal = np.asarray(goal, dtype=float)[:2]
    length = float(np.linalg.norm(goal - start))
    direction = (goal - start) / length if length > 0 else np.array([1.0, 0.0])
    return start, direction, length


def reference_speed(arc: Array | float, length: float, cfg: LeaderConfig) -> Array:
    """Reference speed at arc length ``arc`` along a path of ``length`` [m/s]."""
    remaining = np.clip(length - np.asarray(arc, dtype=float), 0.0, None)
    return cfg.cruise_speed * np.clip(remaining / cfg.slow_radius, 0.0, 1.0)


def leader_nominal(position: Array, start: Array, goal: Array, cfg: LeaderConfig) -> Array:
    """Leader's nominal state ``[px, py, theta, v]`` for its current position.

    Args:
        position: Leader position, shape ``(2,)`` (extra trailing entries are ignored) [m].
        start: Path start, shape ``(2,)`` [m].
        goal: Path end, shape ``(2,)`` [m].
        cfg: Cruise speed and slow-down radius.

    Returns:
        Nominal state, shape ``(4,)``.
    """
    origin, direction, length = _path(start, goal)
    arc = float(np.clip((np.asarray(position, dtype=float)[:2] - origin) @ direction, 0, length))
    point = origin + arc * direction
    heading = float(np.arctan2(direction[1], direction[0]))
    return np.array([point[0], point[1], heading, float(reference_speed(arc, length, cfg))])


def leader_reference_trajectory(
    position: Array, start: Array, goal: Array, cfg: LeaderConfig, dt: float, steps: int
) -> Array:
    """Nominal states over a horizon: the reference point advanced at its own speed.

    Args:
        position: Leader position now, shape ``(2,)`` [m].
        start: Path start, shape ``(2,)`` [m].
        goal: Path end, shape ``(2,)`` [m].
        cfg: Cruise speed and slow-down radius.
        dt: Step of the horizon [s].
        steps: Number of steps ``H``.

    Returns:
        Nominal states at ``t, t + dt, ..., t + H dt``, shape ``(H + 1, 4)``.
    """
    origin, direction, length = _path(start, goal)
    arc = float(np.clip((np.asarray(position, dtype=float)[:2] - origin) @ direction, 0, length))
    out = np.empty((steps + 1, 4))
    if math.isfinite(arc) and cfg.slow_radius > 0:
        # reference_speed in Python floats: the same arithmetic, without arrays per step.
        cruise, slow = cfg.cruise_speed, cfg.slow_radius
        arcs, speeds = [arc], []
        for _ in range(steps + 1):
            speeds.append(cruise * min(max(max(length - arc, 0.0) / slow, 0.0), 1.0))
            arc = min(length, arc + dt * speeds[-1])
            arcs.append(arc)
        arcs.pop()
        out[:, 3] = speeds
        out[:, :2] = origin + np.array(arcs)[:, None] * direction
    else:
        path = np.empty(steps + 1)
        path[0] = arc
        for k in range(steps):
            path[k + 1] = min(length, path[k] + dt * float(reference_speed(path[k], length, cfg)))
        out[:, 3] = reference_speed(path, length, cfg)
        out[:, :2] = origin + path[:, None] * direction
    out[:, 2] = capture_heading(position, goal, direction, cfg)
    return out


def capture_heading(position: Array, goal: Array, direction: Array, cfg: LeaderConfig) -> float:
    """Reference heading of the horizon: the path's, or turned towards a near goal [rad].

    Farther than ``slow_radius`` from the goal, or with ``goal_capture`` off, it is the
    path's heading. Nearer, it turns from the path's heading towards the bearing from
    ``position`` to ``goal``, by at most 90 degrees (a leader past its goal is sent back
    towards the path's line, never into a U-turn), and by a weight that grows with the
    leader's distance from the path's line: zero within ``heading_hold_radius``, one
    beyond twice that. A leader on its path thus keeps the path's heading, and the
    bearing, undefined at the goal and flipping sides just past it, never matters there.

    Args:
        position: Leader position, shape ``(2,)`` [m].
        goal: Its goal, shape ``(2,)`` [m].
        direction: Unit direction of its path, shape ``(2,)``.
        cfg: ``goal_capture``, ``slow_radius`` and ``heading_hold_radius``.
    """
    path_heading = float(np.arctan2(direction[1], direction[0]))
    to_goal = np.asarray(goal, dtype=float)[:2] - np.asarray(position, dtype=float)[:2]
    if not cfg.goal_capture or not math.hypot(to_goal[0], to_goal[1]) < cfg.slow_radius:
        return path_heading
    aside = abs(direction[0] * to_goal[1] - direction[1] * to_goal[0])  # off the line [m]
    hold = cfg.heading_hold_radius
    weight = min(max((aside - hold) / hold, 0.0), 1.0)
    if weight == 0.0:
        return path_heading
    bearing = math.atan2(to_goal[1], to_goal[0])
    turn = min(max(math.remainder(bearing - path_heading, math.tau), -math.pi / 2), math.pi / 2)
    return float(wrap_angle(path_heading + weight * turn))
