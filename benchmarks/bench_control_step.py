"""Benchmark the whole control step of a team: every robot of ``paper-8``, one step.

Run on demand (not a test)::

    python benchmarks/bench_control_step.py                # paper-8, every 5th step
    python benchmarks/bench_control_step.py --every 1 --rounds 9

A control step is what every robot computes between two simulator steps: its nominal
trajectory from the plans its sources broadcast (``mpc_clf.horizon_reference``), its
MPC-CLF solve (``formula_mpc.mpc``), the saturation, and the QP safety filter on the MPC's
input (``SafetyFilter.certify`` with the analytic distance barrier of ``clf-cbf-qp``; the
neural barrier of FORMULA plugs into the same filter). The observations and controller
states come from a real closed loop of that stack on ``paper-8`` (seed 0), recorded once;
each recorded step is then replayed for every robot, so every variant sees exactly the
same inputs:

* ``MPC-CLF fast + filter``: the fast solver with the settings of an MPC behind a filter
  (``MPCConfig.filtered()``, FORMULA's; the MPC-CLF weights), the step as the simulator runs it:
  the team's nominal trajectories, problems and MPCs in one batch (``MpcClf.act_team``,
  ``formula_mpc.mpc.sqp.solve_batch``), then the filters with their barrier rows built in
  one batch (``SafetyFilter.certify``);
* ``MPC-CLF fast + filter, one by one``: the same, every robot's ``act`` in turn;
* ``MPC-CLF reference + filter``: the same step with the CasADi + IPOPT reference solver
  (``mpc.solver = "reference"``), started from the recorded plan (primal only: the
  recorded warm start carries no IPOPT multipliers; needs CasADi);
* ``CLF+CBF-QP``: the ``clf-cbf-qp`` baseline's step on the same observations;
* for the break-down: the fast step without the filter (nominal trajectories and MPC
  only), and with the pure real-time iteration (``transient_iterations = 0``: one SQP
  iteration per solve);
* ``FORMULA``: the registered ``formula`` controller (MPC-CLF with its own configuration,
  the neural-barrier filter, the deadlock resolver), replayed on its own recorded closed
  loop of the same scenario (so on other observations than the rows above), as a team
  step (the target: median <= 0.15 ms per robot) and one by one.

Variants are interleaved step by step, so that all of them see the same machine load,
and the whole replay is repeated ``--rounds`` times (IPOPT's too, so that its ratio is
best against best). Times are per whole step (all robots), as wall-clock and as process
CPU time. These 2-core machines are shared with other jobs whose load slows every variant
by up to 1.5x for seconds to minutes, so each step is reported two ways:

* ``best``: its fastest round, the usual estimate of what the code costs on an unloaded
  machine (the rounds lie seconds apart, so they fall into different load phases); the
  target is judged on the median over steps of this CPU time;
* ``typical``: its median round, what this run saw.

The CLF+CBF-QP row, whose code is the simplest, shows how loaded the machine was.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from _machine import machine
from _replay import Wrapper, fastest, typical
from formula_mpc.barriers import DistanceBarrier
from formula_mpc.config import BarrierFilterConfig, MPCConfig, config_to_dict
from formula_mpc.controllers import make_controller
from formula_mpc.controllers.base import Observation, StepInfo
from formula_mpc.dynamics import Unicycle
from formula_mpc.safety_filter import FilterResult, SafetyFilter
from formula_mpc.scenarios import Scenario, load_scenario
from formula_mpc.simulate import simulate

TARGET_MS_PER_ROBOT = 0.15
TARGET = "FORMULA (`formula`, own loop)"
"""The variant the target is for: FORMULA's team step as the simulator runs it."""


@dataclass(frozen=True)
class FilteredMpc:
    """MPC-CLF followed by the QP safety filter (the shape of FORMULA's control step)."""

    mpc: Any
    safety: SafetyFilter
    name: str = "mpc-clf+filter"

    def init(self, spec: Any) -> Any:
        return self.mpc.init(spec)

    def act(self, obs: Observation, state: Any) -> tuple[np.ndarray, Any, StepInfo]:
        return self._filter(obs, *self.mpc.act(obs, state))

    def act_team(self, observations: list[Observation], states: list[Any]) -> list[Any]:
        """The team's MPCs in one batch (``MpcClf.act_team``), then the filters, their
        barrier rows built in one batch (``SafetyFilter.certify``)."""
        solved = self.mpc.act_team(observations, states)
        results = self.safety.certify(
            np.array([obs.state for obs in observations]),
            np.array([u for u, _, _ in solved]),
            [obs.obstacles for obs in observations],
            [obs.others for obs in observations],
            [obs.others_radius for obs in observations],
        )
        return [
            self._step(u, state, info, result)
            for (u, state, info), result in zip(solved, results, strict=True)
        ]

    def _filter(
        self, obs: Observation, u: np.ndarray, state: Any, info: StepInfo
    ) -> tuple[np.ndarray, Any, StepInfo]:
        result = self.safety.certify_one(obs.state, u, obs.obstacles, obs.others, obs.others_radius)
        return self._step(u, state, info, result)

    @staticmethod
    def _step(
        u: np.ndarray, state: Any, info: StepInfo, result: FilterResult
    ) -> tuple[np.ndarray, Any, StepInfo]:
        return (
            result.u,
            state,
            StepInfo(u_nominal=u, filter_status=result.status, plan=info.plan, extra=info.extra),
        )

    def parameters(self) -> dict[str, Any]:
        return self.mpc.parameters()


def filtered(scenario: Scenario, params: dict[str, Any]) -> FilteredMpc:
    """MPC-CLF and the analytic-barrier filter for ``scenario``: the MPC with the solver
    settings of an MPC behind a filter (``MPCConfig.filtered()``, FORMULA's), overridden
    by ``params``."""
    sim, robot = scenario.sim_config(), scenario.robot_params()
    cfg = BarrierFilterConfig()
    barrier = DistanceBarrier(robot_radius=robot.radius, clearance=sim.safety_distance + cfg.margin)
    mpc = {**config_to_dict(MPCConfig.filtered()), **params.get("mpc", {})}
    return FilteredMpc(
        mpc=make_controller("mpc-clf", robot, sim, {**params, "mpc": mpc}),
        safety=SafetyFilter(barrier, Unicycle(robot), cfg, sim.dt),
    )


@dataclass
class Recorder(Wrapper):
    """Wraps a controller and keeps every ``(obs, state)`` it is called with, per step."""

    n_robots: int
    steps: list[list[tuple[Observation, Any]]]

    def act_team(self, observations: list[Observation], states: list[Any]) -> list[Any]:
        """Record the team's step (what the simulator hands every robot), then take it.
        A robot's second round (``simulate``'s ``act`` calls) is not recorded."""
        self.steps.append(list(zip(observations, states, strict=True)))
        return self.inner.act_team(observations, states)


Step = Callable[[list[tuple[Observation, Any]]], None]


def step_of(controller: Any) -> Step:
    """Replay one recorded step: every robot's ``act`` on its recorded observation."""

    def run(step: list[tuple[Observation, Any]]) -> None:
        for obs, state in step:
            controller.act(obs, state)

    return run


def team_step_of(controller: Any) -> Step:
    """Replay one recorded step as the simulator runs it: ``act_team`` on every robot."""

    def run(step: list[tuple[Observation, Any]]) -> None:
        controller.act_team([obs for obs, _ in step], [state for _, state in step])

    return run


def clf_cbf_qp_step(controller: Any, specs: list[Any]) -> Step:
    """The CLF+CBF-QP baseline on the same observations, robot by robot (its state is only
    the spec): the gauge of machine load."""
    states = [controller.init(spec) for spec in specs]

    def run(step: list[tuple[Observation, Any]]) -> None:
        for (obs, _), state in zip(step, states, strict=True):
            controller.act(obs, state)

    return run


def timed(step: Step, recorded: list[tuple[Observation, Any]]) -> tuple[float, float]:
    """Wall-clock and CPU time of one replay of one step [s]."""
    wall, cpu = time.perf_counter(), time.process_time()
    step(recorded)
    return time.perf_counter() - wall, time.process_time() - cpu


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--scenario", default="paper-8")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--every", type=int, default=5, help="replay every k-th recorded step")
    parser.add_argument("--rounds", type=int, default=5, help="timed replays of every step")
    parser.add_argument("--no-reference", action="store_true", help="skip the IPOPT variant")
    args = parser.parse_args()
    if args.rounds < 1:
        parser.error("--rounds must be at least 1")

    print(machine())
    scenario = load_scenario(args.scenario, seed=args.seed)
    fast = filtered(scenario, {})
    recorder = Recorder(fast, scenario.n_robots, [])
    started = time.perf_counter()
    trajectory = simulate(scenario, recorder)
    recorded = [s for s in recorder.steps[1:] if len(s) == scenario.n_robots]  # not the cold start
    recorded = recorded[:: args.every]
    print(
        f"recorded {trajectory.n_steps} closed-loop steps of {scenario.name} (seed {args.seed}, "
        f"{scenario.n_robots} robots) in {time.perf_counter() - started:.1f} s; replaying "
        f"{len(recorded)} steps x {args.rounds} rounds"
    )

    rti = filtered(scenario, {"mpc": {"transient_iterations": 0}})
    variants: dict[str, Step] = {
        "MPC-CLF fast + filter": team_step_of(fast),
        "  of which MPC-CLF": team_step_of(fast.mpc),
        "MPC-CLF fast + filter, one by one": step_of(fast),
        "  of which MPC-CLF, one by one": step_of(fast.mpc),
        "MPC-CLF pure RTI + filter": team_step_of(rti),
    }
    if not args.no_reference:
        try:
            variants["MPC-CLF reference + filter"] = step_of(
                filtered(scenario, {"mpc": {"solver": "reference"}})
            )
        except ImportError as exc:
            print(f"(reference variant skipped: {exc})")
    specs = [state.spec for _, state in recorded[0]]
    baseline = make_controller("clf-cbf-qp", scenario.robot_params(), scenario.sim_config())
    variants["CLF+CBF-QP"] = clf_cbf_qp_step(baseline, specs)

    own = {}  # variants replayed on their own closed loop
    try:
        formula = make_controller("formula", scenario.robot_params(), scenario.sim_config())
        formula_recorder = Recorder(formula, scenario.n_robots, [])
        simulate(scenario, formula_recorder)
        formula_steps = [s for s in formula_recorder.steps[1:] if len(s) == scenario.n_robots]
        own["FORMULA (`formula`, own loop)"] = (team_step_of(formula), formula_steps[:: args.every])
        own["FORMULA, one by one"] = (step_of(formula), formula_steps[:: args.every])
    except (ImportError, ValueError, OSError) as exc:  # not registered, or no weights
        raise SystemExit(f"the target's variant cannot run: {exc}") from exc

    for step in variants.values():  # warm-up: first calls compile and allocate
        for recorded_step in recorded[:3]:
            step(recorded_step)
    # times[name][k]: the (wall, cpu) of every round of step k.
    times: dict[str, list[list[tuple[float, float]]]] = {
        name: [[] for _ in recorded] for name in variants
    }
    for name, (_, steps) in own.items():
        times[name] = [[] for _ in steps[: len(recorded)]]
    for round_ in range(args.rounds):
        for k, recorded_step in enumerate(recorded):
            for name, step in variants.items():
                times[name][k].append(timed(step, recorded_step))
            for name, (step, steps) in own.items():
                if k < len(steps):
                    times[name][k].append(timed(step, steps[k]))
        print(f"round {round_ + 1} of {args.rounds} done", flush=True)

    def column(name: str, index: int) -> list[list[float]]:  # 0: wall, 1: cpu
        return [[t[index] for t in rounds] for rounds in times[name]]

    robots = scenario.n_robots
    target_best = float(np.median(fastest(column(TARGET, 1)))) / robots
    target_typical = float(np.median(typical(column(TARGET, 1)))) / robots
    gauge = float(np.median(fastest(column("CLF+CBF-QP", 1))))
    print(
        f"\nwhole control step, {robots} robots (ms, median over steps; best: each step's "
        f"fastest of {args.rounds} rounds, typical: its median round; per robot: cpu best / "
        f"{robots}; ratio: cpu best / CLF+CBF-QP's, measured in the same rounds)"
    )
    print(
        f"{'variant':<36}{'cpu best':>10}{'best p95':>10}{'cpu typ':>10}{'typ p95':>10}"
        f"{'wall typ':>10}{'per robot':>11}{'ratio':>8}"
    )
    for name in times:
        best, seen = fastest(column(name, 1)), typical(column(name, 1))
        wall = typical(column(name, 0))
        print(
            f"{name:<36}{np.median(best):>10.2f}{np.percentile(best, 95):>10.2f}"
            f"{np.median(seen):>10.2f}{np.percentile(seen, 95):>10.2f}"
            f"{np.median(wall):>10.2f}{np.median(best) / robots:>11.3f}"
            f"{np.median(best) / gauge:>8.2f}"
        )
    verdict = "meets" if target_best <= TARGET_MS_PER_ROBOT else "misses"
    print(
        f"\ntarget: FORMULA team step median <= {TARGET_MS_PER_ROBOT} ms per robot: {verdict} "
        f"it (cpu best {target_best:.3f} ms per robot; typical in this run "
        f"{target_typical:.3f})"
    )


if __name__ == "__main__":
    main()
