"""Time a ``formula reproduce`` sweep with 1 and 2 Dask workers and print the speed-up.

Usage:
    python benchmarks/bench_reproduce.py                 # quick preset, 2 seeds
    python benchmarks/bench_reproduce.py --preset full --seeds 2 --workers 2
    python benchmarks/bench_reproduce.py --workers 1 2 4

Each configuration runs the same sweep from an empty temporary folder (nothing reused),
end to end: planning, the runs, ``results.csv``, the tables and the figures. ``workers =
1`` is the serial in-process path; more workers include the start and shutdown of the
local Dask cluster. The script also checks that every configuration wrote the same
``results.csv`` apart from the wall-clock columns, and measures how much CPU parallelism
the machine offers at the time (two busy processes against one), since on a shared
machine the speed-up of the sweep cannot exceed it. With fewer seeds than the preset
ships with, it also prints the preset's estimated wall time as shipped (the measured time
scaled by the number of runs). Record the printed lines in ``docs/benchmarks.md`` with the
date and the machine.
"""

from __future__ import annotations

import argparse
import csv
import multiprocessing
import os
import platform
import tempfile
import time
from pathlib import Path

from formula_mpc.experiments import TIMING_COLUMNS, Preset, plan, reproduce


def _cells(path: Path) -> list[list[str]]:
    with open(path, newline="") as handle:
        rows = list(csv.reader(handle))
    keep = [i for i, name in enumerate(rows[0]) if name not in TIMING_COLUMNS]
    return [[row[i] for i in keep] for row in rows]


def _spin(n: int) -> float:
    total = 0.0
    for i in range(n):
        total += (i % 7) * 0.5
    return total


def cpu_parallelism(work: int = 6_000_000) -> float:
    """Throughput of 2 concurrent CPU-bound processes over 1 (2.0 on two idle cores).

    A shared or loaded machine gives less, and no sweep can beat this ratio there.
    """
    with multiprocessing.get_context("spawn").Pool(2) as pool:
        pool.map(_spin, [1000, 1000])  # start both workers first
        tic = time.perf_counter()
        pool.map(_spin, [work])
        one = time.perf_counter() - tic
        tic = time.perf_counter()
        pool.map(_spin, [work, work], chunksize=1)
        two = time.perf_counter() - tic
    return 2.0 * one / two


def main() -> int:
    """Run the benchmark; returns the exit code (1 if the results differ)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="quick", help="preset name (default quick)")
    parser.add_argument("--seeds", type=int, default=2, help="seeds per cell (default 2)")
    parser.add_argument("--workers", type=int, nargs="+", default=[1, 2], help="worker counts")
    args = parser.parse_args()

    preset = Preset.named(args.preset).with_seeds(args.seeds)
    the_plan = plan(preset)
    print(
        f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, "
        f"Python {platform.python_version()}, {platform.system()}"
    )
    load = ", ".join(f"{v:.1f}" for v in os.getloadavg())
    print(f"load average before the runs (1, 5, 15 min): {load}")
    print(f"CPU parallelism available now (2 busy processes vs 1): {cpu_parallelism():.2f}x")
    print(f"preset {preset.name}, {preset.seeds} seeds: {len(the_plan.tasks)} runs")
    for message in the_plan.skipped:
        print(f"  skipped: {message}")
    times: dict[int, float] = {}
    reference: list[list[str]] | None = None
    same = True
    with tempfile.TemporaryDirectory(prefix="bench-reproduce-") as tmp:
        for workers in args.workers:
            out = Path(tmp) / f"workers-{workers}"
            tic = time.perf_counter()
            result = reproduce(preset, out, workers=workers, progress=False)
            times[workers] = time.perf_counter() - tic
            run_time = sum(float(r.get("wall_time_s") or 0.0) for r in result.rows)
            print(
                f"workers {workers}: {times[workers]:7.1f} s wall, {run_time:7.1f} s summed "
                f"over runs, {result.errors} errors"
            )
            cells = _cells(out / "results.csv")
            if reference is None:
                reference = cells
            elif cells != reference:
                same = False
                print(f"  results.csv with {workers} workers differs from the first!")
    load = ", ".join(f"{v:.1f}" for v in os.getloadavg())
    print(f"load average after the runs (1, 5, 15 min): {load}")
    print(f"CPU parallelism available now (2 busy processes vs 1): {cpu_parallelism():.2f}x")
    base = args.workers[0]
    for workers in args.workers[1:]:
        print(f"speed-up {workers} vs {base} workers: {times[base] / times[workers]:.2f}x")
    print("results.csv identical across worker counts (timing columns excluded):", same)
    shipped = Preset.named(args.preset)
    if shipped.seeds != preset.seeds:
        # Every seed of a cell is one more run of the same scenarios and methods, so the
        # wall time scales with the number of runs.
        runs = len(plan(shipped).tasks)
        for workers in args.workers:
            estimate = times[workers] * runs / len(the_plan.tasks)
            print(
                f"estimate for preset {shipped.name} as shipped ({shipped.seeds} seeds, {runs} "
                f"runs) with {workers} workers: {estimate:.0f} s ({estimate / 60:.0f} min)"
            )
    return 0 if same else 1


if __name__ == "__main__":
    raise SystemExit(main())
