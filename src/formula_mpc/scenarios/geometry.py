"""Geometry that the layout generators share: the leader's path, the goal footprint,
segment distances and the packing bound.

Every function is pure; positions are in the world frame [m].
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np
from numpy.typing import NDArray

from formula_mpc.formation import rotation
from formula_mpc.scenarios.errors import ScenarioError
from formula_mpc.scenarios.schema import Scenario

Array = NDArray[np.float64]

DECIMALS = 3
"""Generated coordinates and radii are rounded to this many decimals of a metre (1 mm)."""


def leader_path(scenario: Scenario) -> tuple[Array, Array]:
    """Start and goal position of the single leader's straight path, each ``(2,)`` [m].

    Raises:
        ScenarioError: unless the scenario has exactly one leader.
    """
    leaders = [i for i, role in enumerate(scenario.roles()) if role == "leader"]
    if len(leaders) != 1:
        raise ScenarioError(
            f"{scenario.name}: a leader path needs exactly one leader, found {len(leaders)}"
        )
    goal = scenario.goals()[leaders[0]]
    assert goal is not None  # leaders have goals (validated)
    return scenario.start_states()[leaders[0], :2], goal


def segment_distance(points: Array, start: Array, end: Array) -> Array:
    """Distance from points ``(..., 2)`` to the segment ``start``-``end`` [m]; shape ``(...)``."""
    points = np.asarray(points, dtype=float)
    axis = end - start
    length_sq = float(axis @ axis)
    t = np.zeros(points.shape[:-1]) if length_sq == 0 else ((points - start) @ axis) / length_sq
    nearest = start + np.clip(t, 0.0, 1.0)[..., None] * axis
    return np.linalg.norm(points - nearest, axis=-1)


def goal_footprint(scenario: Scenario) -> Array:
    """Robot positions with the formation in its slots at the leader's goal, ``(N, 2)`` [m]."""
    start, goal = leader_path(scenario)
    heading = float(np.arctan2(*(goal - start)[::-1]))
    return goal + scenario.slots() @ rotation(np.asarray(heading)).T


def check_packing(
    scenario: Scenario, groups: Iterable[tuple[int, float]], min_gap: float, where: str
) -> None:
    """Refuse, before sampling, obstacle counts that cannot fit.

    Obstacles keep ``min_gap`` to each other and to the walls, so discs of radius ``r +
    min_gap / 2`` around them are disjoint and lie in the workspace shrunk by ``min_gap /
    2``; their total area (with the smallest radii) cannot exceed that area.

    Args:
        scenario: The scenario (its explicit obstacles count too).
        groups: ``(count, smallest radius)`` of each kind of generated obstacle.
        min_gap: Least surface gap between obstacles, and to the walls [m].
        where: Prefix of the error message.

    Raises:
        ScenarioError: when the obstacles cannot fit.
    """
    ws = scenario.workspace
    area = max(ws.x_max - ws.x_min - min_gap, 0.0) * max(ws.y_max - ws.y_min - min_gap, 0.0)
    half = min_gap / 2.0
    groups = list(groups)
    need = sum(count * np.pi * (r + half) ** 2 for count, r in groups)
    need += sum(np.pi * (o.r + half) ** 2 for o in scenario.obstacles)
    if need > area:
        raise ScenarioError(
            f"{where}: {sum(count for count, _ in groups)} obstacles with their gaps "
            f"need at least {need:.3g} m^2, the workspace has {area:.3g} m^2; lower the count "
            "or the radii"
        )


def fits(
    centre: Array,
    r: float,
    scenario: Scenario,
    placed: list[tuple[float, float, float]],
    min_gap: float,
    start_clearance: float,
    goal_clearance: float,
    starts: Array,
    goals: Array,
) -> bool:
    """Whether an obstacle of radius ``r`` at ``centre`` keeps ``min_gap`` to the walls and
    to every obstacle in ``placed``, ``start_clearance`` to every start footprint
    ``starts`` ``(N, 2)`` and ``goal_clearance`` to every goal footprint ``goals`` ``(N, 2)``
    [m]."""
    ws = scenario.workspace
    radius = scenario.robot.radius
    lo = np.array([ws.x_min, ws.y_min]) + r + min_gap
    hi = np.array([ws.x_max, ws.y_max]) - r - min_gap
    if np.any(centre < lo) or np.any(centre > hi):
        return False
    if np.min(np.linalg.norm(starts - centre, axis=1)) - r - radius < start_clearance:
        return False
    if np.min(np.linalg.norm(goals - centre, axis=1)) - r - radius < goal_clearance:
        return False
    if placed:
        others = np.array(placed)
        gaps = np.linalg.norm(others[:, :2] - centre, axis=1) - others[:, 2] - r
        if np.min(gaps) < min_gap:
            return False
    return True
