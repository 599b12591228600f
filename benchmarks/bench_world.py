"""The world loop's overhead over the controllers' own time, on a ``paper-8`` FORMULA run.

Times one :func:`formula_mpc.simulate.simulate` run (the loop over a
:class:`~formula_mpc.world.World`): the controllers' time is the sum of the recorded
``control_time`` (the team steps and second rounds), the rest of the loop's wall time is
the world's (observations, saturation and RK4, recording, settling check). Target: the
world's share at most 10 % of the controllers' time::

    python benchmarks/bench_world.py [--scenario paper-8] [--seed 0] [--repeat 1]
"""

from __future__ import annotations

import argparse
import time

from _machine import machine
from formula_mpc.controllers import make_controller
from formula_mpc.scenarios import load_scenario
from formula_mpc.simulate import simulate


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", default="paper-8")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--method", default="formula")
    parser.add_argument("--repeat", type=int, default=1)
    args = parser.parse_args()
    print(machine())
    scenario = load_scenario(args.scenario, seed=args.seed)
    controller = make_controller(args.method, scenario.robot_params(), scenario.sim_config())
    print("run  steps  total [s]  controllers [s]  world [s]  world / controllers")
    for r in range(args.repeat):
        tic = time.perf_counter()
        trajectory = simulate(scenario, controller)
        total = time.perf_counter() - tic
        control = float(trajectory.control_time.sum())
        world = total - control
        print(
            f"{r:>3} {trajectory.n_steps:>6} {total:>10.2f} {control:>16.2f} {world:>10.2f}"
            f" {100 * world / control:>19.1f} %"
        )


if __name__ == "__main__":
    main()
