"""Seeded generators a scenario may name: obstacle layouts (``layout``) and the
perturbation of starts and goals (``perturbation``), as validated data; the generators
themselves are :mod:`formula_mpc.scenarios.generators` and
:mod:`formula_mpc.scenarios.random_clutter`."""

from __future__ import annotations

from typing import Annotated, Literal, Self

from pydantic import Field, model_validator

from formula_mpc.scenarios.errors import invalid
from formula_mpc.scenarios.parts import Count, Frozen, NonNegative, Positive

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


class CorridorClutterLayout(Frozen):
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
                raise invalid(f"{field}: range [{lo}, {hi}] has min above max")
        attempts = (self.edge_count + self.clutter_count) * self.max_tries
        if attempts > MAX_LAYOUT_ATTEMPTS:
            raise invalid(
                f"max_tries: (edge_count + clutter_count) x max_tries = {attempts} attempts "
                f"exceeds {MAX_LAYOUT_ATTEMPTS}"
            )
        return self


class RandomClutterLayout(Frozen):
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
            raise invalid(f"radius: range [{lo}, {hi}] has min above max")
        attempts = self.count * self.max_tries * self.max_worlds
        if attempts > MAX_WORLD_ATTEMPTS:
            raise invalid(
                f"max_tries: count x max_tries x max_worlds = {attempts} attempts exceeds "
                f"{MAX_WORLD_ATTEMPTS}"
            )
        return self


Layout = Annotated[CorridorClutterLayout | RandomClutterLayout, Field(discriminator="kind")]
"""Every layout kind, told apart by ``kind``."""


class StartGoalPerturbation(Frozen):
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
