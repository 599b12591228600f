"""Benchmark the per-robot MPC solvers: fast SQP/RTI (daqp) against CasADi + IPOPT.

Run on demand (not a test)::

    python benchmarks/bench_mpc.py                 # MPC-CLF and MPC-CBF tables
    python benchmarks/bench_mpc.py --steps 40 --followers 2

Instances come from a closed loop of a leader on a straight path and followers in a V,
the fast MPC-CLF in the loop (``formula_mpc.dynamics.Unicycle.step`` integrates, the
nominal trajectories come from the neighbours' shifted plans through
``formation.nominal_state``); every robot-step's problem and warm start is recorded, then
every solver solves every recorded problem, interleaved instance by instance so that all
of them see the same machine load (each after one untimed solve of the same instance):

* ``fast RTI``: the default, one SQP iteration from the recorded shifted plan, and up to
  ``transient_iterations`` more while an iteration still cuts the cost by 10 % or more;
* ``fast RTI, pure``: exactly one iteration;
* ``fast SQP``: the same solver iterated to convergence;
* ``reference``: IPOPT (tol 1e-10) on the same NLP, warm-started primal-dual from its own
  previous solution of the same robot (its own chain, so it never starts from the fast
  solver's answer);
* ablations: the pure RTI without the CLF curvature (plain Gauss-Newton) and with the
  SPEC's per-row curvature ``sum_k mu_k 2 G_k^T G_k`` instead of the Lagrangian's.

The cost gap is ``(J - J_ref) / (|J_ref| + 1e-4)``: relative, with an absolute floor (the
cost of a 0.01 m/s^2 input held over the 1-s horizon) below which differences are
meaningless. Violations are of the hard constraints (input box, speed band); the soft rows
hold by construction with the slacks the plan needs. A second table does the same for the
MPC-CBF baseline on a robot passing an obstacle and a crossing neighbour.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import os
import platform
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import numpy as np

from formula_mpc.config import LeaderConfig, MPCCBFConfig, MPCConfig, RobotParams
from formula_mpc.dynamics import Unicycle
from formula_mpc.mpc import (
    HorizonProblem,
    HorizonSolver,
    MPCSolution,
    WarmStart,
    cbf_problem,
    circles_over_horizon,
    clf_problem,
    constant_velocity_plan,
    frame_headings,
    make_solver,
    nominal_trajectory,
    source_trajectories,
)
from formula_mpc.reference import leader_reference_trajectory

ROBOT = RobotParams()
DT = 0.05
COST_FLOOR = 1e-4


@dataclass(frozen=True)
class Instance:
    """One robot-step: the problem and the fast solver's warm start before the solve."""

    robot: int
    step: int
    problem: HorizonProblem
    warm: WarmStart | None


def formation(n_followers: int) -> tuple[np.ndarray, list[list[int]]]:
    """Slots of a V behind the leader and each follower's sources (the one ahead + leader)."""
    slots = [[0.0, 0.0]]
    sources: list[list[int]] = [[]]
    for i in range(1, n_followers + 1):
        rank, side = (i + 1) // 2, 1 if i % 2 else -1
        slots.append([-0.6 * rank, 0.5 * rank * side])
        sources.append([0] if rank == 1 else [i - 2, 0])
    return np.array(slots), sources


def clf_instances(n_followers: int, steps: int, seed: int) -> Iterator[Instance]:
    """Closed loop of the fast MPC-CLF; yields every robot-step's problem and warm start."""
    cfg = MPCConfig()
    n = cfg.horizon_steps
    rng = np.random.default_rng(seed)
    slots, sources = formation(n_followers)
    count = len(slots)
    x = np.zeros((count, 4))
    x[1:, :2] = slots[1:] + rng.uniform(-0.3, 0.3, (count - 1, 2))
    x[1:, 2] = rng.uniform(-0.5, 0.5, count - 1)
    start, goal = np.zeros(2), np.array([8.0, 0.0])
    solver, dyn = make_solver(cfg), Unicycle(ROBOT)
    plans: list[np.ndarray | None] = [None] * count
    warm: list[WarmStart | None] = [None] * count
    for step in range(steps):
        u = np.zeros((count, 2))
        new_plans: list[np.ndarray | None] = [None] * count
        for i in range(count):
            if i == 0:
                x_hat = leader_reference_trajectory(x[0, :2], start, goal, LeaderConfig(), DT, n)
            else:
                src = sources[i]
                have = all(plans[j] is not None for j in src)
                traj = source_trajectories(
                    x[src], np.array([plans[j] for j in src]) if have else None, n, DT
                )
                leader_plan = plans[0]
                headings = frame_headings(
                    x[0, 2], None if leader_plan is None else leader_plan[:, 2], n
                )
                x_hat = nominal_trajectory(slots[i], slots[src], traj, headings)
            problem = clf_problem(
                x[i], x_hat, ROBOT, cfg, DT, None if warm[i] is None else warm[i].inputs
            )
            yield Instance(i, step, problem, warm[i])
            sol = solver.solve(problem, warm[i])
            warm[i], new_plans[i], u[i] = sol.warm_start, sol.states, sol.u
        x = dyn.step(x, u, DT)
        plans = new_plans


def cbf_instances(steps: int) -> Iterator[Instance]:
    """Closed loop of the fast MPC-CBF: a robot passing an obstacle and a crossing robot."""
    cfg = MPCCBFConfig()
    n = cfg.horizon_steps
    obstacles = np.array([[1.2, 0.25, 0.25]])
    x = np.array([0.0, 0.0, 0.0, 0.3])
    other = np.array([2.4, 1.2, -np.pi / 2, 0.25])
    solver, dyn = make_solver(cfg), Unicycle(ROBOT)
    warm = None
    for step in range(steps):
        x_ref = constant_velocity_plan(np.array([0.3 + 0.3 * step * DT, 0.0, 0.0, 0.3]), n, DT)
        neighbour = constant_velocity_plan(other, n, DT)[None]
        centers, radii = circles_over_horizon(
            obstacles, neighbour, [ROBOT.radius], ROBOT.radius, 0.05 + cfg.margin, n
        )
        gammas = np.array([cfg.gamma, cfg.neighbor_gamma])
        problem = cbf_problem(
            x, x_ref, centers, radii, gammas, ROBOT, cfg, DT, None if warm is None else warm.inputs
        )
        yield Instance(0, step, problem, warm)
        sol = solver.solve(problem, warm)
        x, warm = dyn.step(x, sol.u, DT), sol.warm_start
        other = dyn.step(other, np.zeros(2), DT)


def gap(sol: MPCSolution, ref: MPCSolution) -> float:
    return (sol.cost - ref.cost) / (abs(ref.cost) + COST_FLOOR)


Solve = Callable[[Instance, bool], MPCSolution]
"""``solve(instance, advance)``: a stateful solver (the reference's warm-start chain)
moves its state on only when ``advance`` is true, so repeated solves see the same start."""


def timed(solve: Solve, inst: Instance, repeats: int) -> MPCSolution:
    """One untimed solve (the solvers run interleaved, and the one after IPOPT would
    otherwise pay for the caches IPOPT evicted), then ``repeats`` solves; the last result,
    carrying the median solve time (robust to one-off preemption on a shared machine)."""
    solve(inst, False)
    sols = [solve(inst, r == repeats - 1) for r in range(repeats)]
    times = sorted(sol.solve_time for sol in sols)
    return dataclasses.replace(sols[-1], solve_time=times[len(times) // 2])


def run(
    instances: list[Instance], solvers: dict[str, Solve], reference: Solve, repeats: int
) -> tuple[dict[str, dict[str, np.ndarray]], int]:
    """Solve every instance with every solver, interleaved; returns per-solver solve times,
    cost gaps to the reference and hard-constraint violations, and the number of instances
    on which the reference did not converge."""
    for inst in instances[:10]:  # warm-up: first calls allocate and build
        for solve in solvers.values():
            solve(inst, False)
    out = {name: {"time": [], "gap": [], "violation": []} for name in [*solvers, "reference"]}
    ref_failed = 0
    for inst in instances:
        ref = timed(reference, inst, repeats)
        out["reference"]["time"].append(ref.solve_time)
        if ref.status.name != "CONVERGED":
            ref_failed += 1
        for name, solve in solvers.items():
            sol = timed(solve, inst, repeats)
            out[name]["time"].append(sol.solve_time)
            out[name]["violation"].append(
                max(sol.evaluation.input_violation, sol.evaluation.speed_violation)
            )
            if ref.ok:
                out[name]["gap"].append(gap(sol, ref))
    return {k: {m: np.asarray(v) for m, v in d.items()} for k, d in out.items()}, ref_failed


def chained(solver: HorizonSolver) -> Solve:
    """The reference, warm-started from its own previous solution of the same robot."""
    chain: dict[int, WarmStart | None] = {}

    def solve(inst: Instance, advance: bool) -> MPCSolution:
        sol = solver.solve(inst.problem, chain.get(inst.robot))
        if advance:
            chain[inst.robot] = sol.warm_start
        return sol

    return solve


def fast(solver: HorizonSolver) -> Solve:
    """A fast solver, from the recorded warm start."""
    return lambda inst, _: solver.solve(inst.problem, inst.warm)


def table(title: str, results: dict[str, dict[str, np.ndarray]], ref_failed: int, n: int) -> str:
    ref_median = np.median(results["reference"]["time"])
    lines = [
        f"\n{title}: {n} instances (reference not converged on {ref_failed})",
        f"{'solver':<26}{'median ms':>10}{'p95 ms':>9}{'ref/this':>9}"
        f"{'gap med':>10}{'gap p95':>10}{'gap max':>10}{'max viol':>10}",
    ]
    for name, r in results.items():
        t = r["time"] * 1e3
        row = f"{name:<26}{np.median(t):>10.3f}{np.percentile(t, 95):>9.3f}"
        row += f"{ref_median * 1e3 / np.median(t):>9.1f}"
        if name != "reference":
            g = r["gap"]
            row += f"{np.median(g):>10.1e}{np.percentile(g, 95):>10.1e}{g.max():>10.1e}"
            row += f"{r['violation'].max():>10.1e}"
        lines.append(row)
    return "\n".join(lines)


def machine() -> str:
    cpu = platform.processor() or "unknown"
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next(line.split(":", 1)[1].strip() for line in f if "model name" in line)
    except (OSError, StopIteration):
        pass
    import casadi
    import daqp  # noqa: F401

    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    return (
        f"{datetime.date.today()}  {cpu}, {os.cpu_count()} cores, load {load:.2f}; "
        f"Python {platform.python_version()}, numpy {np.__version__}, casadi {casadi.__version__}"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--followers", type=int, default=4)
    parser.add_argument("--steps", type=int, default=60, help="closed-loop steps per robot")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--cbf-steps", type=int, default=160)
    parser.add_argument("--repeats", type=int, default=3, help="timed solves per instance")
    args = parser.parse_args()

    print(machine())
    started = time.perf_counter()
    clf = [i for i in clf_instances(args.followers, args.steps, args.seed) if i.warm is not None]
    results, failed = run(
        clf,
        {
            "fast RTI (default)": fast(make_solver(MPCConfig())),
            "fast RTI, pure (1 iter)": fast(make_solver(MPCConfig.rti())),
            "fast SQP (converged)": fast(make_solver(MPCConfig.converged())),
            "pure RTI, Gauss-Newton": fast(
                make_solver(MPCConfig(clf_curvature="none", transient_iterations=0))
            ),
            "pure RTI, per-row curv.": fast(
                make_solver(MPCConfig(clf_curvature="rows", transient_iterations=0))
            ),
        },
        chained(make_solver(MPCConfig(), "reference")),
        args.repeats,
    )
    print(table("MPC-CLF (paper eq. 3), H = 20, dt = 0.05 s", results, failed, len(clf)))

    cbf = [i for i in cbf_instances(args.cbf_steps) if i.warm is not None]
    results, failed = run(
        cbf,
        {
            "fast RTI (default)": fast(make_solver(MPCCBFConfig())),
            "fast RTI, pure (1 iter)": fast(make_solver(MPCCBFConfig(transient_iterations=0))),
            "fast SQP (converged)": fast(
                make_solver(MPCCBFConfig(max_iterations=50, transient_iterations=0))
            ),
        },
        chained(make_solver(MPCCBFConfig(), "reference")),
        args.repeats,
    )
    print(table("MPC-CBF (paper IV-B ii), 1 obstacle + 1 robot", results, failed, len(cbf)))
    print(
        f"\n(total {time.perf_counter() - started:.1f} s; wall-clock time per solve, median of "
        f"{args.repeats} repeats per instance)"
    )


if __name__ == "__main__":
    main()
