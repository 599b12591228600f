"""The fast solver, the MPC-CLF controller and the safety filter keep their recorded answers.

``tests/data/mpc_regression.npz`` holds instances recorded from real closed loops and the
answers the code gave when they were recorded (``scripts/make_regression_data.py``):
speed work on these paths must not change the numerics beyond round-off. Checked: planned
inputs within ``1e-9``, the same SQP, daqp and line-search counts and status; the
controller's nominal trajectory, input and plan; the filter's input and status.

Instances where the recorded answer itself does not survive a change of the data in its
last bit (see :func:`_ill_conditioned`) are held to validity instead (:func:`_check_valid`).
"""

from __future__ import annotations

import dataclasses
import json
from functools import cache
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from formula_mpc.barriers import DistanceBarrier
from formula_mpc.config import (
    BarrierFilterConfig,
    LeaderConfig,
    MPCCBFConfig,
    MPCConfig,
    RobotParams,
    SimConfig,
)
from formula_mpc.controllers.base import Observation, RobotSpec
from formula_mpc.controllers.mpc_clf import MpcClf, MpcState, horizon_reference
from formula_mpc.dynamics import Unicycle
from formula_mpc.mpc import (
    CbfRows,
    ClfRows,
    HorizonProblem,
    HorizonSolver,
    SolveStatus,
    WarmStart,
    make_solver,
)
from formula_mpc.run import RECORDED_BEFORE
from formula_mpc.safety_filter import SafetyFilter

DATA = Path(__file__).parent / "data" / "mpc_regression.npz"
INPUT_TOL = 1e-9
"""Largest allowed difference of a planned input [m/s^2, rad/s]."""
STATE_TOL = 1e-9
"""Largest allowed difference of a planned state or nominal trajectory entry."""


@cache
def data() -> dict[str, np.ndarray]:
    with np.load(DATA, allow_pickle=False) as npz:
        return {key: npz[key] for key in npz.files}


@cache
def meta() -> dict[str, Any]:
    return json.loads(str(data()["meta.json"]))


def _tuples(config: dict[str, Any]) -> dict[str, Any]:
    return {k: tuple(v) if isinstance(v, list) else v for k, v in config.items()}


def recorded_mpc(config: dict[str, Any]) -> MPCConfig:
    """The ``MPCConfig`` an instance was recorded with: the file predates the fields of
    ``run.RECORDED_BEFORE`` (``restart_cost``), which take their value of its time."""
    return MPCConfig(**{**RECORDED_BEFORE, **_tuples(config)})


def count(family: str) -> int:
    """How many recorded instances of ``family`` the file holds (at least one, or the
    replay below would check nothing)."""
    n = int(data()[f"{family}.count"])
    assert n > 0, f"tests/data/mpc_regression.npz holds no {family!r} instances"
    return n


def get(family: str, i: int, name: str) -> np.ndarray | None:
    """Instance ``i``'s array ``name`` (unpadded), or ``None`` where it has none."""
    key = f"{family}.{name}"
    if key not in data():
        return None
    shape = data()[f"{key}.shape"][i]
    if (shape < 0).any():
        return None
    return data()[key][(i, *(slice(0, int(s)) for s in shape))]


def need(family: str, i: int, name: str) -> np.ndarray:
    value = get(family, i, name)
    assert value is not None, f"{family}{i}.{name} missing"
    return value


def problem(family: str, i: int) -> HorizonProblem:
    def field(name: str) -> np.ndarray:
        return need(family, i, name)

    clf = cbf = None
    if get(family, i, "clf_scalars") is not None:
        decay, w1, w2 = field("clf_scalars")
        clf = ClfRows(field("clf_error_weights"), float(decay), float(w1), float(w2))
    if get(family, i, "cbf_scalars") is not None:
        w1, w2 = field("cbf_scalars")
        cbf = CbfRows(
            field("cbf_centers"), field("cbf_radii"), field("cbf_decay"), float(w1), float(w2)
        )
    return HorizonProblem(
        x0=field("x0"),
        x_ref=field("x_ref"),
        dt=float(field("dt")),
        u_lower=field("u_lower"),
        u_upper=field("u_upper"),
        v_lower=field("v_lower"),
        v_upper=field("v_upper"),
        input_weights=field("input_weights"),
        tracking_weights=field("tracking_weights"),
        clf=clf,
        cbf=cbf,
    )


def warm(family: str, i: int, prefix: str = "") -> WarmStart | None:
    inputs = get(family, i, f"{prefix}warm_inputs")
    if inputs is None:
        return None
    return WarmStart(
        inputs=inputs,
        multipliers=get(family, i, f"{prefix}warm_multipliers"),
        qp_duals=get(family, i, f"{prefix}warm_qp_duals"),
    )


def check_solution(family: str, i: int, name: str, sol: Any) -> None:
    where = f"{family}{i} {name}"
    counts = need(family, i, f"{name}.counts")
    got = [
        sol.iterations,
        int(sol.info.get("qp_iterations", -1)),
        int(sol.info.get("backtracks", -1)),
        int(sol.status),
    ]
    assert got == counts.tolist(), f"{where}: (iterations, qp, backtracks, status)"
    np.testing.assert_allclose(
        sol.inputs, need(family, i, f"{name}.inputs"), rtol=0, atol=INPUT_TOL, err_msg=where
    )
    states = get(family, i, f"{name}.states")
    if states is not None:
        np.testing.assert_allclose(sol.states, states, rtol=0, atol=STATE_TOL, err_msg=where)
    cost = float(need(family, i, f"{name}.cost"))
    assert sol.cost == pytest.approx(cost, rel=1e-9, abs=1e-12), where
    expected = warm(family, i, f"{name}.next.")
    assert expected is not None
    np.testing.assert_allclose(sol.warm_start.inputs, expected.inputs, rtol=0, atol=INPUT_TOL)
    for got_array, want in (
        (sol.warm_start.multipliers, expected.multipliers),
        (sol.warm_start.qp_duals, expected.qp_duals),
    ):
        assert (got_array is None) == (want is None), where
        if want is not None:
            # Multipliers scale with the slack price (1e3-1e4): a relative tolerance.
            np.testing.assert_allclose(got_array, want, rtol=1e-6, atol=1e-6, err_msg=where)


def _ill_conditioned(solver: HorizonSolver, family: str, i: int, name: str) -> bool:
    """Whether the solve of instance ``i`` leaves the recorded plan by more than
    ``INPUT_TOL`` when the reference ``x_ref`` is scaled by ``1 + 1e-15`` (its last bits).

    Such an answer is not an answer to round-off: on some instances the converged SQP
    stalls, rejecting steps, and a change in the 15th digit of the data moves its plan by
    up to 0.3 (15 of the 50 recorded instances with ``MPCConfig.converged()``, measured
    2026-12-13); a change of the arithmetic's round-off moves it likewise."""
    p = problem(family, i)
    nudged = dataclasses.replace(p, x_ref=p.x_ref * (1.0 + 1e-15))
    plan = solver.solve(nudged, warm(family, i)).inputs
    return bool(np.abs(plan - need(family, i, f"{name}.inputs")).max() > INPUT_TOL)


def _check_valid(family: str, i: int, sol: Any) -> None:
    """A usable plan: finite, inside the input box and the speed band, from a solve that
    did not fail, its merit no higher than its first iterate's (the warm start projected
    onto the bounds: the line search takes decreasing steps only)."""
    from formula_mpc.mpc import evaluate
    from formula_mpc.mpc.model import project_inputs, rollout

    p, w = problem(family, i), warm(family, i)
    assert sol.status in (SolveStatus.CONVERGED, SolveStatus.ITERATION_LIMIT)
    assert np.isfinite(sol.inputs).all() and np.isfinite(sol.cost)
    assert np.all(sol.inputs >= p.u_lower - 1e-12) and np.all(sol.inputs <= p.u_upper + 1e-12)
    speeds = sol.states[1:, 3]
    assert np.all(speeds >= p.v_lower - 1e-9) and np.all(speeds <= p.v_upper + 1e-9)
    assert w is not None
    first = project_inputs(p.x0, w.inputs, p.u_lower, p.u_upper, p.v_lower, p.v_upper, p.dt)
    assert sol.cost <= evaluate(p, first, rollout(p.x0, first, p.dt)).cost * (1 + 1e-12)


@pytest.mark.parametrize("name", ["default", "rti", "converged", "gauss_newton", "rows"])
def test_fast_clf_solver_keeps_its_recorded_answers(name: str) -> None:
    config = recorded_mpc(meta()["clf_configs"][name])
    solver = make_solver(config)
    exempt = []
    for i in range(count("clf")):
        sol = solver.solve(problem("clf", i), warm("clf", i))
        try:
            check_solution("clf", i, name, sol)
        except AssertionError:
            if not _ill_conditioned(solver, "clf", i, name):
                raise
            _check_valid("clf", i, sol)
            exempt.append(i)
    # Measured: instances 13 and 18, with the converged SQP only; the comparison is the rule.
    assert len(exempt) <= (3 if name == "converged" else 0), exempt


@pytest.mark.parametrize("name", ["default", "converged"])
def test_fast_cbf_solver_keeps_its_recorded_answers(name: str) -> None:
    solver = make_solver(MPCCBFConfig(**_tuples(meta()["cbf_configs"][name])))
    for i in range(count("cbf")):
        check_solution("cbf", i, name, solver.solve(problem("cbf", i), warm("cbf", i)))


def _spec(i: int) -> RobotSpec:
    radius, dt, safety = need("step", i, "spec_scalars")
    return RobotSpec(
        index=int(need("step", i, "spec_index")),
        role="leader" if bool(need("step", i, "spec_leader")) else "follower",
        slot=need("step", i, "spec_slot"),
        sources=tuple(int(s) for s in need("step", i, "spec_sources")),
        source_slots=need("step", i, "spec_source_slots"),
        start=need("step", i, "spec_start"),
        goal=get("step", i, "spec_goal"),
        radius=float(radius),
        dt=float(dt),
        safety_distance=float(safety),
    )


def _observation(i: int) -> Observation:
    heading = get("step", i, "frame_heading")
    return Observation(
        t=float(need("step", i, "t")),
        state=need("step", i, "state"),
        source_states=need("step", i, "source_states"),
        source_plans=get("step", i, "source_plans"),
        obstacles=need("step", i, "obstacles"),
        others=need("step", i, "others"),
        others_radius=need("step", i, "others_radius"),
        frame_heading=None if heading is None else float(heading),
        frame_plan=get("step", i, "frame_plan"),
    )


def _stack() -> tuple[MpcClf, SafetyFilter]:
    m = meta()
    robot = RobotParams(**m["robot"])
    sim = SimConfig(**m["sim"])
    mpc = recorded_mpc(m["mpc"])
    controller = MpcClf(
        robot=robot, sim=sim, mpc=mpc, leader=LeaderConfig(**m["leader"]), solver=make_solver(mpc)
    )
    barrier = DistanceBarrier(robot_radius=m["barrier"][0], clearance=m["barrier"][1])
    config = BarrierFilterConfig(**_tuples(m["filter"]))
    return controller, SafetyFilter(barrier, Unicycle(robot), config, sim.dt)


def test_mpc_clf_control_step_keeps_its_recorded_answers() -> None:
    controller, safety = _stack()
    for i in range(count("step")):
        obs, spec = _observation(i), _spec(i)
        state = MpcState(spec=spec, warm=warm("step", i))
        x_hat = horizon_reference(
            spec, obs, controller.mpc.horizon_steps, controller.sim.dt, controller.leader
        )
        np.testing.assert_allclose(x_hat, need("step", i, "x_hat"), rtol=0, atol=STATE_TOL)
        u, _, info = controller.act(obs, state)
        assert int(info.extra["iterations"]) == int(need("step", i, "iterations")), i
        np.testing.assert_allclose(u, need("step", i, "u_mpc"), rtol=0, atol=INPUT_TOL)
        np.testing.assert_allclose(info.plan, need("step", i, "plan"), rtol=0, atol=STATE_TOL)
        result = safety.certify_one(obs.state, u, obs.obstacles, obs.others, obs.others_radius)
        np.testing.assert_allclose(result.u, need("step", i, "u_filter"), rtol=0, atol=INPUT_TOL)
        status, _, n_rows = need("step", i, "filter")
        assert (int(result.status), result.n_rows) == (int(status), int(n_rows)), i


def test_safety_filter_keeps_its_recorded_answers() -> None:
    _, safety = _stack()
    for i in range(count("filter")):
        result = safety.certify_one(
            need("filter", i, "state"),
            need("filter", i, "u_ref"),
            need("filter", i, "obstacles"),
            need("filter", i, "others"),
            need("filter", i, "others_radius"),
        )
        status, violation, n_rows = need("filter", i, "result")
        np.testing.assert_allclose(result.u, need("filter", i, "u"), rtol=0, atol=INPUT_TOL)
        assert (int(result.status), result.n_rows) == (int(status), int(n_rows)), i
        assert result.max_violation == pytest.approx(float(violation), rel=1e-9, abs=1e-9), i
