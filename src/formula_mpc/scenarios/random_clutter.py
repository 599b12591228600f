"""The ``random-clutter`` layout: obstacles anywhere, in worlds the team can pass.

Like the paper's experiments (IV-A), obstacles are placed at random over the whole
workspace, on the leader's straight path too, so the leader meets obstacles and the team
must split, compress or detour. The generator draws a world of ``count`` obstacles by
rejection sampling (radius uniform in ``radius``; centre uniform in the workspace), each
keeping ``start_clearance`` from every start footprint, ``goal_clearance`` from every
footprint in formation at the goal, and a gap of at least ``2 radius + 2 safety_distance
+ gap_margin`` to every other obstacle and to the walls, so one robot fits through every
gap. It then checks that the world is solvable for the team (:func:`passage`): a disc of
radius ``passage_half_width``, the half-width of the compressed formation, must find a
path from the leader's start to its goal. A world that fails either step is drawn again,
up to ``max_worlds`` times.

The random numbers come from ``numpy.random.default_rng([seed, RANDOM_WORLD_STREAM])``:
the same seed gives the same world on every machine, and no random world shares its
numbers with a ``corridor-clutter`` layout or a perturbation of the same seed.
"""

from __future__ import annotations

from collections import deque
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage

from formula_mpc.scenarios.errors import ScenarioError
from formula_mpc.scenarios.geometry import (
    DECIMALS,
    check_packing,
    fits,
    goal_footprint,
    leader_path,
)
from formula_mpc.scenarios.layouts import RandomClutterLayout
from formula_mpc.scenarios.schema import Scenario

Array = NDArray[np.float64]

RANDOM_WORLD_STREAM = 2
"""Second entry of the random world's seed sequence (the perturbation uses 1)."""
PASSAGE_GRID = 0.05
"""Cell size of the passage search [m]."""

_NEIGHBOURS = ((-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1))


def clearance_field(scenario: Scenario, obstacles: Array, points: Array) -> Array:
    """Distance from points ``(..., 2)`` to the nearest obstacle surface or wall [m].

    Walls count only where the workspace has them (``workspace.walls``); with neither
    walls nor obstacles the distance is ``inf``.
    """
    points = np.asarray(points, dtype=float)
    out = np.full(points.shape[:-1], np.inf)
    for x, y, r in np.asarray(obstacles, dtype=float).reshape(-1, 3):
        np.minimum(out, np.hypot(points[..., 0] - x, points[..., 1] - y) - r, out=out)
    ws = scenario.workspace
    if ws.walls:
        x, y = points[..., 0], points[..., 1]
        walls = np.minimum.reduce([x - ws.x_min, ws.x_max - x, y - ws.y_min, ws.y_max - y])
        out = np.minimum(out, walls)
    return out


class _Grid(NamedTuple):
    """The passage search's grid: free cells and the leader's start and goal cells."""

    centres: Array  # (X, Y, 2) [m]
    free: NDArray[np.bool_]  # (X, Y)
    first: tuple[int, int]
    last: tuple[int, int]


def _grid(scenario: Scenario, obstacles: Array, half_width: float) -> _Grid:
    start, goal = leader_path(scenario)
    ws = scenario.workspace
    xs = np.arange(ws.x_min + PASSAGE_GRID / 2, ws.x_max, PASSAGE_GRID)
    ys = np.arange(ws.y_min + PASSAGE_GRID / 2, ws.y_max, PASSAGE_GRID)
    centres = np.stack(np.meshgrid(xs, ys, indexing="ij"), axis=-1)
    obstacles = np.asarray(obstacles, dtype=float).reshape(-1, 3)
    free = clearance_field(scenario, obstacles, centres) >= half_width + PASSAGE_GRID / np.sqrt(2)

    def cell(point: Array) -> tuple[int, int]:
        i = int(np.clip(np.floor((point[0] - ws.x_min) / PASSAGE_GRID), 0, len(xs) - 1))
        j = int(np.clip(np.floor((point[1] - ws.y_min) / PASSAGE_GRID), 0, len(ys) - 1))
        return i, j

    return _Grid(centres, free, cell(start), cell(goal))


def passable(scenario: Scenario, obstacles: Array, half_width: float) -> bool:
    """Whether :func:`passage` finds a path (by connected components, without the path)."""
    grid = _grid(scenario, obstacles, half_width)
    if not (grid.free[grid.first] and grid.free[grid.last]):
        return False
    labels, _ = ndimage.label(grid.free, structure=np.ones((3, 3), dtype=bool))
    return bool(labels[grid.first] == labels[grid.last])


def passage(scenario: Scenario, obstacles: Array, half_width: float) -> Array | None:
    """A path of a disc of radius ``half_width`` from the leader's start to its goal.

    The search runs on a grid of :data:`PASSAGE_GRID` cells (breadth first, 8 neighbours).
    A cell is free when its centre's clearance (:func:`clearance_field`) is at least
    ``half_width + PASSAGE_GRID / sqrt(2)``: every point of a segment between two
    neighbouring free centres, and between the start or goal and its nearest centre, is
    within ``PASSAGE_GRID / sqrt(2)`` of a free centre, so the whole returned polyline
    keeps ``half_width`` from every obstacle surface and wall. The search is sound, not
    complete: a passage narrower than the margin by less than a cell may be missed.

    Args:
        scenario: The scenario (one leader; workspace and walls).
        obstacles: Every obstacle, ``(M, 3)`` rows ``[x, y, r]`` [m].
        half_width: Radius of the disc that must pass [m].

    Returns:
        The polyline ``(K, 2)`` from the leader's start to its goal [m], or ``None`` when
        the grid has no such path.
    """
    grid = _grid(scenario, obstacles, half_width)
    free, first, last = grid.free, grid.first, grid.last
    if not (free[first] and free[last]):
        return None
    previous = {first: first}
    queue = deque([first])
    while queue and last not in previous:
        i, j = queue.popleft()
        for di, dj in _NEIGHBOURS:
            nxt = (i + di, j + dj)
            if (
                0 <= nxt[0] < free.shape[0]
                and 0 <= nxt[1] < free.shape[1]
                and free[nxt]
                and nxt not in previous
            ):
                previous[nxt] = (i, j)
                queue.append(nxt)
    if last not in previous:
        return None
    cells = [last]
    while cells[-1] != first:
        cells.append(previous[cells[-1]])
    start, goal = leader_path(scenario)
    return np.vstack([start, [grid.centres[c] for c in reversed(cells)], goal])


def random_clutter(scenario: Scenario, layout: RandomClutterLayout, seed: int) -> Array:
    """Obstacles of the ``random-clutter`` layout (module docstring), for one seed.

    Args:
        scenario: The scenario (one leader; its explicit obstacles are respected).
        layout: Generator parameters.
        seed: Layout seed.

    Returns:
        The generated obstacles only, shape ``(count, 3)`` rows ``[x, y, r]`` [m].

    Raises:
        ScenarioError: when ``passage_half_width`` is below one robot with its safety
            distance, the explicit obstacles or walls already block the passage, the
            obstacles cannot fit, or no world in ``max_worlds`` draws is solvable.
    """
    radius = scenario.robot.radius
    where = f"{scenario.name}: layout (random-clutter, seed {seed})"
    half_width = layout.passage_half_width
    if half_width < radius + scenario.safety_distance:
        raise ScenarioError(
            f"{where}: passage_half_width {half_width} m is below radius + safety_distance "
            f"= {radius + scenario.safety_distance} m, no robot fits"
        )
    given = scenario.obstacle_array()
    if not passable(scenario, given, half_width):
        raise ScenarioError(
            f"{where}: the walls and explicit obstacles already leave no passage of "
            f"half-width {half_width} m from the leader's start to its goal"
        )
    min_gap = 2.0 * radius + 2.0 * scenario.safety_distance + layout.gap_margin
    check_packing(scenario, [(layout.count, layout.radius[0])], min_gap, where)
    rng = np.random.default_rng([seed, RANDOM_WORLD_STREAM])
    starts = scenario.start_states()[:, :2]
    goals = goal_footprint(scenario)
    ws = scenario.workspace
    unplaced = blocked = 0
    for _ in range(layout.max_worlds):
        placed = [tuple(float(v) for v in row) for row in given]
        for _ in range(layout.count):
            for _ in range(layout.max_tries):
                r = round(float(rng.uniform(*layout.radius)), DECIMALS)
                inset = r + min_gap
                x = rng.uniform(ws.x_min + inset, max(ws.x_max - inset, ws.x_min + inset))
                y = rng.uniform(ws.y_min + inset, max(ws.y_max - inset, ws.y_min + inset))
                centre = np.round(np.array([x, y]), DECIMALS)
                if fits(
                    centre,
                    r,
                    scenario,
                    placed,  # type: ignore[arg-type]
                    min_gap,
                    layout.start_clearance,
                    layout.goal_clearance,
                    starts,
                    goals,
                ):
                    placed.append((float(centre[0]), float(centre[1]), r))
                    break
            else:
                break
        if len(placed) < len(given) + layout.count:
            unplaced += 1
            continue
        world = np.array(placed, dtype=float).reshape(-1, 3)
        if not passable(scenario, world, half_width):
            blocked += 1
            continue
        return world[len(given) :]
    raise ScenarioError(
        f"{where}: no solvable world in {layout.max_worlds} draws ({unplaced} could not "
        f"place every obstacle in {layout.max_tries} tries, {blocked} left no passage of "
        f"half-width {half_width} m); lower the count, the radii or passage_half_width"
    )
