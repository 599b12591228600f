"""FORMULA under each target fault of docs/faults.md, over many seeds, and the fault
machinery's cost.

For each factor (2 cm position noise, 20 % message drop, 100 ms delay, a follower stopping
mid-run) runs FORMULA on ``paper-4`` with that ``faults:`` section and the robust margin
(:func:`formula_mpc.faults.robust_margin`) for seeds ``0 .. N - 1``, and prints the
collisions, the lowest and mean safety rate and the success count. Then times the world's
share of a fault-free run with and without an empty ``faults:`` section (every hook
active, nothing perturbed) against the whole step time::

    python benchmarks/bench_faults.py [--seeds 100] [--scenario paper-4]
"""

from __future__ import annotations

import argparse
import time

from _machine import machine
from formula_mpc.controllers import make_controller
from formula_mpc.faults import Faults, robust_margin
from formula_mpc.metrics import compute_metrics
from formula_mpc.scenarios import load_scenario
from formula_mpc.simulate import simulate

FACTORS = {
    "noise 2 cm": {"sensing": {"position_std": 0.02}},
    "drop 20 %": {"comms": {"drop": 0.2}},
    "delay 100 ms": {"comms": {"delay_s": 0.1}},
    "failure F1 at 5 s": {"failures": [{"robot": "F1", "at_s": 5.0}]},
}


def with_faults(name: str, seed: int, faults: dict | None):
    scenario = load_scenario(name, seed=seed)
    return scenario.model_validate({**scenario.model_dump(), "faults": faults})


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", default="paper-4")
    parser.add_argument("--seeds", type=int, default=100)
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args()
    print(machine())
    print("factor              seeds  margin [m]  collisions  min safety  mean safety  success")
    for label, faults in FACTORS.items():
        margin = robust_margin(Faults.model_validate(faults))
        probe = load_scenario(args.scenario, seed=0)
        controller = make_controller(
            "formula", probe.robot_params(), probe.sim_config(), {"safety": {"margin": margin}}
        )
        collisions, rates, wins = 0, [], 0
        for seed in range(args.seeds):
            scenario = with_faults(args.scenario, seed, faults)
            metrics = compute_metrics(simulate(scenario, controller), scenario)
            collisions += metrics["collisions"]
            rates.append(metrics["safety_rate"])
            wins += bool(metrics["success"])
        print(
            f"{label:<18}  {args.seeds:5d}  {margin:10.4f}  {collisions:10d}  {min(rates):10.4f}"
            f"  {sum(rates) / len(rates):11.4f}  {wins:4d}/{args.seeds}"
        )
    probe = load_scenario(args.scenario, seed=0)
    controller = make_controller("formula", probe.robot_params(), probe.sim_config())
    print("fault-free run      world [ms/step]  step [ms/step]  world share")
    for label, faults in (("no faults section", None), ("empty faults: {}", {})):
        worlds, steps = [], []
        for _ in range(args.repeat):
            scenario = with_faults(args.scenario, 0, faults)
            tic = time.perf_counter()
            trajectory = simulate(scenario, controller)
            total = time.perf_counter() - tic
            n = trajectory.n_steps
            worlds.append((total - float(trajectory.control_time.sum())) / n)
            steps.append(total / n)
        world, step = min(worlds), min(steps)
        print(f"{label:<18}  {1e3 * world:15.3f}  {1e3 * step:14.3f}  {world / step:10.2%}")


if __name__ == "__main__":
    main()
