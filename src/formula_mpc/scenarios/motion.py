"""How an obstacle moves: the ``motion`` entry of a scenario's obstacle (docs/faults.md).

An obstacle without ``motion`` is static, exactly as before. A moving obstacle's ``x, y``
is where it is at ``t = 0``; its motion is one of

* ``constant-velocity``: ``velocity [vx, vy]``, bouncing off the workspace walls;
* ``waypoints``: ``points`` visited in order at ``speed`` from the start, then (``loop``)
  back to the start and round again, or stopped at the last point;
* ``random-walk``: ``speed`` along a heading that turns by a seeded Gaussian increment of
  standard deviation ``turn_rate_std * sqrt(dt)`` per step, bouncing off the walls; the
  draws come from the run's seed and the obstacle's index (:mod:`formula_mpc.obstacle_motion`).

Speeds are finite, non-negative and at most :data:`MAX_OBSTACLE_SPEED`; the cross-field
checks (waypoints inside the workspace, a moving circle inside the walls at its start) are
the scenario's (:mod:`formula_mpc.scenarios.schema`).
"""

from __future__ import annotations

import math
from typing import Annotated, Literal, Self

from pydantic import BaseModel, ConfigDict, Field, StrictBool, model_validator
from pydantic_core import PydanticCustomError

MAX_OBSTACLE_SPEED = 2.0
"""Fastest obstacle motion a scenario may ask for [m/s]."""
MAX_WAYPOINTS = 256
"""Most waypoints of one obstacle."""
MAX_TURN_RATE_STD = 20.0
"""Largest random-walk turn-rate intensity [rad/s^0.5]."""

_Finite = Annotated[float, Field(strict=True, allow_inf_nan=False)]
_Speed = Annotated[float, Field(strict=True, allow_inf_nan=False, ge=0, le=MAX_OBSTACLE_SPEED)]


class _Frozen(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class ConstantVelocity(_Frozen):
    """Straight motion at a fixed velocity, reflected at the walls."""

    kind: Literal["constant-velocity"]
    """Motion name."""
    velocity: tuple[_Finite, _Finite]
    """``[vx, vy]`` [m/s]; its norm is at most :data:`MAX_OBSTACLE_SPEED`."""

    @model_validator(mode="after")
    def _speed(self) -> Self:
        speed = math.hypot(*self.velocity)
        if speed > MAX_OBSTACLE_SPEED:
            raise PydanticCustomError(
                "scenario_invalid",
                "{detail}",
                {"detail": f"velocity: speed {speed:.6g} m/s exceeds {MAX_OBSTACLE_SPEED} m/s"},
            )
        return self

    @property
    def speed(self) -> float:
        """Norm of :attr:`velocity` [m/s]."""
        return math.hypot(*self.velocity)


class Waypoints(_Frozen):
    """A polyline from the start through ``points`` at constant speed."""

    kind: Literal["waypoints"]
    """Motion name."""
    points: tuple[tuple[_Finite, _Finite], ...] = Field(min_length=1, max_length=MAX_WAYPOINTS)
    """Points visited in order, ``[[x, y], ...]`` [m]."""
    speed: _Speed
    """Speed along the path [m/s]."""
    loop: StrictBool = False
    """After the last point, go back to the start and round again; ``false``: stop there."""


class RandomWalk(_Frozen):
    """Constant speed along a heading that diffuses (seeded), reflected at the walls."""

    kind: Literal["random-walk"]
    """Motion name."""
    speed: _Speed
    """Speed [m/s]."""
    turn_rate_std: Annotated[
        float, Field(strict=True, allow_inf_nan=False, ge=0, le=MAX_TURN_RATE_STD)
    ] = 1.0
    """Heading diffusion: the turn over a step ``dt`` is Gaussian with standard deviation
    ``turn_rate_std * sqrt(dt)`` [rad/s^0.5]."""
    heading: _Finite | None = None
    """Heading at ``t = 0`` [rad]; ``None``: drawn uniformly from the seed."""


Motion = Annotated[ConstantVelocity | Waypoints | RandomWalk, Field(discriminator="kind")]
"""Every motion kind, told apart by ``kind``."""


def top_speed(motion: ConstantVelocity | Waypoints | RandomWalk | None) -> float:
    """The fastest the obstacle moves, ``0`` for a static one [m/s]."""
    return 0.0 if motion is None else float(motion.speed)


__all__ = [
    "MAX_OBSTACLE_SPEED",
    "MAX_TURN_RATE_STD",
    "MAX_WAYPOINTS",
    "ConstantVelocity",
    "Motion",
    "RandomWalk",
    "Waypoints",
    "top_speed",
]
