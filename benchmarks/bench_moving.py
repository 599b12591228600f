"""FORMULA among moving obstacles: collisions, safety rate and success over seeds.

Runs a method (default FORMULA) on ``moving-crossing`` (four obstacles crossing the team's
path at 0.3 m/s; docs/faults.md, "Moving obstacles") for seeds ``0 .. N - 1`` and prints
one line per seed and the totals. Target: 0 collisions and a safety rate >= 0.999 over
100 seeds; success is reported::

    python benchmarks/bench_moving.py [--seeds 100] [--first 0] [--method formula]
        [--scenario moving-crossing] [--csv results.csv]
"""

from __future__ import annotations

import argparse
import csv
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from formula_mpc.controllers import make_controller
from formula_mpc.metrics import compute_metrics
from formula_mpc.scenarios import load_scenario
from formula_mpc.simulate import simulate

COLUMNS = (
    "seed",
    "collisions",
    "safety_rate",
    "min_distance_swept",
    "filter_infeasible",
    "success",
    "steps",
    "seconds",
)


@dataclass(frozen=True)
class Summary:
    """Totals over the seeds of one benchmark.

    Attributes:
        seeds: Seeds run.
        collisions: Collisions summed over the runs (``metrics.collisions``).
        runs_with_collision: Runs with at least one collision.
        safety_rate: Fraction of all recorded states with clearance >= s.
        success_rate: Fraction of runs with ``success``.
        min_distance_swept: Smallest swept clearance of any run [m].
    """

    seeds: int
    collisions: int
    runs_with_collision: int
    safety_rate: float
    success_rate: float
    min_distance_swept: float


def run_seeds(
    seeds: range | list[int],
    method: str = "formula",
    scenario: str = "moving-crossing",
    on_row: Callable[[dict[str, Any]], None] | None = None,
) -> tuple[list[dict[str, Any]], Summary]:
    """One run per seed; rows of :data:`COLUMNS` (each passed to ``on_row`` as it is
    done) and their :class:`Summary`."""
    rows: list[dict[str, Any]] = []
    safe_states = all_states = 0
    for seed in seeds:
        resolved = load_scenario(scenario, seed=seed)
        controller = make_controller(method, resolved.robot_params(), resolved.sim_config())
        tic = time.perf_counter()
        trajectory = simulate(resolved, controller)
        metrics = compute_metrics(trajectory, resolved, controller.parameters())
        n_states = trajectory.n_steps + 1
        safe_states += round(metrics["safety_rate"] * n_states)
        all_states += n_states
        rows.append(
            {
                "seed": seed,
                "collisions": metrics["collisions"],
                "safety_rate": metrics["safety_rate"],
                "min_distance_swept": metrics["min_distance_swept"],
                "filter_infeasible": metrics["filter_infeasible"],
                "success": metrics["success"],
                "steps": metrics["steps"],
                "seconds": round(time.perf_counter() - tic, 2),
            }
        )
        if on_row is not None:
            on_row(rows[-1])
    summary = Summary(
        seeds=len(rows),
        collisions=sum(r["collisions"] for r in rows),
        runs_with_collision=sum(r["collisions"] > 0 for r in rows),
        safety_rate=safe_states / all_states if all_states else 1.0,
        success_rate=sum(bool(r["success"]) for r in rows) / len(rows) if rows else 0.0,
        min_distance_swept=min((r["min_distance_swept"] for r in rows), default=float("inf")),
    )
    return rows, summary


def main() -> None:
    from _machine import machine

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=100)
    parser.add_argument("--first", type=int, default=0, help="first seed (a shard)")
    parser.add_argument("--method", default="formula")
    parser.add_argument("--scenario", default="moving-crossing")
    parser.add_argument("--csv", default=None, help="also write one row per seed here")
    args = parser.parse_args()
    print(machine())
    print(" ".join(COLUMNS))
    rows, summary = run_seeds(
        range(args.first, args.first + args.seeds),
        args.method,
        args.scenario,
        on_row=lambda row: print(" ".join(str(row[c]) for c in COLUMNS), flush=True),
    )
    print(
        f"{args.method} on {args.scenario}, {summary.seeds} seeds: collisions "
        f"{summary.collisions} ({summary.runs_with_collision} runs), safety rate "
        f"{summary.safety_rate:.4f}, success {summary.success_rate:.2f}, min swept "
        f"clearance {summary.min_distance_swept:.3f} m"
    )
    if args.csv:
        with open(args.csv, "w", newline="") as handle:
            writer = csv.DictWriter(handle, fieldnames=COLUMNS)
            writer.writeheader()
            writer.writerows(rows)


if __name__ == "__main__":
    main()
