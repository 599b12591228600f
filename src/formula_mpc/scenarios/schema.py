"""The scenario data model and its cross-field validation (SPEC part 8).

A scenario is plain data: the workspace, simulation settings, robot limits, the team
(roles, starts, goals, formation slots and the communication graph), circular obstacles,
optionally a seeded ``layout`` that generates more obstacles and a seeded
``perturbation`` of starts and goals (:mod:`formula_mpc.scenarios.generators`). Every
model is a frozen pydantic model that rejects unknown keys; every number must be finite.
Defaults of the simulation settings and robot limits come from
:class:`formula_mpc.config.SimConfig` and :class:`formula_mpc.config.RobotParams`, so a
file states only what it changes.

The parts a scenario is made of (workspace, robots, obstacles) are
:mod:`formula_mpc.scenarios.parts`; its seeded layouts and perturbation,
:mod:`formula_mpc.scenarios.layouts`. Errors never escape as multi-line pydantic reports:
:func:`scenario_from_dict` raises :class:`ScenarioError`
(:mod:`formula_mpc.scenarios.errors`) with a one-line message that names the file, the
field and the problem, for example ``paper-4.yaml: robots.2.slot: Field required``.
"""

from __future__ import annotations

from typing import Annotated, Any, Self

import numpy as np
from numpy.typing import NDArray
from pydantic import Field, ValidationError, model_validator

from formula_mpc.config import RobotParams, SimConfig
from formula_mpc.faults import Faults
from formula_mpc.formation import Formation, rotation
from formula_mpc.moved import moved_names
from formula_mpc.scenarios.errors import ScenarioError, format_validation_error, invalid
from formula_mpc.scenarios.layouts import Layout, StartGoalPerturbation
from formula_mpc.scenarios.parts import (
    MAX_OBSTACLES,
    ControllerChoice,
    Frozen,
    Name,
    NonNegative,
    Obstacle,
    Positive,
    RobotEntry,
    RobotLimits,
    Workspace,
)

Array = NDArray[np.float64]

MAX_STEPS = 1_000_000
"""Most simulation steps (duration / dt) a scenario may ask for."""
MAX_ROBOTS = 512
"""Most robots in one scenario (the validation checks every pair)."""
MIN_DT = 1e-4
"""Shortest control and integration step accepted [s]."""
MAX_DT = 1.0
"""Longest control and integration step accepted [s]."""
MAX_RUN_BYTES = 2 << 30
"""Largest memory estimate of one run accepted (:func:`run_bytes`) [bytes] (2 GiB)."""
BYTES_PER_ROBOT_STEP = 700
"""Memory one recorded (robot, step) takes: the trajectory arrays (about 80 bytes) and
its ``trajectory.csv`` row held as text and as bytes while the file is written [bytes]."""
BYTES_PER_PAIR_STEP = 32
"""Memory one (robot-robot or robot-obstacle pair, step) takes in the metrics' distance
tables: the distance and the difference vector it is computed from [bytes]."""

_SIM = SimConfig()


class Scenario(Frozen):
    """A complete scenario: world, team, obstacles and settings.

    Build one with :func:`formula_mpc.scenarios.load_scenario` (registered name or file),
    which also runs the ``layout`` generator; the result has explicit follower starts,
    explicit obstacles, ``layout = None`` and the ``seed`` recorded.
    """

    name: Name
    """Scenario name (a registered scenario's name equals its registry key)."""
    description: str = ""
    """One line for listings."""
    workspace: Workspace
    """Walls [m]."""
    dt: Annotated[float, Field(strict=True, allow_inf_nan=False, ge=MIN_DT, le=MAX_DT)] = _SIM.dt
    """Control and integration step, in [:data:`MIN_DT`, :data:`MAX_DT`] [s]."""
    duration: Positive = _SIM.duration
    """Simulated time [s]."""
    goal_tolerance: Positive = _SIM.goal_tolerance
    """A robot has reached its goal within this distance [m]."""
    safety_distance: NonNegative = _SIM.safety_distance
    """Required surface-to-surface clearance s [m]."""
    sensing_radius: Positive = _SIM.sensing_radius
    """Perception range, surface distance [m]."""
    robot: RobotLimits = RobotLimits()
    """Limits shared by every robot."""
    robots: tuple[RobotEntry, ...] = Field(min_length=1, max_length=MAX_ROBOTS)
    """The team; the order fixes robot indices everywhere."""
    obstacles: tuple[Obstacle, ...] = Field(default=(), max_length=MAX_OBSTACLES)
    """Circular obstacles (generated ones are appended by the layout)."""
    layout: Layout | None = None
    """Optional seeded obstacle generator; ``None`` once resolved."""
    perturbation: StartGoalPerturbation | None = None
    """Optional seeded offsets of starts and goals; ``None`` once resolved."""
    seed: Annotated[int, Field(strict=True, ge=0)] | None = None
    """Seed the layout and the perturbation were generated with (recorded, ignored
    without either)."""
    controller: ControllerChoice | None = None
    """The method and parameters of a recorded run; ``formula run`` uses it when no
    ``--controller`` is given, so a run folder's ``scenario.yaml`` replays the run."""
    faults: Faults | None = None
    """Sensing noise, message drop and delay, actuation faults and robot failures, all
    seeded (:mod:`formula_mpc.faults`; docs/faults.md); ``None``: a fault-free run."""

    @model_validator(mode="after")
    def _consistent(self) -> Self:
        _check_steps(self)
        _check_sizes(self)
        _check_team(self)
        _check_geometry(self)
        _check_start_speeds(self)
        _check_failures(self)
        return self

    # -- accessors ------------------------------------------------------------------

    @property
    def n_robots(self) -> int:
        """Number of robots ``N``."""
        return len(self.robots)

    def names(self) -> tuple[str, ...]:
        """Robot names in index order."""
        return tuple(r.name for r in self.robots)

    def roles(self) -> tuple[str, ...]:
        """``"leader"`` or ``"follower"`` per robot."""
        return tuple(r.role for r in self.robots)

    def robot_params(self) -> RobotParams:
        """The team's radius and limits."""
        return self.robot.to_params()

    def sim_config(self) -> SimConfig:
        """Step, duration, goal tolerance, safety distance and sensing radius."""
        return SimConfig(
            dt=self.dt,
            duration=self.duration,
            goal_tolerance=self.goal_tolerance,
            safety_distance=self.safety_distance,
            sensing_radius=self.sensing_radius,
        )

    def start_states(self) -> Array:
        """Start states ``[px, py, theta, v]``, shape ``(N, 4)``, follower defaults resolved."""
        return _start_states(self.robots)

    def goals(self) -> list[Array | None]:
        """Goal position, shape ``(2,)`` [m], per robot; ``None`` for followers."""
        return [None if r.goal is None else np.array(r.goal, dtype=float) for r in self.robots]

    def moving(self) -> bool:
        """Whether any obstacle has a ``motion``."""
        return any(o.motion is not None for o in self.obstacles)

    def obstacle_array(self) -> Array:
        """Obstacles as rows ``[x, y, r]``, shape ``(M, 3)`` [m] (moving ones where they are
        at ``t = 0``; their motion is :func:`formula_mpc.obstacle_motion.obstacle_tracks`)."""
        return np.array([[o.x, o.y, o.r] for o in self.obstacles], dtype=float).reshape(-1, 3)

    def slots(self) -> Array:
        """Formation slots in the leader's body frame, shape ``(N, 2)``; zeros for leaders [m]."""
        return np.array(
            [(0.0, 0.0) if r.slot is None else r.slot for r in self.robots], dtype=float
        ).reshape(-1, 2)

    def formation(self) -> Formation | None:
        """The formation over robot indices, or ``None`` when there are no followers.

        With followers there is exactly one leader and every robot is a member.
        """
        roles = self.roles()
        if "follower" not in roles:
            return None
        index = {r.name: i for i, r in enumerate(self.robots)}
        return Formation(
            slots=self.slots(),
            leader=roles.index("leader"),
            neighbors=tuple(tuple(index[n] for n in r.neighbors) for r in self.robots),
            hears_leader=tuple(r.hears_leader for r in self.robots),
            members=(True,) * self.n_robots,
        )

    def to_yaml_dict(self) -> dict[str, Any]:
        """The scenario as plain Python data, fully resolved, for ``scenario.yaml``.

        Starts are explicit ``[px, py, theta, v]``, every setting is written, ``seed`` is
        recorded, and ``Scenario.model_validate`` of the result equals a resolved scenario.

        Raises:
            ScenarioError: if the layout has not been generated yet (use ``load_scenario``).
        """
        for what, section in (("layout", self.layout), ("perturbation", self.perturbation)):
            if section is not None:
                raise ScenarioError(
                    f"{self.name}: {what} {section.kind!r} is not resolved; build the scenario "
                    "with load_scenario(..., seed=...) before writing it"
                )
        document = self.model_dump(
            mode="json", exclude_none=True, exclude={"layout", "perturbation"}
        )
        starts = self.start_states()
        for entry, start in zip(document["robots"], starts, strict=True):
            entry["start"] = [float(v) for v in start]
        document["seed"] = self.seed
        return document


# -- cross-field checks (run by Scenario's validator) -------------------------------


def _start_states(robots: tuple[RobotEntry, ...]) -> Array:
    """Start states with defaults: v = 0, followers in slot around the leader's start."""
    starts = np.zeros((len(robots), 4))
    leader_start = next(
        (np.array(r.start, dtype=float) for r in robots if r.role == "leader" and r.start), None
    )
    for i, r in enumerate(robots):
        if r.start is not None:
            starts[i, : len(r.start)] = r.start
        elif leader_start is not None and r.slot is not None:
            theta = float(leader_start[2])
            starts[i, :2] = leader_start[:2] + rotation(np.asarray(theta)) @ np.array(r.slot)
            starts[i, 2] = theta
    return starts


def _check_steps(s: Scenario) -> None:
    steps = s.duration / s.dt
    if steps < 1.0 - 1e-9:
        raise invalid(f"duration: {s.duration} s is shorter than one step dt = {s.dt} s")
    if steps > MAX_STEPS:
        raise invalid(
            f"duration: {s.duration} s / dt {s.dt} s = {steps:.3g} steps exceeds {MAX_STEPS}"
        )


def run_bytes(n_robots: int, n_obstacles: int, n_steps: int) -> int:
    """Memory estimate of one run of ``n_robots`` among ``n_obstacles`` over ``n_steps``
    steps: the recording (:data:`BYTES_PER_ROBOT_STEP` per robot and state) and the
    metrics' distance tables (:data:`BYTES_PER_PAIR_STEP` per robot pair or robot-obstacle
    pair and state) [bytes]."""
    pairs = n_robots * (n_robots - 1) // 2 + n_robots * n_obstacles
    return (n_steps + 1) * (n_robots * BYTES_PER_ROBOT_STEP + pairs * BYTES_PER_PAIR_STEP)


def _check_sizes(s: Scenario) -> None:
    """Bounds checked before any work: the obstacle count with the layout's obstacles
    included (refused before generating them), and the run's memory estimate."""
    generated = 0 if s.layout is None else s.layout.n_obstacles
    steps = round(s.duration / s.dt)
    need = run_bytes(s.n_robots, len(s.obstacles) + generated, steps)
    if need > MAX_RUN_BYTES:
        raise invalid(
            f"duration: {s.n_robots} robots x {steps} steps (with "
            f"{len(s.obstacles) + generated} obstacles) would take about {need / 2**30:.3g} "
            f"GiB, above the {MAX_RUN_BYTES / 2**30:.3g} GiB limit; shorten the duration, "
            "lengthen dt or use fewer robots or obstacles"
        )
    if len(s.obstacles) + generated > MAX_OBSTACLES:
        raise invalid(
            f"layout: {len(s.obstacles)} obstacles + {generated} generated exceed "
            f"{MAX_OBSTACLES} obstacles"
        )


def _check_team(s: Scenario) -> None:
    robots = s.robots
    seen: set[str] = set()
    for r in robots:
        if r.name in seen:
            raise invalid(f"robots: names must be unique, {r.name!r} appears twice")
        seen.add(r.name)
    roles = [r.role for r in robots]
    leaders = [i for i, role in enumerate(roles) if role == "leader"]
    has_followers = "follower" in roles
    if not leaders:
        raise invalid("robots: the team needs a leader")
    if has_followers and len(leaders) != 1:
        names = ", ".join(repr(robots[i].name) for i in leaders)
        raise invalid(f"robots: a team with followers needs exactly one leader, found {names}")
    for i, r in enumerate(robots):
        where = f"robots.{i}"
        if r.role == "leader":
            if r.goal is None:
                raise invalid(f"{where}.goal: leader {r.name!r} needs a goal")
            if r.start is None:
                raise invalid(f"{where}.start: leader {r.name!r} needs a start")
            if r.slot is not None and any(v != 0.0 for v in r.slot):
                raise invalid(f"{where}.slot: the leader's slot is the origin, got {list(r.slot)}")
            if r.neighbors:
                raise invalid(f"{where}.neighbors: leader {r.name!r} follows its path, not robots")
            if r.hears_leader:
                raise invalid(f"{where}.hears_leader: only followers hear the leader")
            continue
        if r.goal is not None:
            raise invalid(f"{where}.goal: follower {r.name!r} must not have a goal")
        if r.slot is None:
            raise invalid(f"{where}.slot: follower {r.name!r} needs a slot")
        if len(set(r.neighbors)) != len(r.neighbors):
            raise invalid(f"{where}.neighbors: {list(r.neighbors)} lists a robot twice")
        for n in r.neighbors:
            if n == r.name:
                raise invalid(f"{where}.neighbors: follower {r.name!r} lists itself")
            if n not in seen:
                raise invalid(f"{where}.neighbors: unknown robot {n!r}")
        if not r.neighbors and not r.hears_leader:
            raise invalid(
                f"{where}: follower {r.name!r} hears nobody; give it neighbors or hears_leader"
            )
    if has_followers:
        _check_anchored(robots, leaders[0])


def _check_anchored(robots: tuple[RobotEntry, ...], leader: int) -> None:
    """Every follower must reach the leader through the robots it hears."""
    index = {r.name: i for i, r in enumerate(robots)}
    heard = [
        {index[n] for n in r.neighbors} | ({leader} if r.hears_leader else set()) for r in robots
    ]
    anchored = {leader}
    changed = True
    while changed:
        changed = False
        for i in range(len(robots)):
            if i not in anchored and heard[i] & anchored:
                anchored.add(i)
                changed = True
    for i, r in enumerate(robots):
        if i not in anchored:
            raise invalid(
                f"robots.{i}.neighbors: follower {r.name!r} has no chain of heard robots to the "
                f"leader {robots[leader].name!r}"
            )


def _check_start_speeds(s: Scenario) -> None:
    """A start speed outside ``[v_min, v_max]`` is a state the robot cannot be in (the
    integrator would clip it in one step, a jump the metrics cannot see)."""
    lo, hi = s.robot.v_min, s.robot.v_max
    for i, r in enumerate(s.robots):
        if r.start is not None and len(r.start) == 4 and not lo <= r.start[3] <= hi:
            raise invalid(
                f"robots.{i}.start: speed {r.start[3]} m/s of {r.name!r} is outside the "
                f"robot's limits [{lo}, {hi}] m/s"
            )


def _check_geometry(s: Scenario) -> None:
    radius = s.robot.radius
    clearance = s.safety_distance
    ws = s.workspace
    for i, o in enumerate(s.obstacles):
        if not ws.contains(np.array([o.x, o.y])):
            raise invalid(f"obstacles.{i}: centre ({o.x}, {o.y}) lies outside the workspace")
        _check_motion(i, o, ws)
    starts = _start_states(s.robots)
    for i, r in enumerate(s.robots):
        what = "start" if r.start is not None else "start (default: leader start + slot)"
        if not ws.contains(starts[i], margin=radius):
            raise invalid(
                f"robots.{i}.start: {what} ({starts[i, 0]:.3f}, {starts[i, 1]:.3f}) of "
                f"{r.name!r} puts its footprint outside the workspace"
            )
        if r.goal is not None and not ws.contains(np.array(r.goal), margin=radius):
            raise invalid(
                f"robots.{i}.goal: goal {list(r.goal)} of {r.name!r} puts its footprint outside "
                "the workspace"
            )
    positions = starts[:, :2]
    centre = np.linalg.norm(positions[:, None, :] - positions[None, :, :], axis=-1)
    np.fill_diagonal(centre, np.inf)
    need = 2.0 * radius + clearance
    if np.any(centre < need):
        i, j = sorted(np.unravel_index(int(np.argmin(centre)), centre.shape))
        raise invalid(
            f"robots.{j}.start: {s.robots[j].name!r} overlaps {s.robots[i].name!r}: centre "
            f"distance {centre[i, j]:.3f} m < 2 radius + safety_distance = {need:.3f} m"
        )
    obstacles = s.obstacle_array()
    if len(obstacles):
        surface = (
            np.linalg.norm(positions[:, None, :] - obstacles[None, :, :2], axis=-1)
            - obstacles[None, :, 2]
            - radius
        )
        if np.any(surface < clearance):
            i, k = np.unravel_index(int(np.argmin(surface)), surface.shape)
            raise invalid(
                f"robots.{i}.start: {s.robots[i].name!r} is {surface[i, k]:.3f} m from "
                f"obstacles.{k}, below safety_distance {clearance} m"
            )


def _check_motion(index: int, obstacle: Obstacle, ws: Workspace) -> None:
    """A moving circle starts inside the walls (it bounces off them, or its path must
    stay inside): a waypoint's circle lies inside the workspace."""
    motion = obstacle.motion
    if motion is None:
        return
    where = f"obstacles.{index}"
    if not ws.contains(np.array([obstacle.x, obstacle.y]), margin=obstacle.r):
        raise invalid(
            f"{where}: moving obstacle at ({obstacle.x}, {obstacle.y}) with radius {obstacle.r} "
            "crosses a wall; a moving circle must start inside the workspace"
        )
    if motion.kind == "waypoints":
        for k, point in enumerate(motion.points):
            if not ws.contains(np.array(point), margin=obstacle.r):
                raise invalid(
                    f"{where}.motion.points.{k}: {list(point)} puts the circle of radius "
                    f"{obstacle.r} outside the workspace"
                )


# -- validation entry point --------------------------------------------------------


def _check_failures(s: Scenario) -> None:
    """Every failing robot is one of the team."""
    if s.faults is None:
        return
    names = set(s.names())
    for k, failure in enumerate(s.faults.failures):
        if failure.robot not in names:
            raise invalid(
                f"faults.failures.{k}.robot: no robot named {failure.robot!r} in the team"
            )


def scenario_from_dict(data: Any, source: str = "<scenario>") -> Scenario:
    """Validate plain data as a :class:`Scenario`.

    Raises:
        ScenarioError: with a one-line message naming ``source`` and the field.
    """
    if not isinstance(data, dict):
        raise ScenarioError(
            f"{source}: top level must be a mapping of scenario fields, got {type(data).__name__}"
        )
    try:
        return Scenario.model_validate(data)
    except ValidationError as exc:
        raise ScenarioError(format_validation_error(exc, source)) from None


__getattr__ = moved_names(
    __name__,
    {
        "formula_mpc.scenarios.layouts": (
            "CorridorClutterLayout",
            "RandomClutterLayout",
            "MAX_LAYOUT_ATTEMPTS",
            "MAX_TRIES",
            "MAX_WORLDS",
            "MAX_WORLD_ATTEMPTS",
        ),
        "formula_mpc.scenarios.parts": ("Finite", "Count"),
    },
)
