"""The world a team acts in, one step at a time (SPEC "The world loop").

A :class:`World` owns everything outside the robots' heads: the resolved scenario, what
each robot senses, the messages it hears, the physics and the recording of the run. It
knows nothing of controllers: ``reset(seed)`` returns one
:class:`~formula_mpc.controllers.base.Observation` per robot, ``step(inputs)`` applies the
team's inputs ``(N, 2)`` and returns the next observations. Whatever chooses the inputs
(one of the library's controllers, a user's policy, or a mix of both, robot by robot) is
the caller's; :func:`formula_mpc.simulate.simulate` is the library's loop over a world.

Every step, each robot's observation is built from local information only: its own state,
the states its formation sources communicate now (delay-free, paper Assumption 1) and the
plans they broadcast at the previous step, the obstacles and robots whose surfaces lie
within the sensing radius (a moving obstacle where it is now, with its velocity), and the
workspace walls within it (when the scenario's ``workspace.walls`` is on). Obstacles move
by :func:`formula_mpc.obstacle_motion.obstacle_tracks`, computed at the reset. The team's
inputs are saturated to the admissible box
(:meth:`~formula_mpc.dynamics.Unicycle.saturate`) and integrated by one RK4 step.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from formula_mpc.controllers.base import FilterStatus, Observation, RobotSpec, StepInfo
from formula_mpc.dynamics import Unicycle
from formula_mpc.obstacle_motion import ObstacleTrack, obstacle_tracks
from formula_mpc.safety_filter import wall_planes
from formula_mpc.sensing import (
    perceive,
    perceived_obstacles,
    perceived_robots,
    perceived_walls,
)
from formula_mpc.trajectory import Trajectory

if TYPE_CHECKING:
    from formula_mpc.fault_injection import FaultInjector
    from formula_mpc.formation import Formation
    from formula_mpc.scenarios import Scenario

Array = NDArray[np.float64]

_CACHED_LAYOUTS = 128  # resolved scenarios kept per world, by seed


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


def goals_reached(scenario: Scenario, states: Array) -> bool:
    """Every robot with a goal is within the goal tolerance of it."""
    tol = scenario.sim_config().goal_tolerance
    return all(
        goal is None or float(np.linalg.norm(states[i, :2] - goal)) <= tol
        for i, goal in enumerate(scenario.goals())
    )


def settled(scenario: Scenario, states: Array, formation: Formation | None = None) -> bool:
    """Every goal is reached and every follower sits within the goal tolerance of its
    nominal position (the end of a run with ``stop_when_settled``).

    Args:
        scenario: The resolved scenario.
        states: The team's states, shape ``(N, 4)``.
        formation: ``scenario.formation()``, if already built.
    """
    if not goals_reached(scenario, states):
        return False
    if formation is None:
        formation = scenario.formation()
    if formation is None or not formation.followers:
        return True
    followers = list(formation.followers)
    error = states[followers, :2] - formation.nominal_states(states)[followers, :2]
    return bool(np.all(np.linalg.norm(error, axis=1) <= scenario.sim_config().goal_tolerance))


@dataclass(frozen=True)
class WorldStep:
    """What one :meth:`World.step` did.

    Attributes:
        step: Steps taken since the reset, this one included.
        t: Time after the step [s].
        states: The team's states after the step, shape ``(N, 4)``.
        inputs: The inputs applied (saturated to the admissible box), shape ``(N, 2)``.
        settled: Every goal reached and every follower within the goal tolerance of its
            nominal position (:func:`settled`).
        truncated: The scenario's time limit (``sim.duration``) is reached: the world
            takes no further step until it is reset.
    """

    step: int
    t: float
    states: Array
    inputs: Array
    settled: bool
    truncated: bool


class World:
    """A scenario's world, stepped by its caller (module docstring).

    Args:
        scenario: A registered name or a YAML path (resolved at :meth:`reset` with the
            seed given there, or the default seed), or a :class:`Scenario` (used as
            given when :meth:`reset` gets no seed; a seed re-resolves its layout).

    Example:
        >>> world = World("paper-4")
        >>> observations = world.reset(seed=0)
        >>> inputs = np.zeros((world.n_robots, 2))
        >>> observations, info = world.step(inputs)
        >>> info.states.shape
        (5, 4)
    """

    def __init__(self, scenario: str | Path | Scenario) -> None:
        from formula_mpc.scenarios import Scenario, read_scenario

        if isinstance(scenario, Scenario):
            self._source, self._given = scenario, scenario
        else:
            self._source, self._given = read_scenario(scenario), None
        self._layouts: dict[int | None, Scenario] = {}
        self._ready = False

    # -- setup -------------------------------------------------------------------------

    def _resolved(self, seed: int | None) -> Scenario:
        if seed is None and self._given is not None:
            return self._given
        if seed not in self._layouts:
            from formula_mpc.scenarios import resolve_scenario

            if len(self._layouts) >= _CACHED_LAYOUTS:
                self._layouts.pop(next(iter(self._layouts)))
            self._layouts[seed] = resolve_scenario(self._source, seed)
        return self._layouts[seed]

    def reset(self, seed: int | None = None) -> list[Observation]:
        """Start a run: the scenario resolved with layout seed ``seed``, robots at their
        starts, nothing recorded, no plans broadcast.

        Args:
            seed: Layout (and perturbation) seed of the scenario; ``None``: a
                :class:`Scenario` as given, a name or path with its default seed.

        Returns:
            One observation per robot at ``t = 0``.
        """
        scenario = self._resolved(seed)
        self.scenario = scenario
        self.sim = scenario.sim_config()
        self.dynamics = Unicycle(scenario.robot_params())
        self.specs = robot_specs(scenario)
        self.obstacles = scenario.obstacle_array().reshape(-1, 3)
        self._track: ObstacleTrack | None = None
        if scenario.moving():
            self._track = obstacle_tracks(scenario, round(self.sim.duration / self.sim.dt))
        self._obstacle_velocity = np.zeros((len(self.obstacles), 2))
        self._nearby_velocity: list[Array | None] = []
        self.radius = self.dynamics.params.radius
        self.formation = scenario.formation()
        formation = self.formation
        self._leader = formation.leader if formation is not None and formation.followers else None
        ws = scenario.workspace
        self.walls = (
            wall_planes(ws.x_min, ws.x_max, ws.y_min, ws.y_max) if ws.walls else np.zeros((0, 3))
        )
        n = scenario.n_robots
        self.n_robots = n
        self.max_steps = round(self.sim.duration / self.sim.dt)
        self._states = np.empty((self.max_steps + 1, n, 4))
        self._states[0] = scenario.start_states()
        self._inputs = np.zeros((self.max_steps, n, 2))
        self._nominal = np.zeros((self.max_steps, n, 2))
        self._status = np.zeros((self.max_steps, n), dtype=np.int8)
        self._fallbacks = np.zeros((self.max_steps, n), dtype=np.int64)
        self._control_time = np.zeros((self.max_steps, n))
        self._extras: dict[str, Array] = {}
        self._plans: list[Array | None] = [None] * n
        self._k = 0
        self._move_obstacles()
        self._heard: list[NDArray[np.intp]] = []
        self._nearby: list[Array] = []
        self._heard_at = -1
        self._ready = True
        self._faults: FaultInjector | None = None
        if scenario.faults is not None:
            from formula_mpc.fault_injection import FaultInjector

            self._faults = FaultInjector(self, scenario.seed if seed is None else seed)
        return self.observe()

    # -- the current step --------------------------------------------------------------

    def _check_ready(self) -> None:
        if not self._ready:
            raise RuntimeError("World: call reset() before observing or stepping")

    @property
    def step_count(self) -> int:
        """Steps taken since the reset."""
        self._check_ready()
        return self._k

    @property
    def t(self) -> float:
        """Time now [s]."""
        return self.step_count * self.sim.dt

    @property
    def states(self) -> Array:
        """The team's states now, shape ``(N, 4)`` (a copy)."""
        self._check_ready()
        return self._states[self._k].copy()

    @property
    def moving(self) -> bool:
        """Whether the world has moving obstacles (``obstacles`` then changes each step)."""
        return self._track is not None

    @property
    def truncated(self) -> bool:
        """The time limit is reached (no further step until a reset)."""
        return self.step_count >= self.max_steps

    def neighbours(self, index: int) -> NDArray[np.intp]:
        """Indices of the robots robot ``index`` perceives now, in the order of its
        observation's ``others``."""
        self._check_ready()
        if self._heard_at != self._k:
            self._perceive()
        return self._heard[index]

    def _perceive(self) -> None:
        """Who and what each robot perceives now, for the whole team at once (the same
        arithmetic as :func:`~formula_mpc.sensing.perceived_robots` and
        :func:`~formula_mpc.sensing.perceived_obstacles`)."""
        x, sensing, radius = self._states[self._k], self.sim.sensing_radius, self.radius
        p = x[:, :2]
        robot_gap = np.linalg.norm(p[None, :, :] - p[:, None, :], axis=-1) - 2.0 * radius
        seen = robot_gap <= sensing
        np.fill_diagonal(seen, False)
        self._heard = [np.flatnonzero(row) for row in seen]
        obstacles = self.obstacles
        gap = (
            np.linalg.norm(obstacles[None, :, :2] - p[:, None, :], axis=-1)
            - obstacles[None, :, 2]
            - radius
        )
        near = gap <= sensing
        self._nearby = [obstacles[row] for row in near]
        self._nearby_velocity = (
            [self._obstacle_velocity[row] for row in near]
            if self._track is not None
            else [None] * len(near)
        )
        self._heard_at = self._k

    def observe(self) -> list[Observation]:
        """Every robot's observation now, one per robot (module docstring; with a
        ``faults:`` section, :mod:`formula_mpc.fault_injection`)."""
        self._check_ready()
        if self._faults is not None:
            return self._faults.observe(self)
        k, sim, radius, leader, plans = self._k, self.sim, self.radius, self._leader, self._plans
        x = self._states[k]
        observations = []
        for i, spec in enumerate(self.specs):
            seen = self.neighbours(i)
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
                    obstacles=self._nearby[i],
                    obstacle_velocities=self._nearby_velocity[i],
                    others=x[seen],
                    others_radius=np.full(len(seen), radius),
                    frame_heading=None if leader is None or i == leader else float(x[leader, 2]),
                    frame_plan=None
                    if leader is None or i == leader or plans[leader] is None
                    else plans[leader][:, 2].copy(),  # type: ignore[index]
                    walls=self._walls_near(i),
                )
            )
        return observations

    def _walls_near(self, index: int) -> Array:
        """The walls robot ``index`` perceives now, shape ``(w, 3)``."""
        if not len(self.walls):
            return self.walls
        x = self._states[self._k, index]
        return perceived_walls(x, self.walls, self.radius, self.sim.sensing_radius)

    # -- stepping ----------------------------------------------------------------------

    def step(
        self,
        inputs: Array,
        infos: Sequence[StepInfo | None] | None = None,
        control_time: Array | None = None,
    ) -> tuple[list[Observation], WorldStep]:
        """Apply the team's inputs for one step and record it.

        Args:
            inputs: Each robot's ``[a, omega]``, shape ``(N, 2)`` [m/s^2, rad/s]; saturated
                to the admissible box before integration.
            infos: Per robot, its controller's :class:`StepInfo` (nominal input, filter
                status, fallbacks, diagnostics and the plan it broadcasts, heard by its
                followers at the next step), or ``None`` for a robot driven otherwise
                (recorded: nominal input = its input, status ``NONE``, no plan).
            control_time: Each robot's control time for this step, shape ``(N,)`` [s]
                (``None``: zeros).

        Returns:
            ``(observations, info)``: every robot's observation after the step and what
            the step did.

        Raises:
            ValueError: for inputs or infos of the wrong shape or length.
            RuntimeError: before :meth:`reset`, or past the time limit.
        """
        self._check_ready()
        k, n = self._k, self.n_robots
        if k >= self.max_steps:
            raise RuntimeError(
                f"World: the time limit of {self.sim.duration} s ({self.max_steps} steps) is "
                "reached; reset() to start again"
            )
        u = np.asarray(inputs, dtype=float)
        if u.shape != (n, 2):
            raise ValueError(f"World.step: inputs must have shape ({n}, 2), got {u.shape}")
        if infos is not None and len(infos) != n:
            raise ValueError(f"World.step: infos must have {n} entries, got {len(infos)}")
        new_plans: list[Array | None] = [None] * n
        self._inputs[k] = u
        if infos is None:
            self._nominal[k] = u
        else:
            for i, info in enumerate(infos):
                if info is None:
                    self._nominal[k, i] = u[i]
                    continue
                self._nominal[k, i] = info.u_nominal
                self._status[k, i] = int(info.filter_status)
                self._fallbacks[k, i] = info.barrier_fallbacks
                new_plans[i] = info.plan
                for key, value in info.extra.items():
                    if key not in self._extras:
                        self._extras[key] = np.full((self.max_steps, n), np.nan)
                    self._extras[key][k, i] = value
        if control_time is not None:
            self._control_time[k] = control_time
        x = self._states[k]
        if self._faults is not None:
            self._inputs[k] = self._faults.actuate(self, k, self._inputs[k])
            self._faults.publish_plans(k, new_plans)
        self._inputs[k] = self.dynamics.saturate(x, self._inputs[k], self.sim.dt)
        self._states[k + 1] = self.dynamics.step(x, self._inputs[k], self.sim.dt)
        self._plans = new_plans
        self._k = k + 1
        self._move_obstacles()
        info = WorldStep(
            step=k + 1,
            t=(k + 1) * self.sim.dt,
            states=self._states[k + 1].copy(),
            inputs=self._inputs[k].copy(),
            settled=settled(self.scenario, self._states[k + 1], self.formation)
            if self._faults is None
            else self._faults.settled(self, k + 1),
            truncated=k + 1 >= self.max_steps,
        )
        return self.observe(), info

    def fail(self, index: int, mode: str = "stop") -> None:
        """Robot ``index`` fails from the current step on, exactly as a ``faults.failures``
        entry at this time makes it (docs/faults.md: its failure input, no broadcasts,
        perceived as an obstacle, its followers re-attached); :meth:`observe` builds the
        current step's observations again.

        Raises:
            RuntimeError: in a world without a ``faults:`` section (``faults: {}`` will
                do: it changes nothing else).
        """
        self._check_ready()
        if self._faults is None:
            raise RuntimeError("World.fail: the scenario needs a faults: section ({} will do)")
        self._faults.fail(int(index), self._k, mode)

    def failed(self) -> set[int]:
        """Indices of the robots failed now (empty without a ``faults:`` section)."""
        self._check_ready()
        return set() if self._faults is None else self._faults.failed(self._k)

    def _move_obstacles(self) -> None:
        """The obstacles and their velocities at the current step (moving ones only)."""
        if self._track is not None:
            self.obstacles = self._track.circles[self._k]
            self._obstacle_velocity = self._track.velocities[self._k]

    def trajectory(self) -> Trajectory:
        """The run recorded since the reset (copies; stepping on does not change it)."""
        self._check_ready()
        last = self._k
        return Trajectory(
            times=np.arange(last + 1) * self.sim.dt,
            states=self._states[: last + 1].copy(),
            inputs=self._inputs[:last].copy(),
            nominal_inputs=self._nominal[:last].copy(),
            filter_status=self._status[:last].copy(),
            control_time=self._control_time[:last].copy(),
            barrier_fallbacks=self._fallbacks[:last].copy(),
            extras={key: value[:last].copy() for key, value in self._extras.items()},
            obstacles=None if self._track is None else self._track.circles[: last + 1].copy(),
        )


__all__ = [
    "FilterStatus",
    "Trajectory",
    "World",
    "WorldStep",
    "goals_reached",
    "perceive",
    "perceived_obstacles",
    "perceived_robots",
    "perceived_walls",
    "robot_specs",
    "settled",
]
