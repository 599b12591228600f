"""What one robot perceives: the robots, obstacles and walls within its sensing radius.

Pure functions of the true states; distances are surface to surface [m]. The
:class:`~formula_mpc.world.World` builds every observation with them (sensing noise, where
a scenario declares it, is added afterwards by :mod:`formula_mpc.fault_injection`).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from formula_mpc.safety_filter import wall_gaps

Array = NDArray[np.float64]


def perceived_robots(
    index: int, states: Array, radius: float, sensing_radius: float
) -> NDArray[np.intp]:
    """Indices of the robots whose surface is within ``sensing_radius`` of robot ``index``."""
    p = states[index, :2]
    robot_gap = np.linalg.norm(states[:, :2] - p, axis=1) - 2.0 * radius
    seen = robot_gap <= sensing_radius
    seen[index] = False
    return np.flatnonzero(seen)


def perceived_obstacles(
    state: Array, obstacles: Array, radius: float, sensing_radius: float
) -> Array:
    """The obstacles ``[x, y, r]`` (shape ``(m, 3)``) within ``sensing_radius`` of a robot."""
    gap = np.linalg.norm(obstacles[:, :2] - state[:2], axis=1) - obstacles[:, 2] - radius
    return obstacles[gap <= sensing_radius]


def perceived_walls(state: Array, walls: Array, radius: float, sensing_radius: float) -> Array:
    """The walls ``[nx, ny, offset]`` (shape ``(w, 3)``) within ``sensing_radius`` of a robot."""
    return walls[wall_gaps(state, walls, radius) <= sensing_radius]


def perceive(
    index: int, states: Array, radius: float, obstacles: Array, sensing_radius: float
) -> tuple[Array, Array, Array]:
    """Obstacles and robots whose surface is within ``sensing_radius`` of robot ``index``.

    Args:
        index: The perceiving robot.
        states: All states, shape ``(N, 4)``.
        radius: Robot radius (the same for the whole team) [m].
        obstacles: All obstacles ``[x, y, r]``, shape ``(M, 3)`` [m].
        sensing_radius: Perception range, surface to surface [m].

    Returns:
        ``(obstacles (m, 3), other_states (q, 4), other_radii (q,))``.
    """
    seen = perceived_robots(index, states, radius, sensing_radius)
    nearby = perceived_obstacles(states[index], obstacles, radius, sensing_radius)
    return nearby, states[seen], np.full(len(seen), radius)
