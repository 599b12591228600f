"""What a learning robot observes, the reward it gets and when its episode ends
(docs/world.md, "Environments").

**Observation** of robot ``i``, a float32 vector of :meth:`EnvConfig.observation_size`
entries; every relative vector is in the robot's body frame (``x`` ahead, ``y`` to its
left):

=====================  =====  ==========================================================
block                  size   entries
=====================  =====  ==========================================================
own                    3      ``v`` [m/s], ``cos theta``, ``sin theta``
target                 4      target position relative to the robot (2) [m]; heading error
                              [rad]; speed error [m/s]. A follower's target is its nominal
                              state (its formation slot, :meth:`Formation.nominal_states`),
                              a leader's its goal (heading error: bearing of the goal;
                              speed error 0); zeros for a robot with neither.
neighbours             6 K_n  per perceived robot, nearest first: relative position (2)
                              [m], relative velocity (2) [m/s], surface gap [m], mask 1
obstacles              5 K_o  per perceived obstacle, nearest first: relative position of
                              its centre (2) [m], radius [m], surface gap [m], mask 1
walls                  4      gap to the workspace edges ``x_min, x_max, y_min, y_max`` [m],
                              capped at the sensing radius
=====================  =====  ==========================================================

Slots beyond what the robot perceives are zeros (mask 0); beyond ``K_n`` robots or
``K_o`` obstacles, the farthest are left out.

**Reward** of robot ``i`` for a step, weights in :class:`RewardConfig`::

    r = - w_formation * e * dt                  (follower: distance to its slot [m])
        + w_progress * (d_before - d_after)     (distance to its target: goal or slot [m])
        - w_clearance * max(0, s - c) / s       (c: its clearance after the step [m])
        - w_collision * [c < 0]

**Episode end**: terminated when any robot touches a robot or an obstacle (clearance
below zero), or every goal is reached (the leader's goal, within the goal tolerance);
truncated at the scenario's time limit (or ``EnvConfig.max_steps``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from formula_mpc.dynamics import wrap_angle
from formula_mpc.world import World, WorldStep, goals_reached

Array = NDArray[np.float64]

OWN, TARGET, NEIGHBOUR, OBSTACLE, WALLS = 3, 4, 6, 5, 4
"""Sizes of the observation's blocks (per slot for neighbours and obstacles)."""


@dataclass(frozen=True)
class RewardConfig:
    """Weights of the reward (module docstring)."""

    formation: float = 1.0
    """Weight of a follower's distance to its slot, integrated over time [1/(m s)]."""
    progress: float = 1.0
    """Reward per metre of approach to the target (goal or slot) [1/m]."""
    clearance: float = 1.0
    """Penalty at zero clearance for coming closer than s, linear in ``(s - c) / s`` [1]."""
    collision: float = 10.0
    """Penalty of a step that ends in contact [1]."""


@dataclass(frozen=True)
class EnvConfig:
    """Settings of the environments.

    Attributes:
        neighbours: Perceived robots in the observation, ``K_n``.
        obstacles: Perceived obstacles in the observation, ``K_o``.
        reward: Reward weights.
        max_steps: Truncate episodes after this many steps (``None``: the scenario's
            time limit, ``duration / dt``).
    """

    neighbours: int = 4
    obstacles: int = 6
    reward: RewardConfig = field(default_factory=RewardConfig)
    max_steps: int | None = None

    def observation_size(self) -> int:
        """Length of the observation vector."""
        return OWN + TARGET + NEIGHBOUR * self.neighbours + OBSTACLE * self.obstacles + WALLS


def targets(world: World, states: Array) -> tuple[Array, Array, NDArray[np.bool_]]:
    """Each robot's target: position ``(N, 2)`` [m], nominal state ``(N, 4)`` (a leader's:
    its own state with the goal position), and whether it has one ``(N,)``."""
    n = world.n_robots
    position = states[:, :2].copy()
    nominal = states.copy()
    has = np.zeros(n, dtype=bool)
    if world.formation is not None and world.formation.followers:
        x_hat = world.formation.nominal_states(states)
        for i in world.formation.followers:
            nominal[i] = x_hat[i]
            position[i] = x_hat[i, :2]
            has[i] = True
    for i, spec in enumerate(world.specs):
        if spec.goal is not None:
            position[i] = spec.goal
            nominal[i, :2] = spec.goal
            has[i] = True
    return position, nominal, has


def clearances(world: World, states: Array) -> Array:
    """Each robot's smallest surface gap to another robot or an obstacle, ``(N,)`` [m]
    (``inf`` when there is nothing)."""
    p = states[:, :2]
    radius = world.radius
    gap = np.full(len(states), np.inf)
    if len(states) > 1:
        pair = np.linalg.norm(p[:, None] - p[None], axis=-1) - 2.0 * radius
        np.fill_diagonal(pair, np.inf)
        gap = pair.min(axis=1)
    if len(world.obstacles):
        obstacle = (
            np.linalg.norm(p[:, None] - world.obstacles[None, :, :2], axis=-1)
            - world.obstacles[None, :, 2]
            - radius
        )
        gap = np.minimum(gap, obstacle.min(axis=1))
    return gap


def _body(vectors: Array, theta: float) -> Array:
    """World-frame vectors ``(..., 2)`` in the body frame of heading ``theta``."""
    c, s = np.cos(theta), np.sin(theta)
    x, y = vectors[..., 0], vectors[..., 1]
    return np.stack([c * x + s * y, -s * x + c * y], axis=-1)


def observe(world: World, config: EnvConfig, index: int) -> NDArray[np.float32]:
    """Robot ``index``'s observation vector now (module docstring), float32."""
    states = world.states
    x = states[index]
    theta, v = float(x[2]), float(x[3])
    out = np.zeros(config.observation_size())
    out[:OWN] = [v, np.cos(theta), np.sin(theta)]
    position, nominal, has = targets(world, states)
    at = OWN
    if has[index]:
        out[at : at + 2] = _body(position[index] - x[:2], theta)
        if world.specs[index].role == "leader":
            bearing = np.arctan2(*(position[index] - x[:2])[::-1])
            out[at + 2] = wrap_angle(bearing - theta)
        else:
            out[at + 2] = wrap_angle(nominal[index, 2] - theta)
            out[at + 3] = nominal[index, 3] - v
    at += TARGET
    seen = world.neighbours(index)
    if len(seen):
        others = states[seen]
        gaps = np.linalg.norm(others[:, :2] - x[:2], axis=1) - 2.0 * world.radius
        order = np.argsort(gaps, kind="stable")[: config.neighbours]
        velocity = others[:, 3:4] * np.stack([np.cos(others[:, 2]), np.sin(others[:, 2])], 1)
        own_velocity = v * np.array([np.cos(theta), np.sin(theta)])
        block = np.zeros((len(order), NEIGHBOUR))
        block[:, :2] = _body(others[order, :2] - x[:2], theta)
        block[:, 2:4] = _body(velocity[order] - own_velocity, theta)
        block[:, 4] = gaps[order]
        block[:, 5] = 1.0
        out[at : at + block.size] = block.ravel()
    at += NEIGHBOUR * config.neighbours
    obstacles = world.obstacles
    if len(obstacles):
        gaps = np.linalg.norm(obstacles[:, :2] - x[:2], axis=1) - obstacles[:, 2] - world.radius
        near = np.flatnonzero(gaps <= world.sim.sensing_radius)
        order = near[np.argsort(gaps[near], kind="stable")][: config.obstacles]
        block = np.zeros((len(order), OBSTACLE))
        block[:, :2] = _body(obstacles[order, :2] - x[:2], theta)
        block[:, 2] = obstacles[order, 2]
        block[:, 3] = gaps[order]
        block[:, 4] = 1.0
        out[at : at + block.size] = block.ravel()
    at += OBSTACLE * config.obstacles
    ws = world.scenario.workspace
    edges = np.array([x[0] - ws.x_min, ws.x_max - x[0], x[1] - ws.y_min, ws.y_max - x[1]])
    out[at : at + WALLS] = np.minimum(edges - world.radius, world.sim.sensing_radius)
    return out.astype(np.float32)


def action_bounds(world: World) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    """The action box ``[a, omega]`` of a robot: its input limits, float32."""
    p = world.dynamics.params
    return (
        np.array([p.a_min, p.omega_min], dtype=np.float32),
        np.array([p.a_max, p.omega_max], dtype=np.float32),
    )


@dataclass(frozen=True)
class StepOutcome:
    """Rewards and episode end of one step, for every robot.

    Attributes:
        rewards: Shape ``(N,)``.
        clearance: Each robot's clearance after the step, shape ``(N,)`` [m].
        collision: Whether the step ended in contact (some clearance below zero).
        goal_reached: Every goal is reached.
    """

    rewards: Array
    clearance: Array
    collision: bool
    goal_reached: bool


def outcome(world: World, config: RewardConfig, before: Array, after: Array) -> StepOutcome:
    """The reward (module docstring) of the step from states ``before`` to ``after``
    (each ``(N, 4)``)."""
    target_before, _, has = targets(world, before)
    target_after, _, _ = targets(world, after)
    d_before = np.linalg.norm(before[:, :2] - target_before, axis=1)
    d_after = np.linalg.norm(after[:, :2] - target_after, axis=1)
    follower = np.array([spec.role == "follower" for spec in world.specs]) & has
    s = world.sim.safety_distance
    clearance = clearances(world, after)
    rewards = (
        -config.formation * np.where(follower, d_after, 0.0) * world.sim.dt
        + config.progress * np.where(has, d_before - d_after, 0.0)
        - config.clearance * np.maximum(0.0, s - clearance) / s
        - config.collision * (clearance < 0.0)
    )
    return StepOutcome(
        rewards=rewards,
        clearance=clearance,
        collision=bool((clearance < 0.0).any()),
        goal_reached=goals_reached(world.scenario, after),
    )


def episode_end(config: EnvConfig, result: StepOutcome, step: WorldStep) -> tuple[bool, bool]:
    """``(terminated, truncated)`` after a step: terminated on contact or with every goal
    reached; truncated at the scenario's time limit or ``config.max_steps``, unless the
    same step terminated."""
    terminated = result.collision or result.goal_reached
    limit = config.max_steps
    truncated = step.truncated or (limit is not None and step.step >= limit)
    return terminated, truncated and not terminated
