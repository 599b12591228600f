"""Fixed-step closed-loop simulation of a team (issue 2, item 7).

Every step, each robot receives an :class:`~formula_mpc.controllers.base.Observation`
built from local information only: its own state, the states its formation sources
communicate now (delay-free, paper Assumption 1) and the plans they broadcast at the
previous step, the obstacles and robots whose surfaces lie within the sensing radius, and
the workspace walls within it (when the scenario's ``workspace.walls`` is on). All robots
act on the same snapshot, then the team is integrated by one step.

A step has a second round when a robot did not keep its half of a robot-robot barrier
condition (its filter was infeasible, or it has none): it announces its input, and every
robot that perceives it and kept its own rows acts again on the same snapshot, taking
the whole condition for that pair with the announced acceleration
(``Observation.others_share`` / ``others_acceleration``; :mod:`formula_mpc.safety_filter`).
Rounds repeat while they turn up new such robots.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray
from tqdm import tqdm

from formula_mpc.controllers.base import Controller, FilterStatus, Observation, RobotSpec
from formula_mpc.dynamics import Unicycle
from formula_mpc.safety_filter import COOPERATING, wall_gaps, wall_planes

if TYPE_CHECKING:
    from formula_mpc.scenarios import Scenario

Array = NDArray[np.float64]


@dataclass(frozen=True)
class Trajectory:
    """A recorded run, time-major.

    Attributes:
        times: Sample times, shape ``(T + 1,)`` [s].
        states: States, shape ``(T + 1, N, 4)``.
        inputs: Applied inputs from ``t_k`` to ``t_k + dt``, shape ``(T, N, 2)``.
        nominal_inputs: Inputs before the safety filter, shape ``(T, N, 2)``.
        filter_status: :class:`FilterStatus` codes, shape ``(T, N)``.
        control_time: Each robot's control time, shape ``(T, N)`` [s]: its share of the
            team's batched step (the step's time divided by the number of robots), or
            its own ``act`` call's time with ``simulate(..., team_step=False)``.
        barrier_fallbacks: Circles each robot's learned barrier left to the analytic one
            (outside its certified domain), shape ``(T, N)``; ``None`` reads as zeros.
        extras: Per-step scalar diagnostics by name, each of shape ``(T, N)`` (NaN where
            a robot did not report it).
    """

    times: Array
    states: Array
    inputs: Array
    nominal_inputs: Array
    filter_status: NDArray[np.int8]
    control_time: Array
    barrier_fallbacks: NDArray[np.int64] | None = None
    extras: dict[str, Array] = field(default_factory=dict)

    def fallbacks(self) -> NDArray[np.int64]:
        """:attr:`barrier_fallbacks`, zeros when not recorded, shape ``(T, N)``."""
        if self.barrier_fallbacks is None:
            return np.zeros(self.filter_status.shape, dtype=np.int64)
        return self.barrier_fallbacks

    @property
    def n_steps(self) -> int:
        """Number of control steps ``T``."""
        return len(self.inputs)


def robot_specs(scenario: Scenario) -> list[RobotSpec]:
    """The static facts each robot starts with."""
    formation = scenario.formation()
    starts = scenario.start_states()
    goals = scenario.goals()
    roles = scenario.roles()
    sim = scenario.sim_config()
    radius = scenario.robot_params().radius
    specs = []
    for i in range(scenario.n_robots):
        if formation is not None and roles[i] == "follower":
            sources = formation.sources(i)
            slot = formation.slots[i]
            source_slots = formation.slots[list(sources)]
        else:
            sources, slot, source_slots = (), np.zeros(2), np.zeros((0, 2))
        specs.append(
            RobotSpec(
                index=i,
                role=roles[i],
                slot=np.asarray(slot, dtype=float),
                sources=tuple(sources),
                source_slots=np.asarray(source_slots, dtype=float).reshape(-1, 2),
                start=starts[i].copy(),
                goal=None if goals[i] is None else np.asarray(goals[i], dtype=float),
                radius=radius,
                dt=sim.dt,
                safety_distance=sim.safety_distance,
            )
        )
    return specs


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


def goals_reached(scenario: Scenario, states: Array) -> bool:
    """Every robot with a goal is within the goal tolerance of it."""
    tol = scenario.sim_config().goal_tolerance
    return all(
        goal is None or float(np.linalg.norm(states[i, :2] - goal)) <= tol
        for i, goal in enumerate(scenario.goals())
    )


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
            and filters in batches); each robot's ``control_time`` is then its share, the
            step's time divided by the number of robots. ``False``: every robot's ``act``
            (the same code, a batch of one) timed on its own, as on its own computer.
        deadline: A :func:`time.monotonic` time after which no new step starts: the run
            ends there with the steps recorded so far (``None``: no limit) [s].

    Returns:
        The recorded trajectory.
    """
    sim = scenario.sim_config()
    dynamics = Unicycle(scenario.robot_params())
    obstacles = scenario.obstacle_array().reshape(-1, 3)
    radius = dynamics.params.radius
    formation = scenario.formation()
    specs = robot_specs(scenario)
    leader = formation.leader if formation is not None and formation.followers else None
    n = scenario.n_robots
    n_steps = round(sim.duration / sim.dt)

    states = np.empty((n_steps + 1, n, 4))
    states[0] = scenario.start_states()
    inputs = np.zeros((n_steps, n, 2))
    nominal = np.zeros((n_steps, n, 2))
    status = np.zeros((n_steps, n), dtype=np.int8)
    fallbacks = np.zeros((n_steps, n), dtype=np.int64)
    control_time = np.zeros((n_steps, n))
    ws = scenario.workspace
    walls = wall_planes(ws.x_min, ws.x_max, ws.y_min, ws.y_max) if ws.walls else np.zeros((0, 3))
    extras: dict[str, Array] = {}
    controller_states: list[Any] = [controller.init(spec) for spec in specs]
    plans: list[Array | None] = [None] * n

    # Every robot's observation depends only on the states of step k and the plans of
    # step k - 1, so a controller may compute the whole team's step at once (act_team).
    team = getattr(controller, "act_team", None) if team_step else None
    steps = tqdm(range(n_steps), desc=f"{scenario.name} {controller.name}", disable=not progress)
    last = n_steps
    for k in steps:
        if deadline is not None and time.monotonic() >= deadline:
            last = k
            break
        x = states[k]
        observations = []
        heard: list[NDArray[np.intp]] = []
        for i, spec in enumerate(specs):
            seen = perceived_robots(i, x, radius, sim.sensing_radius)
            heard.append(seen)
            src = list(spec.sources)
            src_plans = [plans[j] for j in src]
            observations.append(
                Observation(
                    t=k * sim.dt,
                    state=x[i].copy(),
                    source_states=x[src].copy(),
                    source_plans=None
                    if not src or any(p is None for p in src_plans)
                    else np.stack(src_plans),  # type: ignore[arg-type]
                    obstacles=perceived_obstacles(x[i], obstacles, radius, sim.sensing_radius),
                    others=x[seen],
                    others_radius=np.full(len(seen), radius),
                    frame_heading=None if leader is None or i == leader else float(x[leader, 2]),
                    frame_plan=None
                    if leader is None or i == leader or plans[leader] is None
                    else plans[leader][:, 2].copy(),  # type: ignore[index]
                    walls=perceived_walls(x[i], walls, radius, sim.sensing_radius),
                )
            )
        if team is not None:
            tic = time.perf_counter()
            results = team(observations, controller_states)
            control_time[k] = (time.perf_counter() - tic) / n
        else:
            results = []
            for i, obs in enumerate(observations):
                tic = time.perf_counter()
                results.append(controller.act(obs, controller_states[i]))
                control_time[k, i] = time.perf_counter() - tic
        _second_rounds(
            controller,
            observations,
            controller_states,
            heard,
            results,
            control_time[k],
            dynamics,
            sim.dt,
        )
        new_plans: list[Array | None] = [None] * n
        for i, (u, controller_states[i], info) in enumerate(results):
            inputs[k, i] = u
            nominal[k, i] = info.u_nominal
            status[k, i] = int(info.filter_status)
            fallbacks[k, i] = info.barrier_fallbacks
            new_plans[i] = info.plan
            for key, value in info.extra.items():
                if key not in extras:
                    extras[key] = np.full((n_steps, n), np.nan)
                extras[key][k, i] = value
        inputs[k] = dynamics.saturate(x, inputs[k], sim.dt)
        states[k + 1] = dynamics.step(x, inputs[k], sim.dt)
        plans = new_plans
        if stop_when_settled and _settled(scenario, formation, states[k + 1]):
            last = k + 1
            break
    steps.close()
    return Trajectory(
        times=np.arange(last + 1) * sim.dt,
        states=states[: last + 1],
        inputs=inputs[:last],
        nominal_inputs=nominal[:last],
        filter_status=status[:last],
        control_time=control_time[:last],
        barrier_fallbacks=fallbacks[:last],
        extras={key: value[:last] for key, value in extras.items()},
    )


def _second_rounds(
    controller: Controller,
    observations: list[Observation],
    before: list[Any],
    heard: list[NDArray[np.intp]],
    results: list[Any],
    control_time: Array,
    dynamics: Unicycle,
    dt: float,
) -> None:
    """The step's later rounds (module docstring), replacing entries of ``results``.

    Args:
        controller: The method.
        observations: This step's observations, one per robot.
        before: Each robot's controller state before this step.
        heard: Per robot, the indices of the robots it perceives (``obs.others``' order).
        results: Each robot's ``(u, state, info)`` of the first round; updated in place.
        control_time: This step's control times, one per robot [s]; later rounds add
            their time.
        dynamics: The model, for the announced accelerations.
        dt: Control step [s].
    """
    n = len(results)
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
            share = np.array([1.0 if int(j) in announced else 0.5 for j in heard[i]])
            accel = np.array([announced.get(int(j), np.zeros(2)) for j in heard[i]])
            obs = replace(
                observations[i], others_share=share, others_acceleration=accel.reshape(-1, 2)
            )
            tic = time.perf_counter()
            results[i] = controller.act(obs, before[i])
            control_time[i] += time.perf_counter() - tic


def _acceleration(state: Array, u: Array, dynamics: Unicycle, dt: float) -> Array:
    """Planar acceleration ``a c + v omega c_perp`` of a robot applying ``u`` (saturated as
    the world applies it), shape ``(2,)`` [m/s^2]."""
    a, omega = (float(value) for value in dynamics.saturate(state, u, dt))
    theta, v = float(state[2]), float(state[3])
    c, s = np.cos(theta), np.sin(theta)
    return np.array([a * c - v * omega * s, a * s + v * omega * c])


def _settled(scenario: Scenario, formation: Any, states: Array) -> bool:
    if not goals_reached(scenario, states):
        return False
    if formation is None or not formation.followers:
        return True
    followers = list(formation.followers)
    error = states[followers, :2] - formation.nominal_states(states)[followers, :2]
    return bool(np.all(np.linalg.norm(error, axis=1) <= scenario.sim_config().goal_tolerance))


__all__ = [
    "FilterStatus",
    "Trajectory",
    "goals_reached",
    "perceive",
    "perceived_robots",
    "perceived_walls",
    "robot_specs",
    "simulate",
]
