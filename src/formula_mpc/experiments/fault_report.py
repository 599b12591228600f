"""``faults.md``, ``faults.csv`` and ``figures/faults.png``: every method against each factor.

One :class:`FaultCell` per (factor, level, method) of the preset's
:class:`~.fault_levels.FaultGrid`, computed from the result rows alone (each row holds its
run's ``metrics.json``), so the files of a finished output folder can be rebuilt without
simulating. The fault-free run of a scenario is the level 0 of every fault factor on it.
Over the runs with ``status = ok``:

* ``collisions``: the runs' ``collisions`` summed (recorded states with a clearance below
  0, ``metrics.json``), and ``runs_with_collision`` the runs where it is positive;
* ``safety_rate``: mean with its Student-t 95% interval (:func:`~.results.mean_ci`) and the
  smallest run's value;
* ``success``: the count, and its 95% Wilson score interval (:func:`~.results.wilson_interval`);
* ``filter_infeasible``: the runs' infeasible filter steps summed (absent for a method
  without a filter).

Runs that raised or timed out are counted in ``errors`` and left out of the rest.
"""

from __future__ import annotations

import csv
import io
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from formula_mpc.experiments.presets import Preset
from formula_mpc.experiments.results import mean_ci, total, wilson_interval
from formula_mpc.experiments.table1 import md_row
from formula_mpc.experiments.tasks import FAULTS
from formula_mpc.run_output import write_atomic

CSV_COLUMNS = (
    "factor",
    "parameter",
    "scenario",
    "level",
    "variant",
    "method",
    "controller",
    "margin",
    "runs",
    "errors",
    "collisions",
    "runs_with_collision",
    "safety_rate_mean",
    "safety_rate_ci",
    "safety_rate_min",
    "successes",
    "success_rate",
    "success_low",
    "success_high",
    "filter_infeasible",
)
"""Columns of ``faults.csv``, one row per :class:`FaultCell`."""


@dataclass(frozen=True)
class FaultCell:
    """The runs of one method at one level of one factor (module docstring).

    Attributes:
        factor: Factor name.
        parameter: The parameter it varies.
        scenario: Its scenario.
        level: The level, in the parameter's unit.
        variant: Label of the variant (``""``: the scenario as registered).
        method: Method label.
        controller: Registered controller.
        margin: ``safety.margin`` the method ran with by the robust-margin rule [m];
            ``None`` for a method the rule leaves alone.
        runs: Runs with ``status = ok``.
        errors: Runs that raised or timed out.
        collisions: Collisions summed over the runs [states].
        runs_with_collision: Runs with at least one.
        safety_rate_mean: Mean safety rate (``nan`` without runs).
        safety_rate_ci: Half-width of its 95% interval; ``None`` with fewer than 2 runs.
        safety_rate_min: Smallest safety rate (``nan`` without runs).
        successes: Runs with ``success``.
        success_interval: 95% Wilson interval of the success rate; ``None`` without runs.
        filter_infeasible: Infeasible filter steps summed; ``None`` if no run reports it.
    """

    factor: str
    parameter: str
    scenario: str
    level: float
    variant: str
    method: str
    controller: str
    margin: float | None
    runs: int
    errors: int
    collisions: int
    runs_with_collision: int
    safety_rate_mean: float
    safety_rate_ci: float | None
    safety_rate_min: float
    successes: int
    success_interval: tuple[float, float] | None
    filter_infeasible: int | None

    @property
    def success_rate(self) -> float:
        """``successes / runs`` (``nan`` without runs)."""
        return self.successes / self.runs if self.runs else math.nan


def fault_cells(rows: Sequence[dict[str, Any]], preset: Preset) -> list[FaultCell]:
    """One cell per factor, level and method of ``preset`` (factor, method, level order).

    Args:
        rows: Result rows of the sweep (``results.csv``).
        preset: A preset with a fault grid.

    Returns:
        The cells; empty for a preset without a fault grid.
    """
    grid = preset.fault_grid
    if grid is None:
        return []
    cells = []
    for factor in grid.factors:
        for method in preset.methods:
            for level in factor.levels:
                variant = factor.variant(level)
                label = "" if variant is None else variant.label
                found = [
                    r
                    for r in rows
                    if r.get("group") == FAULTS
                    and r.get("scenario") == factor.scenario
                    and r.get("method") == method.label
                    and r.get("variant", "") == label
                ]
                ok = [r for r in found if r.get("status") == "ok"]
                collisions = [int(r.get("collisions") or 0) for r in ok]
                rates = [float(r["safety_rate"]) for r in ok if r.get("safety_rate") is not None]
                safety = mean_ci(rates)
                successes = sum(bool(r.get("success")) for r in ok)
                params = grid.method_params(method.controller, method.params, variant)
                cells.append(
                    FaultCell(
                        factor=factor.name,
                        parameter=factor.parameter,
                        scenario=factor.scenario,
                        level=level,
                        variant=label,
                        method=method.label,
                        controller=method.controller,
                        margin=params["safety"]["margin"]
                        if method.controller in grid.margin_controllers
                        else None,
                        runs=len(ok),
                        errors=len(found) - len(ok),
                        collisions=sum(collisions),
                        runs_with_collision=sum(c > 0 for c in collisions),
                        safety_rate_mean=safety.mean,
                        safety_rate_ci=safety.half_width,
                        safety_rate_min=min(rates) if rates else math.nan,
                        successes=successes,
                        success_interval=wilson_interval(successes, len(ok)),
                        filter_infeasible=total(ok, "filter_infeasible"),
                    )
                )
    return cells


def _num(value: float | None, digits: int) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "n/a"
    return f"{value:.{digits}f}"


def _success(cell: FaultCell) -> str:
    if cell.success_interval is None:
        return "n/a"
    low, high = cell.success_interval
    return f"{cell.successes}/{cell.runs} [{low:.2f}, {high:.2f}]"


def render_faults_md(cells: Sequence[FaultCell], preset: Preset) -> str:
    """``faults.md``: a table per factor, a row per method and level."""
    grid = preset.fault_grid
    if grid is None:
        raise ValueError(f"preset {preset.name!r} has no fault grid")
    lines = [
        f"# Faults: each factor alone (preset `{preset.name}`)",
        "",
        f"Seeds {preset.first_seed}..{preset.first_seed + preset.seeds - 1} per level "
        "(a scenario without a seeded layout or perturbation runs once). One factor varies, "
        "every other stays at zero; level 0 of the factors on one scenario is the same "
        "fault-free run. Margin: `safety.margin` by the robust-margin rule "
        f"(`formula_mpc.faults.robust_margin`, k = {grid.margin_k:g}) for "
        f"{', '.join(f'`{c}`' for c in grid.margin_controllers)}; every other method "
        "runs with its own parameters (`-`).",
        "",
        "Collisions: recorded states with a clearance below 0, summed over the runs. "
        "Safety rate: mean ± 95% Student-t half-width, and the lowest run. Success: "
        "count over the runs with its 95% Wilson score interval. Infeasible: filter "
        "steps without a feasible QP, summed.",
        "",
    ]
    for factor in grid.factors:
        lines += [f"## {factor.name}: {factor.title} on `{factor.scenario}`", ""]
        header = [
            "Method",
            factor.title,
            "margin [m]",
            "runs",
            "collisions",
            "runs with a collision",
            "safety rate",
            "min safety rate",
            "success [95% Wilson]",
            "infeasible",
        ]
        lines += [md_row(header), md_row(["---"] * len(header))]
        for cell in (c for c in cells if c.factor == factor.name):
            runs = f"{cell.runs}" + (f" (+{cell.errors} failed)" if cell.errors else "")
            safety = _num(cell.safety_rate_mean, 4)
            if cell.safety_rate_ci is not None:
                safety += f" ± {cell.safety_rate_ci:.4f}"
            lines.append(
                md_row(
                    [
                        cell.method,
                        f"{cell.level:g}",
                        "-" if cell.margin is None else f"{cell.margin:.4f}",
                        runs,
                        str(cell.collisions) if cell.runs else "n/a",
                        str(cell.runs_with_collision) if cell.runs else "n/a",
                        safety,
                        _num(cell.safety_rate_min, 4),
                        _success(cell),
                        "-" if cell.filter_infeasible is None else str(cell.filter_infeasible),
                    ]
                )
            )
        lines.append("")
    return "\n".join(lines)


def faults_csv(cells: Sequence[FaultCell]) -> str:
    """``faults.csv``: one row per cell, :data:`CSV_COLUMNS` (empty where undefined)."""

    def cell_text(value: Any) -> str:
        if value is None or (isinstance(value, float) and math.isnan(value)):
            return ""
        return repr(value) if isinstance(value, float) else str(value)

    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(CSV_COLUMNS)
    for c in cells:
        low, high = c.success_interval if c.success_interval is not None else (None, None)
        values = {
            **{k: getattr(c, k) for k in CSV_COLUMNS if hasattr(c, k)},
            "success_rate": c.success_rate,
            "success_low": low,
            "success_high": high,
        }
        writer.writerow([cell_text(values[k]) for k in CSV_COLUMNS])
    return buffer.getvalue()


def write_fault_reports(
    out: Path, rows: Sequence[dict[str, Any]], preset: Preset, figures: bool = True
) -> dict[str, Path]:
    """Write ``faults.md``, ``faults.csv`` and (``figures``) ``figures/faults.png``.

    Returns:
        The written paths by name; empty for a preset without a fault grid.
    """
    cells = fault_cells(rows, preset)
    if not cells:
        return {}
    out = Path(out)
    write_atomic(out / "faults.md", render_faults_md(cells, preset))
    write_atomic(out / "faults.csv", faults_csv(cells))
    paths = {"faults.md": out / "faults.md", "faults.csv": out / "faults.csv"}
    if figures:
        from formula_mpc.experiments.figures import plot_faults

        written = plot_faults(cells, preset, out / "figures" / "faults.png")
        if written is not None:
            paths["figures/faults.png"] = written
    return paths
