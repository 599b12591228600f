"""FORMULA under each target fault of docs/faults.md, over many seeds, and the fault
machinery's cost.

For each factor (2 cm position noise, 20 % message drop, 100 ms delay, a follower stopping
or drifting on mid-run on ``paper-4``; and all three target faults at once among the
obstacles of ``moving-crossing``) runs FORMULA with that ``faults:`` section and the robust
margin (:func:`formula_mpc.faults.robust_margin`) for seeds ``first .. first + N - 1``, and
prints the collisions (all, and ``team_collisions``: without a failed robot's own contacts
with obstacles), the team's smallest clearance on the same terms, the lowest and mean
safety rate and the success count. Then times the
world's share of a fault-free run with and without an empty ``faults:`` section (every hook
active, nothing perturbed) against the whole step time::

    python benchmarks/bench_faults.py [--seeds 100] [--first 0] [--factor noise]
        [--csv rows.csv] [--repeat 3]

``--factor`` keeps the factors whose label contains it (``--seeds 0`` runs the timing
alone, ``--repeat 0`` skips it),
so that shards of seeds and factors can run side by side; ``--csv`` writes one row per run.
"""

from __future__ import annotations

import argparse
import csv
import time
from typing import Any

import numpy as np

from _machine import machine
from formula_mpc.clearance import clearances, team_min, under_control
from formula_mpc.controllers import make_controller
from formula_mpc.faults import Faults, robust_margin
from formula_mpc.metrics import adrift, compute_metrics, run_obstacles
from formula_mpc.scenarios import load_scenario
from formula_mpc.simulate import simulate

TARGET = {"sensing": {"position_std": 0.02}, "comms": {"drop": 0.2, "delay_s": 0.1}}
FACTORS: dict[str, tuple[str, dict[str, Any]]] = {
    "noise 2 cm": ("paper-4", {"sensing": {"position_std": 0.02}}),
    "drop 20 %": ("paper-4", {"comms": {"drop": 0.2}}),
    "delay 100 ms": ("paper-4", {"comms": {"delay_s": 0.1}}),
    "failure F1 at 5 s": ("paper-4", {"failures": [{"robot": "F1", "at_s": 5.0}]}),
    "failure F1 drifts 5 s": (
        "paper-4",
        {"failures": [{"robot": "F1", "at_s": 5.0, "mode": "drift"}]},
    ),
    "moving + all three": ("moving-crossing", TARGET),
}
"""Label: (scenario, ``faults:`` section)."""
COLUMNS = (
    "factor",
    "seed",
    "margin",
    "collisions",
    "team_collisions",
    "team_min_distance",
    "safety_rate",
    "success",
    "seconds",
)


def with_faults(name: str, seed: int, faults: dict | None):
    scenario = load_scenario(name, seed=seed)
    return scenario.model_validate({**scenario.model_dump(), "faults": faults})


def team_min_distance(trajectory, scenario) -> float:
    """The smallest clearance at a recorded state, the contacts nobody steers left out as
    ``team_collisions`` leaves them out (:func:`formula_mpc.clearance.under_control`) [m]."""
    radius = scenario.robot_params().radius
    at = clearances(trajectory.states, radius, run_obstacles(trajectory, scenario))
    out_of_control = adrift(scenario, len(trajectory.states))
    if out_of_control is not None:
        at = under_control(*at, out_of_control)
    return float(team_min(*at).min(initial=np.inf))


def run_factor(label: str, seeds: range) -> list[dict[str, Any]]:
    """One FORMULA run per seed under factor ``label``; rows of :data:`COLUMNS`."""
    name, faults = FACTORS[label]
    margin = robust_margin(Faults.model_validate(faults))
    probe = load_scenario(name, seed=0)
    controller = make_controller(
        "formula", probe.robot_params(), probe.sim_config(), {"safety": {"margin": margin}}
    )
    rows = []
    for seed in seeds:
        scenario = with_faults(name, seed, faults)
        tic = time.perf_counter()
        trajectory = simulate(scenario, controller)
        metrics = compute_metrics(trajectory, scenario)
        rows.append(
            {
                "factor": label,
                "seed": seed,
                "margin": round(margin, 4),
                "collisions": metrics["collisions"],
                "team_collisions": metrics["team_collisions"],
                "team_min_distance": round(team_min_distance(trajectory, scenario), 4),
                "safety_rate": metrics["safety_rate"],
                "success": bool(metrics["success"]),
                "seconds": round(time.perf_counter() - tic, 2),
            }
        )
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=100)
    parser.add_argument("--first", type=int, default=0, help="first seed (a shard)")
    parser.add_argument("--factor", default="", help="only factors whose label contains this")
    parser.add_argument("--csv", default=None, help="also write one row per run here")
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args()
    print(machine())
    labels = [label for label in FACTORS if args.factor in label]
    if not labels:
        parser.error(f"no factor matches {args.factor!r}; factors: {', '.join(FACTORS)}")
    seeds = range(args.first, args.first + args.seeds)
    every: list[dict[str, Any]] = []
    if len(seeds):
        print(
            "factor                 seeds  margin [m]  collisions  team coll.  team min d [m]"
            "  min safety  mean safety  success"
        )
    for label in labels if len(seeds) else ():
        rows = run_factor(label, seeds)
        every += rows
        rates = [r["safety_rate"] for r in rows]
        print(
            f"{label:<21}  {len(rows):5d}  {rows[0]['margin']:10.4f}"
            f"  {sum(r['collisions'] for r in rows):10d}"
            f"  {sum(r['team_collisions'] for r in rows):10d}"
            f"  {min(r['team_min_distance'] for r in rows):14.4f}  {min(rates):10.4f}"
            f"  {sum(rates) / len(rates):11.4f}  {sum(r['success'] for r in rows):4d}/{len(rows)}",
            flush=True,
        )
    if args.csv:
        with open(args.csv, "w", newline="") as handle:
            writer = csv.DictWriter(handle, fieldnames=COLUMNS)
            writer.writeheader()
            writer.writerows(every)
    if args.repeat < 1:
        return
    probe = load_scenario("paper-4", seed=0)
    controller = make_controller("formula", probe.robot_params(), probe.sim_config())
    print("fault-free run      world [ms/step]  step [ms/step]  world share")
    measured = []
    for label, faults in (("no faults section", None), ("empty faults: {}", {})):
        worlds, steps = [], []
        for _ in range(args.repeat):
            scenario = with_faults("paper-4", 0, faults)
            tic = time.perf_counter()
            trajectory = simulate(scenario, controller)
            total = time.perf_counter() - tic
            n = trajectory.n_steps
            worlds.append((total - float(trajectory.control_time.sum())) / n)
            steps.append(total / n)
        world, step = min(worlds), min(steps)
        measured.append((world, step))
        print(f"{label:<18}  {1e3 * world:15.3f}  {1e3 * step:14.3f}  {world / step:10.2%}")
    (bare, step), (hooked, _) = measured
    print(f"fault machinery: +{1e3 * (hooked - bare):.3f} ms/step, {(hooked - bare) / step:.2%}")
    print("of the step without a faults section (target < 5 %)")


if __name__ == "__main__":
    main()
