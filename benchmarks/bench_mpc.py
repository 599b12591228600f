"""Benchmark the per-robot MPC solvers on instances recorded from real closed-loop runs.

Run on demand (not a test)::

    python benchmarks/bench_mpc.py         # solver tables and closed loops, ~25 min
    python benchmarks/bench_mpc.py --closed-loop-seeds 0 --formula-weight-seeds 0 \
        --formula-seeds 0                  # solver tables only, ~3 min

Instances. ``paper-4`` (seed 0) is simulated with the ``mpc-clf`` controller (fast solver);
a thin wrapper around the controller records, at every robot-step, what the solver was
given: the robot's state ``x0``, its nominal trajectory ``x_hat`` (from the plans its
sources broadcast, exactly as the controller computes it) and the warm start it carried.
The same is done with ``mpc-cbf`` for the MPC-CBF table (tracking reference, circles).
From the recorded robot-steps, ``--windows`` windows of ``--window-steps`` consecutive
steps, spread evenly over the run, give a few hundred instances (every robot of every
step in a window), covering the start-up transient, the passage through the clutter and
the arrival.

Solvers, each on every instance, interleaved instance by instance so that all of them
see the same machine load (each timed solve after one untimed solve of the same instance),
the whole pass repeated ``--rounds`` times:

* ``fast`` (default): the real-time iteration from the recorded shifted plan, with up to
  ``transient_iterations`` more SQP iterations while an iteration still cuts the cost by
  ``transient_decrease`` or more, and a cold restart where the plan costs more than
  ``restart_cost`` (a batch of one: ``mpc.sqp.solve_batch``); ``fast, pure RTI`` exactly
  one iteration; ``fast, converged`` the same SQP iterated to convergence from the warm
  start; ablations without the CLF curvature (plain Gauss-Newton) and with the SPEC's
  per-row curvature;
* ``reference``: CasADi + IPOPT (tol 1e-10) on the same NLP, warm-started primal-dual
  from its own solution of the same robot at the previous step (its own chain, primed
  untimed on the step before each window, so it never starts from the fast answer).

Columns: per-solve process CPU time (``process_time``) [ms], median and p95 over the
instances of each instance's ``best`` round (the rounds lie seconds to minutes apart, so
they fall into different load phases of these shared machines; the best is the usual
estimate of the unloaded machine's time, and the target is judged on it), the median of
each instance's ``typical`` (median) round, and its wall-clock (``perf_counter``); the
reference's best median over the solver's (``ref/this``); the relative cost gap
``(J - J_ref) / (|J_ref| + 1e-4)``
(median, p95, max; the floor is the cost of a 0.01 m/s^2 input held over the 1-s
horizon); the largest violation of a hard constraint (input box, speed band; the CLF and
CBF rows hold by construction with the slacks the plan reports).

Closed loops, fast against ``{"mpc": {"solver": "reference"}}``, average formation error
per seed and over seeds (target: at most 2 % above IPOPT's): ``paper-4`` with
``mpc-clf`` (``--closed-loop-seeds``; without a barrier every seed runs the same
trajectory); again with the error weights of ``MPCConfig.formula()`` (heading 0.1,
``--formula-weight-seeds``, a comparison), which make the start-up NLP multimodal
(docs/mpc.md); and FORMULA itself, behind its filter, with its own solver settings
(``--formula-seeds``, the target of FORMULA's closed loop).
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from _machine import machine
from _replay import Wrapper, fastest, typical
from formula_mpc.config import MPCCBFConfig, MPCConfig
from formula_mpc.controllers import make_controller
from formula_mpc.controllers.base import Observation, StepInfo
from formula_mpc.mpc import (
    HorizonProblem,
    HorizonSolver,
    MPCSolution,
    WarmStart,
    make_solver,
)
from formula_mpc.mpc.problem import cbf_rows_that_may_bind
from formula_mpc.run import run as run_scenario
from formula_mpc.scenarios import load_scenario
from formula_mpc.simulate import simulate

COST_FLOOR = 1e-4
TARGET_SPEED_UP = 20.0
TARGET_GAP_P95 = 1e-2
TARGET_VIOLATION = 1e-6
TARGET_CLOSED_LOOP = 0.02
"""Largest allowed excess of the fast solver's closed-loop formation error over IPOPT's
(relative); a lower error than IPOPT's passes."""


@dataclass(frozen=True)
class Instance:
    """One robot-step: the problem the solver was given and the warm start it carried."""

    robot: int
    step: int
    problem: HorizonProblem
    warm: WarmStart | None


@dataclass
class Recording(Wrapper):
    """A controller wrapper that keeps every robot-step's horizon problem and warm start."""

    n_robots: int
    instances: list[Instance]

    def act(self, obs: Observation, state: Any) -> tuple[np.ndarray, Any, StepInfo]:
        step = len(self.instances) // self.n_robots
        problem = problem_of(self.inner, obs, state)
        self.instances.append(Instance(state.spec.index, step, problem, state.warm))
        return self.inner.act(obs, state)


def problem_of(controller: Any, obs: Observation, state: Any) -> HorizonProblem:
    """The problem ``controller.act`` hands its solver for this observation (captured
    from a copy of the controller whose solver records it)."""
    captured: list[HorizonProblem] = []

    @dataclass(frozen=True)
    class Capture:
        def solve_batch(
            self, problems: list[HorizonProblem], warms: list[WarmStart | None]
        ) -> list[MPCSolution]:
            captured.extend(problems)
            return controller.solver.solve_batch(problems, warms)

    dataclasses.replace(controller, solver=Capture()).act(obs, state)
    return captured[0]


def record(scenario_name: str, controller_name: str, seed: int) -> list[Instance]:
    """Every robot-step of a closed-loop run of ``controller_name`` on the scenario."""
    scenario = load_scenario(scenario_name, seed=seed)
    controller = make_controller(controller_name, scenario.robot_params(), scenario.sim_config())
    recording = Recording(controller, scenario.n_robots, [])
    simulate(scenario, recording)
    return recording.instances


def windows(
    instances: list[Instance], count: int, length: int
) -> tuple[list[Instance], list[Instance]]:
    """``count`` windows of ``length`` consecutive steps spread over the run.

    Returns:
        ``(timed, primers)``: every robot-step inside the windows, and the robot-steps
        just before each window (solved untimed by the reference to start its chain).
    """
    steps = max(inst.step for inst in instances) + 1
    starts = np.linspace(1, max(steps - length, 1), count).astype(int)
    chosen = {s + k for s in starts for k in range(length)}
    before = {s - 1 for s in starts}
    timed = [i for i in instances if i.step in chosen and i.warm is not None]
    primers = [i for i in instances if i.step in before and i.step not in chosen]
    return timed, primers


def gap(sol: MPCSolution, ref: MPCSolution) -> float:
    return (sol.cost - ref.cost) / (abs(ref.cost) + COST_FLOOR)


Solve = Callable[[Instance, bool], MPCSolution]
"""``solve(instance, advance)``: a stateful solver (the reference's warm-start chain)
moves its state on only when ``advance`` is true, so repeated solves see the same start."""


def timed(solve: Solve, inst: Instance) -> tuple[MPCSolution, float, float]:
    """One untimed solve (the solvers run interleaved, and the one after IPOPT would
    otherwise pay for the caches IPOPT evicted), then one timed solve.

    Returns:
        The solution and the wall-clock and CPU time of the timed solve [s].
    """
    solve(inst, False)
    wall, cpu = time.perf_counter(), time.process_time()
    sol = solve(inst, True)
    return sol, time.perf_counter() - wall, time.process_time() - cpu


def chained(solver: HorizonSolver) -> Solve:
    """The reference, warm-started from its own previous solution of the same robot."""
    chain: dict[int, tuple[int, WarmStart]] = {}

    def solve(inst: Instance, advance: bool) -> MPCSolution:
        last = chain.get(inst.robot)
        warm = last[1] if last is not None and last[0] == inst.step - 1 else None
        sol = solver.solve(inst.problem, warm)
        if advance:
            chain[inst.robot] = (inst.step, sol.warm_start)
        return sol

    return solve


def fast(solver: HorizonSolver) -> Solve:
    """A fast solver, from the recorded warm start."""
    return lambda inst, _: solver.solve(inst.problem, inst.warm)


Results = dict[str, dict[str, list[Any]]]
"""Per solver: ``wall`` and ``cpu`` (per instance, a list with one time per round [s]),
``gap`` and ``violation`` (per instance)."""


def compare(
    instances: list[Instance],
    primers: list[Instance],
    solvers: dict[str, Solve],
    reference: Solve,
    rounds: int,
) -> tuple[Results, int]:
    """Solve every instance with every solver, interleaved, in ``rounds`` passes (the
    answers are the same in every pass; the reference's chain is primed again at every
    window's start).

    Returns:
        Per solver: wall and CPU times, cost gaps to the reference and hard-constraint
        violations; and the number of instances on which IPOPT did not converge.
    """
    for inst in instances[:10]:  # warm-up: first calls allocate, build and compile
        for solve in solvers.values():
            solve(inst, False)
    primer = {(inst.robot, inst.step): inst for inst in primers}
    names = [*solvers, "reference"]
    out: Results = {k: {"wall": [], "cpu": [], "gap": [], "violation": []} for k in names}
    for name in names:
        out[name]["wall"] = [[] for _ in instances]
        out[name]["cpu"] = [[] for _ in instances]
    ref_failed = 0
    for round_ in range(rounds):
        first = round_ == 0
        for k, inst in enumerate(instances):
            if (inst.robot, inst.step - 1) in primer:  # a window starts: prime the chain
                reference(primer[inst.robot, inst.step - 1], True)
            ref, wall, cpu = timed(reference, inst)
            out["reference"]["wall"][k].append(wall)
            out["reference"]["cpu"][k].append(cpu)
            if first:
                ref_failed += ref.status.name != "CONVERGED"
            for name, solve in solvers.items():
                sol, wall, cpu = timed(solve, inst)
                out[name]["wall"][k].append(wall)
                out[name]["cpu"][k].append(cpu)
                if first:
                    ev = sol.evaluation
                    out[name]["violation"].append(max(ev.input_violation, ev.speed_violation))
                    if ref.ok:
                        out[name]["gap"].append(gap(sol, ref))
    return out, ref_failed


def table(title: str, results: Results, ref_failed: int, n: int, rounds: int) -> str:
    ref_cpu = np.median(fastest(results["reference"]["cpu"]))
    lines = [
        f"\n{title}: {n} recorded instances (IPOPT not converged on {ref_failed}); CPU "
        f"[ms]: best and typical of {rounds} rounds",
        f"{'solver':<26}{'cpu best':>9}{'best p95':>9}{'cpu typ':>9}{'wall typ':>9}"
        f"{'ref/this':>9}{'gap med':>10}{'gap p95':>10}{'gap max':>10}{'max viol':>10}",
    ]
    for name, r in results.items():
        cpu = fastest(r["cpu"])
        row = f"{name:<26}{np.median(cpu):>9.3f}{np.percentile(cpu, 95):>9.3f}"
        row += f"{np.median(typical(r['cpu'])):>9.3f}{np.median(typical(r['wall'])):>9.3f}"
        row += f"{ref_cpu / np.median(cpu):>9.1f}"
        if name != "reference":
            g = np.array(r["gap"])
            row += f"{np.median(g):>10.1e}{np.percentile(g, 95):>10.1e}{g.max():>10.1e}"
            row += f"{max(r['violation']):>10.1e}"
        lines.append(row)
    return "\n".join(lines)


def verdict(results: Results, name: str = "fast (default)") -> str:
    r, ref = results[name], results["reference"]
    cpu, seen = np.median(fastest(r["cpu"])), np.median(typical(r["cpu"]))
    speed_up = np.median(fastest(ref["cpu"])) / cpu
    p95 = np.percentile(r["gap"], 95)
    checks = [
        (
            f">= {TARGET_SPEED_UP:.0f}x the reference ({speed_up:.1f}x; cpu best {cpu:.3f} ms, "
            f"typical {seen:.3f})",
            speed_up >= TARGET_SPEED_UP,
        ),
        (f"gap p95 <= {TARGET_GAP_P95:.0e} ({p95:.1e})", p95 <= TARGET_GAP_P95),
        (
            f"max violation <= {TARGET_VIOLATION:.0e} ({max(r['violation']):.1e})",
            max(r["violation"]) <= TARGET_VIOLATION,
        ),
    ]
    load = np.median(typical(ref["cpu"])) / np.median(fastest(ref["cpu"]))
    return (
        "targets ("
        + name
        + "): "
        + "; ".join(f"{text} {'ok' if ok else 'MISSED'}" for text, ok in checks)
        + f"\nmachine load: the reference's typical round took {load:.2f}x its best (about "
        "1.05 on a quiet machine; well above that, some rounds ran on a loaded machine)"
    )


def closed_loop(
    seeds: int, params: dict[str, Any], label: str, target: bool = True, method: str = "mpc-clf"
) -> str:
    """Average formation error on paper-4, fast against reference, per seed.

    ``mpc-clf`` has no barrier, so on ``paper-4`` the seed (the obstacle layout) does not
    change its trajectory; ``formula`` meets each seed's obstacles. The target is an
    excess of at most ``TARGET_CLOSED_LOOP`` over the reference's mean (a lower error
    passes). With ``target=False`` the last line reports the same comparison without
    calling it a target.
    """
    lines = [
        f"\nclosed loop: paper-4, {method} {label}, {seeds} seeds; average formation error [mm]",
        f"{'seed':>4}{'fast':>10}{'reference':>11}{'rel. diff':>11}{'fast s':>8}{'ref s':>8}",
    ]
    fast_err, ref_err = [], []
    reference = {**params, "solver": "reference"}
    for seed in range(seeds):
        row = []
        for mpc in (params, reference):
            started = time.process_time()
            metrics = run_scenario("paper-4", method, seed=seed, params={"mpc": mpc}).metrics
            row.append((metrics["avg_formation_error"], time.process_time() - started))
        fast_err.append(row[0][0])
        ref_err.append(row[1][0])
        rel = (row[0][0] - row[1][0]) / row[1][0]
        lines.append(
            f"{seed:>4}{row[0][0] * 1e3:>10.3f}{row[1][0] * 1e3:>11.3f}{rel:>+11.2%}"
            f"{row[0][1]:>8.1f}{row[1][1]:>8.1f}"
        )
    mean_fast, mean_ref = np.mean(fast_err), np.mean(ref_err)
    rel = (mean_fast - mean_ref) / mean_ref
    ok = rel <= TARGET_CLOSED_LOOP
    if target:
        verdict = f"target diff <= +{TARGET_CLOSED_LOOP:.0%}: {'ok' if ok else 'MISSED'}"
    else:
        verdict = f"diff {'within' if ok else 'beyond'} +{TARGET_CLOSED_LOOP:.0%} (a comparison)"
    lines.append(
        f"mean{mean_fast * 1e3:>10.3f}{mean_ref * 1e3:>11.3f}{rel:>+11.2%}   {verdict} "
        "(CPU seconds per run)"
    )
    return "\n".join(lines)


def machine_line() -> str:
    import casadi
    import daqp  # noqa: F401

    return machine(f"casadi {casadi.__version__}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--scenario", default="paper-4")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--windows", type=int, default=6, help="windows of consecutive steps")
    parser.add_argument("--window-steps", type=int, default=10, help="steps per window")
    parser.add_argument("--cbf-windows", type=int, default=4)
    parser.add_argument("--rounds", type=int, default=5, help="timed passes over the instances")
    parser.add_argument(
        "--closed-loop-seeds", type=int, default=1, help="mpc-clf loops (seeds run alike)"
    )
    parser.add_argument(
        "--formula-weight-seeds",
        type=int,
        default=1,
        help="mpc-clf again with MPCConfig.formula()'s error weights (heading 0.1)",
    )
    parser.add_argument(
        "--formula-seeds", type=int, default=20, help="FORMULA's loop, fast against IPOPT"
    )
    args = parser.parse_args()
    if args.rounds < 1:
        parser.error("--rounds must be at least 1")

    print(machine_line())
    started = time.perf_counter()
    recorded = record(args.scenario, "mpc-clf", args.seed)
    clf, primers = windows(recorded, args.windows, args.window_steps)
    results, failed = compare(
        clf,
        primers,
        {
            "fast (default)": fast(make_solver(MPCConfig())),
            "fast, pure RTI": fast(make_solver(MPCConfig.rti())),
            "fast, converged SQP": fast(make_solver(MPCConfig.converged())),
            "pure RTI, Gauss-Newton": fast(
                make_solver(dataclasses.replace(MPCConfig.rti(), clf_curvature="none"))
            ),
            "pure RTI, per-row curv.": fast(
                make_solver(dataclasses.replace(MPCConfig.rti(), clf_curvature="rows"))
            ),
        },
        chained(make_solver(MPCConfig(), "reference")),
        args.rounds,
    )
    title = f"MPC-CLF (paper eq. 3), H = 20, dt = 0.05 s, {args.scenario} seed {args.seed}"
    print(table(title, results, failed, len(clf), args.rounds))
    print(verdict(results))

    recorded = record(args.scenario, "mpc-cbf", args.seed)
    cbf, primers = windows(recorded, args.cbf_windows, args.window_steps)
    results, failed = compare(
        cbf,
        primers,
        {
            "fast (default)": fast(make_solver(MPCCBFConfig())),
            "fast, pure RTI": fast(make_solver(MPCCBFConfig(transient_iterations=0))),
            "fast, converged SQP": fast(
                make_solver(MPCCBFConfig(max_iterations=50, transient_iterations=0))
            ),
        },
        chained(make_solver(MPCCBFConfig(), "reference")),
        args.rounds,
    )
    rows = np.mean([i.problem.cbf.n_circles for i in cbf]) * MPCCBFConfig().horizon_steps
    kept = np.mean([np.count_nonzero(cbf_rows_that_may_bind(i.problem)) for i in cbf])
    title = f"MPC-CBF (paper IV-B ii), {args.scenario} seed {args.seed}"
    print(table(title, results, failed, len(cbf), args.rounds))
    print(f"CBF rows per problem: {rows:.0f}, of which {kept:.0f} may bind and enter the QP")
    print(f"(solver tables: {time.perf_counter() - started:.0f} s)")

    if args.closed_loop_seeds:
        print(closed_loop(args.closed_loop_seeds, {}, "(default MPCConfig)"))
    if args.formula_weight_seeds:
        weights = {"error_weights": list(MPCConfig.formula().error_weights)}
        print(
            closed_loop(
                args.formula_weight_seeds, weights, "with MPCConfig.formula()'s V", target=False
            )
        )
    if args.formula_seeds:
        print(closed_loop(args.formula_seeds, {}, "(its defaults)", method="formula"))
    print(f"\n(total {time.perf_counter() - started:.0f} s)")


if __name__ == "__main__":
    main()
