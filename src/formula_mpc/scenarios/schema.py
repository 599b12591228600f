"""The scenario data model and its cross-field validation (SPEC part 8).

A scenario is plain data: the workspace, simulation settings, robot limits, the team
(roles, starts, goals, formation slots and the communication graph), circular obstacles,
optionally a seeded ``layout`` that generates more obstacles and a seeded
``perturbation`` of starts and goals (:mod:`formula_mpc.scenarios.generators`). Every
model is a frozen pydantic model that rejects unknown keys; every number must be finite.
Defaults of the simulation settings and robot limits come from
:class:`formula_mpc.config.SimConfig` and :class:`formula_mpc.config.RobotParams`, so a
file states only what it changes.

Errors never escape as multi-line pydantic reports: :func:`scenario_from_dict` raises
:class:`ScenarioError` with a one-line message that names the file, the field and the
problem, for example ``paper-4.yaml: robots.2.slot: Field required``.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal, Self

import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field, StrictBool, ValidationError, model_validator
from pydantic_core import PydanticCustomError

from formula_mpc.config import RobotParams, SimConfig
from formula_mpc.config.core import describe
from formula_mpc.errors import InputError
from formula_mpc.faults import Faults
from formula_mpc.formation import Formation, rotation
from formula_mpc.scenarios.motion import Motion

Array = NDArray[np.float64]

MAX_STEPS = 1_000_000
"""Most simulation steps (duration / dt) a scenario may ask for."""
MAX_ROBOTS = 512
"""Most robots in one scenario (the validation checks every pair)."""
MAX_OBSTACLES = 2_000
"""Most obstacles in one scenario, explicit and generated together (the perception of
every robot at every step checks each one)."""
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
MAX_LAYOUT_ATTEMPTS = 100_000
"""Most rejection-sampling attempts a layout may ask for, ``(edge_count +
clutter_count) x max_tries`` [1]."""
MAX_TRIES = 10_000
"""Most rejection-sampling attempts per obstacle (``max_tries``) [1]."""
MAX_WORLDS = 1_000
"""Most worlds a random layout may draw before it gives up (``max_worlds``) [1]."""
MAX_WORLD_ATTEMPTS = 1_000_000
"""Most rejection-sampling attempts a random layout may ask for, ``count x max_tries x
max_worlds`` [1]."""

_SIM = SimConfig()
_ROBOT = RobotParams()

Finite = Annotated[float, Field(strict=True, allow_inf_nan=False)]
"""A finite real number; ints are accepted, strings and booleans are not."""
Positive = Annotated[float, Field(strict=True, allow_inf_nan=False, gt=0)]
"""A finite number > 0."""
NonNegative = Annotated[float, Field(strict=True, allow_inf_nan=False, ge=0)]
"""A finite number >= 0."""
Name = Annotated[str, Field(strict=True, pattern=r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")]
"""A short identifier: letters, digits, ``_ . -``; at most 64 characters."""
Count = Annotated[int, Field(strict=True, ge=0, le=MAX_OBSTACLES)]
"""A non-negative count."""


class ScenarioError(InputError):
    """An invalid scenario file or definition; the message is one line."""

    def __init__(self, message: str) -> None:
        super().__init__(" ".join(str(message).split()))


def _invalid(message: str) -> PydanticCustomError:
    """A validation error whose message is ``message`` verbatim (field path first)."""
    return PydanticCustomError("scenario_invalid", "{detail}", {"detail": message})


def format_validation_error(exc: ValidationError, source: str) -> str:
    """One line from a pydantic error: source, dotted location and message of the first error.

    Args:
        exc: The validation error.
        source: What was validated, usually the file name (``paper-4.yaml``).

    Returns:
        For example ``paper-4.yaml: robots.2.slot: Field required (+1 more)``.
    """
    errors = exc.errors(include_url=False, include_input=True)
    if not errors:
        return f"{source}: invalid scenario"
    first = errors[0]
    location = ".".join(str(part) for part in first["loc"])
    message = " ".join(str(first["msg"]).split())
    if first["type"] == "finite_number":
        message += f", got {describe(first.get('input'))}"
    line = f"{source}: {location}: {message}" if location else f"{source}: {message}"
    if len(errors) > 1:
        line += f" (+{len(errors) - 1} more)"
    return line


class _Frozen(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class Workspace(_Frozen):
    """Axis-aligned rectangle the robots must stay in; its edges are walls."""

    x_min: Finite
    """Left wall [m]."""
    x_max: Finite
    """Right wall [m]."""
    y_min: Finite
    """Bottom wall [m]."""
    y_max: Finite
    """Top wall [m]."""
    walls: StrictBool = True
    """Whether the edges are walls: the safety filters keep every footprint inside, and a
    run that leaves the workspace fails (``success``); ``false`` lets robots leave (exits
    are still counted in ``workspace_exits``)."""

    @model_validator(mode="after")
    def _ordered(self) -> Self:
        for lo, hi in (("x_min", "x_max"), ("y_min", "y_max")):
            if not getattr(self, lo) < getattr(self, hi):
                raise _invalid(f"{lo} must be below {hi}")
        return self

    def contains(self, point: Array, margin: float = 0.0) -> bool:
        """Whether ``point`` (shape ``(2,)``) is at least ``margin`` inside every wall [m]."""
        x, y = float(point[0]), float(point[1])
        return (
            self.x_min + margin <= x <= self.x_max - margin
            and self.y_min + margin <= y <= self.y_max - margin
        )


class RobotLimits(_Frozen):
    """Geometry and actuation limits shared by the team; mirrors :class:`RobotParams`."""

    radius: Finite = _ROBOT.radius
    """Footprint radius [m]."""
    v_min: Finite = _ROBOT.v_min
    """Lowest forward speed [m/s]."""
    v_max: Finite = _ROBOT.v_max
    """Highest forward speed [m/s]."""
    a_min: Finite = _ROBOT.a_min
    """Strongest braking acceleration [m/s^2]."""
    a_max: Finite = _ROBOT.a_max
    """Strongest forward acceleration [m/s^2]."""
    omega_min: Finite = _ROBOT.omega_min
    """Fastest clockwise turn rate [rad/s]."""
    omega_max: Finite = _ROBOT.omega_max
    """Fastest counter-clockwise turn rate [rad/s]."""

    @model_validator(mode="after")
    def _physical(self) -> Self:
        try:
            self.to_params()
        except ValueError as exc:
            raise _invalid(str(exc)) from None
        return self

    def to_params(self) -> RobotParams:
        """The limits as the library's :class:`RobotParams` (validated there)."""
        return RobotParams(**self.model_dump())


class RobotEntry(_Frozen):
    """One robot of the team."""

    name: Name
    """Unique name, used in messages and plots."""
    role: Literal["leader", "follower"]
    """A leader tracks its straight path to ``goal``; a follower keeps its ``slot``."""
    start: tuple[Finite, ...] | None = None
    """``[px, py, theta]`` or ``[px, py, theta, v]`` [m, m, rad, m/s]; ``v`` defaults to 0.
    Required for leaders; a follower's default is its slot around the leader's start,
    with the leader's heading and ``v = 0``."""
    goal: tuple[Finite, Finite] | None = None
    """End of a leader's straight path, ``[px, py]`` [m]; followers have none."""
    slot: tuple[Finite, Finite] | None = None
    """Desired position relative to the leader in the leader's body frame, ``[forward,
    left]`` [m]; required for followers, the origin (or omitted) for the leader."""
    hears_leader: StrictBool = False
    """Whether this follower receives the leader's state (paper ``s_i``)."""
    neighbors: tuple[Name, ...] = ()
    """Robots whose states this follower receives (paper ``c_ij = 1``)."""

    @model_validator(mode="after")
    def _start_length(self) -> Self:
        if self.start is not None and len(self.start) not in (3, 4):
            raise _invalid(
                f"start: expected [px, py, theta] or [px, py, theta, v], got {len(self.start)} "
                "numbers"
            )
        return self


class Obstacle(_Frozen):
    """A circular obstacle, static or moving (:mod:`formula_mpc.scenarios.motion`)."""

    x: Finite
    """Centre abscissa (of a moving obstacle: at ``t = 0``) [m]."""
    y: Finite
    """Centre ordinate (of a moving obstacle: at ``t = 0``) [m]."""
    r: Positive
    """Radius [m]."""
    motion: Motion | None = None
    """How it moves; ``None`` (omitted): static."""


class CorridorClutterLayout(_Frozen):
    """Seeded obstacles around a free corridor on the leader's straight path.

    See :func:`formula_mpc.scenarios.generators.corridor_clutter`. Distances between
    obstacles and walls are surface to surface.
    """

    kind: Literal["corridor-clutter"]
    """Generator name."""
    corridor_half_width: Positive
    """No obstacle surface lies closer than this to the leader's path [m]."""
    edge_count: Count
    """Obstacles placed just outside the corridor, alternating sides along the path."""
    edge_gap: tuple[NonNegative, NonNegative] = (0.0, 0.4)
    """Range of an edge obstacle's surface distance beyond the corridor edge [m]."""
    edge_radius: tuple[Positive, Positive] = (0.15, 0.35)
    """Range of the edge obstacles' radii [m]."""
    clutter_count: Count = 0
    """Obstacles placed uniformly anywhere else."""
    clutter_radius: tuple[Positive, Positive] = (0.15, 0.35)
    """Range of the clutter obstacles' radii [m]."""
    start_clearance: NonNegative = 0.6
    """Least distance from an obstacle to any robot's start footprint [m]."""
    goal_clearance: NonNegative = 0.6
    """Least distance from an obstacle to any robot's footprint in formation at the goal [m]."""
    gap_margin: NonNegative = 0.05
    """Obstacle-obstacle and obstacle-wall gaps are at least
    ``2 radius + 2 safety_distance + gap_margin``, so a robot fits through every gap [m]."""
    max_tries: Annotated[int, Field(strict=True, ge=1, le=MAX_TRIES)] = 2000
    """Rejection-sampling attempts per obstacle before the generator gives up."""

    @property
    def n_obstacles(self) -> int:
        """Obstacles the layout generates."""
        return self.edge_count + self.clutter_count

    @model_validator(mode="after")
    def _ranges(self) -> Self:
        for field in ("edge_gap", "edge_radius", "clutter_radius"):
            lo, hi = getattr(self, field)
            if lo > hi:
                raise _invalid(f"{field}: range [{lo}, {hi}] has min above max")
        attempts = (self.edge_count + self.clutter_count) * self.max_tries
        if attempts > MAX_LAYOUT_ATTEMPTS:
            raise _invalid(
                f"max_tries: (edge_count + clutter_count) x max_tries = {attempts} attempts "
                f"exceeds {MAX_LAYOUT_ATTEMPTS}"
            )
        return self


class ControllerChoice(_Frozen):
    """The method a run used, with every parameter value (written into ``scenario.yaml``)."""

    name: str
    """Registered method name."""
    params: dict[str, Any] = Field(default_factory=dict)
    """Parameter groups of the method, e.g. ``{"safety": {"alpha1": 2.0}}``."""


class RandomClutterLayout(_Frozen):
    """Seeded obstacles anywhere in the workspace, on the leader's path too, in worlds
    checked to be passable by the compressed team.

    See :func:`formula_mpc.scenarios.random_clutter.random_clutter`. Distances between
    obstacles and walls are surface to surface.
    """

    kind: Literal["random-clutter"]
    """Generator name."""
    count: Count
    """Obstacles placed uniformly over the workspace."""
    radius: tuple[Positive, Positive] = (0.15, 0.35)
    """Range of the obstacles' radii [m]."""
    passage_half_width: Positive
    """Half-width of the compressed team: every world has a path from the leader's start
    to its goal along which no obstacle surface or wall comes closer than this [m]."""
    start_clearance: NonNegative = 0.6
    """Least distance from an obstacle to any robot's start footprint [m]."""
    goal_clearance: NonNegative = 0.6
    """Least distance from an obstacle to any robot's footprint in formation at the goal [m]."""
    gap_margin: NonNegative = 0.05
    """Obstacle-obstacle and obstacle-wall gaps are at least
    ``2 radius + 2 safety_distance + gap_margin``, so a robot fits through every gap [m]."""
    max_tries: Annotated[int, Field(strict=True, ge=1, le=MAX_TRIES)] = 300
    """Rejection-sampling attempts per obstacle before the world is drawn again."""
    max_worlds: Annotated[int, Field(strict=True, ge=1, le=MAX_WORLDS)] = 100
    """Worlds drawn before the generator gives up (a world is drawn again when an
    obstacle cannot be placed or the team has no passage)."""

    @property
    def n_obstacles(self) -> int:
        """Obstacles the layout generates."""
        return self.count

    @model_validator(mode="after")
    def _ranges(self) -> Self:
        lo, hi = self.radius
        if lo > hi:
            raise _invalid(f"radius: range [{lo}, {hi}] has min above max")
        attempts = self.count * self.max_tries * self.max_worlds
        if attempts > MAX_WORLD_ATTEMPTS:
            raise _invalid(
                f"max_tries: count x max_tries x max_worlds = {attempts} attempts exceeds "
                f"{MAX_WORLD_ATTEMPTS}"
            )
        return self


Layout = Annotated[CorridorClutterLayout | RandomClutterLayout, Field(discriminator="kind")]
"""Every layout kind, told apart by ``kind``."""


class StartGoalPerturbation(_Frozen):
    """Seeded small offsets of every start and goal: the perturbed variants of a scenario.

    See :func:`formula_mpc.scenarios.generators.perturb_starts_goals`. Seed 0 leaves the
    scenario exactly as written (for example exactly symmetric).
    """

    kind: Literal["start-goal"]
    """Perturbation name."""
    position: NonNegative = 0.05
    """Largest offset of a start or goal position (uniform in a disc) [m]."""
    heading: NonNegative = 0.05235987755982988
    """Largest offset of a start heading (uniform; 3 degrees) [rad]."""


class Scenario(_Frozen):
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
        raise _invalid(f"duration: {s.duration} s is shorter than one step dt = {s.dt} s")
    if steps > MAX_STEPS:
        raise _invalid(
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
        raise _invalid(
            f"duration: {s.n_robots} robots x {steps} steps (with "
            f"{len(s.obstacles) + generated} obstacles) would take about {need / 2**30:.3g} "
            f"GiB, above the {MAX_RUN_BYTES / 2**30:.3g} GiB limit; shorten the duration, "
            "lengthen dt or use fewer robots or obstacles"
        )
    if len(s.obstacles) + generated > MAX_OBSTACLES:
        raise _invalid(
            f"layout: {len(s.obstacles)} obstacles + {generated} generated exceed "
            f"{MAX_OBSTACLES} obstacles"
        )


def _check_team(s: Scenario) -> None:
    robots = s.robots
    seen: set[str] = set()
    for r in robots:
        if r.name in seen:
            raise _invalid(f"robots: names must be unique, {r.name!r} appears twice")
        seen.add(r.name)
    roles = [r.role for r in robots]
    leaders = [i for i, role in enumerate(roles) if role == "leader"]
    has_followers = "follower" in roles
    if not leaders:
        raise _invalid("robots: the team needs a leader")
    if has_followers and len(leaders) != 1:
        names = ", ".join(repr(robots[i].name) for i in leaders)
        raise _invalid(f"robots: a team with followers needs exactly one leader, found {names}")
    for i, r in enumerate(robots):
        where = f"robots.{i}"
        if r.role == "leader":
            if r.goal is None:
                raise _invalid(f"{where}.goal: leader {r.name!r} needs a goal")
            if r.start is None:
                raise _invalid(f"{where}.start: leader {r.name!r} needs a start")
            if r.slot is not None and any(v != 0.0 for v in r.slot):
                raise _invalid(f"{where}.slot: the leader's slot is the origin, got {list(r.slot)}")
            if r.neighbors:
                raise _invalid(f"{where}.neighbors: leader {r.name!r} follows its path, not robots")
            if r.hears_leader:
                raise _invalid(f"{where}.hears_leader: only followers hear the leader")
            continue
        if r.goal is not None:
            raise _invalid(f"{where}.goal: follower {r.name!r} must not have a goal")
        if r.slot is None:
            raise _invalid(f"{where}.slot: follower {r.name!r} needs a slot")
        if len(set(r.neighbors)) != len(r.neighbors):
            raise _invalid(f"{where}.neighbors: {list(r.neighbors)} lists a robot twice")
        for n in r.neighbors:
            if n == r.name:
                raise _invalid(f"{where}.neighbors: follower {r.name!r} lists itself")
            if n not in seen:
                raise _invalid(f"{where}.neighbors: unknown robot {n!r}")
        if not r.neighbors and not r.hears_leader:
            raise _invalid(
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
            raise _invalid(
                f"robots.{i}.neighbors: follower {r.name!r} has no chain of heard robots to the "
                f"leader {robots[leader].name!r}"
            )


def _check_start_speeds(s: Scenario) -> None:
    """A start speed outside ``[v_min, v_max]`` is a state the robot cannot be in (the
    integrator would clip it in one step, a jump the metrics cannot see)."""
    lo, hi = s.robot.v_min, s.robot.v_max
    for i, r in enumerate(s.robots):
        if r.start is not None and len(r.start) == 4 and not lo <= r.start[3] <= hi:
            raise _invalid(
                f"robots.{i}.start: speed {r.start[3]} m/s of {r.name!r} is outside the "
                f"robot's limits [{lo}, {hi}] m/s"
            )


def _check_geometry(s: Scenario) -> None:
    radius = s.robot.radius
    clearance = s.safety_distance
    ws = s.workspace
    for i, o in enumerate(s.obstacles):
        if not ws.contains(np.array([o.x, o.y])):
            raise _invalid(f"obstacles.{i}: centre ({o.x}, {o.y}) lies outside the workspace")
        _check_motion(i, o, ws)
    starts = _start_states(s.robots)
    for i, r in enumerate(s.robots):
        what = "start" if r.start is not None else "start (default: leader start + slot)"
        if not ws.contains(starts[i], margin=radius):
            raise _invalid(
                f"robots.{i}.start: {what} ({starts[i, 0]:.3f}, {starts[i, 1]:.3f}) of "
                f"{r.name!r} puts its footprint outside the workspace"
            )
        if r.goal is not None and not ws.contains(np.array(r.goal), margin=radius):
            raise _invalid(
                f"robots.{i}.goal: goal {list(r.goal)} of {r.name!r} puts its footprint outside "
                "the workspace"
            )
    positions = starts[:, :2]
    centre = np.linalg.norm(positions[:, None, :] - positions[None, :, :], axis=-1)
    np.fill_diagonal(centre, np.inf)
    need = 2.0 * radius + clearance
    if np.any(centre < need):
        i, j = sorted(np.unravel_index(int(np.argmin(centre)), centre.shape))
        raise _invalid(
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
            raise _invalid(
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
        raise _invalid(
            f"{where}: moving obstacle at ({obstacle.x}, {obstacle.y}) with radius {obstacle.r} "
            "crosses a wall; a moving circle must start inside the workspace"
        )
    if motion.kind == "waypoints":
        for k, point in enumerate(motion.points):
            if not ws.contains(np.array(point), margin=obstacle.r):
                raise _invalid(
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
            raise _invalid(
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
