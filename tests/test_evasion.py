"""Evasion against moving obstacles (formula_mpc.evasion): a robot at rest is not a target."""

from __future__ import annotations

import math

import numpy as np
import pytest

from formula_mpc.barriers import DistanceBarrier
from formula_mpc.config import BarrierFilterConfig, RobotParams
from formula_mpc.controllers import make_controller
from formula_mpc.dynamics import Unicycle
from formula_mpc.evasion import (
    PREDICTION_STEP,
    evasive_input,
    margins,
    required_clearance,
    rollout,
    surroundings,
)
from formula_mpc.metrics import compute_metrics
from formula_mpc.safety_filter import SafetyFilter
from formula_mpc.scenarios import resolve_scenario, scenario_from_dict
from formula_mpc.simulate import simulate

ROBOT = RobotParams()
S = 0.05
MARGIN = 0.02
LOOKAHEAD = 1.0


def _standing_robot_scenario(obstacle_velocity: tuple[float, float], duration: float = 10.0):
    """A leader at rest on its own goal at (3, 2), facing +x, and an obstacle 2 m ahead
    of it that comes at it with ``obstacle_velocity`` (run on after the goal is reached)."""
    return resolve_scenario(
        scenario_from_dict(
            {
                "name": "standing",
                "workspace": {"x_min": 0.0, "x_max": 8.0, "y_min": 0.0, "y_max": 4.0},
                "duration": duration,
                "robots": [
                    {"name": "L", "role": "leader", "start": [3.0, 2.0, 0.0], "goal": [3.0, 2.0]}
                ],
                "obstacles": [
                    {
                        "x": 5.0,
                        "y": 2.0,
                        "r": 0.25,
                        "motion": {
                            "kind": "constant-velocity",
                            "velocity": list(obstacle_velocity),
                        },
                    }
                ],
            },
            source="standing.yaml",
        )
    )


def _run(method: str, params: dict | None = None, velocity=(-0.3, 0.0)) -> dict:
    scenario = _standing_robot_scenario(velocity)
    controller = make_controller(method, scenario.robot_params(), scenario.sim_config(), params)
    trajectory = simulate(scenario, controller, stop_when_settled=False)
    return compute_metrics(trajectory, scenario, controller.parameters())


@pytest.mark.parametrize("method", ["formula", "clf-cbf-qp"])
def test_a_robot_at_rest_drives_out_of_the_way_of_an_oncoming_obstacle(method: str) -> None:
    metrics = _run(method)
    assert metrics["collisions"] == 0
    # It keeps most of the reserve the manoeuvres aim for (s + margin + 1 s x 0.3 m/s).
    assert metrics["min_distance_swept"] >= 0.3


def test_without_evasion_the_robot_at_rest_is_hit() -> None:
    """The case is real: the filter's rows alone cannot turn a robot at rest away."""
    metrics = _run("formula", {"safety": {"evasion_horizon": 0.0}})
    assert metrics["collisions"] > 0
    assert metrics["min_distance_swept"] < 0.0


def _oncoming(state, velocity=(-0.3, 0.0), centre=(4.2, 2.0), u_ref=(0.0, 0.0)):
    around = surroundings(
        np.array([[*centre, 0.25]]), np.array([velocity]), np.zeros((0, 4)), 0.1, None
    )
    speed = np.hypot(*velocity)
    needed = required_clearance(np.array([speed]), S, MARGIN, LOOKAHEAD)
    u = evasive_input(np.asarray(state, float), np.array(u_ref), around, ROBOT, needed, 3.0, 16)
    return u, around, needed


def test_an_obstacle_that_moves_away_or_passes_wide_leaves_the_nominal_input() -> None:
    assert _oncoming([3.0, 2.0, 0.0, 0.0], velocity=(0.3, 0.0))[0] is None
    assert _oncoming([3.0, 2.0, 0.0, 0.0], centre=(4.2, 3.5))[0] is None


def test_an_oncoming_obstacle_turns_a_robot_at_rest_and_its_manoeuvre_clears_it() -> None:
    state = np.array([3.0, 2.0, 0.0, 0.0])
    u, around, needed = _oncoming(state)
    assert u is not None
    assert abs(u[1]) == pytest.approx(ROBOT.omega_max)  # turns at full rate first
    # Follow the manoeuvre the input starts: its roll-out keeps the needed clearance from
    # a second on (the first second is spent turning and accelerating).
    heading = state[2] + math.copysign(math.pi / 2, u[1])
    path = rollout(state, np.array([heading]), np.array([False]), ROBOT, 30)
    clear = margins(path, around, ROBOT.radius, needed)[0]
    assert clear[int(1.0 / PREDICTION_STEP) :].min() >= -1e-9


@pytest.mark.parametrize("angle", [0.7, -2.1, math.pi])
def test_evasion_is_the_same_in_a_rotated_and_translated_world(angle: float) -> None:
    state = np.array([3.0, 2.0, 0.3, 0.1])
    centre, velocity = np.array([4.6, 2.4]), np.array([-0.25, -0.1])
    u, _, _ = _oncoming(state, tuple(velocity), tuple(centre))
    rotation = np.array([[math.cos(angle), -math.sin(angle)], [math.sin(angle), math.cos(angle)]])
    shift = np.array([-7.0, 11.0])
    turned = np.array([*(rotation @ state[:2] + shift), state[2] + angle, state[3]])
    u_turned, _, _ = _oncoming(turned, tuple(rotation @ velocity), tuple(rotation @ centre + shift))
    assert u is not None and u_turned is not None
    np.testing.assert_allclose(u_turned, u, atol=1e-9)


def test_evasion_settings_are_checked() -> None:
    with pytest.raises(ValueError, match="evasion_headings"):
        BarrierFilterConfig(evasion_headings=0)
    with pytest.raises(ValueError, match="evasion_horizon"):
        BarrierFilterConfig(evasion_horizon=-1.0)


def test_a_non_finite_perception_leaves_the_reference_to_the_filter() -> None:
    from formula_mpc.evasion import evasive_references

    state = np.array([[3.0, 2.0, 0.0, 0.0]])
    around = surroundings(
        np.array([[4.2, 2.0, 0.25]]), np.array([[np.nan, 0.0]]), np.zeros((0, 4)), 0.1, None
    )
    refs, evading = evasive_references(
        state, np.zeros((1, 2)), [around], ROBOT, S, MARGIN, LOOKAHEAD, 3.0, 16
    )
    assert not evading.any()
    np.testing.assert_array_equal(refs, np.zeros((1, 2)))


@pytest.mark.parametrize(
    ("failed", "share", "acceleration", "evades"),
    [
        (True, 1.0, None, True),
        (True, 1.0, (0.0, 0.0), True),
        (True, 1.0, (1.0, 0.0), False),
        (False, 1.0, (0.0, 0.0), False),
        (False, 0.5, None, False),
    ],
)
def test_a_failed_robot_drifting_at_a_robot_at_rest_is_evaded_like_an_obstacle(
    failed: bool, share: float, acceleration: tuple[float, float] | None, evades: bool
) -> None:
    """A failed robot rolling at 0.4 m/s towards a robot at rest: the robot turns away as
    from a moving obstacle, unless the failed robot is known to brake (acceleration
    against its motion, -x). A robot that has not failed is left to the rows, whether it
    shares the condition (0.5) or announced its input in a second round (share 1)."""
    safety = SafetyFilter(
        DistanceBarrier(robot_radius=ROBOT.radius, clearance=S + MARGIN),
        Unicycle(ROBOT),
        BarrierFilterConfig(),
        dt=0.05,
        safety_distance=S,
    )
    state = np.array([[3.0, 2.0, 0.0, 0.0]])
    drifting = np.array([[4.0, 2.0, math.pi, 0.4]])
    (result,) = safety.certify(
        state,
        np.zeros((1, 2)),
        [np.zeros((0, 3))],
        [drifting],
        [np.array([0.1])],
        others_share=[np.array([share])],
        others_acceleration=None if acceleration is None else [np.array([acceleration])],
        others_failed=[np.array([failed])],
    )
    turned = bool(abs(result.u[1]) > 0.5 * ROBOT.omega_max)
    assert turned is evades
