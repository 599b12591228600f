"""The team solve: every robot's MPC-CLF in one batch gives the one-by-one answers, bit for bit.

With either arithmetic (``MPCConfig.kernels``): the numpy batch gives the bits of
``solve_sqp``, the compiled batch those of the compiled solve of a robot alone
(``FastSolver.solve``), whatever the batch. That the two arithmetics agree with each other
up to round-off is ``tests/test_mpc_kernels.py``'s.
"""

from __future__ import annotations

from dataclasses import fields, replace
from importlib.util import find_spec

import numpy as np
import pytest

from formula_mpc.config import MPCCBFConfig, MPCConfig, RobotParams
from formula_mpc.controllers import make_controller
from formula_mpc.mpc import (
    FastSolver,
    SolveStatus,
    cbf_problem,
    clf_problem,
    make_solver,
    solve_sqp,
    solve_sqp_team,
)
from formula_mpc.scenarios import load_scenario
from formula_mpc.simulate import simulate

ROBOT, DT = RobotParams(), 0.05


def _alone(problem, warm, options):
    """A robot's solve on its own with ``options``' arithmetic (what the team must match)."""
    return FastSolver(options).solve(problem, warm)


class OneByOne:
    """A controller with its ``act_team`` hidden: the simulator calls ``act`` per robot."""

    def __init__(self, inner):
        self.inner, self.name = inner, inner.name

    def init(self, spec):
        return self.inner.init(spec)

    def act(self, obs, state):
        return self.inner.act(obs, state)

    def parameters(self):
        return self.inner.parameters()


def short(name: str, seed: int, duration: float):
    scenario = load_scenario(name, seed=seed)
    return type(scenario).model_validate({**scenario.to_yaml_dict(), "duration": duration})


@pytest.mark.parametrize(
    ("name", "seed", "controller", "duration"),
    [("paper-8", 0, "mpc-clf", 5.0), ("intersection", 0, "formula", 9.0)],
)
def test_team_step_gives_the_one_by_one_trajectory_bit_for_bit(
    name: str, seed: int, controller: str, duration: float, kernels: str
) -> None:
    scenario = short(name, seed, duration)
    params = {"mpc": {"kernels": kernels}}
    method = make_controller(controller, scenario.robot_params(), scenario.sim_config(), params)
    assert hasattr(method, "act_team") and method.solver.options.kernels == kernels
    team = simulate(scenario, method, team_step=True)
    alone = simulate(scenario, OneByOne(method), team_step=True)
    default = simulate(scenario, method)  # each robot's act timed on its own
    np.testing.assert_array_equal(default.states, alone.states)
    np.testing.assert_array_equal(team.states, alone.states)
    np.testing.assert_array_equal(team.inputs, alone.inputs)
    np.testing.assert_array_equal(team.nominal_inputs, alone.nominal_inputs)
    for key in ("iterations", "cost", "slack_total"):
        np.testing.assert_array_equal(team.extras[key], alone.extras[key])
    if controller == "formula":  # the symmetric crossing: the resolver ran in the batch
        assert team.extras["resolver_active"].any()
    else:  # paper-8's start-up: SQP transients, so robots stop after different counts
        assert len(np.unique(team.extras["iterations"][1:])) > 1


def _assert_same(a, b) -> None:
    np.testing.assert_array_equal(a.inputs, b.inputs)
    np.testing.assert_array_equal(a.states, b.states)
    assert a.status == b.status and a.iterations == b.iterations and a.info == b.info
    np.testing.assert_array_equal(a.cost, b.cost)  # NaN for a non-finite problem
    for field in fields(a.evaluation):  # cost parts, slacks and bound violations
        name = field.name
        np.testing.assert_array_equal(getattr(a.evaluation, name), getattr(b.evaluation, name))
    for x, y in zip(a.warm_start.arrays(), b.warm_start.arrays(), strict=True):
        np.testing.assert_array_equal(x, y)


def test_solve_clf_team_gives_each_robots_solve_clf(monkeypatch, kernels: str) -> None:
    from formula_mpc.mpc import solve_clf, solve_clf_team

    rng = np.random.default_rng(13)
    cfg = MPCConfig(kernels=kernels)
    solver, n = make_solver(cfg), cfg.horizon_steps
    states = np.column_stack(
        [rng.uniform(-1, 1, (4, 2)), rng.uniform(-np.pi, np.pi, 4), rng.uniform(0, 0.4, 4)]
    )
    x_hats = [np.zeros((n + 1, 4)) for _ in range(4)]
    for x_hat in x_hats:
        x_hat[:, 0], x_hat[:, 3] = 0.3 * DT * np.arange(n + 1), 0.3
    cold = solve_clf_team(solver, states, x_hats, ROBOT, cfg, DT, [None] * 4)
    warms = [None, *(s.warm_start for s in cold[1:])]  # one cold start in the team
    batched = _spy_batches(monkeypatch)
    team = solve_clf_team(solver, states, x_hats, ROBOT, cfg, DT, warms)
    assert batched == [3]
    for state, x_hat, warm, got in zip(states, x_hats, warms, team, strict=True):
        _assert_same(got, solve_clf(solver, state, x_hat, ROBOT, cfg, DT, warm))


def test_a_mixed_team_solves_what_it_cannot_batch_one_by_one(
    monkeypatch, kernels: str, warm_problems
) -> None:
    cfg, problems, warms = warm_problems(5, kernels=kernels)
    options = make_solver(cfg).options
    cold = clf_problem(problems[0].x0, problems[0].x_ref, ROBOT, cfg, DT)
    circles = np.tile([0.5, 0.0], (cfg.horizon_steps + 1, 1, 1))
    cbf = cbf_problem(
        problems[1].x0,
        problems[1].x_ref,
        circles,
        np.full((cfg.horizon_steps + 1, 1), 0.3),
        np.array([0.2]),
        ROBOT,
        MPCCBFConfig(),
        DT,
    )
    broken = replace(problems[2], x0=np.array([np.nan, 0.0, 0.0, 0.0]))
    other_weights = clf_problem(
        problems[3].x0,
        problems[3].x_ref,
        ROBOT,
        replace(cfg, error_weights=(1.0, 1.0, 0.1, 1.0)),
        DT,
        warms[3].inputs,
    )
    tracking = replace(problems[4], tracking_weights=np.full((cfg.horizon_steps, 4), 0.5))
    # The unbatchable first: the batch's lead is the first problem that can join it.
    team = [cold, tracking, *problems, cbf, broken, other_weights]
    team_warms = [None, warms[4], *warms, None, warms[2], warms[3]]
    batched = _spy_batches(monkeypatch)
    solved = solve_sqp_team(team, team_warms, options)
    # The five plain problems, nothing else; compiled, the one with other weights alone too.
    assert batched == ([len(problems)] if kernels == "numpy" else [1, len(problems)])
    for problem, warm, solution in zip(team, team_warms, solved, strict=True):
        _assert_same(solution, _alone(problem, warm, options))
    assert solved[8].status == SolveStatus.INVALID_INPUT
    assert np.isfinite(solved[8].u).all()


def test_a_lead_with_a_tracking_cost_is_not_batched(
    monkeypatch, kernels: str, warm_problems
) -> None:
    cfg, problems, warms = warm_problems(3, seed=2, kernels=kernels)
    weights = np.full((cfg.horizon_steps, 4), 0.5)  # one array shared by all three
    team = [replace(p, tracking_weights=weights) for p in problems]
    options = make_solver(cfg).options
    batched = _spy_batches(monkeypatch)
    solved = solve_sqp_team(team, warms, options)
    assert batched == []
    for problem, warm, solution in zip(team, warms, solved, strict=True):
        _assert_same(solution, solve_sqp(problem, warm, options))  # the numpy path, alone


def _spy_batches(monkeypatch) -> list[int]:
    """Record the size of every batch ``solve_sqp_team`` runs, in numpy or compiled."""
    from formula_mpc.mpc import team

    sizes: list[int] = []

    def spying(real):
        def spy(problems, warms, options):
            sizes.append(len(problems))
            return real(problems, warms, options)

        return spy

    monkeypatch.setattr(team, "_solve_batch", spying(team._solve_batch))
    if find_spec("numba") is not None:
        from formula_mpc.mpc import compiled

        monkeypatch.setattr(compiled, "solve_batch", spying(compiled.solve_batch))
    return sizes


def test_team_matches_one_by_one_for_every_iteration_setting(
    iteration_change: dict, monkeypatch, kernels: str, warm_problems
) -> None:
    cfg, problems, warms = warm_problems(6, seed=3, kernels=kernels)
    options = replace(make_solver(cfg).options, **iteration_change)
    batched = _spy_batches(monkeypatch)
    solved = solve_sqp_team(problems, warms, options)
    assert batched == [6]
    for problem, warm, solution in zip(problems, warms, solved, strict=True):
        _assert_same(solution, _alone(problem, warm, options))


def test_warm_starts_without_multipliers_or_duals_batch_as_alone(
    monkeypatch, kernels: str, warm_problems
) -> None:
    """Warm starts whose multipliers or QP duals are missing or of another length start
    those robots with none, as a solve alone does."""
    cfg, problems, warms = warm_problems(5, seed=8, kernels=kernels)
    assert all(w.multipliers is not None and w.qp_duals is not None for w in warms)
    warms[1] = replace(warms[1], multipliers=None)
    warms[2] = replace(warms[2], qp_duals=warms[2].qp_duals[:-3])
    options = make_solver(cfg).options
    batched = _spy_batches(monkeypatch)
    solved = solve_sqp_team(problems, warms, options)
    assert batched == [5]
    for problem, warm, solution in zip(problems, warms, solved, strict=True):
        _assert_same(solution, _alone(problem, warm, options))


def test_a_robot_whose_qp_fails_drops_out_of_the_batch_as_alone(
    monkeypatch, kernels: str, warm_problems
) -> None:
    """QPs fail by a rule on their data, so the same QPs fail in the batch and alone:
    at the first iteration (the fallback plan) or later (the last good iterate)."""
    from formula_mpc.mpc import qp

    real = qp.solve_dense
    failures = []

    def flaky(P, q, A, lower, upper, sense, soft, tolerance):
        if int(abs(q[0]) * 1e6) % 3 == 0:  # about one QP in three
            failures.append(1)
            return np.full(len(q), np.nan), np.zeros(len(upper)), -1, 0
        return real(P, q, A, lower, upper, sense, soft, tolerance)

    monkeypatch.setattr(qp, "solve_dense", flaky)  # every path's daqp call
    cfg, problems, warms = warm_problems(9, seed=5, kernels=kernels)
    options = replace(make_solver(cfg).options, transient_iterations=6)
    solved = solve_sqp_team(problems, warms, options)
    assert failures
    statuses = {s.status for s in solved}
    assert SolveStatus.SOLVER_FAILED in statuses and len(statuses) > 1
    for problem, warm, solution in zip(problems, warms, solved, strict=True):
        _assert_same(solution, _alone(problem, warm, options))
        assert np.isfinite(solution.u).all()


def test_team_of_one_and_of_none(kernels: str, warm_problems) -> None:
    cfg, problems, warms = warm_problems(1, kernels=kernels)
    options = make_solver(cfg).options
    (only,) = solve_sqp_team(problems, warms, options)
    _assert_same(only, _alone(problems[0], warms[0], options))
    assert solve_sqp_team([], [], options) == []
    with pytest.raises(ValueError, match="warm starts"):
        solve_sqp_team(problems, [], options)


def test_warm_starts_outside_the_speed_band_are_projected_as_alone(
    monkeypatch, warm_problems
) -> None:
    """The numpy batch (the compiled one: ``test_mpc_kernels.py``)."""
    from formula_mpc.mpc import team as team_module

    projected = []
    real = team_module.project_inputs

    def spy(x0, *args):
        projected.append(float(x0[3]))
        return real(x0, *args)

    monkeypatch.setattr(team_module, "project_inputs", spy)
    cfg, problems, warms = warm_problems(4, seed=7)
    options = make_solver(cfg).options
    assert options.kernels == "numpy"
    # Full throttle, then full braking, all along the horizon: both leave the speed band.
    pushed = [
        replace(warms[0], inputs=np.tile([ROBOT.a_max, 0.0], (cfg.horizon_steps, 1))),
        replace(warms[1], inputs=np.tile([ROBOT.a_min, 0.5], (cfg.horizon_steps, 1))),
        *warms[2:],
    ]
    solved = solve_sqp_team(problems, pushed, options)
    assert projected == [float(problems[0].x0[3]), float(problems[1].x0[3])]  # the loop ran
    for problem, warm, solution in zip(problems, pushed, solved, strict=True):
        _assert_same(solution, solve_sqp(problem, warm, options))
        speeds = solution.states[1:, 3]
        assert np.all(speeds >= problem.v_lower - 1e-9) and np.all(speeds <= problem.v_upper + 1e-9)


class Recording:
    """Wraps a controller; keeps every step's (spec, observation) pairs."""

    def __init__(self, inner, robots: int):
        self.inner, self.name, self.robots, self.steps = inner, inner.name, robots, []

    def init(self, spec):
        return self.inner.init(spec)

    def act(self, obs, state):
        if not self.steps or len(self.steps[-1]) == self.robots:
            self.steps.append([])
        self.steps[-1].append((state.spec, obs))
        return self.inner.act(obs, state)

    def parameters(self):
        return self.inner.parameters()


def test_team_horizon_references_are_each_robots_bit_for_bit() -> None:
    from formula_mpc.config import LeaderConfig
    from formula_mpc.controllers.mpc_clf import horizon_reference, horizon_references

    scenario = short("paper-8", 0, 3.0)
    method = make_controller("mpc-clf", scenario.robot_params(), scenario.sim_config())
    recording = Recording(method, scenario.n_robots)
    simulate(scenario, recording)
    leader, n = LeaderConfig(), MPCConfig().horizon_steps
    steps = [s for s in recording.steps if len(s) == scenario.n_robots]
    # The first step has no plans. Make one robot's plans NaN, drop another's frame plan
    # and a third's frame heading (its sources' mean heading then orients the offsets),
    # and put a NaN into a fourth's frame plan (its frame is then held constant).
    poisoned = np.array(steps[10][5][1].frame_plan, dtype=float)
    poisoned[7] = np.nan
    changes = {
        2: {"source_plans": np.full_like(steps[10][2][1].source_plans, np.nan)},
        3: {"frame_plan": None},
        4: {"frame_heading": None},
        5: {"frame_plan": poisoned},
    }
    assert all(steps[10][k][0].role == "follower" for k in changes)
    broken = [replace(obs, **changes.get(k, {})) for k, (_, obs) in enumerate(steps[10])]
    only_nan = [
        replace(obs, **changes[5]) if k == 5 else obs for k, (_, obs) in enumerate(steps[10])
    ]
    cases = [
        *steps,
        list(zip([spec for spec, _ in steps[10]], broken, strict=True)),
        list(zip([spec for spec, _ in steps[10]], only_nan, strict=True)),  # batched frames
    ]
    for step in cases:
        specs, observations = [s for s, _ in step], [o for _, o in step]
        team = horizon_references(specs, observations, n, DT, leader)
        for spec, obs, got in zip(specs, observations, team, strict=True):
            np.testing.assert_array_equal(got, horizon_reference(spec, obs, n, DT, leader))


def test_team_problems_are_each_robots_bit_for_bit(warm_problems) -> None:
    from formula_mpc.mpc import clf_problems

    cfg, problems, warms = warm_problems(5, seed=9)
    rng = np.random.default_rng(9)
    states = np.array([p.x0 for p in problems])
    states[1, 3] = np.nan  # a non-finite speed: the band of a robot at rest
    states[2, 2] = 7.0  # a heading beyond pi: the reference is unwrapped towards it
    x_hats = [p.x_ref + rng.normal(scale=3.0, size=p.x_ref.shape) for p in problems]
    inputs = [w.inputs for w in warms]
    inputs[3] = None  # no warm start
    team = clf_problems(states, x_hats, ROBOT, cfg, DT, inputs)
    for r, got in enumerate(team):
        alone = clf_problem(states[r], x_hats[r], ROBOT, cfg, DT, inputs[r])
        for field in fields(alone):
            want, have = getattr(alone, field.name), getattr(got, field.name)
            if field.name == "clf":
                np.testing.assert_array_equal(have.error_weights, want.error_weights)
                assert (have.decay, have.slack_weight, have.slack_quadratic_weight) == (
                    want.decay,
                    want.slack_weight,
                    want.slack_quadratic_weight,
                )
            else:
                np.testing.assert_array_equal(have, want)
    with pytest.raises(ValueError, match="one entry per robot"):
        clf_problems(states, x_hats[:2], ROBOT, cfg, DT, inputs)


def test_a_robot_whose_qp_data_turn_non_finite_fails_alone(monkeypatch, warm_problems) -> None:
    """Non-finite QP data (which finite problems do not produce) end that robot's solve
    with the fallback, as ``solve_sqp`` does; the others are unaffected. (The numpy
    batch; the compiled one: ``test_mpc_kernels.py``.)"""
    from formula_mpc.mpc import team

    real = team._Team.qps

    def poisoned(self, rows, *args):
        out = real(self, rows, *args)
        out[-1][0, 0] = np.nan  # the first robot of the round: its P, via the buffer
        return out

    monkeypatch.setattr(team._Team, "qps", poisoned)
    cfg, problems, warms = warm_problems(4, seed=4)
    options = make_solver(cfg).options
    solved = solve_sqp_team(problems, warms, options)
    assert solved[0].status == SolveStatus.SOLVER_FAILED and np.isfinite(solved[0].u).all()
    monkeypatch.undo()
    clean = 0
    for problem, warm, solution in zip(problems[1:], warms[1:], solved[1:], strict=True):
        if solution.status != SolveStatus.SOLVER_FAILED:  # the poison of later rounds
            _assert_same(solution, solve_sqp(problem, warm, options))  # hit another robot
            clean += 1
        assert np.isfinite(solution.u).all()
    assert clean >= 1


def test_weights_given_as_lists_build_and_batch() -> None:
    """Parameters read from JSON or YAML hold lists: the memoised builders take them."""
    scenario = short("paper-4", 0, 1.0)
    params = {"mpc": {"error_weights": [1, 1, 0.1, 1], "input_weights": [1.0, 1.0]}}
    method = make_controller("mpc-clf", scenario.robot_params(), scenario.sim_config(), params)
    team = simulate(scenario, method, team_step=True)
    alone = simulate(scenario, OneByOne(method), team_step=True)
    np.testing.assert_array_equal(team.states, alone.states)
    assert np.isfinite(team.states).all()
