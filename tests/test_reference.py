"""The leader's reference: the path heading, and the goal capture of the MPC's horizon."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from formula_mpc.config import LeaderConfig, MPCConfig, RobotParams
from formula_mpc.dynamics import Unicycle
from formula_mpc.mpc import make_solver, solve_clf
from formula_mpc.reference import capture_heading, leader_reference_trajectory

CFG = LeaderConfig()
START, GOAL = np.array([0.0, 0.0]), np.array([2.0, 1.0])
DIRECTION = (GOAL - START) / np.linalg.norm(GOAL - START)
PATH_HEADING = float(np.arctan2(DIRECTION[1], DIRECTION[0]))
NORMAL = np.array([-DIRECTION[1], DIRECTION[0]])
DT, STEPS = 0.05, 20


@pytest.mark.parametrize("remaining", [2.0, 0.5, 0.2, 0.07, 0.01, 0.0])
def test_a_leader_on_its_path_gets_the_path_heading(remaining: float) -> None:
    position = GOAL - remaining * DIRECTION
    trajectory = leader_reference_trajectory(position, START, GOAL, CFG, DT, STEPS)
    np.testing.assert_allclose(trajectory[:, 2], PATH_HEADING, atol=1e-12)


def test_a_leader_beside_its_goal_heads_for_it() -> None:
    position = GOAL - 0.03 * DIRECTION + 0.18 * NORMAL  # pushed off its path, 0.18 m aside
    trajectory = leader_reference_trajectory(position, START, GOAL, CFG, DT, STEPS)
    bearing = np.arctan2(*(GOAL - position)[::-1])
    np.testing.assert_allclose(trajectory[:, 2], bearing, atol=1e-12)
    assert abs(bearing - PATH_HEADING) > 1.0  # mostly sideways: the path heading is no use
    # Positions and speeds are those of the path, as without the capture.
    plain = leader_reference_trajectory(
        position, START, GOAL, replace(CFG, goal_capture=False), DT, STEPS
    )
    np.testing.assert_array_equal(trajectory[:, [0, 1, 3]], plain[:, [0, 1, 3]])
    np.testing.assert_allclose(plain[:, 2], PATH_HEADING, atol=1e-12)


def test_the_capture_works_only_inside_the_slow_radius() -> None:
    aside = GOAL - 0.5 * DIRECTION + 0.5 * NORMAL  # 0.71 m from the goal: outside
    assert np.linalg.norm(GOAL - aside) > CFG.slow_radius
    assert capture_heading(aside, GOAL, DIRECTION, CFG) == pytest.approx(PATH_HEADING, abs=1e-12)


def test_the_turn_grows_with_the_distance_from_the_path_line() -> None:
    hold = CFG.heading_hold_radius

    def heading(aside: float) -> float:
        # From beside the goal the bearing is 90 degrees to the right of the path.
        return capture_heading(GOAL + aside * NORMAL, GOAL, DIRECTION, CFG)

    assert heading(0.5 * hold) == pytest.approx(PATH_HEADING, abs=1e-12)
    assert heading(1.5 * hold) == pytest.approx(PATH_HEADING - np.pi / 4, abs=1e-12)
    assert heading(2.5 * hold) == pytest.approx(PATH_HEADING - np.pi / 2, abs=1e-12)
    assert capture_heading(GOAL, GOAL, DIRECTION, CFG) == PATH_HEADING  # at the goal


@pytest.mark.parametrize("past", [0.075, 0.2, 0.4])
def test_a_leader_past_its_goal_never_turns_around(past: float) -> None:
    # Just past the goal the bearing points backwards and its side flips with the sign of
    # a tiny sideways offset: near the path's line the path's heading holds.
    for side in (-1e-9, 0.0, 1e-9, 0.04):
        position = GOAL + past * DIRECTION + side * NORMAL
        assert capture_heading(position, GOAL, DIRECTION, CFG) == PATH_HEADING
    # Well aside, it turns back towards the line, at most 90 degrees off the path.
    position = GOAL + past * DIRECTION + 0.18 * NORMAL
    heading = capture_heading(position, GOAL, DIRECTION, CFG)
    assert heading == pytest.approx(PATH_HEADING - np.pi / 2, abs=1e-12)


def test_config_rejects_a_non_positive_hold_radius() -> None:
    with pytest.raises(ValueError, match="heading_hold_radius"):
        LeaderConfig(heading_hold_radius=0.0)
    assert LeaderConfig(goal_capture=False).goal_capture is False  # a switch, not a sign


def _park_beside_the_goal(leader: LeaderConfig, seconds: float = 12.0) -> float:
    """MPC-CLF (FORMULA's weights) from rest 0.18 m beside the goal, heading along the
    path; returns the final distance to the goal [m]."""
    robot, mpc = RobotParams(), MPCConfig.formula()
    solver, dynamics = make_solver(mpc), Unicycle(robot)
    x = np.array([*(GOAL - 0.03 * DIRECTION + 0.18 * NORMAL), PATH_HEADING, 0.0])
    warm = None
    for _ in range(round(seconds / DT)):
        x_ref = leader_reference_trajectory(x[:2], START, GOAL, leader, DT, mpc.horizon_steps)
        sol = solve_clf(solver, x[None], [x_ref], robot, mpc, DT, [warm])[0]
        x, warm = dynamics.step(x, sol.u, DT), sol.warm_start
    return float(np.linalg.norm(x[:2] - GOAL))


def test_a_leader_pushed_beside_its_goal_drives_to_it_instead_of_parking() -> None:
    tolerance = 0.15  # SimConfig.goal_tolerance
    assert _park_beside_the_goal(CFG) < 0.5 * tolerance
    # Without the capture the MPC-CLF parks beside the goal (a unicycle cannot slide).
    assert _park_beside_the_goal(replace(CFG, goal_capture=False)) > tolerance
