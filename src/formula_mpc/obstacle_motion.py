"""Obstacle motion over a run: a pure function of the scenario and its seed (docs/faults.md).

:func:`obstacle_tracks` integrates every obstacle's motion
(:mod:`formula_mpc.scenarios.motion`) at the scenario's step ``dt``. Over each step an
obstacle moves in a straight line at a constant velocity (the chord of its path), so:

* the recorded positions ``p_k`` and the velocities ``v_k`` satisfy ``p_{k+1} = p_k + v_k dt``
  exactly, and the swept metrics (:mod:`formula_mpc.metrics`) are exact for the recorded
  motion;
* the safety filter's assumption, a constant obstacle velocity over the step, holds; the
  velocity changes only between steps (a wall bounce, a waypoint corner, a random-walk
  turn), by ``|v_{k+1} - v_k|``, an acceleration of ``|v_{k+1} - v_k| / dt`` on average.

Walls: a ``constant-velocity`` or ``random-walk`` obstacle whose circle would cross an edge
of the workspace during a step has that velocity component reversed before the step (an
elastic bounce at the edge; whether or not ``workspace.walls`` is on). A ``waypoints``
obstacle stays inside by construction (its points and start are inside a convex
workspace); without ``loop`` it stops at its last point.

Random walks draw from ``numpy.random.default_rng([seed, MOTION_STREAM, index])``: the run's
seed (``scenario.seed``, recorded in ``scenario.yaml``) and the obstacle's index, so a run
replays exactly and two obstacles never share draws.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from formula_mpc.scenarios.motion import ConstantVelocity, RandomWalk, Waypoints
from formula_mpc.scenarios.parts import Obstacle, Workspace
from formula_mpc.scenarios.schema import Scenario

Array = NDArray[np.float64]

MOTION_STREAM = 2
"""Second entry of a random walk's seed sequence (layouts use the seed alone, perturbations
stream 1), so a walk never shares random numbers with the layout or the perturbation."""


@dataclass(frozen=True)
class ObstacleTrack:
    """Every obstacle at every step of a run.

    Attributes:
        circles: ``[x, y, r]`` at ``t_k``, shape ``(T + 1, M, 3)`` [m].
        velocities: Velocity over ``[t_k, t_k + dt]``, shape ``(T + 1, M, 2)`` [m/s] (the
            last row: over the step after the run); zero for a static obstacle.
    """

    circles: Array
    velocities: Array

    def max_acceleration(self, dt: float) -> float:
        """Largest velocity change between two steps over ``dt`` [m/s^2] (0 for none)."""
        if len(self.velocities) < 2 or self.velocities.shape[1] == 0:
            return 0.0
        jumps = np.linalg.norm(np.diff(self.velocities, axis=0), axis=-1)
        return float(jumps.max() / dt)


def moving_mask(circles: Array | None, count: int = 0) -> NDArray[np.bool_]:
    """Which obstacles of a recorded track ever leave their start, shape ``(M,)``.

    Args:
        circles: ``[x, y, r]`` over a run, shape ``(T + 1, M, 3)`` [m]
            (``Trajectory.obstacles``); ``None``: a run without moving obstacles.
        count: ``M`` when ``circles`` is ``None``.
    """
    if circles is None:
        return np.zeros(count, dtype=bool)
    return np.any(circles[:, :, :2] != circles[:1, :, :2], axis=(0, 2))


def obstacle_tracks(scenario: Scenario, n_steps: int, seed: int | None = None) -> ObstacleTrack:
    """The obstacles of ``scenario`` over ``n_steps`` steps of ``scenario.dt`` (module
    docstring).

    Args:
        scenario: A resolved scenario.
        n_steps: Steps ``T``.
        seed: Random-walk seed; ``None``: ``scenario.seed`` (0 if unset).

    Returns:
        The track, static obstacles constant.
    """
    seed = (scenario.seed or 0) if seed is None else seed
    dt = scenario.dt
    obstacles = scenario.obstacle_array()
    m = len(obstacles)
    circles = np.broadcast_to(obstacles, (n_steps + 1, m, 3)).copy()
    velocities = np.zeros((n_steps + 1, m, 2))
    for j, obstacle in enumerate(scenario.obstacles):
        if obstacle.motion is None:
            continue
        positions, speeds = _one_track(obstacle, scenario.workspace, dt, n_steps, seed, j)
        circles[:, j, :2] = positions
        velocities[:, j] = speeds
    return ObstacleTrack(circles=circles, velocities=velocities)


def _one_track(
    obstacle: Obstacle, ws: Workspace, dt: float, n_steps: int, seed: int, index: int
) -> tuple[Array, Array]:
    """Positions ``(T + 1, 2)`` and velocities ``(T + 1, 2)`` of one moving obstacle."""
    motion = obstacle.motion
    start = np.array([obstacle.x, obstacle.y], dtype=float)
    if isinstance(motion, Waypoints):
        return _waypoint_track(start, motion, dt, n_steps)
    r = obstacle.r
    lower = np.array([ws.x_min + r, ws.y_min + r])
    upper = np.array([ws.x_max - r, ws.y_max - r])
    positions = np.empty((n_steps + 2, 2))
    velocities = np.empty((n_steps + 1, 2))
    positions[0] = start
    if isinstance(motion, ConstantVelocity):
        velocity = np.array(motion.velocity, dtype=float)
        for k in range(n_steps + 1):
            velocity = _bounce(positions[k], velocity, lower, upper, dt)
            velocities[k] = velocity
            positions[k + 1] = np.clip(positions[k] + velocity * dt, lower, upper)
        return positions[:-1], velocities
    assert isinstance(motion, RandomWalk)
    rng = np.random.default_rng([seed, MOTION_STREAM, index])
    heading = rng.uniform(-math.pi, math.pi) if motion.heading is None else motion.heading
    turns = rng.standard_normal(n_steps + 1) * (motion.turn_rate_std * math.sqrt(dt))
    for k in range(n_steps + 1):
        velocity = motion.speed * np.array([math.cos(heading), math.sin(heading)])
        bounced = _bounce(positions[k], velocity, lower, upper, dt)
        if not np.array_equal(bounced, velocity):
            heading = math.atan2(bounced[1], bounced[0])
        velocities[k] = bounced
        positions[k + 1] = np.clip(positions[k] + bounced * dt, lower, upper)
        heading += float(turns[k])
    return positions[:-1], velocities


def _bounce(position: Array, velocity: Array, lower: Array, upper: Array, dt: float) -> Array:
    """``velocity`` with each component reversed that would carry the centre past its
    bound during the step (an elastic bounce), shape ``(2,)``."""
    after = position + velocity * dt
    out = velocity.copy()
    out[(after > upper) & (velocity > 0)] *= -1.0
    out[(after < lower) & (velocity < 0)] *= -1.0
    return out


def _waypoint_track(
    start: Array, motion: Waypoints, dt: float, n_steps: int
) -> tuple[Array, Array]:
    """A polyline walked at ``motion.speed``; each step's velocity is its chord over ``dt``."""
    path = [start, *(np.array(p, dtype=float) for p in motion.points)]
    positions = np.empty((n_steps + 2, 2))
    positions[0] = start
    target, stopped = 1, False
    for k in range(n_steps + 1):
        position = positions[k].copy()
        budget = motion.speed * dt
        while budget > 0.0 and not stopped:
            leg = path[target] - position
            length = float(np.hypot(leg[0], leg[1]))
            if length > budget:
                position += leg * (budget / length)
                break
            position, budget = path[target].copy(), budget - length
            if target + 1 < len(path):
                target += 1
            elif motion.loop:
                target = 0
            else:
                stopped = True
            if length == 0.0 and budget == motion.speed * dt and target == 1:
                break  # a loop of coincident points: no progress is possible
        positions[k + 1] = position
    velocities = np.diff(positions, axis=0) / dt
    return positions[:-1], velocities


__all__ = ["MOTION_STREAM", "ObstacleTrack", "moving_mask", "obstacle_tracks"]
