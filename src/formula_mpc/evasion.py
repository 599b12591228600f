"""Evasive reference against moving obstacles: a short backup manoeuvre the filter certifies.

The filter's rows see only an input's instant effect. A unicycle at rest has no such effect
through its turn rate (``omega`` enters the rows with the factor ``v``), and it cannot back
off (``v_min = 0``): a robot that stands facing an obstacle that comes at it, waiting in
formation or yielding, finds every row-admissible input equally useless and is hit. The
nominal controllers do not help, because they ignore obstacles.

:func:`evasive_references` looks ahead instead. For every robot that perceives a moving
obstacle it predicts its motion under its nominal input held for ``evasion_horizon``
seconds, and every perceived circle moving at its current velocity (obstacles; robots at
``v c``). If the nominal motion keeps each moving obstacle's clearance
(:func:`required_clearance`), the nominal input stands. Otherwise it rolls out a fan of
simple manoeuvres (turn towards a heading at the full turn rate, then drive at full speed;
or brake where it stands), scores each by how far and how long it intrudes into the needed
clearance of every perceived circle and wall over the horizon, and hands the filter the
first input of the best one. The filter
then certifies that input like any other: the manoeuvre only chooses where to go, the rows
still decide what is safe.

Everything here is a function of what the robot perceives. The filter calls it only for
robots that perceive a moving obstacle (an obstacle with a velocity, or a failed robot
drifting on) and only with finite inputs;
``BarrierFilterConfig.evasion_horizon = 0`` turns it off, leaving the filter a pure
projection of the nominal input.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from formula_mpc.config import RobotParams

Array = NDArray[np.float64]

PREDICTION_STEP = 0.1
"""Time step of the manoeuvre roll-outs [s]."""
TURN_FIRST = math.pi / 3.0
"""A manoeuvre turns in place (brakes) while its heading error exceeds this [rad]."""


@dataclass(frozen=True)
class Surroundings:
    """What one robot perceives, as :meth:`formula_mpc.safety_filter.SafetyFilter.certify`
    receives it for that robot.

    Attributes:
        circles: Obstacles and robots as ``[x, y, r]``, shape ``(m, 3)`` [m].
        velocities: Their velocities, shape ``(m, 2)`` [m/s].
        moving: Which circles are moving obstacles (the ones that can trigger an
            evasion), shape ``(m,)``.
        walls: Walls ``[nx, ny, offset]`` (outward normal, ``n . p <= offset`` inside),
            shape ``(w, 3)``.
    """

    circles: Array
    velocities: Array
    moving: NDArray[np.bool_]
    walls: Array


def required_clearance(
    speed: Array, safety_distance: float, margin: float, lookahead: float
) -> Array:
    """Clearance an evasion keeps to each circle: ``s + margin + lookahead |v_o|`` [m],
    shape of ``speed`` (the reserve the filter grows a moving obstacle by; static circles
    get ``s + margin``)."""
    return safety_distance + margin + lookahead * np.asarray(speed, dtype=float)


def rollout(
    state: Array, headings: Array, brake: NDArray[np.bool_], params: RobotParams, steps: int
) -> Array:
    """Positions of the manoeuvres from ``state`` ``[px, py, theta, v]``, shape ``(K,
    steps + 1, 2)`` [m], one per target heading ``headings`` ``(K,)`` [rad].

    A manoeuvre turns towards its heading at the full turn rate and drives at full
    acceleration to ``v_max`` once within :data:`TURN_FIRST` of it (braking until then);
    ``brake[k]``: brake to a stop without turning. Forward Euler with
    :data:`PREDICTION_STEP`.
    """
    dt = PREDICTION_STEP
    k = len(headings)
    px, py = np.full(k, float(state[0])), np.full(k, float(state[1]))
    theta, v = np.full(k, float(state[2])), np.full(k, float(state[3]))
    out = np.empty((k, steps + 1, 2))
    out[:, 0, 0], out[:, 0, 1] = px, py
    for step in range(1, steps + 1):
        error = np.angle(np.exp(1j * (headings - theta)))
        omega = np.where(brake, 0.0, np.clip(error / dt, params.omega_min, params.omega_max))
        target = np.where(brake | (np.abs(error) > TURN_FIRST), params.v_min, params.v_max)
        a = np.clip((target - v) / dt, params.a_min, params.a_max)
        px = px + v * np.cos(theta) * dt
        py = py + v * np.sin(theta) * dt
        theta = theta + omega * dt
        v = np.clip(v + a * dt, params.v_min, params.v_max)
        out[:, step, 0], out[:, step, 1] = px, py
    return out


def held_input_rollout(state: Array, u: Array, params: RobotParams, steps: int) -> Array:
    """Positions under the input ``u = [a, omega]`` held constant (speed saturated), shape
    ``(steps + 1, 2)`` [m]."""
    dt = PREDICTION_STEP
    px, py, theta, v = (float(x) for x in state)
    out = np.empty((steps + 1, 2))
    out[0] = px, py
    for step in range(1, steps + 1):
        px += v * math.cos(theta) * dt
        py += v * math.sin(theta) * dt
        theta += float(u[1]) * dt
        v = min(max(v + float(u[0]) * dt, params.v_min), params.v_max)
        out[step] = px, py
    return out


def margins(paths: Array, around: Surroundings, radius: float, needed: Array) -> Array:
    """Each path's clearance minus what is needed, at each sample, to the nearest circle
    or wall, shape ``(K, T)`` [m].

    Args:
        paths: Robot positions, shape ``(K, T, 2)``, sampled every :data:`PREDICTION_STEP`.
        around: The circles (each moving at its velocity) and walls.
        radius: The robot's radius [m].
        needed: Clearance needed per circle, shape ``(m,)`` [m]; walls need the smallest
            of these (or 0 without circles).
    """
    times = PREDICTION_STEP * np.arange(paths.shape[1])
    worst = np.full(paths.shape[:2], np.inf)
    if len(around.circles):
        centres = around.circles[None, :, :2] + times[:, None, None] * around.velocities[None]
        gaps = np.linalg.norm(paths[:, :, None, :] - centres[None], axis=-1)  # (K, T, m)
        gaps -= radius + around.circles[:, 2] + needed
        worst = gaps.min(axis=2)
    if len(around.walls):
        slack = around.walls[:, 2] - paths @ around.walls[:, :2].T - radius  # (K, T, w)
        floor = float(needed.min()) if len(needed) else 0.0
        worst = np.minimum(worst, slack.min(axis=2) - floor)
    return worst


def evasive_input(
    state: Array,
    u_ref: Array,
    around: Surroundings,
    params: RobotParams,
    needed: Array,
    horizon: float,
    headings: int,
) -> Array | None:
    """The first input of the best evasive manoeuvre, shape ``(2,)``, or ``None`` where the
    nominal input ``u_ref`` held for ``horizon`` seconds does not bring the robot nearer
    than ``needed`` to a moving obstacle (nor deeper inside, if it is already nearer).

    The candidates are ``headings`` directions evenly around the circle, the robot's own
    heading and braking in place. Each is scored by its intrusion into the needed clearance
    of every circle and wall over the horizon (the worst plus the mean, clear being 0);
    among the best, the one that turns least from the current heading wins.
    """
    if not around.moving.any():
        return None
    steps = max(1, math.ceil(horizon / PREDICTION_STEP))
    nominal = held_input_rollout(state, u_ref, params, steps)[None]
    moving = Surroundings(
        around.circles[around.moving],
        around.velocities[around.moving],
        around.moving[around.moving],
        np.zeros((0, 3)),
    )
    ahead = margins(nominal, moving, params.radius, needed[around.moving])[0]
    if ahead[1:].min() >= min(0.0, float(ahead[0])):
        return None
    theta = float(state[2])
    fan = theta + 2.0 * math.pi * np.arange(headings) / headings
    targets = np.concatenate([[theta, theta], fan])
    brake = np.zeros(len(targets), dtype=bool)
    brake[1] = True
    paths = rollout(state, targets, brake, params, steps)
    intrusion = np.minimum(margins(paths, around, params.radius, needed)[:, 1:], 0.0)
    score = intrusion.min(axis=1) + intrusion.mean(axis=1)
    turn = np.abs(np.angle(np.exp(1j * (targets - theta))))
    best = np.flatnonzero(score >= score.max() - 1e-9)
    k = int(best[np.argmin(turn[best])])
    if brake[k]:
        return np.array([params.a_min, 0.0])
    error = float(np.angle(np.exp(1j * (targets[k] - theta))))
    omega = min(max(error / PREDICTION_STEP, params.omega_min), params.omega_max)
    a = params.a_max if abs(error) <= TURN_FIRST else params.a_min
    return np.array([a, omega])


def drifting(
    others: Array, failed: NDArray[np.bool_] | None, acceleration: Array | None
) -> NDArray[np.bool_]:
    """Which perceived robots to evade like moving obstacles, shape ``(q,)``: failed ones
    that move and do not brake (their known acceleration does not oppose their motion). A
    failed robot drifting on is one; a stopping one stands within half a second and is
    left to the rows.

    Args:
        others: The perceived robots ``[x, y, theta, v]``, shape ``(q, 4)``.
        failed: Which of them have failed, shape ``(q,)``; ``None``: none.
        acceleration: Their known accelerations, shape ``(q, 2)`` [m/s^2]; ``None``:
            unknown (taken as none).
    """
    others = np.asarray(others, dtype=float).reshape(-1, 4)
    if failed is None:
        return np.zeros(len(others), dtype=bool)
    out = np.asarray(failed, dtype=bool).reshape(-1) & (others[:, 3] != 0.0)
    if acceleration is not None:
        heading = np.column_stack([np.cos(others[:, 2]), np.sin(others[:, 2])])
        along = np.sum(np.asarray(acceleration, dtype=float).reshape(-1, 2) * heading, axis=1)
        out &= along * others[:, 3] >= 0.0
    return out


def surroundings(
    obstacles: Array,
    velocities: Array,
    others: Array,
    others_radius: Array | float,
    walls: Array | None,
    others_moving: NDArray[np.bool_] | None = None,
) -> Surroundings:
    """One robot's :class:`Surroundings` from its slice of ``certify``'s arguments:
    obstacles ``(m, 3)`` with velocities ``(m, 2)``, robots ``(q, 4)`` with radii ``(q,)``
    or one radius, walls ``(w, 3)`` or ``None``; ``others_moving`` ``(q,)`` marks the
    robots to evade like moving obstacles (failed ones drifting on; default none)."""
    obstacles = np.asarray(obstacles, dtype=float).reshape(-1, 3)
    velocities = np.asarray(velocities, dtype=float).reshape(-1, 2)
    others = np.asarray(others, dtype=float).reshape(-1, 4)
    radii = np.broadcast_to(np.asarray(others_radius, dtype=float), (len(others),))
    robots = np.column_stack([others[:, :2], radii])
    robot_velocity = others[:, 3:4] * np.column_stack([np.cos(others[:, 2]), np.sin(others[:, 2])])
    robots_moving = (
        np.zeros(len(others), dtype=bool)
        if others_moving is None
        else np.asarray(others_moving, dtype=bool)
    )
    moving = np.concatenate([np.any(velocities != 0.0, axis=1), robots_moving])
    return Surroundings(
        np.concatenate([obstacles, robots]),
        np.concatenate([velocities, robot_velocity]),
        moving,
        np.zeros((0, 3)) if walls is None else np.asarray(walls, dtype=float).reshape(-1, 3),
    )


def evasive_references(
    states: Array,
    u_refs: Array,
    seen: Sequence[Surroundings],
    params: RobotParams,
    safety_distance: float,
    margin: float,
    lookahead: float,
    horizon: float,
    headings: int,
) -> tuple[Array, NDArray[np.bool_]]:
    """Each robot's reference after :func:`evasive_input`: the nominal input where it is
    clear, the evasive one where not; shapes ``(B, 2)`` and ``(B,)`` (which robots evade).

    Args:
        states: The robots' states, shape ``(B, 4)``.
        u_refs: Their nominal inputs, shape ``(B, 2)``.
        seen: Each robot's :class:`Surroundings`.
        params: The robots' limits and radius.
        safety_distance: ``s`` [m].
        margin: The filter's margin [m].
        lookahead: The filter's ``obstacle_lookahead`` [s].
        horizon: How far the manoeuvres look [s].
        headings: Directions in the fan.
    """
    refs = np.array(u_refs, dtype=float, copy=True).reshape(-1, 2)
    evading = np.zeros(len(refs), dtype=bool)
    for i, around in enumerate(seen):
        finite = (
            np.isfinite(refs[i]).all()
            and np.isfinite(states[i]).all()
            and np.isfinite(around.circles).all()
            and np.isfinite(around.velocities).all()
            and np.isfinite(around.walls).all()
        )
        if not finite:  # the filter's own checks decide what to do with it
            continue
        speed = np.hypot(around.velocities[:, 0], around.velocities[:, 1])
        needed = required_clearance(
            np.where(around.moving, speed, 0.0), safety_distance, margin, lookahead
        )
        u = evasive_input(states[i], refs[i], around, params, needed, horizon, headings)
        if u is not None:
            refs[i], evading[i] = u, True
    return refs, evading


__all__ = [
    "PREDICTION_STEP",
    "Surroundings",
    "drifting",
    "evasive_input",
    "evasive_references",
    "margins",
    "required_clearance",
    "rollout",
    "surroundings",
]
