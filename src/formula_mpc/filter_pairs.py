"""Every (robot, circle or wall) pair a team's safety filter certifies against, with its
barrier values (:class:`formula_mpc.safety_filter.SafetyFilter`).

:func:`team_pairs` evaluates the barrier once for every pair of a batch of robots (each
robot's obstacles, then the robots it perceives, then its walls); :func:`inflated` grows
moving obstacles by the look-ahead reserve and :func:`with_obstacle_velocities` puts their
velocities (and the acceleration margin) into the pairs (module docstring of
:mod:`formula_mpc.barrier_rows`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray

from formula_mpc.barriers.base import Barrier

Array = NDArray[np.float64]

NEIGHBOUR_SHARE = 0.5
"""Fraction of a robot-robot barrier condition each robot of the pair enforces."""

SAFETY_TOL = 1e-9
"""Round-off allowed against the safety distance, as in the metrics [m]."""


def per_robot(values: Array | float | None, count: int, default: float, width: int = 0) -> Array:
    """``values`` for ``count`` robots (``count`` of them in any shape, or one for all, or
    ``None`` for ``default``), shape ``(count,)`` or ``(count, width)``."""
    shape = (count, width) if width else (count,)
    if values is None:
        return np.full(shape, default)
    values = np.asarray(values, dtype=float)
    if values.size == math.prod(shape):
        return values.reshape(shape)
    return np.broadcast_to(values, shape)


@dataclass(frozen=True)
class Pairs:
    """Every (robot, circle or wall) pair of a team, robot by robot (each robot's
    obstacles, then the robots it perceives, then its walls).

    Attributes:
        owner: The robot of each pair, shape ``(P,)``.
        h, grad, hess: Barrier values and derivatives, ``(P,)``, ``(P, 2)``, ``(P, 2, 2)``.
        velocity: Velocity of the circle, ``(P, 2)`` [m/s] (zero for obstacles and walls).
        acceleration: Its known acceleration, ``(P, 2)`` [m/s^2], or ``None`` (all zero).
        share: Fraction of the condition the robot enforces, ``(P,)``.
        fallback: Pairs on the analytic fallback of a learned barrier, ``(P,)``.
        unsafe: Pairs already closer than the safety distance (a wall: crossed), ``(P,)``.
        sizes: Pairs per robot, ``(B,)``.
        kind: Each pair's kind: 0 obstacle, 1 robot, 2 wall, ``(P,)``.
    """

    owner: NDArray[np.intp]
    h: Array
    grad: Array
    hess: Array
    velocity: Array
    acceleration: Array | None
    share: Array
    fallback: NDArray[np.bool_]
    unsafe: NDArray[np.bool_]
    sizes: NDArray[np.intp]
    kind: NDArray[np.intp]


def team_pairs(
    barrier: Barrier,
    radius: float,
    margin: float,
    safety_distance: float | None,
    states: Array,
    obstacles: Sequence[Array],
    others: Sequence[Array],
    others_radius: Sequence[Array | float],
    walls: Sequence[Array | None] | None,
    others_share: Sequence[Array | None] | None,
    others_acceleration: Sequence[Array | None] | None,
    reserve: Sequence[Array] | None = None,
) -> Pairs:
    """Every pair of the team with its barrier values, robot by robot (``reserve``:
    per robot, the radius each obstacle was inflated by, left out of the unsafe-start
    check)."""
    count = len(states)
    seen = [np.asarray(o, dtype=float).reshape(-1, 3) for o in obstacles]
    heard = [np.asarray(o, dtype=float).reshape(-1, 4) for o in others]
    fences = [
        np.zeros((0, 3)) if walls is None or w is None else np.asarray(w, float).reshape(-1, 3)
        for w in (walls if walls is not None else [None] * count)
    ]
    n_seen = np.array([len(o) for o in seen], dtype=np.intp).reshape(-1)
    n_heard = np.array([len(q) for q in heard], dtype=np.intp).reshape(-1)
    n_walls = np.array([len(w) for w in fences], dtype=np.intp).reshape(-1)
    # Kinds per robot in order: obstacles (0), robots (1), walls (2).
    kinds = np.tile(np.arange(3), count)
    owner = np.repeat(
        np.repeat(np.arange(count), 3), np.column_stack([n_seen, n_heard, n_walls]).ravel()
    )
    kind = np.repeat(kinds, np.column_stack([n_seen, n_heard, n_walls]).ravel())
    total = len(owner)
    h, grad = np.zeros(total), np.zeros((total, 2))
    hess = np.zeros((total, 2, 2))
    velocity, share = np.zeros((total, 2)), np.ones(total)
    fallback = np.zeros(total, dtype=bool)
    unsafe = np.zeros(total, dtype=bool)
    acceleration = None
    circle = kind < 2
    if circle.any():
        circles = np.empty((int(circle.sum()), 3))
        robot_rows = kind[circle] == 1
        circles[~robot_rows] = np.concatenate(seen)
        if robot_rows.any():
            moving = np.concatenate(heard)
            circles[robot_rows, :2] = moving[:, :2]
            circles[robot_rows, 2] = np.concatenate(
                [per_robot(r, len(q), 0.0) for r, q in zip(others_radius, heard, strict=True)]
            )
            speed = np.empty((len(moving), 2))
            np.cos(moving[:, 2], out=speed[:, 0])
            np.sin(moving[:, 2], out=speed[:, 1])
            speed *= moving[:, 3:4]
            at = np.flatnonzero(circle)[robot_rows]
            velocity[at] = speed
            shares = others_share if others_share is not None else [None] * count
            share[at] = np.concatenate(
                [per_robot(x, len(q), NEIGHBOUR_SHARE) for x, q in zip(shares, heard, strict=True)]
            )
            if others_acceleration is not None:
                acceleration = np.zeros((total, 2))
                acceleration[at] = np.concatenate(
                    [
                        per_robot(x, len(q), 0.0, width=2)
                        for x, q in zip(others_acceleration, heard, strict=True)
                    ]
                )
        at_robot = states[owner[circle], :2]
        values = barrier.evaluate(at_robot, circles)
        h[circle], grad[circle], hess[circle] = values.h, values.grad, values.hess
        if safety_distance is not None:
            centre = np.hypot(at_robot[:, 0] - circles[:, 0], at_robot[:, 1] - circles[:, 1])
            surface = centre - radius - circles[:, 2]
            if reserve is not None:
                surface[~robot_rows] += np.concatenate(reserve)
            unsafe[circle] = surface < safety_distance - SAFETY_TOL
        if values.fallback is not None:
            fallback[circle] = values.fallback
    wall = kind == 2
    if wall.any():
        planes = np.concatenate(fences)
        gaps = planes[:, 2] - np.einsum("ij,ij->i", planes[:, :2], states[owner[wall], :2])
        h[wall] = gaps - (radius + margin)
        grad[wall] = -planes[:, :2]
        if safety_distance is not None:
            unsafe[wall] = gaps - radius < -SAFETY_TOL
    return Pairs(
        owner,
        h,
        grad,
        hess,
        velocity,
        acceleration,
        share,
        fallback,
        unsafe,
        n_seen + n_heard + n_walls,
        kind,
    )


def inflated(
    obstacles: Sequence[Array], velocities: Sequence[Array | None], lookahead: float
) -> tuple[list[Array], list[Array]]:
    """Each moving obstacle's circle grown by ``obstacle_lookahead`` times its speed
    (module docstring), and the growth per obstacle, per robot."""
    grown, reserve = [], []
    for circles, velocity in zip(obstacles, velocities, strict=True):
        circles = np.asarray(circles, dtype=float).reshape(-1, 3)
        extra = np.zeros(len(circles))
        if velocity is not None and len(circles):
            v = np.asarray(velocity, dtype=float).reshape(-1, 2)
            if len(v) == len(circles):
                extra = lookahead * np.hypot(v[:, 0], v[:, 1])
                circles = circles.copy()
                circles[:, 2] += extra
        grown.append(circles)
        reserve.append(extra)
    return grown, reserve


def with_obstacle_velocities(
    pairs: Pairs, velocities: Sequence[Array | None], acceleration_bound: float
) -> Pairs:
    """``pairs`` with each obstacle row's velocity, and the acceleration margin
    ``|grad h| a_o`` of a moving one as its worst-case acceleration, along ``grad h``
    (towards the robot; module docstring: ``b += grad h . a`` with ``a = a_o grad h /
    |grad h|``)."""
    n_seen = [len(np.reshape(v, (-1, 2))) if v is not None else None for v in velocities]
    rows = np.flatnonzero(pairs.kind == 0)
    if len(rows) == 0:
        return pairs
    counts = np.bincount(pairs.owner[rows], minlength=len(velocities))
    blocks = []
    for i, v in enumerate(velocities):
        if v is None:
            blocks.append(np.zeros((int(counts[i]), 2)))
            continue
        if n_seen[i] != counts[i]:
            raise ValueError(
                f"certify: robot {i} has {counts[i]} obstacles and {n_seen[i]} obstacle velocities"
            )
        blocks.append(np.asarray(v, dtype=float).reshape(-1, 2))
    speeds = np.concatenate(blocks)
    velocity = pairs.velocity.copy()
    velocity[rows] = speeds
    acceleration = pairs.acceleration
    bound = acceleration_bound
    moving = np.any(speeds != 0.0, axis=1)
    if bound > 0.0 and moving.any():
        acceleration = np.zeros_like(velocity) if acceleration is None else acceleration.copy()
        at = rows[moving]
        grad = pairs.grad[at]
        norm = np.hypot(grad[:, 0], grad[:, 1])
        with np.errstate(invalid="ignore", divide="ignore"):
            acceleration[at] = np.where(norm[:, None] > 0, bound * grad / norm[:, None], 0.0)
    return replace(pairs, velocity=velocity, acceleration=acceleration)


__all__ = [
    "NEIGHBOUR_SHARE",
    "SAFETY_TOL",
    "Pairs",
    "inflated",
    "per_robot",
    "team_pairs",
    "with_obstacle_velocities",
]
