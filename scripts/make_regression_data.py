"""Record the fast solver's and the safety filter's answers on real closed-loop instances.

Writes ``tests/data/mpc_regression.npz`` (``allow_pickle=False``), which
``tests/test_mpc_regression.py`` replays: speed work on the solver path must keep its
answers to round-off (inputs within ``1e-9``, the same iteration counts). Regenerate it
only on purpose, when the numerics are meant to change::

    python scripts/make_regression_data.py

Contents, every instance self-contained (no scenario is loaded by the test):

* ``clf``: robot-steps of a ``paper-4`` run of ``mpc-clf`` (the cold start and windows of
  consecutive steps), each solved with the default ``MPCConfig`` and the ablations (pure
  RTI, converged SQP, ``clf_curvature`` ``"none"`` and ``"rows"``);
* ``cbf``: robot-steps of a ``paper-4`` run of ``mpc-cbf``, default and converged;
* ``step``: robot-steps of ``paper-8`` with MPC-CLF and the analytic-barrier filter (the
  control step of ``bench_control_step.py``): observation, warm start, the controller's
  nominal trajectory, input and plan, and the filter's answer.

The answers are reproducible bit for bit on one machine; the test replays them to
``1e-9``. Every configuration is stored in the file's metadata, field by field, so the
test solves with the recorded settings even where the defaults have moved since (a
field the file predates takes its value at recording: ``run.RECORDED_BEFORE``).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import re
import sys
from pathlib import Path
from typing import Any

import numpy as np

from formula_mpc.config import MPCCBFConfig, MPCConfig, config_to_dict
from formula_mpc.controllers.mpc_clf import horizon_reference
from formula_mpc.mpc import HorizonProblem, MPCSolution, WarmStart, make_solver
from formula_mpc.scenarios import load_scenario
from formula_mpc.simulate import simulate

OUT = Path(__file__).resolve().parents[1] / "tests" / "data" / "mpc_regression.npz"

CLF_CONFIGS: dict[str, MPCConfig] = {
    "default": MPCConfig(),
    "rti": MPCConfig.rti(),
    "converged": MPCConfig.converged(),
    "gauss_newton": MPCConfig(clf_curvature="none", transient_iterations=0, restart_cost=None),
    "rows": MPCConfig(clf_curvature="rows", transient_iterations=0, restart_cost=None),
}
CBF_CONFIGS: dict[str, MPCCBFConfig] = {
    "default": MPCCBFConfig(),
    "converged": MPCCBFConfig(max_iterations=50, transient_iterations=0),
}


def _put_optional(out: dict[str, Any], key: str, value: Any) -> None:
    if value is not None:
        out[key] = np.asarray(value, dtype=float)


def pack(flat: dict[str, Any]) -> dict[str, np.ndarray]:
    """Stack the per-instance arrays ``"<family><i>.<field>"`` into one array per field.

    Each ``"<family>.<field>"`` holds the instances' arrays padded with NaN (or -1) to a
    common shape, ``"<family>.<field>.shape"`` their shapes (``-1`` rows where an instance
    has none); ``unpack`` in the test undoes it. Thousands of small zip entries would
    cost more than the numbers.
    """
    grouped: dict[str, dict[int, np.ndarray]] = {}
    counts: dict[str, int] = {}
    for key, value in flat.items():
        match = re.fullmatch(r"([a-z]+)(\d+)\.(.+)", key)
        assert match is not None, key
        family, index, name = match.group(1), int(match.group(2)), match.group(3)
        grouped.setdefault(f"{family}.{name}", {})[index] = np.asarray(value)
        counts[family] = max(counts.get(family, 0), index + 1)
    out: dict[str, np.ndarray] = {f"{f}.count": np.int64(n) for f, n in counts.items()}
    for key, values in grouped.items():
        n = counts[key.split(".", 1)[0]]
        first = next(iter(values.values()))
        ndim = first.ndim
        shapes = np.full((n, ndim), -1, dtype=np.int64)
        for i, v in values.items():
            shapes[i] = v.shape
        big = tuple(int(s) for s in shapes.max(axis=0)) if ndim else ()
        fill = np.nan if first.dtype.kind == "f" else -1
        dtype = np.float64 if first.dtype.kind == "f" else np.int64
        stacked = np.full((n, *big), fill, dtype=dtype)
        for i, v in values.items():
            stacked[(i, *(slice(0, s) for s in v.shape))] = v
        out[key] = stacked
        out[f"{key}.shape"] = shapes
    return out


def put_problem(out: dict[str, Any], key: str, problem: HorizonProblem) -> None:
    """Every field of ``problem`` under ``key``."""
    for name in (
        "x0",
        "x_ref",
        "u_lower",
        "u_upper",
        "v_lower",
        "v_upper",
        "input_weights",
        "tracking_weights",
    ):
        out[f"{key}.{name}"] = np.asarray(getattr(problem, name))
    out[f"{key}.dt"] = np.float64(problem.dt)
    if problem.clf is not None:
        clf = problem.clf
        out[f"{key}.clf_error_weights"] = clf.error_weights
        out[f"{key}.clf_scalars"] = np.array(
            [clf.decay, clf.slack_weight, clf.slack_quadratic_weight]
        )
    if problem.cbf is not None:
        cbf = problem.cbf
        out[f"{key}.cbf_centers"] = cbf.centers
        out[f"{key}.cbf_radii"] = cbf.radii
        out[f"{key}.cbf_decay"] = cbf.decay
        out[f"{key}.cbf_scalars"] = np.array([cbf.slack_weight, cbf.slack_quadratic_weight])


def put_warm(out: dict[str, Any], key: str, warm: WarmStart | None) -> None:
    """The warm start's arrays under ``key`` (nothing for ``None``)."""
    if warm is None:
        return
    out[f"{key}.warm_inputs"] = warm.inputs
    _put_optional(out, f"{key}.warm_multipliers", warm.multipliers)
    _put_optional(out, f"{key}.warm_qp_duals", warm.qp_duals)


def put_solution(out: dict[str, Any], key: str, sol: MPCSolution) -> None:
    """What the regression test compares."""
    out[f"{key}.inputs"] = sol.inputs
    if key.endswith(".default"):
        out[f"{key}.states"] = sol.states
    out[f"{key}.counts"] = np.array(
        [
            sol.iterations,
            int(sol.info.get("qp_iterations", -1)),
            int(sol.info.get("backtracks", -1)),
            int(sol.status),
        ],
        dtype=np.int64,
    )
    out[f"{key}.cost"] = np.float64(sol.cost)
    put_warm(out, f"{key}.next", sol.warm_start)


def record(scenario_name: str, controller: Any) -> list[list[tuple[Any, Any]]]:
    """Every ``(obs, state)`` the controller is called with, per step."""
    scenario = load_scenario(scenario_name, seed=0)
    steps: list[list[tuple[Any, Any]]] = []

    class Recorder:
        name = controller.name

        def init(self, spec: Any) -> Any:
            return controller.init(spec)

        def act(self, obs: Any, state: Any) -> Any:
            if not steps or len(steps[-1]) == scenario.n_robots:
                steps.append([])
            steps[-1].append((obs, state))
            return controller.act(obs, state)

        def parameters(self) -> dict[str, Any]:
            return controller.parameters()

    simulate(scenario, Recorder())
    return steps


def chosen_steps(n_steps: int, windows: int, length: int) -> list[int]:
    """Step 0 (the cold start) and ``windows`` windows of ``length`` consecutive steps."""
    starts = np.linspace(1, max(n_steps - length, 1), windows).astype(int)
    return sorted({0} | {int(s) + k for s in starts for k in range(length)})


def problems_of(controller: Any, steps: list[list[tuple[Any, Any]]], chosen: list[int]):
    """``(problem, warm)`` the controller handed its solver at the chosen steps."""
    captured: list[tuple[HorizonProblem, WarmStart | None]] = []

    class Capture:
        def solve(self, problem: HorizonProblem, warm: WarmStart | None) -> MPCSolution:
            captured.append((problem, warm))
            return controller.solver.solve(problem, warm)

    probe = dataclasses.replace(controller, solver=Capture())
    for k in chosen:
        if k < len(steps):
            for obs, state in steps[k]:
                probe.act(obs, state)
    return captured


def put_observation(out: dict[str, Any], key: str, obs: Any, spec: Any) -> None:
    """An observation and the spec fields ``horizon_reference`` reads."""
    out[f"{key}.t"] = np.float64(obs.t)
    out[f"{key}.state"] = obs.state
    out[f"{key}.source_states"] = obs.source_states
    _put_optional(out, f"{key}.source_plans", obs.source_plans)
    out[f"{key}.obstacles"] = obs.obstacles
    out[f"{key}.others"] = obs.others
    out[f"{key}.others_radius"] = obs.others_radius
    _put_optional(out, f"{key}.frame_heading", obs.frame_heading)
    _put_optional(out, f"{key}.frame_plan", obs.frame_plan)
    out[f"{key}.spec_index"] = np.int64(spec.index)
    out[f"{key}.spec_leader"] = np.bool_(spec.role == "leader")
    out[f"{key}.spec_slot"] = spec.slot
    out[f"{key}.spec_sources"] = np.array(spec.sources, dtype=np.int64)
    out[f"{key}.spec_source_slots"] = np.asarray(spec.source_slots, dtype=float).reshape(-1, 2)
    out[f"{key}.spec_start"] = spec.start
    _put_optional(out, f"{key}.spec_goal", spec.goal)
    out[f"{key}.spec_scalars"] = np.array([spec.radius, spec.dt, spec.safety_distance])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", type=Path, default=OUT)
    args = parser.parse_args()

    from formula_mpc.controllers import make_controller

    out: dict[str, Any] = {}

    def record_family(family: str, method: str, configs: dict[str, Any], windows: int) -> None:
        """Robot-steps of a paper-4 run of ``method``, each solved with every config."""
        scenario = load_scenario("paper-4", seed=0)
        controller = make_controller(method, scenario.robot_params(), scenario.sim_config(), {})
        steps = record("paper-4", controller)
        instances = problems_of(controller, steps, chosen_steps(len(steps), windows, 3))
        solvers = {name: make_solver(cfg) for name, cfg in configs.items()}
        for i, (problem, warm) in enumerate(instances):
            put_problem(out, f"{family}{i}", problem)
            put_warm(out, f"{family}{i}", warm)
            for name, solver in solvers.items():
                put_solution(out, f"{family}{i}.{name}", solver.solve(problem, warm))

    record_family("clf", "mpc-clf", CLF_CONFIGS, 3)
    record_family("cbf", "mpc-cbf", CBF_CONFIGS, 2)

    # The control step of paper-8: MPC-CLF and the filter.
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
    import bench_control_step

    scenario = load_scenario("paper-8", seed=0)
    stack = bench_control_step.filtered(scenario, {})
    steps = record("paper-8", stack)
    count = 0
    for k in chosen_steps(len(steps), 3, 2):
        for obs, state in steps[k]:
            key = f"step{count}"
            put_observation(out, key, obs, state.spec)
            put_warm(out, key, state.warm)
            mpc = stack.mpc
            out[f"{key}.x_hat"] = horizon_reference(
                state.spec, obs, mpc.mpc.horizon_steps, mpc.sim.dt, mpc.leader
            )
            u, _, info = mpc.act(obs, state)
            out[f"{key}.u_mpc"] = u
            out[f"{key}.plan"] = info.plan
            out[f"{key}.iterations"] = np.int64(info.extra["iterations"])
            result = stack.safety.certify_one(
                obs.state, u, obs.obstacles, obs.others, obs.others_radius
            )
            out[f"{key}.u_filter"] = result.u
            out[f"{key}.filter"] = np.array(
                [float(result.status), result.max_violation, float(result.n_rows)]
            )
            count += 1

    # The filter on random states near obstacles and robots (active and infeasible rows).
    rng = np.random.default_rng(7)
    for i in range(150):
        m, q = int(rng.integers(0, 4)), int(rng.integers(0, 4))
        state = np.array(
            [*rng.uniform(-0.3, 0.3, 2), rng.uniform(-np.pi, np.pi), rng.uniform(0, 0.5)]
        )
        obstacles = np.column_stack([rng.uniform(-0.8, 0.8, (m, 2)), rng.uniform(0.05, 0.3, m)])
        others = np.column_stack(
            [rng.uniform(-0.8, 0.8, (q, 2)), rng.uniform(-np.pi, np.pi, q), rng.uniform(0, 0.5, q)]
        )
        radius = rng.uniform(0.05, 0.15, q)
        u_ref = rng.uniform(-2.0, 2.0, 2)
        result = stack.safety.certify_one(state, u_ref, obstacles, others, radius)
        key = f"filter{i}"
        out[f"{key}.state"], out[f"{key}.u_ref"] = state, u_ref
        out[f"{key}.obstacles"], out[f"{key}.others"] = obstacles, others
        out[f"{key}.others_radius"] = radius
        out[f"{key}.u"] = result.u
        out[f"{key}.result"] = np.array(
            [float(result.status), result.max_violation, float(result.n_rows)]
        )

    packed = pack(out)
    barrier = stack.safety.barrier
    packed["meta.json"] = np.array(
        json.dumps(
            {
                "clf_configs": {k: config_to_dict(c) for k, c in CLF_CONFIGS.items()},
                "cbf_configs": {k: config_to_dict(c) for k, c in CBF_CONFIGS.items()},
                "robot": config_to_dict(scenario.robot_params()),
                "sim": config_to_dict(scenario.sim_config()),
                "mpc": config_to_dict(stack.mpc.mpc),
                "leader": config_to_dict(stack.mpc.leader),
                "filter": config_to_dict(stack.safety.config),
                "barrier": [barrier.robot_radius, barrier.clearance],
            }
        )
    )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(args.out, **packed)
    print(f"wrote {args.out} ({args.out.stat().st_size / 1e3:.0f} kB, {len(packed)} arrays)")


if __name__ == "__main__":
    main()
