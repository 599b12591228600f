"""``formula reproduce``: the paper's experiment as a resumable sweep, its tables and figures.

Outputs in ``OUT``:

* ``runs/<scenario>/<method>/seed-<k>/``: every run's folder (docs/output-format.md)
  plus its ``result.json``;
* ``results.csv``: one row per run (:mod:`formula_mpc.experiments.results`);
* ``table1.md``: the paper's Table I with our means and 95% CIs beside the published
  values, and per-cell details (collisions, infeasible filter steps, control time);
* ``deadlock.md``: the deadlock scenarios, when the preset ran any;
* ``ablation.md``: the learned barrier against the analytic one, paired by layout;
* ``paired.md``: every team method against the preset's reference (FORMULA), paired by
  layout: success rates with Wilson intervals, mean differences with paired-t intervals
  (:mod:`formula_mpc.experiments.paired`);
* ``figures/``: Fig. 7a/b, Fig. 8, a box plot per metric and the paired differences;
* for a preset with a fault grid (``faults``): ``faults.md``, ``faults.csv`` and
  ``figures/faults.png``, every method against each factor
  (:mod:`formula_mpc.experiments.fault_report`); the Table I files only when the preset
  also has team or deadlock scenarios;
* ``sweep.json``: the preset, what was skipped, counts and the wall time of this call.

Every file is written atomically; ``results.csv`` and the tables are rebuilt from the
``result.json`` files at the end of every call, so a resumed sweep writes the same
``results.csv`` as an uninterrupted one. One call at a time works in ``OUT``
(:mod:`formula_mpc.experiments.outdir`): a second is refused while the first holds the
folder's lock, and a call first removes the temporary files a killed one left.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from formula_mpc._version import __version__
from formula_mpc.errors import InputError
from formula_mpc.experiments.ablation import render_ablation
from formula_mpc.experiments.fault_report import write_fault_reports
from formula_mpc.experiments.outdir import locked, remove_temporaries
from formula_mpc.experiments.paired import render_paired
from formula_mpc.experiments.presets import Preset
from formula_mpc.experiments.results import write_results_csv
from formula_mpc.experiments.scheduler import check_scheduler
from formula_mpc.experiments.sweep import SweepError, default_workers, run_sweep
from formula_mpc.experiments.table1 import render_deadlock_table, render_table1
from formula_mpc.experiments.tasks import Plan
from formula_mpc.run_output import output_dir, write_atomic


@dataclass(frozen=True)
class ReproduceResult:
    """What :func:`reproduce` did and wrote.

    Attributes:
        out: The output folder.
        plan: The tasks and the skipped methods and scenarios.
        rows: One result row per task, in ``results.csv`` order.
        paths: Written files by name (``results.csv``, ``table1.md``, figures, ...).
        reused: Tasks that were already complete.
        ran: Tasks run by this call.
        errors: Rows whose ``status`` is not ``ok`` (``error`` or ``timeout``).
        elapsed_s: Wall time of this call [s].
        workers: Worker processes used (1: serial, in this process).
        damaged: Finished runs found damaged and run again, each as
            ``"<run folder>: <what was wrong>"``.
        timed_out: Rows with ``status = "timeout"``.
    """

    out: Path
    plan: Plan
    rows: tuple[dict[str, Any], ...]
    paths: dict[str, Path]
    reused: int
    ran: int
    errors: int
    elapsed_s: float
    workers: int
    damaged: tuple[str, ...] = ()
    timed_out: int = 0


def write_reports(
    out: Path, rows: tuple[dict[str, Any], ...], preset: Preset, plan: Plan, figures: bool = True
) -> dict[str, Path]:
    """Write ``results.csv``, the tables (``table1.md``, ``deadlock.md``, ``ablation.md``,
    ``paired.md``; ``faults.md`` and ``faults.csv`` for a fault grid) and the figures.

    Args:
        out: The sweep's output folder.
        rows: Every task's row, in plan order.
        preset: The preset that ran.
        plan: Its plan (for the skipped items).
        figures: Also draw the figures.

    Returns:
        The written paths by name.
    """
    out = Path(out)
    paths = {"results.csv": write_results_csv(list(rows), out / "results.csv")}
    paths.update(write_fault_reports(out, rows, preset, figures=figures))
    if preset.fault_grid is not None and not (preset.scenarios or preset.deadlock_scenarios):
        return paths
    table = render_table1(rows, preset, plan.skipped)
    write_atomic(out / "table1.md", table)
    paths["table1.md"] = out / "table1.md"
    deadlock = render_deadlock_table(rows, preset, plan.skipped)
    if deadlock is not None:
        write_atomic(out / "deadlock.md", deadlock)
        paths["deadlock.md"] = out / "deadlock.md"
    ablation = render_ablation(rows, preset)
    if ablation is not None:
        write_atomic(out / "ablation.md", ablation)
        paths["ablation.md"] = out / "ablation.md"
    comparison = render_paired(rows, preset)
    if comparison is not None:
        write_atomic(out / "paired.md", comparison)
        paths["paired.md"] = out / "paired.md"
    if figures:
        from formula_mpc.experiments.figures import save_figures

        paths.update({f"figures/{k}": v for k, v in save_figures(out, rows, preset).items()})
    return paths


def reproduce(
    preset: Preset | str = "quick",
    out: str | Path = "runs/reproduce",
    *,
    workers: int | None = None,
    scheduler: str | None = None,
    seeds: int | None = None,
    progress: bool = True,
    retry_errors: bool = False,
    figures: bool = True,
    max_wall_time: float | None = None,
) -> ReproduceResult:
    """Run (or resume) the sweep of ``preset`` and write its tables and figures.

    Args:
        preset: A :class:`Preset` or a preset name (``quick``, ``full``).
        out: Output folder.
        workers: Worker processes; 1 runs serially in this process without Dask;
            ``None``: every CPU when Dask is installed, else 1.
        scheduler: Address of an existing Dask scheduler (``tcp://HOST:PORT``); its
            workers must see ``out`` at the same absolute path.
        seeds: Overrides the preset's seeds per cell.
        progress: Show a progress bar over runs.
        retry_errors: Rerun tasks whose recorded result is an error or a time-out.
        figures: Draw the figures.
        max_wall_time: Wall-clock limit of each run [s] (``formula run --max-wall-time``);
            ``None``: none.

    Returns:
        What ran and what was written.

    Raises:
        InputError: for an unknown preset name, invalid seeds/workers/time limit, an
            output folder another live ``reproduce`` holds, or a malformed or unreachable
            scheduler address.
    """
    tic = time.perf_counter()
    if scheduler is not None:
        scheduler = check_scheduler(scheduler)
    try:
        if isinstance(preset, str):
            preset = Preset.named(preset)
        if seeds is not None:
            preset = preset.with_seeds(seeds)
    except ValueError as exc:
        raise InputError(str(exc)) from exc
    n_workers = default_workers() if workers is None else workers
    if n_workers < 1:
        raise SweepError(f"workers must be >= 1, got {n_workers}")
    if max_wall_time is not None:
        from formula_mpc.run import wall_limit

        max_wall_time = wall_limit(max_wall_time)
    out = output_dir(out)
    with locked(out):
        remove_temporaries(out)  # of a killed call; nothing else writes here now
        outcome = run_sweep(
            preset,
            out,
            workers=n_workers,
            scheduler=scheduler,
            progress=progress,
            retry_errors=retry_errors,
            max_wall_time=max_wall_time,
        )
        paths = write_reports(out, outcome.rows, preset, outcome.plan, figures=figures)
        errors = sum(1 for r in outcome.rows if r.get("status") != "ok")
        timed_out = sum(1 for r in outcome.rows if r.get("status") == "timeout")
        elapsed = time.perf_counter() - tic
        summary = {
            "version": __version__,
            "preset": preset.to_dict(),
            "tasks": len(outcome.plan.tasks),
            "reused": outcome.reused,
            "ran": outcome.ran,
            "errors": errors,
            "timed_out": timed_out,
            "damaged": list(outcome.damaged),
            "max_wall_time": max_wall_time,
            "skipped": list(outcome.plan.skipped),
            "workers": n_workers,
            "scheduler": scheduler,
            "elapsed_s": elapsed,
        }
        write_atomic(out / "sweep.json", json.dumps(summary, indent=2) + "\n")
        paths["sweep.json"] = out / "sweep.json"
    return ReproduceResult(
        out=out,
        plan=outcome.plan,
        rows=outcome.rows,
        paths=paths,
        reused=outcome.reused,
        ran=outcome.ran,
        errors=errors,
        elapsed_s=elapsed,
        workers=n_workers,
        damaged=outcome.damaged,
        timed_out=timed_out,
    )
