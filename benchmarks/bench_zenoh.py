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
robot-steps), each robot node's CPU per step (process CPU time from its first step on,
Zenoh's threads included; median and max over the nodes) and the world's, the closed
loop's collisions and success, and the load average at start and end (CPU time per step
depends little on the machine's load; the deadline misses do).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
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

    print(machine())  # with the load average at start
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
    load_end = os.getloadavg()
    metrics = result.metrics
    if metrics is None:
        raise SystemExit(f"no run written: {'; '.join(result.messages)}")
    nodes = json.loads((folder / "nodes.json").read_text())
    per_step = sorted(metrics["node_cpu_ms_per_step"].values())
    act = sorted(node["cpu_ms_per_step"]["process"].get("act", 0.0) for node in nodes.values())
    print(
        f"{scenario} with {args.controller}: {len(result.robot_rc)} robots, clock "
        f"{metrics['clock']}, {metrics['steps']} steps ({metrics['duration_s']:.2f} s "
        f"simulated) in {elapsed:.1f} s wall including start-up"
    )
    print(
        f"  robot node CPU per step [ms]: median {statistics.median(per_step):.2f}, max "
        f"{per_step[-1]:.2f} (of which act: median {statistics.median(act):.2f}); world "
        f"{metrics['world_cpu_ms_per_step']:.2f}"
    )
    print(
        f"  latency median {metrics['latency_ms_median']:.3f} ms, p99 "
        f"{metrics['latency_ms_p99']:.3f} ms over {metrics['latency_samples']} messages; "
        f"lost {metrics['messages_lost']}; refused {metrics['messages_refused']}"
    )
    print(
        f"  deadline misses {metrics['deadline_misses']} "
        f"({100 * metrics['deadline_miss_fraction']:.2f} % of the robot-steps), late inputs "
        f"{metrics['late_inputs']}"
    )
    print(
        f"  collisions {metrics['collisions']} (between states "
        f"{metrics['collisions_between_states']}), min distance {metrics['min_distance']:.3f} m, "
        f"success {metrics['success']}, run {metrics['run_status']}"
    )
    print(f"  load average at end {' '.join(f'{v:.2f}' for v in load_end)}")
    for line in result.messages:
        print(f"  {line}")


if __name__ == "__main__":
    main()
