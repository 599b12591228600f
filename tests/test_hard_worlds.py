"""FORMULA with the learned barrier on worlds it was not trained on: moved, turned and
re-ordered copies of the paper's worlds, large pillars, dense clutter, a walled channel,
an asymmetric crossing and a start at speed (tests/worlds.py)."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

import worlds
from formula_mpc.run import run
from formula_mpc.scenarios import Scenario


def _formula(scenario: Scenario, **barrier: object) -> dict:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # fallback warnings are checked where they matter
        return run(scenario, "formula", params={"barrier": dict(barrier)}).metrics


def _safe(metrics: dict) -> None:
    assert metrics["collisions"] == 0, metrics
    assert metrics["unsafe_feasible_steps"] == 0, metrics
    assert metrics["workspace_exits"] == 0, metrics
    assert metrics["min_distance"] >= 0.05 - 1e-9, metrics


def _back(states: np.ndarray, shift: tuple[float, float], turns: int) -> np.ndarray:
    """Positions of a moved world's run in the original frame."""
    p = states[..., :2] - np.asarray(shift)
    for _ in range(turns % 4):
        p = np.stack([p[..., 1], -p[..., 0]], axis=-1)
    return p


MOVES = [((30.0, 30.0), 0), ((-1000.0, 1000.0), 0), ((0.0, 0.0), 1), ((7.0, -3.0), 3)]


@pytest.mark.parametrize(("shift", "turns"), MOVES)
def test_a_moved_or_turned_world_behaves_the_same(shift: tuple[float, float], turns: int) -> None:
    data = worlds.document("paper-4", seed=0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        base = run(worlds.moved(data, (0.0, 0.0)), "formula")
        moved = run(worlds.moved(data, shift, turns), "formula")
    # The same motion up to round-off at first. The closed loop then amplifies the
    # round-off of the moved coordinates (1e-6 m after about 10 steps, 1 cm after 100-180:
    # the SQP's iteration counts and the filter's active sets are discrete), so over the
    # whole run the test asks for the same safety and outcome and a close formation error.
    early = _back(moved.trajectory.states[:6], shift, turns)
    np.testing.assert_allclose(early, base.trajectory.states[:6, :, :2], atol=1e-8)
    _safe(base.metrics)
    _safe(moved.metrics)
    for key in ("safety_rate", "collisions", "unsafe_feasible_steps", "workspace_exits"):
        assert moved.metrics[key] == base.metrics[key], key
    # The closest approach is where the filter holds s + margin: equal to well within 1 mm.
    assert moved.metrics["min_distance"] == pytest.approx(base.metrics["min_distance"], abs=1e-3)
    assert moved.metrics["barrier_fallbacks"] == base.metrics["barrier_fallbacks"] == 0
    assert moved.metrics["success"] == base.metrics["success"]
    error, reference = moved.metrics["avg_formation_error"], base.metrics["avg_formation_error"]
    assert error == pytest.approx(reference, rel=0.15)


def test_reordering_the_obstacles_changes_nothing() -> None:
    data = worlds.document("paper-4", seed=1)
    base = _formula(worlds.moved(data, (0.0, 0.0)))
    data = {**data, "obstacles": list(reversed(data["obstacles"]))}
    shuffled = _formula(worlds.moved(data, (0.0, 0.0)))
    assert shuffled["avg_formation_error"] == pytest.approx(base["avg_formation_error"], rel=1e-6)
    assert shuffled["min_distance"] == pytest.approx(base["min_distance"], abs=1e-9)


@pytest.mark.parametrize("radius", [0.6, 1.0, 2.0])
def test_large_pillars_on_the_path_are_safe_through_the_analytic_fallback(radius: float) -> None:
    scenario = worlds.pillars_on_path(radius, n=1)
    with pytest.warns(UserWarning, match="outside its certified domain"):
        metrics = run(scenario, "formula").metrics
    _safe(metrics)
    assert metrics["barrier_fallbacks"] > 0
    assert metrics["goal_reached"]


@pytest.mark.slow
@pytest.mark.parametrize("seed", range(4))
def test_dense_clutter_on_the_leaders_path_is_safe(seed: int) -> None:
    _safe(_formula(worlds.dense_clutter(seed)))


def test_walls_keep_the_team_inside_a_channel() -> None:
    metrics = _formula(worlds.channel())
    _safe(metrics)
    assert metrics["success"]


def test_asymmetric_crossing_keeps_the_safety_distance() -> None:
    for offset in (0.0, 0.15, 0.4):
        _safe(_formula(worlds.crossing(offset)))


def test_a_start_that_cannot_be_kept_safe_is_reported_not_hidden() -> None:
    metrics = _formula(worlds.start_at_speed(0.5, 0.1))
    assert metrics["infeasible_start"] == [0]
    assert metrics["unsafe_feasible_steps"] == 0  # every unsafe state is on the record
    assert metrics["filter_infeasible"] > 0


def test_a_start_at_speed_with_room_to_brake_is_safe() -> None:
    metrics = _formula(worlds.start_at_speed(0.5, 0.3))
    _safe(metrics)
    assert metrics["infeasible_start"] == []


def test_safety_margin_moves_the_learned_barrier() -> None:
    scenario = worlds.pillars_on_path(0.3, n=1)
    tight = run(scenario, "formula", params={"safety": {"margin": 0.0}}).metrics
    wide = run(scenario, "formula", params={"safety": {"margin": 0.1}}).metrics
    _safe(tight)
    _safe(wide)
    assert wide["min_distance"] >= 0.05 + 0.1 - 1e-6
    assert tight["min_distance"] < wide["min_distance"] - 0.05


def test_neural_and_analytic_barriers_both_keep_s_on_the_shipped_worlds() -> None:
    for kind in ("neural", "analytic"):
        for name in ("paper-2", "paper-8"):
            metrics = _formula(worlds.moved(worlds.document(name, seed=5), (0.0, 0.0)), kind=kind)
            _safe(metrics)
            assert metrics["barrier_kind"] == kind


def test_hard_worlds_are_what_they_claim() -> None:
    big = worlds.pillars_on_path(2.0, n=1).obstacle_array()
    assert big[0, 2] == 2.0
    clutter = worlds.dense_clutter(0)
    leader = clutter.start_states()[0, :2]
    goal = clutter.goals()[0]
    obstacles = clutter.obstacle_array()
    # Some obstacles sit within a robot width of the leader's straight path.
    direction = (goal - leader) / np.linalg.norm(goal - leader)
    rel = obstacles[:, :2] - leader
    offsets = np.abs(direction[0] * rel[:, 1] - direction[1] * rel[:, 0]) - obstacles[:, 2]
    assert np.sum(offsets < 0.2) >= 3
