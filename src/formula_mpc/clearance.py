"""Clearances between robots and obstacles over a recorded run, and the collisions they
count, as pure functions of state arrays (the geometry behind :mod:`formula_mpc.metrics`).

Distances are surface to surface: centre distance minus both radii. The swept variants
take each robot's motion from state ``k`` to ``k + 1`` as the straight segment between its
two recorded positions, travelled at constant speed (a moving obstacle too).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]


def obstacles_over_time(obstacles: Array, n_states: int) -> Array:
    """Obstacles ``[x, y, r]`` at every recorded state, shape ``(T + 1, M, 3)`` [m].

    Args:
        obstacles: Static obstacles, shape ``(M, 3)``, or obstacles at every state,
            shape ``(T + 1, M, 3)`` (a run with moving obstacles,
            :attr:`formula_mpc.world.Trajectory.obstacles`).
        n_states: ``T + 1``.

    Raises:
        ValueError: for obstacles at a number of states other than ``n_states``.
    """
    obstacles = np.asarray(obstacles, dtype=float)
    if obstacles.ndim == 3:
        if len(obstacles) != n_states:
            raise ValueError(
                f"obstacles: {len(obstacles)} recorded states for {n_states} robot states"
            )
        return obstacles
    obstacles = obstacles.reshape(-1, 3)
    return np.broadcast_to(obstacles[None], (n_states, *obstacles.shape))


def clearances(states: Array, radius: float, obstacles: Array) -> tuple[Array, Array]:
    """Surface-to-surface distances at every recorded state.

    Args:
        states: Shape ``(T + 1, N, 4)``.
        radius: Robot radius [m].
        obstacles: ``[x, y, r]``, shape ``(M, 3)``, or at every state ``(T + 1, M, 3)`` [m].

    Returns:
        ``(robot_robot, robot_obstacle)`` of shapes ``(T + 1, P)`` for the ``P`` unordered
        robot pairs and ``(T + 1, N, M)`` [m].
    """
    p = states[..., :2]
    rows, cols = np.triu_indices(states.shape[1], k=1)
    robot_robot = np.linalg.norm(p[:, rows] - p[:, cols], axis=-1) - 2.0 * radius
    circles = obstacles_over_time(obstacles, len(states))
    centre = np.linalg.norm(p[:, :, None, :] - circles[:, None, :, :2], axis=-1)
    robot_obstacle = centre - radius - circles[:, None, :, 2]
    return robot_robot, robot_obstacle


def closest_approach(start: Array, displacement: Array) -> Array:
    """Smallest norm of ``start + tau * displacement`` over ``tau`` in ``[0, 1]``.

    The closest approach to the origin of a point moving linearly from ``start`` to
    ``start + displacement``: ``tau* = clip(-start . displacement / |displacement|^2, 0, 1)``.

    Args:
        start: Relative positions at the start, shape ``(..., 2)`` [m].
        displacement: Their change over the step, shape ``(..., 2)`` [m].

    Returns:
        The minimum distances, shape ``(...)`` [m].
    """
    length2 = np.einsum("...i,...i->...", displacement, displacement)
    along = -np.einsum("...i,...i->...", start, displacement)
    tau = np.clip(np.divide(along, length2, out=np.zeros_like(along), where=length2 > 0), 0, 1)
    return np.linalg.norm(start + tau[..., None] * displacement, axis=-1)


def swept_clearances(states: Array, radius: float, obstacles: Array) -> tuple[Array, Array]:
    """Surface-to-surface distances minimised over each step's motion (module docstring).

    Between recorded states ``k`` and ``k + 1`` every robot moves along the segment between
    its two positions at constant speed; robot-robot distances are the closest approach of
    the pair's relative motion, robot-obstacle distances the closest approach of the robot
    to the circle's centre (moving linearly too, for a moving obstacle), both less the radii.

    Args:
        states: Shape ``(T + 1, N, 4)``.
        radius: Robot radius [m].
        obstacles: ``[x, y, r]``, shape ``(M, 3)``, or at every state ``(T + 1, M, 3)``
            (each moving linearly between two states, as the world moves it) [m].

    Returns:
        ``(robot_robot, robot_obstacle)`` of shapes ``(T, P)`` and ``(T, N, M)`` [m].
    """
    p = states[..., :2]
    rows, cols = np.triu_indices(states.shape[1], k=1)
    relative = p[:, rows] - p[:, cols]
    robot_robot = closest_approach(relative[:-1], np.diff(relative, axis=0)) - 2.0 * radius
    circles = obstacles_over_time(obstacles, len(states))
    start = p[:-1, :, None, :] - circles[:-1, None, :, :2]
    motion = np.diff(p, axis=0)[:, :, None, :] - np.diff(circles[:, None, :, :2], axis=0)
    robot_obstacle = closest_approach(start, motion) - radius - circles[:-1, None, :, 2]
    return robot_robot, robot_obstacle


def team_min(robot_robot: Array, robot_obstacle: Array) -> Array:
    """The smallest of each row's distances, ``+inf`` where there is none [m]."""
    n = len(robot_robot)
    width = int(np.prod(robot_robot.shape[1:])) + int(np.prod(robot_obstacle.shape[1:]))
    if n == 0 or width == 0:
        return np.full(n, np.inf)
    flat = np.concatenate([robot_robot.reshape(n, -1), robot_obstacle.reshape(n, -1)], axis=1)
    return flat.min(axis=1)


def swept_min_clearance(states: Array, radius: float, obstacles: Array) -> Array:
    """The team's clearance minimised over each step's motion, shape ``(T,)`` [m]."""
    return team_min(*swept_clearances(states, radius, obstacles))


def under_control(
    robot_robot: Array, robot_obstacle: Array, adrift: NDArray[np.bool_]
) -> tuple[Array, Array]:
    """Clearances (of :func:`clearances` or :func:`swept_clearances`) with the contacts
    nobody steers set to ``+inf``: those of an adrift robot with obstacles, and between two
    adrift robots (``team_collisions``).

    Args:
        robot_robot: Shape ``(K, P)`` for the ``P`` unordered robot pairs [m].
        robot_obstacle: Shape ``(K, N, M)`` [m].
        adrift: Which robots are out of control at each of the ``K`` states (or at the
            start of each of the ``K`` steps), shape ``(K, N)``.
    """
    rows, cols = np.triu_indices(adrift.shape[1], k=1)
    both = adrift[:, rows] & adrift[:, cols]
    return (
        np.where(both, np.inf, robot_robot),
        np.where(adrift[:, :, None], np.inf, robot_obstacle),
    )


def collision_count(
    states: Array, radius: float, obstacles: Array, adrift: NDArray[np.bool_] | None = None
) -> tuple[int, int]:
    """``(collisions, collisions_between_states)`` of :mod:`formula_mpc.metrics`.

    Args:
        states: Shape ``(T + 1, N, 4)``.
        radius: Robot radius [m].
        obstacles: ``[x, y, r]``, shape ``(M, 3)`` [m].
        adrift: Which robots are out of control at each state, shape ``(T + 1, N)``
            (:func:`formula_mpc.metrics.adrift`): their contacts with obstacles, and with
            each other, at those states and over the steps that start there are left out
            (``team_collisions``, :func:`under_control`). ``None``: every contact counts.

    Returns:
        The states with ``d_min < 0`` plus the steps that overlap something between two
        collision-free states, and the number of those steps.
    """
    at = clearances(states, radius, obstacles)
    swept_at = swept_clearances(states, radius, obstacles)
    if adrift is not None:
        at, swept_at = under_control(*at, adrift), under_control(*swept_at, adrift[:-1])
    at_states = team_min(*at) < 0.0
    swept = team_min(*swept_at) < 0.0
    between = int((swept & ~at_states[:-1] & ~at_states[1:]).sum())
    return int(at_states.sum()) + between, between


def min_clearance(states: Array, radius: float, obstacles: Array) -> Array:
    """``d_min(k)``, shape ``(T + 1,)``; ``+inf`` where nothing can be hit [m]."""
    return team_min(*clearances(states, radius, obstacles))


def robot_clearances(states: Array, radius: float, obstacles: Array) -> Array:
    """Each robot's clearance to its nearest other robot or obstacle, ``d_i(k)``.

    Args:
        states: Shape ``(T + 1, N, 4)``.
        radius: Robot radius [m].
        obstacles: ``[x, y, r]``, shape ``(M, 3)`` [m].

    Returns:
        Shape ``(T + 1, N)``; ``+inf`` for a robot with nothing to hit [m].
    """
    robot_robot, robot_obstacle = clearances(states, radius, obstacles)
    n_states, n_robots = states.shape[:2]
    pairwise = np.full((n_states, n_robots, n_robots), np.inf)
    rows, cols = np.triu_indices(n_robots, k=1)
    pairwise[:, rows, cols] = robot_robot
    pairwise[:, cols, rows] = robot_robot
    nearest = pairwise.min(axis=2) if n_robots else np.zeros((n_states, 0))
    if robot_obstacle.shape[-1]:
        nearest = np.minimum(nearest, robot_obstacle.min(axis=2))
    return nearest


__all__ = [
    "clearances",
    "closest_approach",
    "collision_count",
    "min_clearance",
    "obstacles_over_time",
    "robot_clearances",
    "swept_clearances",
    "swept_min_clearance",
    "team_min",
    "under_control",
]
