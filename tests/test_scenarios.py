"""Scenario files, validation, the registry and the seeded layouts."""

from __future__ import annotations

import copy
import itertools
import math
import re
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from formula_mpc.config import RobotParams, SimConfig
from formula_mpc.scenarios import (
    SCENARIOS,
    Scenario,
    ScenarioError,
    corridor_clearance,
    load_scenario,
    parse_scenario_yaml,
    read_scenario,
    read_scenario_file,
    resolve_scenario,
    rigid_sweep_clearance,
    scenario_descriptions,
    scenario_from_dict,
    scenario_names,
    scenario_to_yaml,
)
from formula_mpc.scenarios.generators import goal_footprint, segment_distance
from formula_mpc.scenarios.registry import MAX_FILE_BYTES, MAX_NESTING_DEPTH, data_dir

PAPER = ("paper-2", "paper-4", "paper-8")
SEEDS = range(50)


@pytest.fixture(scope="module")
def resolved() -> dict[tuple[str, int], Scenario]:
    """Every paper scenario on seeds 0..49, loaded once for the module."""
    return {(name, seed): load_scenario(name, seed) for name in PAPER for seed in SEEDS}


def _tiny() -> dict[str, Any]:
    """A small valid scenario: leader, two followers, one obstacle."""
    return {
        "name": "tiny",
        "workspace": {"x_min": 0.0, "x_max": 4.0, "y_min": 0.0, "y_max": 3.0},
        "robots": [
            {"name": "L", "role": "leader", "start": [1.5, 1.5, 0.0], "goal": [3.5, 1.5]},
            {"name": "F1", "role": "follower", "slot": [-0.5, 0.4], "hears_leader": True},
            {"name": "F2", "role": "follower", "slot": [-0.5, -0.4], "neighbors": ["F1"]},
        ],
        "obstacles": [{"x": 3.0, "y": 0.5, "r": 0.2}],
    }


def _with(path: str, value: Any) -> dict[str, Any]:
    """``_tiny()`` with the dotted ``path`` set to ``value`` (``None`` deletes the key)."""
    data = _tiny()
    *parents, last = path.split(".")
    node: Any = data
    for key in parents:
        node = node[int(key)] if isinstance(node, list) else node[key]
    if isinstance(node, list):
        node[int(last)] = value
    elif value is None:
        del node[last]
    else:
        node[last] = value
    return data


def test_tiny_scenario_is_valid_and_followers_start_in_their_slots() -> None:
    s = scenario_from_dict(_tiny())
    starts = s.start_states()
    assert starts.shape == (3, 4)
    np.testing.assert_allclose(starts[1], [1.0, 1.9, 0.0, 0.0])
    np.testing.assert_allclose(starts[2], [1.0, 1.1, 0.0, 0.0])
    assert s.robot_params() == RobotParams()
    assert s.sim_config() == SimConfig()


BAD_INPUTS = [
    ("unknown key", _with("colour", "red"), "colour: Extra inputs are not permitted"),
    ("NaN radius", _with("robot", {"radius": math.nan}), "robot.radius: Input should be a finite"),
    ("negative radius", _with("robot", {"radius": -0.1}), "robot: radius must be positive"),
    ("radius as text", _with("robot", {"radius": "0.1"}), "robot.radius: Input should be a valid"),
    ("v_min >= v_max", _with("robot", {"v_min": 0.5, "v_max": 0.5}), "robot: v_min must be below"),
    ("inf in a list", _with("robots.0.start", [1.5, math.inf, 0.0]), "robots.0.start.1: Input"),
    ("start of 2 numbers", _with("robots.0.start", [1.5, 1.5]), "robots.0: start: expected"),
    (
        "start above v_max",
        _with("robots.0.start", [1.5, 1.5, 0.0, 3.0]),
        "robots.0.start: speed 3.0 m/s of 'L' is outside the robot's limits",
    ),
    (
        "start below v_min",
        _with("robots.0.start", [1.5, 1.5, 0.0, -0.2]),
        "robots.0.start: speed -0.2 m/s",
    ),
    ("inf wall", _with("workspace.x_max", math.inf), "workspace.x_max: Input should be a finite"),
    ("walls reversed", _with("workspace.x_max", -1.0), "workspace: x_min must be below x_max"),
    ("dt zero", _with("dt", 0.0), "dt: Input should be greater than or equal to 0.0001"),
    ("dt tiny", _with("dt", 5e-324), "dt: Input should be greater than or equal to 0.0001"),
    ("dt huge", _with("dt", 5.0), "dt: Input should be less than or equal to 1"),
    ("too many steps", _with("duration", 1e5), "duration: 100000.0 s / dt"),
    ("dt nan", _with("dt", math.nan), "dt: Input should be a finite number, got NaN"),
    (
        "duplicate names",
        _with("robots.2.name", "F1"),
        "robots: names must be unique, 'F1' appears twice",
    ),
    (
        "overlapping starts",
        _with("robots.1.start", [1.55, 1.5, 0.0]),
        "robots.1.start: 'F1' overlaps 'L'",
    ),
    (
        "start inside obstacle",
        _with("robots.1.start", [2.9, 0.6, 0.0]),
        "robots.1.start: 'F1' is -0.159 m from obstacles.0",
    ),
    (
        "start outside workspace",
        _with("robots.1.start", [0.05, 1.5, 0.0]),
        "robots.1.start: start (0.050, 1.500) of 'F1' puts its footprint outside",
    ),
    (
        "default start outside workspace",
        _with("robots.1.slot", [-1.45, 0.0]),
        "robots.1.start: start (default: leader start + slot)",
    ),
    ("goal outside", _with("robots.0.goal", [3.95, 1.5]), "robots.0.goal: goal [3.95, 1.5]"),
    ("follower without slot", _with("robots.1.slot", None), "robots.1.slot: follower 'F1' needs"),
    ("leader off origin", _with("robots.0.slot", [0.1, 0.0]), "robots.0.slot: the leader's slot"),
    ("leader without goal", _with("robots.0.goal", None), "robots.0.goal: leader 'L' needs a goal"),
    (
        "follower with goal",
        _with("robots.1.goal", [3.0, 2.0]),
        "robots.1.goal: follower 'F1' must not have",
    ),
    (
        "unknown neighbour",
        _with("robots.2.neighbors", ["F9"]),
        "robots.2.neighbors: unknown robot 'F9'",
    ),
    ("self neighbour", _with("robots.2.neighbors", ["F2"]), "robots.2.neighbors: follower 'F2'"),
    ("hears nobody", _with("robots.2.neighbors", []), "robots.2: follower 'F2' hears nobody"),
    ("hears_leader as text", _with("robots.1.hears_leader", "yes"), "robots.1.hears_leader: Inp"),
    (
        "two leaders with followers",
        _with(
            "robots.1",
            {"name": "F1", "role": "leader", "start": [1.0, 1.9, 0.0], "goal": [3.0, 2.0]},
        ),
        "robots: a team with followers needs exactly one leader, found 'L', 'F1'",
    ),
    ("negative obstacle radius", _with("obstacles.0.r", -0.2), "obstacles.0.r: Input should be"),
]


@pytest.mark.parametrize(
    ("data", "expected"), [c[1:] for c in BAD_INPUTS], ids=[c[0] for c in BAD_INPUTS]
)
def test_bad_scenario_is_rejected_with_one_line_naming_the_field(
    data: dict[str, Any], expected: str
) -> None:
    with pytest.raises(ScenarioError) as info:
        scenario_from_dict(data, source="bad.yaml")
    message = str(info.value)
    assert "\n" not in message
    assert message.startswith(f"bad.yaml: {expected}"), message


def test_several_errors_are_summarised_on_one_line() -> None:
    data = _with("dt", -1.0)
    data["colour"] = "red"
    with pytest.raises(ScenarioError, match=r"\(\+1 more\)$"):
        scenario_from_dict(data, source="bad.yaml")


def test_followers_that_only_hear_each_other_are_rejected() -> None:
    data = _tiny()
    data["robots"][1].update(hears_leader=False, neighbors=["F2"])
    with pytest.raises(ScenarioError, match=r"robots\.1\.neighbors: follower 'F1' has no chain"):
        scenario_from_dict(data, source="bad.yaml")


def _write(tmp_path: Path, text: str | bytes) -> Path:
    path = tmp_path / "bad.yaml"
    path.write_bytes(text.encode() if isinstance(text, str) else text)
    return path


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        (
            "[" * (MAX_NESTING_DEPTH + 5) + "]" * (MAX_NESTING_DEPTH + 5),
            "top level must be a mapping",
        ),
        (
            "name: x\nextra: " + "[" * MAX_NESTING_DEPTH + "]" * MAX_NESTING_DEPTH,
            f"nesting is deeper than {MAX_NESTING_DEPTH} levels",
        ),
        ("[" * 200_000 + "]" * 200_000, "nesting is deeper than"),
        ("- 1\n- 2\n", "top level must be a mapping of scenario fields, got list"),
        ("just text", "top level must be a mapping of scenario fields, got str"),
        ("", "top level must be a mapping of scenario fields, got NoneType"),
        ("name: [1, 2\n", "invalid YAML"),
        ("a: &x [*x]\n", "a YAML alias refers to itself"),
        (
            "a: &a [1,1,1,1,1,1,1,1,1,1]\nb: &b [*a,*a,*a,*a,*a,*a,*a,*a,*a,*a]\n"
            "c: &c [*b,*b,*b,*b,*b,*b,*b,*b,*b,*b]\nd: &d [*c,*c,*c,*c,*c,*c,*c,*c,*c,*c]\n"
            "e: &e [*d,*d,*d,*d,*d,*d,*d,*d,*d,*d]\nf: [*e,*e,*e,*e,*e,*e,*e,*e,*e,*e]\n",
            "expands to more than",
        ),
        ("name: !!python/object/apply:os.system [echo hi]\n", "invalid YAML"),
    ],
    ids=[
        "deep-list-top",
        "deep-mapping",
        "very-deep",
        "list",
        "scalar",
        "empty",
        "syntax",
        "self-alias",
        "alias-bomb",
        "python-tag",
    ],
)
def test_bad_file_is_rejected_with_one_line(tmp_path: Path, text: str, expected: str) -> None:
    with pytest.raises(ScenarioError) as info:
        read_scenario_file(_write(tmp_path, text))
    message = str(info.value)
    assert "\n" not in message
    assert message.startswith("bad.yaml: ")
    assert expected in message


def test_oversized_file_is_rejected_before_parsing(tmp_path: Path) -> None:
    text = "name: x\n" + "#" * MAX_FILE_BYTES + "\n"
    with pytest.raises(ScenarioError, match=f"bad.yaml: file is larger than {MAX_FILE_BYTES}"):
        read_scenario_file(_write(tmp_path, text))


def test_missing_file_and_unknown_name_are_scenario_errors(tmp_path: Path) -> None:
    with pytest.raises(ScenarioError, match="not a registered name"):
        load_scenario("no-such-scenario")
    with pytest.raises(ScenarioError, match="no such file"):
        load_scenario(tmp_path / "missing.yaml")
    with pytest.raises(ScenarioError, match="seed must be a non-negative integer"):
        load_scenario("paper-2", seed=-1)


def test_registry_matches_the_files_on_disk() -> None:
    on_disk = {p.name for p in data_dir().iterdir() if p.name.endswith(".yaml")}
    assert on_disk == {entry.file for entry in SCENARIOS.values()}
    assert len(set(SCENARIOS.values())) == len(SCENARIOS)
    assert scenario_names() == tuple(SCENARIOS)
    for name, entry in SCENARIOS.items():
        raw = read_scenario(name)
        assert raw.name == name
        assert raw.description == entry.description == scenario_descriptions()[name]
        for seed in (0, 1, 2):
            s = load_scenario(name, seed)
            assert s.layout is None
            assert s.seed == seed
    with pytest.raises(TypeError):
        SCENARIOS["new"] = SCENARIOS["paper-2"]  # type: ignore[index]


def test_scenario_file_path_loads_like_its_name(tmp_path: Path) -> None:
    text = data_dir().joinpath(SCENARIOS["paper-4"].file).read_text()
    path = tmp_path / "copy.yaml"
    path.write_text(text)
    assert load_scenario(path, seed=5) == load_scenario("paper-4", seed=5)
    assert load_scenario(str(path), seed=5) == load_scenario("paper-4", seed=5)


def test_paper_files_state_no_default_value() -> None:
    """Defaults live in formula_mpc.config; a file repeating one would drift from it."""
    defaults = {**vars(SimConfig()), **{f"robot.{k}": v for k, v in vars(RobotParams()).items()}}
    for name in scenario_names():
        data = yaml.safe_load(data_dir().joinpath(SCENARIOS[name].file).read_text())
        flat = {k: v for k, v in data.items() if not isinstance(v, dict | list)}
        flat |= {f"robot.{k}": v for k, v in data.get("robot", {}).items()}
        repeated = {k for k, v in flat.items() if k in defaults and v == defaults[k]}
        assert not repeated, f"{name} repeats defaults {sorted(repeated)}"


def test_same_seed_same_obstacles_different_seeds_differ() -> None:
    for name in PAPER:
        first = load_scenario(name, seed=11).obstacle_array()
        np.testing.assert_array_equal(first, load_scenario(name, seed=11).obstacle_array())
        layouts = [load_scenario(name, seed).obstacle_array() for seed in range(5)]
        for a, b in itertools.combinations(layouts, 2):
            assert a.shape != b.shape or not np.array_equal(a, b)
    assert load_scenario("paper-2").seed == 0
    assert load_scenario("paper-2") == load_scenario("paper-2", seed=0)


def test_scenario_without_layout_ignores_the_seed_but_records_it() -> None:
    data = yaml.safe_load(data_dir().joinpath(SCENARIOS["intersection"].file).read_text())
    del data["perturbation"]
    fixed = scenario_from_dict(data, "intersection.yaml")
    a, b = resolve_scenario(fixed, seed=3), resolve_scenario(fixed)
    assert (a.seed, b.seed) == (3, None)
    np.testing.assert_array_equal(a.start_states(), b.start_states())
    assert a.obstacle_array().shape == (0, 3)


def test_perturbation_seed_zero_is_exact_and_other_seeds_move_starts_and_goals_slightly() -> None:
    for name in ("intersection", "head-on", "narrow-passage"):
        exact = load_scenario(name, seed=0)
        assert exact == load_scenario(name)
        written = read_scenario(name)
        assert written.perturbation is not None
        np.testing.assert_array_equal(exact.start_states(), written.start_states())
        for seed in (1, 2, 3):
            moved = load_scenario(name, seed=seed)
            offset = np.linalg.norm(
                moved.start_states()[:, :2] - exact.start_states()[:, :2], axis=1
            )
            turn = np.angle(np.exp(1j * (moved.start_states()[:, 2] - exact.start_states()[:, 2])))
            assert offset.max() > 0.0
            assert offset.max() <= 0.05 + 1e-9
            assert np.abs(turn).max() <= np.deg2rad(3) + 1e-9
            for g_moved, g_exact in zip(moved.goals(), exact.goals(), strict=True):
                if g_exact is not None:
                    assert np.linalg.norm(g_moved - g_exact) <= 0.05 + 1e-9
            assert moved == load_scenario(name, seed=seed)
            assert resolve_scenario(moved) == moved  # a run's scenario.yaml replays exactly


def test_generated_obstacle_counts_match_the_layout(
    resolved: dict[tuple[str, int], Scenario],
) -> None:
    for name in PAPER:
        layout = read_scenario(name).layout
        assert layout is not None
        count = layout.edge_count + layout.clutter_count
        assert all(resolved[name, seed].obstacle_array().shape == (count, 3) for seed in SEEDS)


def test_corridor_is_free_on_every_seed(resolved: dict[tuple[str, int], Scenario]) -> None:
    """Solvability: a compressed formation in single file on the path keeps clearance s."""
    for name in PAPER:
        layout = read_scenario(name).layout
        assert layout is not None
        for seed in SEEDS:
            s = resolved[name, seed]
            assert corridor_clearance(s).min() >= layout.corridor_half_width
            single_file = layout.corridor_half_width - s.robot.radius
            assert single_file >= s.safety_distance
            assert rigid_sweep_clearance(s)[s.roles().index("leader")] >= single_file - 1e-12


def test_obstacle_gaps_let_a_robot_through_and_spare_start_and_goal(
    resolved: dict[tuple[str, int], Scenario],
) -> None:
    for name in PAPER:
        layout = read_scenario(name).layout
        assert layout is not None
        for seed in SEEDS:
            s = resolved[name, seed]
            obstacles = s.obstacle_array()
            radius, ws = s.robot.radius, s.workspace
            passage = 2 * radius + 2 * s.safety_distance
            centres, radii = obstacles[:, :2], obstacles[:, 2]
            gaps = np.linalg.norm(centres[:, None] - centres[None], axis=-1)
            gaps -= radii[:, None] + radii
            np.fill_diagonal(gaps, np.inf)
            assert gaps.min() >= passage + layout.gap_margin - 1e-9
            walls = np.stack(
                [
                    centres[:, 0] - ws.x_min,
                    ws.x_max - centres[:, 0],
                    centres[:, 1] - ws.y_min,
                    ws.y_max - centres[:, 1],
                ],
                axis=1,
            )
            assert (walls - radii[:, None]).min() >= passage
            for footprint, clearance in (
                (s.start_states()[:, :2], layout.start_clearance),
                (goal_footprint(s), layout.goal_clearance),
            ):
                d = np.linalg.norm(footprint[:, None] - centres[None], axis=-1) - radii - radius
                assert d.min() >= clearance - 1e-9


def test_starts_inside_workspace_and_clear_on_every_seed(
    resolved: dict[tuple[str, int], Scenario],
) -> None:
    for s in resolved.values():
        p, radius, ws = s.start_states()[:, :2], s.robot.radius, s.workspace
        assert np.all(p[:, 0] - radius >= ws.x_min) and np.all(p[:, 0] + radius <= ws.x_max)
        assert np.all(p[:, 1] - radius >= ws.y_min) and np.all(p[:, 1] + radius <= ws.y_max)
        centre = np.linalg.norm(p[:, None] - p[None], axis=-1)
        np.fill_diagonal(centre, np.inf)
        assert centre.min() >= 2 * radius + s.safety_distance
        obstacles = s.obstacle_array()
        surface = np.linalg.norm(p[:, None] - obstacles[None, :, :2], axis=-1) - obstacles[:, 2]
        assert (surface - radius).min() >= s.safety_distance


def test_paper_formations_keep_0_3_m_to_the_walls_along_the_path() -> None:
    for name in PAPER:
        s = load_scenario(name)
        ws, radius = s.workspace, s.robot.radius
        for footprint in (s.start_states()[:, :2], goal_footprint(s)):
            assert footprint[:, 0].min() - radius - ws.x_min >= 0.3
            assert ws.x_max - footprint[:, 0].max() - radius >= 0.3
            assert footprint[:, 1].min() - radius - ws.y_min >= 0.3
            assert ws.y_max - footprint[:, 1].max() - radius >= 0.3


def test_rigid_formation_on_the_path_hits_obstacles_on_most_seeds(
    resolved: dict[tuple[str, int], Scenario],
) -> None:
    """Hardness: without compressing, some follower's footprint enters an obstacle."""
    for name in PAPER:
        hits = []
        for seed in range(20):
            s = resolved[name, seed]
            followers = [i for i, role in enumerate(s.roles()) if role == "follower"]
            hits.append(rigid_sweep_clearance(s)[followers].min() < 0.0)
        assert np.mean(hits) >= 0.7, f"{name}: only {np.mean(hits):.0%} of seeds are hard"


def test_formation_starts_exactly_in_formation(resolved: dict[tuple[str, int], Scenario]) -> None:
    for name in PAPER:
        s = resolved[name, 0]
        formation = s.formation()
        assert formation is not None
        assert formation.leader == 0 and all(formation.members)
        assert formation.followers == tuple(range(1, s.n_robots))
        starts = s.start_states()
        nominal = formation.nominal_states(starts)
        np.testing.assert_allclose(nominal[1:], starts[1:], atol=1e-12)
        assert s.roles() == ("leader",) + ("follower",) * (s.n_robots - 1)
        assert s.goals()[0] is not None and all(g is None for g in s.goals()[1:])


def test_intersection_paths_cross_at_the_origin() -> None:
    s = load_scenario("intersection")
    assert s.formation() is None
    assert s.roles() == ("leader",) * 4
    starts = s.start_states()
    for start, goal in zip(starts, s.goals(), strict=True):
        assert goal is not None
        np.testing.assert_allclose(goal, -start[:2])
        assert segment_distance(np.zeros(2), start[:2], goal) == pytest.approx(0.0, abs=1e-12)
        heading = np.array([np.cos(start[2]), np.sin(start[2])])
        np.testing.assert_allclose(heading, (goal - start[:2]) / 4.0, atol=1e-12)


def _plain(data: Any) -> bool:
    if isinstance(data, dict):
        return all(isinstance(k, str) and _plain(v) for k, v in data.items())
    if isinstance(data, list):
        return all(_plain(v) for v in data)
    return data is None or type(data) in (str, int, float, bool)


@pytest.mark.parametrize("name", list(SCENARIOS))
def test_to_yaml_dict_round_trips(name: str) -> None:
    s = load_scenario(name, seed=7)
    document = s.to_yaml_dict()
    assert _plain(document)
    assert "layout" not in document and document["seed"] == 7
    assert all(len(robot["start"]) == 4 for robot in document["robots"])
    assert Scenario.model_validate(document) == s
    text = scenario_to_yaml(s)
    assert scenario_from_dict(parse_scenario_yaml(text, "out.yaml"), "out.yaml") == s
    assert Scenario.model_validate(copy.deepcopy(document)).to_yaml_dict() == document


def test_unresolved_layout_cannot_be_written() -> None:
    with pytest.raises(ScenarioError, match="layout 'corridor-clutter' is not resolved"):
        read_scenario("paper-2").to_yaml_dict()


def test_generator_reports_an_impossible_request(tmp_path: Path) -> None:
    data = yaml.safe_load(data_dir().joinpath(SCENARIOS["paper-2"].file).read_text())
    crowded = copy.deepcopy(data)
    crowded["layout"].update(clutter_count=60, max_tries=50)
    path = tmp_path / "crowded.yaml"
    path.write_text(yaml.safe_dump(crowded))
    with pytest.raises(ScenarioError, match=r"could not place clutter obstacle \d+ of 60"):
        load_scenario(path)
    narrow = copy.deepcopy(data)
    narrow["layout"]["corridor_half_width"] = 0.1
    path.write_text(yaml.safe_dump(narrow))
    with pytest.raises(ScenarioError, match=r"corridor_half_width 0\.1 m is below"):
        load_scenario(path)


def test_a_layout_that_cannot_fit_is_refused_before_sampling(tmp_path: Path) -> None:
    data = yaml.safe_load(data_dir().joinpath(SCENARIOS["paper-2"].file).read_text())
    data["layout"].update(clutter_count=1500, max_tries=50)
    path = tmp_path / "crowded.yaml"
    path.write_text(yaml.safe_dump(data))
    tic = time.perf_counter()
    with pytest.raises(ScenarioError, match=r"obstacles with their gaps need at least"):
        load_scenario(path)
    assert time.perf_counter() - tic < 1.0
    data["layout"].update(clutter_count=1000, edge_count=1001, max_tries=1)
    path.write_text(yaml.safe_dump(data))
    with pytest.raises(ScenarioError, match=r"generated exceed 2000 obstacles"):
        load_scenario(path)


def test_a_zero_length_leader_path_is_refused_by_the_corridor_layout(tmp_path: Path) -> None:
    data = yaml.safe_load(data_dir().joinpath(SCENARIOS["paper-2"].file).read_text())
    leader = next(r for r in data["robots"] if r["role"] == "leader")
    leader["goal"] = list(leader["start"][:2])
    path = tmp_path / "still.yaml"
    path.write_text(yaml.safe_dump(data))
    with pytest.raises(ScenarioError, match=r"path from its start to its goal is 0 m long"):
        load_scenario(path)


def test_a_run_too_large_for_memory_is_refused_before_simulating() -> None:
    data = read_scenario("head-on").model_dump(mode="json", exclude_none=True)
    ws = data["workspace"]
    x, y0 = ws["x_min"] + 0.5, ws["y_min"] + 0.3
    team = [
        {"name": f"r{i}", "role": "leader", "start": [x, y0 + 0.3 * i, 0.0], "goal": [x, y0]}
        for i in range(4)
    ]
    data.update(dt=0.001, duration=999.0, robots=team, obstacles=[])
    with pytest.raises(ScenarioError, match=r"would take about [\d.]+ GiB, above the 2 GiB"):
        scenario_from_dict(data)


@pytest.mark.parametrize(
    ("text", "problem"),
    [
        ("duration: 010", "'010' is ambiguous (YAML 1.1 reads it as 8)"),
        ("duration: 1:30", "'1:30' is ambiguous (YAML 1.1 reads it as 90)"),
        ("duration: 1_000", "'1_000' is ambiguous"),
        ("workspace: {x_min: 0, x_max: 1, y_min: 0, y_max: 1, walls: no}", "'no' is ambiguous"),
    ],
)
def test_ambiguous_yaml_1_1_scalars_are_refused_with_their_line(text: str, problem: str) -> None:
    with pytest.raises(ScenarioError, match=re.escape(problem)) as info:
        parse_scenario_yaml(f"name: x\n{text}\n", "x.yaml")
    assert "(line 2, column" in str(info.value)


def test_yaml_1_2_numbers_are_read_as_written() -> None:
    data = parse_scenario_yaml("a: 1e-3\nb: 0o17\nc: .5\nd: 10\ne: NaN\n", "x.yaml")
    assert data["a"] == 1e-3 and data["b"] == 15 and data["c"] == 0.5 and data["d"] == 10
    assert math.isnan(data["e"])


def test_the_memory_estimate_counts_robot_pairs_and_obstacles() -> None:
    from formula_mpc.scenarios.schema import BYTES_PER_PAIR_STEP, BYTES_PER_ROBOT_STEP, run_bytes

    assert run_bytes(1, 0, 9) == 10 * BYTES_PER_ROBOT_STEP
    assert run_bytes(3, 2, 0) == 3 * BYTES_PER_ROBOT_STEP + (3 + 6) * BYTES_PER_PAIR_STEP
    # 512 robots: the pair table dominates, a few hundred steps at most
    assert run_bytes(512, 0, 1000) > 2 << 30 > run_bytes(512, 0, 400)


@pytest.mark.parametrize(
    "text",
    ["dt: !!python/object/apply:os.system ['true']", "dt: !!python/name:os.system", "dt: !x 1"],
)
def test_the_strict_loader_stays_safe(text: str) -> None:
    with pytest.raises(ScenarioError, match=r"invalid YAML: .*\(line 2, column"):
        parse_scenario_yaml(f"name: x\n{text}\n", "x.yaml")


def test_what_the_writer_dumps_the_strict_loader_reads_back_equal() -> None:
    from formula_mpc.scenarios.yaml_loader import dump_yaml, load_yaml

    data = {"s": ["1e3", "010", "yes", "1:30", "nan", "2026-01-01"], "f": [1e-5, 0.1, 1e300]}
    assert load_yaml(dump_yaml(data)) == data


def test_names_moved_out_of_the_schema_module_still_import_with_a_warning() -> None:
    from formula_mpc.scenarios import layouts, parts, schema

    with pytest.warns(DeprecationWarning, match="formula_mpc.scenarios.layouts"):
        from formula_mpc.scenarios.schema import CorridorClutterLayout
    assert CorridorClutterLayout is layouts.CorridorClutterLayout
    with pytest.warns(DeprecationWarning, match="formula_mpc.scenarios.parts"):
        assert schema.Finite is parts.Finite
    with pytest.raises(AttributeError, match="no attribute 'Nonexistent'"):
        _ = schema.Nonexistent
