"""The deadlock resolver's escape round a failed robot and the park on a slot at rest
(formula_mpc.escape, docs/faults.md "After a failure")."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from formula_mpc.config import DeadlockConfig
from formula_mpc.controllers import make_controller
from formula_mpc.controllers.base import escape_step, knows_failure
from formula_mpc.controllers.formula import FormulaState
from formula_mpc.deadlock import DeadlockState
from formula_mpc.escape import (
    approach,
    escape_angle,
    escape_heading,
    escape_path,
    turn_in_place,
)
from formula_mpc.metrics import compute_metrics
from formula_mpc.scenarios import load_scenario
from formula_mpc.simulate import simulate
from formula_mpc.world import World

RADIUS, CLEARANCE = 0.1, 0.1
NO_WALLS = np.zeros((0, 3))
# A robot wedged between a failed robot (south-east) and an obstacle (north-east), its
# slot far to the east: seed 10 of paper-4 with F1 failed at 5 s, where it stood.
WEDGED = np.array([2.35, 2.94])
WEDGE = np.array([[2.49, 2.70, 0.10], [2.62, 3.18, 0.17], [1.80, 3.55, 0.25]])
SLOT = np.array([8.0, 3.15])


def _gap(points, circles):
    centres = np.asarray(circles)[:, :2]
    return np.hypot(*(points[:, None, :] - centres[None]).transpose(2, 0, 1)) - (
        np.asarray(circles)[None, :, 2] + RADIUS
    )


def test_the_escape_path_keeps_the_clearance_from_everything_away_from_the_start():
    path = escape_path(WEDGED, SLOT, WEDGE, NO_WALLS, RADIUS, CLEARANCE)
    assert path is not None
    assert np.allclose(path[0], WEDGED)
    assert np.all(np.hypot(*np.diff(path, axis=0).T) <= 0.05 * np.sqrt(2) + 1e-12)
    away = np.hypot(*(path - WEDGED).T) > 0.15
    assert np.all(_gap(path[away], WEDGE) >= CLEARANCE - 1e-9)
    # near the start it never gets closer to anything than the robot is now
    now = _gap(WEDGED[None], WEDGE)[0]
    assert np.all(_gap(path[~away], WEDGE) >= np.minimum(now, CLEARANCE) - 1e-9)
    # it leaves the searched disk (1.5 m) on its rim: the slot is 5.7 m away
    assert np.hypot(*(path[-1] - WEDGED)) > 1.4


def test_the_escape_heading_leads_out_of_the_wedge_where_the_fixed_turn_does_not():
    angle = escape_angle(WEDGED, SLOT, WEDGE, NO_WALLS, RADIUS, CLEARANCE)
    assert angle is not None
    heading = escape_heading(WEDGED, SLOT, angle)
    fixed = escape_heading(WEDGED, SLOT, DeadlockConfig().turn_angle)

    def free_run(h):  # how far a straight drive along h keeps each gap clear or growing
        steps = np.arange(0.0, 0.6, 0.01)[:, None] * np.array([np.cos(h), np.sin(h)])
        gaps = _gap(WEDGED + steps, WEDGE)
        ok = np.all((gaps >= CLEARANCE) | (gaps >= gaps[0] - 1e-9), axis=1)
        return 0.6 if ok.all() else float(np.argmin(ok)) * 0.01

    assert free_run(heading) >= 0.3
    assert free_run(fixed) < 0.05


def test_the_escape_is_the_same_in_a_translated_and_a_quarter_turned_world():
    angle = escape_angle(WEDGED, SLOT, WEDGE, NO_WALLS, RADIUS, CLEARANCE)
    shift = np.array([-13.7, 4.2])
    moved = WEDGE.copy()
    moved[:, :2] += shift
    translated = escape_angle(WEDGED + shift, SLOT + shift, moved, NO_WALLS, RADIUS, CLEARANCE)
    assert translated == pytest.approx(angle, abs=1e-9)
    quarter = np.array([[0.0, -1.0], [1.0, 0.0]])
    turned = WEDGE.copy()
    turned[:, :2] = WEDGE[:, :2] @ quarter.T
    rotated = escape_angle(quarter @ WEDGED, quarter @ SLOT, turned, NO_WALLS, RADIUS, CLEARANCE)
    assert rotated == pytest.approx(angle, abs=0.1)  # the grid's ties may break otherwise


def test_a_robot_boxed_in_has_no_escape():
    ring = np.array(
        [[0.5 * np.cos(a), 0.5 * np.sin(a), 0.2] for a in np.linspace(0, 2 * np.pi, 13)[:-1]]
    )
    assert escape_path(np.zeros(2), SLOT, ring, NO_WALLS, RADIUS, CLEARANCE) is None
    assert escape_angle(np.zeros(2), SLOT, ring, NO_WALLS, RADIUS, CLEARANCE) is None


def test_walls_bound_the_escape_path():
    walls = np.array([[0.0, 1.0, 0.3]])  # y <= 0.3
    path = escape_path(np.zeros(2), np.array([0.0, 5.0]), NO_WALLS[:0], walls, RADIUS, 0.05)
    assert path is not None
    assert np.all(path[1:, 1] <= 0.3 - RADIUS - 0.05 + 1e-9)


def test_non_finite_positions_give_no_escape_and_bad_grids_are_refused():
    assert escape_path(np.array([np.nan, 0.0]), SLOT, WEDGE, NO_WALLS, RADIUS, CLEARANCE) is None
    with pytest.raises(ValueError, match="cell"):
        escape_path(WEDGED, SLOT, WEDGE, NO_WALLS, RADIUS, CLEARANCE, cell=0.0)
    with pytest.raises(ValueError, match="escape_margin"):
        DeadlockConfig(escape_margin=-0.1)
    with pytest.raises(ValueError, match="escape_cell"):
        DeadlockConfig(escape_cell=0.0)
    with pytest.raises(ValueError, match="200 cells"):
        DeadlockConfig(escape_cell=0.005)  # 1.5 m / 5 mm: refused at load, not mid-run


def test_turning_in_place_brakes_and_turns_towards_the_heading_until_aligned():
    state = np.array([0.0, 0.0, 0.0, 0.05])
    u = turn_in_place(state, 1.0, np.array([0.5, -0.3]), (-2.0, 2.0), -1.0, 0.05, 0.2)
    assert u[0] == pytest.approx(-1.0)  # -v/dt = -1 m/s^2, the strongest braking here
    assert u[1] == pytest.approx(2.0)  # counter-clockwise, at the rate limit
    aligned = turn_in_place(state, 0.1, np.array([0.5, -0.3]), (-2.0, 2.0), -1.0, 0.05, 0.2)
    assert np.array_equal(aligned, [0.5, -0.3])


def test_parking_faces_the_slot_then_drives_on_it_slowly():
    beside = np.array([8.0, 3.34, 0.0, 0.0])  # 0.19 m north of its slot, facing east
    slot = np.array([8.0, 3.15])
    u = approach(beside, slot, 0.1, (-2.0, 2.0), (-1.0, 1.0), 0.05, 0.2)
    assert u[1] < 0 and u[0] <= 0  # turns clockwise, to the south, without driving
    facing = np.array([8.0, 3.34, -np.pi / 2, 0.0])
    u = approach(facing, slot, 0.1, (-2.0, 2.0), (-1.0, 1.0), 0.05, 0.2)
    assert u[0] > 0 and abs(u[1]) < 1e-9
    assert facing[3] + u[0] * 0.05 <= 0.1 + 1e-12  # never above the park speed


def test_only_robots_that_know_of_a_failure_escape():
    scenario = load_scenario("paper-4", seed=0)
    assert not any(knows_failure(o) for o in World(scenario).reset())
    failing = scenario.model_validate(
        {**scenario.model_dump(), "faults": {"failures": [{"robot": "F1", "at_s": 0.0}]}}
    )
    world = World(failing)
    observations = world.reset()
    f1, f3 = failing.names().index("F1"), failing.names().index("F3")
    assert observations[f3].sources_failed is not None and observations[f3].sources_failed.all()
    others = world.neighbours(f3)
    assert observations[f3].others_failed is not None
    assert list(observations[f3].others_failed) == [int(j) == f1 for j in others]
    assert knows_failure(observations[f3])


@pytest.mark.parametrize("seed", [10, 39])
def test_the_rest_of_the_team_arrives_where_the_fixed_turn_left_a_follower_stuck(seed):
    """Seed 10: F3 wedged between the stopped F1 and an obstacle; seed 39: F3 beside its
    slot at rest. Both stood still until the 45 s limit without the escape and the park."""
    scenario = load_scenario("paper-4", seed=seed)
    scenario = scenario.model_validate(
        {**scenario.model_dump(), "faults": {"failures": [{"robot": "F1", "at_s": 5.0}]}}
    )
    controller = make_controller("formula", scenario.robot_params(), scenario.sim_config())
    metrics = compute_metrics(simulate(scenario, controller), scenario, controller.parameters())
    assert metrics["collisions"] == 0
    assert metrics["min_distance_swept"] >= scenario.safety_distance - 1e-3
    assert metrics["success"]
    without = make_controller(
        "formula",
        scenario.robot_params(),
        scenario.sim_config(),
        {"deadlock": {"escape_failures": False}},
    )
    assert not compute_metrics(simulate(scenario, without), scenario)["success"]


def _leader_near_its_goal(speed: float, failure_known: bool):
    """FORMULA's leader of ``paper-4`` at rest (or moving) 0.5 m beside its goal, and its
    horizon reference at rest on the goal."""
    scenario = load_scenario("paper-4", seed=0)
    controller = make_controller("formula", scenario.robot_params(), scenario.sim_config())
    world = World(scenario)
    obs = world.reset()[0]
    spec = world.specs[0]
    goal = np.asarray(spec.goal, dtype=float)
    here = np.array([goal[0], goal[1] + 0.5, 0.0, speed])
    obs = dataclasses.replace(obs, state=here)
    x_hat = np.tile(np.array([goal[0], goal[1], 0.0, 0.0]), (controller.mpc.horizon_steps + 1, 1))
    state = FormulaState(spec=spec, failure_known=failure_known)
    return controller, obs, state, x_hat, goal


def test_a_robot_that_has_known_of_a_failure_parks_on_a_target_at_rest():
    controller, obs, state, x_hat, goal = _leader_near_its_goal(0.0, failure_known=True)
    assert np.allclose(controller._parking(obs, state, x_hat), goal)
    # not without a failure known, not while it moves, not beyond park_radius
    assert controller._parking(*_leader_near_its_goal(0.0, False)[1:4]) is None
    assert controller._parking(*_leader_near_its_goal(0.2, True)[1:4]) is None
    far = dataclasses.replace(obs, state=obs.state + np.array([0.0, 1.0, 0.0, 0.0]))
    assert controller._parking(far, state, x_hat) is None


def _wedged_follower():
    """F3 of ``paper-4`` (F1, its source, failed) placed in the wedge, at rest."""
    scenario = load_scenario("paper-4", seed=0)
    failing = scenario.model_validate(
        {**scenario.model_dump(), "faults": {"failures": [{"robot": "F1", "at_s": 0.0}]}}
    )
    world = World(failing)
    f3 = failing.names().index("F3")
    obs = dataclasses.replace(
        world.reset()[f3],
        state=np.array([*WEDGED, 0.0, 0.0]),
        obstacles=WEDGE,
        obstacle_velocities=None,
        others=np.zeros((0, 4)),
        others_radius=np.zeros(0),
        others_failed=None,
        walls=NO_WALLS,
    )
    return world.specs[f3], obs, np.array([*SLOT, 0.0, 0.0])


def test_an_escape_goes_on_while_the_way_is_blocked_and_times_out_at_its_limit():
    cfg = DeadlockConfig()
    spec, obs, x_hat = _wedged_follower()
    going = escape_step(cfg, DeadlockState(active=True, events=1, angle=0.1), spec, obs, x_hat)
    assert going.active and abs(going.angle) > cfg.escape_release_angle  # planned again
    assert going.active_time == pytest.approx(spec.dt)
    late = DeadlockState(active=True, events=1, angle=2.0, active_time=cfg.escape_max_time)
    ended = escape_step(cfg, late, spec, obs, x_hat)
    assert not ended.active and ended.angle is None and ended.timed_out and ended.events == 1


def test_an_escape_ends_once_the_way_on_is_straight_but_not_before_its_minimum_time():
    cfg = DeadlockConfig()
    spec, obs, _ = _wedged_follower()
    ahead = np.array([WEDGED[0] - 0.4, WEDGED[1], 0.0, 0.0])  # free, straight to the west
    early = escape_step(cfg, DeadlockState(active=True, events=1, angle=1.0), spec, obs, ahead)
    assert early.active and abs(early.angle) <= cfg.escape_release_angle
    done = DeadlockState(active=True, events=1, angle=1.0, active_time=cfg.min_active_time)
    released = escape_step(cfg, done, spec, obs, ahead)
    assert not released.active and released.angle is None and not released.timed_out
