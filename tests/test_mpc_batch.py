"""The batch-first solver: a robot's answer does not depend on the batch it is solved in.

Held by tolerances, not bits: a robot in a team batch gets its answer alone to 1e-9 in its
plan (batched matrix products may round differently), the same status, and permuting the
robots permutes the answers. Mixed batches (cold and warm starts, MPC-CLF and MPC-CBF with
different numbers of circles, a problem with NaN) are split by structure and each group
keeps its robots' answers.
"""

from __future__ import annotations

import numpy as np
import pytest

from formula_mpc.config import MPCCBFConfig, MPCConfig, RobotParams, SimConfig, config_to_dict
from formula_mpc.controllers import make_controller
from formula_mpc.mpc import (
    SolveStatus,
    WarmStart,
    cbf_problem,
    cbf_problems,
    clf_problem,
    make_solver,
    solve_batch,
)
from formula_mpc.mpc.sqp import SQPOptions
from formula_mpc.run import _replayed

ROBOT, DT = RobotParams(), 0.05
PLAN_TOL = 1e-9


def _clf_team(count: int, seed: int) -> tuple[list, list]:
    """MPC-CLF problems of robots off a moving slot, half of them warm-started."""
    rng = np.random.default_rng(seed)
    cfg = MPCConfig()
    solver = make_solver(cfg)
    n = cfg.horizon_steps
    problems, warms = [], []
    for r in range(count):
        x0 = np.array([*rng.uniform(-1, 1, 2), rng.uniform(-np.pi, np.pi), rng.uniform(0, 0.4)])
        x_hat = np.zeros((n + 1, 4))
        x_hat[:, 0] = 0.3 * DT * np.arange(n + 1)
        x_hat[:, 3] = 0.3
        warm = None
        if r % 2:
            warm = solver.solve(clf_problem(x0, x_hat, ROBOT, cfg, DT), None).warm_start
        problems.append(
            clf_problem(x0, x_hat, ROBOT, cfg, DT, None if warm is None else warm.inputs)
        )
        warms.append(warm)
    return problems, warms


def _cbf_problem(seed: int, circles: int):
    rng = np.random.default_rng(seed)
    cfg = MPCCBFConfig()
    n = cfg.horizon_steps
    x_ref = np.zeros((n + 1, 4))
    x_ref[:, 0] = 0.3 * DT * np.arange(n + 1) + 0.4
    x_ref[:, 3] = 0.3
    centers = np.broadcast_to(rng.uniform(-0.3, 1.2, (1, circles, 2)), (n + 1, circles, 2))
    radii = np.full((n + 1, circles), 0.25)
    gammas = np.full(circles, 0.2)
    x0 = np.array([0.0, rng.uniform(-0.1, 0.1), 0.0, 0.2])
    return cbf_problem(x0, x_ref, centers, radii, gammas, ROBOT, cfg, DT), cfg


def _assert_same(got, want) -> None:
    assert got.status == want.status
    np.testing.assert_allclose(got.inputs, want.inputs, rtol=0, atol=PLAN_TOL)
    np.testing.assert_allclose(got.states, want.states, rtol=0, atol=PLAN_TOL)
    assert got.cost == pytest.approx(want.cost, rel=1e-9, abs=1e-12)
    assert got.iterations == want.iterations


def test_a_robot_in_a_team_batch_gets_its_answer_alone() -> None:
    problems, warms = _clf_team(9, seed=3)
    options = SQPOptions.from_config(MPCConfig())
    team = solve_batch(problems, warms, options)
    for problem, warm, got in zip(problems, warms, team, strict=True):
        _assert_same(got, solve_batch([problem], [warm], options)[0])


def test_permuting_the_robots_permutes_the_answers() -> None:
    problems, warms = _clf_team(7, seed=4)
    options = SQPOptions.from_config(MPCConfig())
    order = np.random.default_rng(0).permutation(len(problems))
    straight = solve_batch(problems, warms, options)
    shuffled = solve_batch([problems[i] for i in order], [warms[i] for i in order], options)
    for k, i in enumerate(order):
        _assert_same(shuffled[k], straight[i])


def test_a_mixed_batch_is_split_by_structure_and_keeps_every_answer() -> None:
    clf, clf_warms = _clf_team(3, seed=5)
    cbf_a, _ = _cbf_problem(1, circles=2)
    cbf_b, _ = _cbf_problem(2, circles=3)
    broken = clf_problem(np.array([np.nan, 0.0, 0.0, 0.0]), clf[0].x_ref, ROBOT, MPCConfig(), DT)
    problems = [cbf_a, *clf, broken, cbf_b]
    warms = [None, *clf_warms, WarmStart(inputs=np.zeros((20, 2))), None]
    # MPC-CBF's configuration differs only in the CLF curvature, which CBF problems ignore.
    clf_options = SQPOptions.from_config(MPCConfig())
    got = solve_batch(problems, warms, clf_options)
    assert got[4].status == SolveStatus.INVALID_INPUT and np.isfinite(got[4].u).all()
    for k in (0, 1, 2, 3, 5):
        _assert_same(got[k], solve_batch([problems[k]], [warms[k]], clf_options)[0])


def test_far_padding_circles_change_no_mpc_cbf_answer() -> None:
    problem, cfg = _cbf_problem(7, circles=2)
    options = SQPOptions.from_config(cfg)
    n = cfg.horizon_steps
    cbf = problem.cbf
    far = problem.x0[:2] + 1.0e4
    padded = cbf_problem(
        problem.x0,
        problem.x_ref,
        np.concatenate([cbf.centers, np.broadcast_to(far, (n + 1, 3, 2))], axis=1),
        np.concatenate([cbf.radii, np.zeros((n + 1, 3))], axis=1),
        np.concatenate([1.0 - cbf.decay, np.full(3, 0.2)]),
        ROBOT,
        cfg,
        DT,
    )
    want = solve_batch([problem], [None], options)[0]
    got = solve_batch([padded], [None], options)[0]
    np.testing.assert_allclose(got.inputs, want.inputs, rtol=0, atol=PLAN_TOL)
    assert got.cost == pytest.approx(want.cost, rel=1e-12)
    assert got.evaluation.cbf_slack[:, 2:].max() == 0.0


def test_a_batch_of_mpc_cbf_problems_holds_each_robots_own_problem() -> None:
    """``cbf_problems`` builds, for every robot of a batch, the problem ``cbf_problem``
    builds for it alone: the same reference (headings unwrapped towards its own warm
    start), circles, decays and bounds."""
    rng = np.random.default_rng(5)
    cfg = MPCCBFConfig()
    n, m, b = cfg.horizon_steps, 3, 4
    states = np.column_stack(
        [rng.uniform(-1, 1, (b, 2)), rng.uniform(-np.pi, np.pi, b), rng.uniform(0, 0.5, b)]
    )
    states[2, 3] = 0.7  # above v_max: its band starts above and is driven back
    x_refs = [np.tile([0.5, 0.0, 7.0, 0.3], (n + 1, 1)) for _ in range(b)]  # theta off by 2 pi
    centers = rng.uniform(-1, 1, (b, n + 1, m, 2))
    radii = rng.uniform(0.2, 0.4, (b, n + 1, m))
    gammas = rng.uniform(0.1, 0.3, (b, m))
    warms = [None, rng.uniform(-1, 1, (n, 2)), None, rng.uniform(-1, 1, (n, 2))]
    batch = cbf_problems(states, x_refs, centers, radii, gammas, ROBOT, cfg, DT, warms)
    for r, got in enumerate(batch):
        want = cbf_problem(
            states[r], x_refs[r], centers[r], radii[r], gammas[r], ROBOT, cfg, DT, warms[r]
        )
        for name in ("x0", "x_ref", "tracking_weights", "v_lower", "v_upper"):
            np.testing.assert_array_equal(getattr(got, name), getattr(want, name), err_msg=name)
        for name in ("centers", "radii", "decay"):
            np.testing.assert_array_equal(getattr(got.cbf, name), getattr(want.cbf, name))
        # Independently of cbf_problem: the robot's own circles and decays, its heading
        # unwrapped towards its own, and the speed band of its own speed.
        assert abs(got.x_ref[0, 2] - states[r, 2]) <= np.pi
        np.testing.assert_allclose(got.x_ref[:, 2] % (2 * np.pi), 7.0 % (2 * np.pi), atol=1e-12)
        np.testing.assert_array_equal(got.cbf.centers, centers[r])
        np.testing.assert_allclose(got.cbf.decay, 1.0 - gammas[r], rtol=0, atol=1e-15)
        above = np.maximum(ROBOT.v_max, states[r, 3] + ROBOT.a_min * DT * np.arange(1, n + 1))
        np.testing.assert_allclose(got.v_upper, above, rtol=0, atol=1e-12)
        assert (got.v_lower == ROBOT.v_min).all()
    with pytest.raises(ValueError, match="gammas"):
        cbf_problems(states, x_refs, centers, radii, gammas[:, :2], ROBOT, cfg, DT, warms)


def test_batched_team_plans_match_ipopt() -> None:
    pytest.importorskip("casadi", reason="the reference solver needs CasADi (dev extra)")
    cfg = MPCConfig.converged()
    problems, _ = _clf_team(4, seed=6)
    fast = make_solver(cfg).solve_batch(problems, [None] * len(problems))
    reference = make_solver(cfg, "reference").solve_batch(problems, [None] * len(problems))
    for got, want in zip(fast, reference, strict=True):
        assert got.ok and want.ok
        assert (got.cost - want.cost) / (abs(want.cost) + 1e-4) < 1e-6
        assert got.evaluation.input_violation <= 1e-9
        assert got.evaluation.speed_violation <= 1e-9


def test_a_record_that_names_an_arithmetic_replays_anywhere() -> None:
    recorded = {"mpc": {"kernels": "numba", "horizon_steps": 20}, "leader": {}}
    params = _replayed(recorded)
    assert "kernels" not in params["mpc"]
    controller = make_controller("mpc-clf", ROBOT, SimConfig(), params)
    assert controller.mpc.horizon_steps == 20


def test_a_record_older_than_restarts_replays_without_them() -> None:
    old = config_to_dict(MPCConfig())
    del old["restart_cost"]
    controller = make_controller("mpc-clf", ROBOT, SimConfig(), _replayed({"mpc": old}))
    assert controller.mpc.restart_cost is None
    current = config_to_dict(MPCConfig())  # a record that has the field keeps it
    controller = make_controller("mpc-clf", ROBOT, SimConfig(), _replayed({"mpc": current}))
    assert controller.mpc.restart_cost == MPCConfig().restart_cost
    cbf = config_to_dict(MPCCBFConfig())  # MPC-CBF has no such field
    assert _replayed({"mpc": cbf})["mpc"] == cbf
