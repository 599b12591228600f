"""APF baseline: the repulsive field's shape and the method's bounds."""

from __future__ import annotations

import numpy as np

from formula_mpc.config import APFConfig
from formula_mpc.controllers.apf import repulsion
from formula_mpc.run import run

CFG = APFConfig()


def test_repulsion_points_away_and_vanishes_beyond_the_influence_distance() -> None:
    circle = np.array([[1.0, 0.0, 0.2]])
    near = repulsion(np.array([0.5, 0.0]), circle, 0.1, 0.05, CFG)  # clearance 0.15 beyond s
    assert near[0] < 0 and abs(near[1]) < 1e-12
    expected = CFG.repulsion_gain * (1 / 0.15 - 1 / CFG.influence_distance)
    assert np.isclose(np.linalg.norm(near), expected)
    far = repulsion(np.array([-0.5, 0.0]), circle, 0.1, 0.05, CFG)  # clearance 1.15
    np.testing.assert_array_equal(far, 0.0)


def test_repulsion_stays_finite_inside_an_obstacle() -> None:
    push = repulsion(np.array([1.05, 0.0]), np.array([[1.0, 0.0, 0.2]]), 0.1, 0.05, CFG)
    assert np.all(np.isfinite(push)) and push[0] > 0


def test_apf_respects_input_bounds_and_collides_in_clutter() -> None:
    result = run("paper-8", "apf", seed=0)
    scenario = result.scenario
    p = scenario.robot_params()
    u = result.trajectory.inputs
    assert np.all(np.abs(u[..., 1]) <= p.omega_max + 1e-12)
    assert np.all((u[..., 0] >= p.a_min - 1e-12) & (u[..., 0] <= p.a_max + 1e-12))
    # No safety filter: APF is the baseline that is expected to collide in dense clutter.
    assert result.metrics["collisions"] > 0
    assert result.metrics["filter_infeasible"] == 0
