"""The parts a scenario is made of: field types, the workspace, the robots' limits and
entries, obstacles and the recorded controller choice (frozen pydantic models that reject
unknown keys; every number must be finite)."""

from __future__ import annotations

from typing import Annotated, Any, Literal, Self

import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field, StrictBool, model_validator

from formula_mpc.config import RobotParams
from formula_mpc.scenarios.errors import invalid
from formula_mpc.scenarios.motion import Motion

Array = NDArray[np.float64]

MAX_OBSTACLES = 2_000
"""Most obstacles in one scenario, explicit and generated together (the perception of
every robot at every step checks each one)."""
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


class Frozen(BaseModel):
    """Base of every scenario model: immutable, unknown keys rejected."""

    model_config = ConfigDict(extra="forbid", frozen=True)


class Workspace(Frozen):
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
                raise invalid(f"{lo} must be below {hi}")
        return self

    def contains(self, point: Array, margin: float = 0.0) -> bool:
        """Whether ``point`` (shape ``(2,)``) is at least ``margin`` inside every wall [m]."""
        x, y = float(point[0]), float(point[1])
        return (
            self.x_min + margin <= x <= self.x_max - margin
            and self.y_min + margin <= y <= self.y_max - margin
        )


class RobotLimits(Frozen):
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
            raise invalid(str(exc)) from None
        return self

    def to_params(self) -> RobotParams:
        """The limits as the library's :class:`RobotParams` (validated there)."""
        return RobotParams(**self.model_dump())


class RobotEntry(Frozen):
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
            raise invalid(
                f"start: expected [px, py, theta] or [px, py, theta, v], got {len(self.start)} "
                "numbers"
            )
        return self


class Obstacle(Frozen):
    """A circular obstacle, static or moving (:mod:`formula_mpc.scenarios.motion`)."""

    x: Finite
    """Centre abscissa (of a moving obstacle: at ``t = 0``) [m]."""
    y: Finite
    """Centre ordinate (of a moving obstacle: at ``t = 0``) [m]."""
    r: Positive
    """Radius [m]."""
    motion: Motion | None = None
    """How it moves; ``None`` (omitted): static."""


class ControllerChoice(Frozen):
    """The method a run used, with every parameter value (written into ``scenario.yaml``)."""

    name: str
    """Registered method name."""
    params: dict[str, Any] = Field(default_factory=dict)
    """Parameter groups of the method, e.g. ``{"safety": {"alpha1": 2.0}}``."""
