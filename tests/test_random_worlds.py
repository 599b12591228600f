"""The ``random-clutter`` layout family: obstacles anywhere, worlds checked to be passable."""

from __future__ import annotations

import copy
import itertools
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from formula_mpc.scenarios import SCENARIOS, Scenario, ScenarioError, load_scenario
from formula_mpc.scenarios.geometry import goal_footprint, leader_path, segment_distance
from formula_mpc.scenarios.random_clutter import (
    PASSAGE_GRID,
    clearance_field,
    passable,
    passage,
)
from formula_mpc.scenarios.registry import data_dir, read_scenario

RANDOM = ("random-2", "random-4", "random-8")
SEEDS = range(20)


@pytest.fixture(scope="module")
def worlds() -> dict[tuple[str, int], Scenario]:
    """Every random scenario on seeds 0..19, loaded once for the module."""
    return {(name, seed): load_scenario(name, seed) for name in RANDOM for seed in SEEDS}


def _document(name: str = "random-4") -> dict[str, Any]:
    return yaml.safe_load(data_dir().joinpath(SCENARIOS[name].file).read_text())


def _write(tmp_path: Path, data: dict[str, Any]) -> Path:
    path = tmp_path / "world.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def _densely(polyline: np.ndarray, step: float = 0.005) -> np.ndarray:
    """Points along a polyline ``(K, 2)`` at most ``step`` apart."""
    points = [polyline[:1]]
    for a, b in itertools.pairwise(polyline):
        k = max(1, int(np.ceil(np.linalg.norm(b - a) / step)))
        points.append(a + np.linspace(0.0, 1.0, k + 1)[1:, None] * (b - a))
    return np.concatenate(points)


def test_same_seed_same_world_and_seeds_differ() -> None:
    for name in RANDOM:
        first = load_scenario(name, 7).obstacle_array()
        np.testing.assert_array_equal(first, load_scenario(name, 7).obstacle_array())
        assert not np.array_equal(first, load_scenario(name, 8).obstacle_array())


def test_every_world_has_its_count_and_a_passage_the_team_fits_through(
    worlds: dict[tuple[str, int], Scenario],
) -> None:
    for (name, seed), world in worlds.items():
        layout = read_scenario(name).layout
        assert layout is not None and layout.kind == "random-clutter"
        obstacles = world.obstacle_array()
        assert len(obstacles) == layout.count, (name, seed)
        path = passage(world, obstacles, layout.passage_half_width)
        assert path is not None, (name, seed)
        start, goal = leader_path(world)
        np.testing.assert_allclose(path[0], start)
        np.testing.assert_allclose(path[-1], goal)
        # Brute force along the whole polyline, every 5 mm: no obstacle surface or wall
        # comes closer than the passage half-width.
        points = _densely(path)
        centre = np.linalg.norm(points[:, None, :] - obstacles[None, :, :2], axis=-1)
        ws = world.workspace
        walls = np.minimum.reduce(
            [
                points[:, 0] - ws.x_min,
                ws.x_max - points[:, 0],
                points[:, 1] - ws.y_min,
                ws.y_max - points[:, 1],
            ]
        )
        least = min(float((centre - obstacles[:, 2]).min()), float(walls.min()))
        assert least >= layout.passage_half_width - 1e-9, (name, seed, least)


def test_obstacles_keep_their_gaps_and_spare_starts_and_goals(
    worlds: dict[tuple[str, int], Scenario],
) -> None:
    for (name, seed), world in worlds.items():
        layout = read_scenario(name).layout
        assert layout is not None
        obstacles = world.obstacle_array()
        radius = world.robot.radius
        min_gap = 2 * radius + 2 * world.safety_distance + layout.gap_margin
        ws = world.workspace
        for i, (x, y, r) in enumerate(obstacles):
            assert layout.radius[0] <= r <= layout.radius[1]
            assert min(x - ws.x_min, ws.x_max - x, y - ws.y_min, ws.y_max - y) - r >= min_gap - 1e-9
            for x2, y2, r2 in obstacles[i + 1 :]:
                assert np.hypot(x - x2, y - y2) - r - r2 >= min_gap - 1e-9, (name, seed)
            starts = world.start_states()[:, :2]
            to_start = np.linalg.norm(starts - [x, y], axis=1) - r - radius
            to_goal = np.linalg.norm(goal_footprint(world) - [x, y], axis=1) - r - radius
            assert to_start.min() >= layout.start_clearance - 1e-9, (name, seed)
            assert to_goal.min() >= layout.goal_clearance - 1e-9, (name, seed)


def test_obstacles_stand_on_the_leaders_straight_path_in_most_worlds(
    worlds: dict[tuple[str, int], Scenario],
) -> None:
    """Unlike the corridor family, the leader meets obstacles: its footprint swept along
    the straight path from start to goal hits one in most worlds of every team size."""
    for name in RANDOM:
        hit = 0
        for seed in SEEDS:
            world = worlds[(name, seed)]
            start, goal = leader_path(world)
            obstacles = world.obstacle_array()
            surface = segment_distance(obstacles[:, :2], start, goal) - obstacles[:, 2]
            hit += bool((surface < world.robot.radius).any())
        assert hit >= 0.75 * len(SEEDS), (name, hit)


def test_a_wall_of_obstacles_leaves_no_passage() -> None:
    world = load_scenario("random-2", 0)
    ws = world.workspace
    wall = np.array([[5.0, y, 0.3] for y in np.arange(ws.y_min, ws.y_max + 0.5, 0.5)])
    assert passage(world, wall, 0.15) is None
    assert not passable(world, wall, 0.15)
    gap = wall[np.abs(wall[:, 1] - 2.0) > 0.9]  # surfaces at y = 1.3 and 2.7: 1.4 m open
    assert passable(world, gap, 0.3)
    assert passage(world, gap, 0.3) is not None
    assert not passable(world, gap, 0.75)


def test_the_passage_check_is_unchanged_by_translation_and_mirroring() -> None:
    world = load_scenario("random-8", 3)
    obstacles = world.obstacle_array()
    for half_width in (0.3, 0.5, 0.7):
        expected = passable(world, obstacles, half_width)
        shift = np.array([3.0, -2.0]) * PASSAGE_GRID * 20  # whole grid cells
        doc = world.model_dump(mode="json", exclude_none=True)
        ws = doc["workspace"]
        for key, axis in (("x_min", 0), ("x_max", 0), ("y_min", 1), ("y_max", 1)):
            ws[key] += float(shift[axis])
        for robot in doc["robots"]:
            robot["start"][0] += float(shift[0])
            robot["start"][1] += float(shift[1])
            if robot.get("goal"):
                robot["goal"] = [
                    robot["goal"][0] + float(shift[0]),
                    robot["goal"][1] + float(shift[1]),
                ]
        doc["obstacles"] = []
        moved = Scenario.model_validate(doc)
        assert passable(moved, obstacles + np.array([*shift, 0.0]), half_width) == expected
        mirrored = obstacles.copy()
        mirrored[:, 1] = world.workspace.y_min + world.workspace.y_max - mirrored[:, 1]
        assert passable(world, mirrored, half_width) == expected  # the path runs on y = 2.25


def test_clearance_field_is_the_nearest_surface_or_wall() -> None:
    world = load_scenario("random-2", 0)
    obstacles = np.array([[2.0, 2.0, 0.5], [6.0, 1.0, 0.2]])
    points = np.array([[2.0, 3.0], [6.0, 1.5], [9.9, 2.25]])
    np.testing.assert_allclose(clearance_field(world, obstacles, points), [0.5, 0.3, 0.1])


def test_an_impossible_random_world_is_refused_with_its_reason(tmp_path: Path) -> None:
    data = _document()
    crowded = copy.deepcopy(data)
    crowded["layout"].update(count=40, max_worlds=5, max_tries=200)
    with pytest.raises(ScenarioError, match=r"no solvable world in 5 draws"):
        load_scenario(_write(tmp_path, crowded))
    wide = copy.deepcopy(data)
    wide["layout"]["passage_half_width"] = 2.3  # wider than the workspace allows
    with pytest.raises(ScenarioError, match=r"already leave no passage of half-width 2\.3 m"):
        load_scenario(_write(tmp_path, wide))
    thin = copy.deepcopy(data)
    thin["layout"]["passage_half_width"] = 0.1
    with pytest.raises(ScenarioError, match=r"passage_half_width 0\.1 m is below"):
        load_scenario(_write(tmp_path, thin))
    packed = copy.deepcopy(data)
    packed["layout"].update(count=1500, max_tries=1, max_worlds=1)
    with pytest.raises(ScenarioError, match=r"obstacles with their gaps need at least"):
        load_scenario(_write(tmp_path, packed))


@pytest.mark.parametrize(
    ("update", "message"),
    [
        ({"radius": [0.3, 0.2]}, r"radius: range \[0\.3, 0\.2\] has min above max"),
        ({"max_tries": 10_000, "max_worlds": 1_000}, r"attempts exceeds 1000000"),
        ({"count": -1}, r"layout\.random-clutter\.count"),
        ({"passage_half_width": 0}, r"passage_half_width"),
        ({"kind": "mystery"}, r"layout"),
        ({"corridor_half_width": 0.3}, r"corridor_half_width"),  # another kind's field
    ],
)
def test_bad_random_layouts_are_refused_with_one_line(
    tmp_path: Path, update: dict[str, Any], message: str
) -> None:
    data = _document()
    data["layout"].update(update)
    with pytest.raises(ScenarioError, match=message) as info:
        load_scenario(_write(tmp_path, data))
    assert "\n" not in str(info.value)


def test_random_worlds_draw_no_numbers_shared_with_the_corridor_family() -> None:
    """The random family and the corridor family of the same team and seed are different
    worlds (separate seed stream), so no random world repeats a training layout."""
    for random_name, corridor in zip(RANDOM, ("paper-2", "paper-4", "paper-8"), strict=True):
        for seed in (0, 1000):
            a = load_scenario(random_name, seed).obstacle_array()
            b = load_scenario(corridor, seed).obstacle_array()
            assert not np.isin(a[:, :2], b[:, :2]).all(axis=1).any()
