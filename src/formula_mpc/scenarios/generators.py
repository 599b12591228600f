"""Seeded obstacle layouts and scenario resolution (SPEC part 8).

A layout generator is a pure function ``(scenario, layout, seed) -> obstacles`` with its
own ``numpy.random.default_rng(seed)``: the same seed gives the same obstacles on every
machine. :func:`resolve_scenario` runs the scenario's generator, appends the obstacles to
the explicit ones, writes every follower's start explicitly and validates the result.

``corridor-clutter`` (the paper's experiments, IV-A). Let the leader's straight path run
from its start to its goal. The generator keeps a corridor of half-width
``corridor_half_width`` around that path free of obstacle surfaces, so a compressed
formation can always pass; it places ``edge_count`` obstacles just outside the corridor,
alternating sides and staggered along the path, whose surfaces lie ``edge_gap`` beyond
the corridor edge: the followers' slot lines run through them, so the team must
compress and re-expand. Then ``clutter_count`` obstacles go anywhere else. Every
obstacle keeps ``start_clearance`` from each robot's start footprint, ``goal_clearance``
from each robot's footprint in formation at the goal, and a gap of at least
``2 radius + 2 safety_distance + gap_margin`` to every other obstacle and to the walls:
one robot fits through every gap with the safety distance on both sides, so the inflated
obstacles are disjoint and free space has no closed pocket. Placement is rejection
sampling with ``max_tries`` attempts per obstacle; coordinates are rounded to 1 mm
before they are checked.

``random-clutter`` (obstacles anywhere, on the leader's path too, in worlds checked to be
passable by the compressed team) is :mod:`formula_mpc.scenarios.random_clutter`.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from types import MappingProxyType
from typing import Any

import numpy as np
from numpy.typing import NDArray

from formula_mpc.dynamics import wrap_angle
from formula_mpc.formation import rotation
from formula_mpc.scenarios.errors import ScenarioError
from formula_mpc.scenarios.geometry import (
    DECIMALS,
    check_packing,
    fits,
    goal_footprint,
    leader_path,
    segment_distance,
)
from formula_mpc.scenarios.layouts import CorridorClutterLayout
from formula_mpc.scenarios.random_clutter import random_clutter
from formula_mpc.scenarios.schema import Scenario, scenario_from_dict

Array = NDArray[np.float64]

LayoutGenerator = Callable[[Scenario, Any, int], Array]
"""``(scenario, layout, seed) -> obstacles`` of shape ``(M, 3)`` rows ``[x, y, r]`` [m]."""

DEFAULT_SEED = 0
"""Layout seed used when none is given."""


def corridor_clearance(scenario: Scenario) -> Array:
    """Surface distance of each obstacle to the leader's straight path, shape ``(M,)`` [m]."""
    start, goal = leader_path(scenario)
    obstacles = scenario.obstacle_array()
    return segment_distance(obstacles[:, :2], start, goal) - obstacles[:, 2]


def rigid_sweep_clearance(scenario: Scenario, step: float = 0.01) -> Array:
    """Least obstacle clearance of each robot in an ideal rigid formation on the leader's path.

    The leader slides along its straight path from start to goal in steps of ``step``;
    every robot sits exactly in its slot, rotated to the path heading (a purely geometric
    stand-in for an unfiltered formation controller). Negative values mean the footprint
    intersects an obstacle.

    Args:
        scenario: A resolved scenario with one leader.
        step: Spacing of the leader positions along the path [m].

    Returns:
        Minimum over the sweep of the surface distance to the nearest obstacle, shape
        ``(N,)`` [m]; ``inf`` when there are no obstacles.
    """
    start, goal = leader_path(scenario)
    obstacles = scenario.obstacle_array()
    if not len(obstacles):
        return np.full(scenario.n_robots, np.inf)
    length = float(np.linalg.norm(goal - start))
    direction = (goal - start) / length if length > 0 else np.array([1.0, 0.0])
    offsets = scenario.slots() @ rotation(np.asarray(np.arctan2(direction[1], direction[0]))).T
    arcs = np.linspace(0.0, length, max(2, int(np.ceil(length / step)) + 1))
    leader = start + arcs[:, None] * direction  # (K, 2)
    positions = leader[:, None, :] + offsets[None, :, :]  # (K, N, 2)
    centre = np.linalg.norm(positions[:, :, None, :] - obstacles[None, None, :, :2], axis=-1)
    surface = centre - obstacles[None, None, :, 2] - scenario.robot.radius
    return surface.min(axis=(0, 2))


MIN_PATH_LENGTH = 1e-3
"""Shortest leader path a corridor layout accepts [m]."""


def corridor_clutter(scenario: Scenario, layout: CorridorClutterLayout, seed: int) -> Array:
    """Obstacles of the ``corridor-clutter`` layout (module docstring), for one seed.

    Args:
        scenario: The scenario (one leader; its existing obstacles are respected).
        layout: Generator parameters.
        seed: Seed of ``numpy.random.default_rng``.

    Returns:
        The generated obstacles only, shape ``(edge_count + clutter_count, 3)`` rows
        ``[x, y, r]`` [m].

    Raises:
        ScenarioError: when the corridor is narrower than one robot with its safety
            distance, or an obstacle cannot be placed within ``max_tries`` attempts.
    """
    rng = np.random.default_rng(seed)
    start, goal = leader_path(scenario)
    radius = scenario.robot.radius
    ws = scenario.workspace
    half_width = layout.corridor_half_width
    where = f"{scenario.name}: layout (corridor-clutter, seed {seed})"
    if half_width < radius + scenario.safety_distance:
        raise ScenarioError(
            f"{where}: corridor_half_width {half_width} m is below radius + safety_distance "
            f"= {radius + scenario.safety_distance} m, no robot fits"
        )
    min_gap = 2.0 * radius + 2.0 * scenario.safety_distance + layout.gap_margin
    length = float(np.linalg.norm(goal - start))
    if not length >= MIN_PATH_LENGTH:
        raise ScenarioError(
            f"{where}: the leader's path from its start to its goal is {length:.3g} m long; a "
            f"corridor needs at least {MIN_PATH_LENGTH} m"
        )
    check_packing(
        scenario,
        [
            (layout.edge_count, layout.edge_radius[0]),
            (layout.clutter_count, layout.clutter_radius[0]),
        ],
        min_gap,
        where,
    )
    starts = scenario.start_states()[:, :2]
    goals = goal_footprint(scenario)
    direction = (goal - start) / length
    normal = np.array([-direction[1], direction[0]])
    placed = [tuple(row) for row in scenario.obstacle_array()]

    def admissible(centre: Array, r: float) -> bool:
        if float(segment_distance(centre, start, goal)) - r < half_width:
            return False
        return fits(
            centre,
            r,
            scenario,
            placed,
            min_gap,
            layout.start_clearance,
            layout.goal_clearance,
            starts,
            goals,
        )

    def place(draw: Callable[[], tuple[Array, float]], what: str) -> None:
        for _ in range(layout.max_tries):
            centre, r = draw()
            centre = np.round(centre, DECIMALS)
            r = round(r, DECIMALS)
            if admissible(centre, r):
                placed.append((float(centre[0]), float(centre[1]), float(r)))
                return
        raise ScenarioError(
            f"{where}: could not place {what} in {layout.max_tries} tries; lower the count "
            "or the radii"
        )

    # Edge obstacles: arc slots between the start and goal footprints, alternating sides.
    arc_lo = float(np.max((starts - start) @ direction)) + radius + layout.start_clearance
    arc_hi = float(np.min((goals - start) @ direction)) - radius - layout.goal_clearance
    if layout.edge_count and arc_hi <= arc_lo:
        raise ScenarioError(f"{where}: no room for edge obstacles between the start and goal zones")
    spacing = (arc_hi - arc_lo) / max(layout.edge_count, 1)
    first_side = 1.0 if rng.random() < 0.5 else -1.0
    for k in range(layout.edge_count):
        side = first_side * (-1.0) ** k
        seg_lo = arc_lo + k * spacing

        def draw_edge(side: float = side, seg_lo: float = seg_lo) -> tuple[Array, float]:
            r = float(rng.uniform(*layout.edge_radius))
            gap = float(rng.uniform(*layout.edge_gap))
            arc = float(rng.uniform(seg_lo, seg_lo + spacing))
            return start + arc * direction + side * (half_width + gap + r) * normal, r

        place(draw_edge, f"edge obstacle {k + 1} of {layout.edge_count}")

    def draw_clutter() -> tuple[Array, float]:
        r = float(rng.uniform(*layout.clutter_radius))
        inset = r + min_gap
        x = float(rng.uniform(ws.x_min + inset, max(ws.x_max - inset, ws.x_min + inset)))
        y = float(rng.uniform(ws.y_min + inset, max(ws.y_max - inset, ws.y_min + inset)))
        return np.array([x, y]), r

    for k in range(layout.clutter_count):
        place(draw_clutter, f"clutter obstacle {k + 1} of {layout.clutter_count}")
    n_given = len(scenario.obstacles)
    return np.array(placed[n_given:], dtype=float).reshape(-1, 3)


PERTURBATION_STREAM = 1
"""Second entry of the seed sequence of :func:`perturb_starts_goals`, so that the
perturbation of a scenario with a layout never shares random numbers with the layout."""


def perturb_starts_goals(
    scenario: Scenario, position: float, heading: float, seed: int
) -> Scenario:
    """Small seeded offsets of every start and goal (perturbed variants of a scenario).

    Each robot's start position moves by an offset drawn uniformly from the disc of radius
    ``position``, its start heading by an angle drawn uniformly from ``[-heading,
    heading]``, and each leader's goal by an independent offset from the same disc.
    Offsets are rounded to 1 mm and 1e-4 rad. Seed 0 returns the scenario unchanged: the
    exactly symmetric original. The random numbers come from
    ``numpy.random.default_rng([seed, PERTURBATION_STREAM])``, so a layout generated with
    the same seed is unaffected.

    Args:
        scenario: A scenario (starts may be implicit; they are made explicit).
        position: Largest start and goal offset [m].
        heading: Largest start heading offset [rad].
        seed: Non-negative seed; 0 means no perturbation.

    Returns:
        The perturbed scenario, validated again.

    Raises:
        ScenarioError: for negative amplitudes, or when an offset makes the scenario
            invalid (for example two starts overlapping).
    """
    if not (position >= 0 and heading >= 0):
        raise ScenarioError(
            f"{scenario.name}: perturbation amplitudes must be >= 0, got position {position} m, "
            f"heading {heading} rad"
        )
    starts = scenario.start_states()
    document = scenario.model_dump(
        mode="json", exclude_none=True, exclude={"layout", "perturbation"}
    )
    if seed != 0:
        rng = np.random.default_rng([seed, PERTURBATION_STREAM])

        def disc() -> Array:
            radius = position * np.sqrt(rng.random())
            angle = 2.0 * np.pi * rng.random()
            return np.round(radius * np.array([np.cos(angle), np.sin(angle)]), DECIMALS)

        for i, robot in enumerate(scenario.robots):
            starts[i, :2] += disc()
            starts[i, 2] = float(
                wrap_angle(starts[i, 2] + round(rng.uniform(-heading, heading), 4))
            )
            if robot.goal is not None:
                goal = np.asarray(robot.goal, dtype=float) + disc()
                document["robots"][i]["goal"] = [float(v) for v in goal]
    for entry, state in zip(document["robots"], starts, strict=True):
        entry["start"] = [float(v) for v in state]
    document["seed"] = seed
    return scenario_from_dict(document, source=f"{scenario.name} (perturbation, seed {seed})")


LAYOUTS: Mapping[str, LayoutGenerator] = MappingProxyType(
    {"corridor-clutter": corridor_clutter, "random-clutter": random_clutter}
)
"""Layout ``kind`` -> generator."""


def resolve_scenario(scenario: Scenario, seed: int | None = None) -> Scenario:
    """Generate the layout's obstacles, apply the perturbation, make every start explicit.

    Args:
        scenario: A validated scenario, possibly with a ``layout`` and a ``perturbation``.
        seed: Layout, perturbation and random-walk seed (default :data:`DEFAULT_SEED` when
            there is any, the scenario's own recorded seed when there is none); recorded
            in the result.

    Returns:
        A scenario with explicit ``[px, py, theta, v]`` starts, the generated obstacles
        appended, starts and goals perturbed (:func:`perturb_starts_goals`),
        ``layout = perturbation = None`` and ``seed`` set; validated again as a whole.

    Raises:
        ScenarioError: if generation fails or the result is invalid.
    """
    if seed is not None and (isinstance(seed, bool) or not isinstance(seed, int) or seed < 0):
        raise ScenarioError(f"{scenario.name}: seed must be a non-negative integer, got {seed!r}")
    obstacles = scenario.obstacle_array()
    generated_by_seed = (
        scenario.layout is not None
        or scenario.perturbation is not None
        or any(o.motion is not None and o.motion.kind == "random-walk" for o in scenario.obstacles)
    )
    if seed is None and not generated_by_seed:
        seed = scenario.seed  # a resolved file (a run's scenario.yaml) keeps its seed
    if generated_by_seed:
        seed = DEFAULT_SEED if seed is None else seed
    if scenario.layout is not None:
        assert seed is not None
        generated = LAYOUTS[scenario.layout.kind](scenario, scenario.layout, seed)
        obstacles = np.concatenate([obstacles, generated])
    document = scenario.model_dump(
        mode="json", exclude_none=True, exclude={"layout", "perturbation"}
    )
    for entry, state in zip(document["robots"], scenario.start_states(), strict=True):
        entry["start"] = [float(v) for v in state]
    document["obstacles"] = [{"x": float(x), "y": float(y), "r": float(r)} for x, y, r in obstacles]
    for entry, given in zip(document["obstacles"], scenario.obstacles, strict=False):
        if given.motion is not None:
            entry["motion"] = given.motion.model_dump(mode="json", exclude_none=True)
    document["seed"] = seed
    resolved = scenario_from_dict(document, source=scenario.name)
    if scenario.perturbation is not None:
        assert seed is not None
        perturbation = scenario.perturbation
        resolved = perturb_starts_goals(resolved, perturbation.position, perturbation.heading, seed)
    return resolved
