"""Benchmark FORMULA over Zenoh in real time: one process per robot on this machine.

Run on demand (not a test; needs the ``zenoh`` extra)::

    python benchmarks/bench_zenoh.py                        # paper-8, real time
    python benchmarks/bench_zenoh.py --grid 5 --duration 10 # 25 robots (bench_team_size's grid)
    python benchmarks/bench_zenoh.py --lockstep             # the lockstep clock instead

``formula deploy`` (:func:`formula_mpc.nodes.launcher.deploy`) starts the world and one
``formula robot`` per robot (Zenoh peers on localhost) and writes the run folder; this
prints what its ``metrics.json`` and ``nodes.json`` say about the transport: message
latency (sender's encode to receiver's callback, every state, plan, sensing and input
message, median and p99), messages lost (gaps in the senders' step sequences), deadline
misses (robot-steps whose input was not in by the end of the step, in % of the live
robot-steps), each node's CPU (process CPU time over its run's wall time) and the
closed loop's collisions and success.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

from _machine import machine
from formula_mpc.nodes.launcher import deploy


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--scenario", default="paper-8")
    parser.add_argument("--grid", type=int, default=None, help="a g x g grid team instead")
    parser.add_argument("--controller", default="formula")
    parser.add_argument("--duration", type=float, default=None, help="shorten the run [s]")
    parser.add_argument("--lockstep", action="store_true", help="lockstep instead of real time")
    parser.add_argument("--out", default=None, help="run folder (default: a temporary one)")
    args = parser.parse_args()

    print(machine(f"load before {os.getloadavg()[0]:.2f}"))
    scenario: str = args.scenario
    folder = Path(args.out or tempfile.mkdtemp(prefix="bench_zenoh_"))
    if args.grid is not None:
        from bench_team_size import grid_scenario
        from formula_mpc.scenarios import scenario_to_yaml

        folder.mkdir(parents=True, exist_ok=True)
        path = folder.parent / f"{folder.name}-grid-{args.grid}.yaml"
        path.write_text(scenario_to_yaml(grid_scenario(args.grid, 0)))
        scenario = str(path)
    started = time.perf_counter()
    result = deploy(
        scenario,
        folder,
        realtime=not args.lockstep,
        controller=args.controller,
        duration=args.duration,
    )
    elapsed = time.perf_counter() - started
    metrics = result.metrics
    if metrics is None:
        raise SystemExit(f"no run written: {'; '.join(result.messages)}")
    nodes = json.loads((folder / "nodes.json").read_text())
    n_robots = len(result.robot_rc)
    print(
        f"{scenario} with {args.controller}, {n_robots} robot nodes + world, clock "
        f"{metrics['clock']}: {metrics['steps']} steps ({metrics['duration_s']:.2f} s simulated) "
        f"in {elapsed:.1f} s wall including start-up; load after {os.getloadavg()[0]:.2f}"
    )
    print(
        f"  latency median {metrics['latency_ms_median']:.3f} ms, p99 "
        f"{metrics['latency_ms_p99']:.3f} ms over {metrics['latency_samples']} messages; "
        f"lost {metrics['messages_lost']}; refused {metrics['messages_refused']}"
    )
    print(
        f"  deadline misses {metrics['deadline_misses']} of the robot-steps "
        f"({100 * metrics['deadline_miss_fraction']:.2f} %), late inputs {metrics['late_inputs']}"
    )
    print(
        f"  collisions {metrics['collisions']} (between states "
        f"{metrics['collisions_between_states']}), min distance {metrics['min_distance']:.3f} m, "
        f"success {metrics['success']}, run {metrics['run_status']}"
    )
    cpu = metrics["node_cpu_percent"]
    act = [node["act_ms"]["median"] for node in nodes.values() if node["act_ms"]["median"]]
    print(
        f"  robot node CPU {min(cpu.values()):.1f}-{max(cpu.values()):.1f} % "
        f"(median act {sorted(act)[len(act) // 2]:.2f} ms); world: see {folder / 'logs'}"
    )
    for line in result.messages:
        print(f"  {line}")


if __name__ == "__main__":
    main()
