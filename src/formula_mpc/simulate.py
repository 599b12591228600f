"""Fixed-step closed-loop simulation of a team: a controller's loop over a
:class:`~formula_mpc.world.World`.

Every step, each robot receives the :class:`~formula_mpc.controllers.base.Observation`
the world builds from local information only (:mod:`formula_mpc.world`). All robots act
on the same snapshot, then the world integrates the team by one step.

A step has a second round when a robot did not keep its half of a robot-robot barrier
condition (its filter was infeasible, or it has none): it announces its input, and every
robot that perceives it and kept its own rows acts again on the same snapshot, taking
the whole condition for that pair with the announced acceleration
(``Observation.others_share`` / ``others_acceleration``; :mod:`formula_mpc.safety_filter`).
Rounds repeat while they turn up new such robots.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import replace
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray
from tqdm import tqdm

from formula_mpc.controllers.base import Controller, FilterStatus, Observation, StepInfo
from formula_mpc.dynamics import Unicycle
from formula_mpc.safety_filter import COOPERATING
from formula_mpc.world import (
    Trajectory,
    World,
    goals_reached,
    perceive,
    perceived_obstacles,
    perceived_robots,
    perceived_walls,
    robot_specs,
)

if TYPE_CHECKING:
    from formula_mpc.scenarios import Scenario

Array = NDArray[np.float64]


def simulate(
    scenario: Scenario,
    controller: Controller,
    *,
    progress: bool = False,
    stop_when_settled: bool = True,
    team_step: bool = True,
    deadline: float | None = None,
) -> Trajectory:
    """Run ``controller`` on every robot of ``scenario``.

    Args:
        scenario: A resolved scenario (obstacles placed).
        controller: The method, shared by every robot (each has its own state).
        progress: Show a progress bar over steps.
        stop_when_settled: End early once every goal is reached and every follower sits
            within the goal tolerance of its nominal position.
        team_step: Compute every robot's step in one batched call where the controller
            can (``act_team``: FORMULA, MPC-CLF and MPC-CBF build and solve the team's MPCs
            and filters in batches, the CLF+CBF-QP baselines certify the team in one
            batch); each robot's ``control_time`` is then its share, the step's time
            divided by the number of robots. ``False``: every robot's ``act``
            (the same code, a batch of one) timed on its own, as on its own computer.
        deadline: A :func:`time.monotonic` time after which no new step starts: the run
            ends there with the steps recorded so far (``None``: no limit) [s].

    Returns:
        The recorded trajectory.
    """
    world = World(scenario)
    observations = world.reset()
    n = world.n_robots
    controller_states: list[Any] = [controller.init(spec) for spec in world.specs]

    # Every robot's observation depends only on the states of step k and the plans of
    # step k - 1, so a controller may compute the whole team's step at once (act_team).
    team = getattr(controller, "act_team", None) if team_step else None
    steps = tqdm(
        range(world.max_steps), desc=f"{scenario.name} {controller.name}", disable=not progress
    )
    for _ in steps:
        if deadline is not None and time.monotonic() >= deadline:
            break
        control_time = np.zeros(n)
        if team is not None:
            tic = time.perf_counter()
            results = team(observations, controller_states)
            control_time[:] = (time.perf_counter() - tic) / n
        else:
            results = []
            for i, obs in enumerate(observations):
                tic = time.perf_counter()
                results.append(controller.act(obs, controller_states[i]))
                control_time[i] = time.perf_counter() - tic
        second_rounds(
            lambda i, obs, before=controller_states: controller.act(obs, before[i]),
            observations,
            [world.neighbours(i) for i in range(n)],
            results,
            control_time,
            world.dynamics,
            world.sim.dt,
        )
        controller_states = [state for _, state, _ in results]
        observations, info = world.step(
            np.array([u for u, _, _ in results], dtype=float).reshape(n, 2),
            [step_info for _, _, step_info in results],
            control_time,
        )
        if stop_when_settled and info.settled:
            break
    steps.close()
    return world.trajectory()


def second_rounds(
    act: Callable[[int, Observation], tuple[Array, Any, StepInfo]],
    observations: list[Observation],
    heard: list[NDArray[np.intp]],
    results: list[Any],
    control_time: Array,
    dynamics: Unicycle,
    dt: float,
) -> None:
    """The step's later rounds (module docstring), replacing entries of ``results``.

    Args:
        act: ``act(i, obs) -> (u, state, info)``: robot ``i``'s step again on ``obs``, from
            its controller state before this step.
        observations: This step's observations, one per robot.
        heard: Per robot, the indices of the robots it perceives (``obs.others``' order).
        results: Each robot's ``(u, state, info)`` of the first round; updated in place.
        control_time: This step's control times, one per robot [s]; later rounds add
            their time.
        dynamics: The model, for the announced accelerations.
        dt: Control step [s].
    """
    n = len(results)
    if not any(result[2].filter_status in COOPERATING for result in results):
        return  # nobody would take an announced acceleration
    announced: dict[int, Array] = {}
    for _ in range(n):
        fresh = [
            j
            for j in range(n)
            if j not in announced and results[j][2].filter_status not in COOPERATING
        ]
        if not fresh:
            return
        for j in fresh:
            announced[j] = _acceleration(observations[j].state, results[j][0], dynamics, dt)
        for i in range(n):
            if i in announced or results[i][2].filter_status not in COOPERATING:
                continue
            if not any(int(j) in fresh for j in heard[i]):
                continue
            # A robot the world already marks as taking no part (share 1: a failed one)
            # keeps its share and acceleration; the others take the round's.
            base = observations[i]
            q = len(heard[i])
            share = np.full(q, 0.5) if base.others_share is None else base.others_share.copy()
            accel = (
                np.zeros((q, 2))
                if base.others_acceleration is None
                else base.others_acceleration.copy()
            )
            for m, j in enumerate(heard[i]):
                if int(j) in announced and share[m] < 1.0:
                    share[m], accel[m] = 1.0, announced[int(j)]
            obs = replace(base, others_share=share, others_acceleration=accel.reshape(-1, 2))
            tic = time.perf_counter()
            results[i] = act(i, obs)
            control_time[i] += time.perf_counter() - tic


def _acceleration(state: Array, u: Array, dynamics: Unicycle, dt: float) -> Array:
    """Planar acceleration ``a c + v omega c_perp`` of a robot applying ``u`` (saturated as
    the world applies it), shape ``(2,)`` [m/s^2]."""
    a, omega = (float(value) for value in dynamics.saturate(state, u, dt))
    theta, v = float(state[2]), float(state[3])
    c, s = np.cos(theta), np.sin(theta)
    return np.array([a * c - v * omega * s, a * s + v * omega * c])


__all__ = [
    "FilterStatus",
    "Trajectory",
    "goals_reached",
    "perceive",
    "perceived_obstacles",
    "perceived_robots",
    "perceived_walls",
    "robot_specs",
    "second_rounds",
    "simulate",
]
