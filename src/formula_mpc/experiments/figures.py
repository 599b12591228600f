"""Sweep figures: Fig. 7a/b on a representative seed, Fig. 8, and box plots per metric.

Every figure is drawn from files the sweep wrote (run folders and result rows), so the
figures of a finished output folder can be redrawn without simulating anything.

* ``fig7a.png`` / ``fig7b.png``: trajectories and formation error of the representative
  run (the preset's ``representative`` scenario and seed, with the first of its
  ``representative_methods`` that has a complete run).
* ``fig8.png``: the first deadlock scenario with complete runs, one panel per deadlock
  method (FORMULA with and without its resolver).
* ``box_<metric>.png``: one box per method and team size over the seeds of each cell,
  for every metric in :data:`BOX_METRICS`; the mean is the white diamond.
* ``paired_differences.png``: per team scenario (columns) and metric of
  :data:`PAIRED_FIGURE_METRICS` (rows), a box per method of its per-layout differences to
  the preset's reference (:func:`~.paired.paired_differences`, the numbers of
  ``paired.md``), with the zero line.
* ``faults.png``: a fault sweep's cells (:mod:`~.fault_report`): one column per factor,
  rows safety rate (mean solid, lowest run dotted), collisions summed over the runs, and
  success rate with its 95% Wilson interval, against the level; a line per method.
"""

from __future__ import annotations

import io
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt
from matplotlib.figure import Figure

from formula_mpc.experiments.paired import PAIRED_METRICS, paired_differences
from formula_mpc.experiments.presets import Preset
from formula_mpc.experiments.results import cell_rows
from formula_mpc.run_output import read_trajectory_csv, write_atomic
from formula_mpc.scenarios import Scenario, read_scenario_file
from formula_mpc.simulate import Trajectory

if TYPE_CHECKING:
    from formula_mpc.experiments.fault_report import FaultCell

BOX_METRICS = (
    ("safety_rate", "safety rate"),
    ("avg_formation_error", "avg formation error [m]"),
    ("avg_min_distance", "avg min distance [m]"),
    ("min_distance", "min distance [m]"),
    ("collisions", "collisions [states]"),
    ("control_time_ms_median", "control time per step, median [ms]"),
)
"""Metric key and axis label of every box plot."""
PAIRED_FIGURE_METRICS = tuple(
    m
    for key in (
        "avg_formation_error",
        "avg_formation_error_state",
        "avg_min_distance_robot",
        "safety_rate",
        "mission_time_s",
    )
    for m in PAIRED_METRICS
    if m.key == key
)
"""The rows of ``paired_differences.png``, in order."""
METHOD_COLOURS = ("tab:orange", "tab:purple", "tab:blue", "tab:green", "tab:red", "tab:gray")


def _box(ax: Any, sample: Sequence[float], position: float, width: float, colour: str) -> None:
    """One box of ``sample`` at ``position``: filled with ``colour``, the mean as a white
    diamond, the median black."""
    parts = ax.boxplot(
        [sample],
        positions=[position],
        widths=width,
        patch_artist=True,
        showmeans=True,
        meanprops={"marker": "D", "markerfacecolor": "white", "markeredgecolor": "k"},
        medianprops={"color": "k"},
        flierprops={"markersize": 3},
    )
    for box in parts["boxes"]:
        box.set_facecolor(colour)
        box.set_alpha(0.75)


def run_folder(out: Path, scenario: str, method: str, seed: int) -> Path:
    """Run folder of a task inside a sweep's output folder."""
    return Path(out) / "runs" / scenario / method / f"seed-{seed}"


def load_run(run_dir: Path) -> tuple[Trajectory, Scenario]:
    """The trajectory and resolved scenario of a complete run folder.

    Raises:
        FileNotFoundError: if the folder has no ``metrics.json`` (incomplete run).
    """
    run_dir = Path(run_dir)
    if not (run_dir / "metrics.json").is_file():
        raise FileNotFoundError(f"{run_dir}: no metrics.json, the run is not complete")
    trajectory = read_trajectory_csv(run_dir / "trajectory.csv")
    return trajectory, read_scenario_file(run_dir / "scenario.yaml", allow_edited=True)


def _save(fig: Figure, path: Path) -> Path:
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=120, bbox_inches="tight")
    plt.close(fig)
    write_atomic(path, buffer.getvalue())
    return path


def representative(out: Path, preset: Preset) -> tuple[str, Path] | None:
    """``(method label, run folder)`` of the Fig. 7 run, or ``None`` if none is complete."""
    scenario, seed = preset.representative
    for label in preset.representative_methods:
        folder = run_folder(out, scenario, label, seed)
        if (folder / "metrics.json").is_file():
            return label, folder
    return None


def save_fig7(out: Path, preset: Preset, fig_dir: Path) -> dict[str, Path]:
    """Write ``fig7a.png`` and ``fig7b.png`` of the representative run (if any)."""
    from formula_mpc.viz import plot_formation_error, plot_trajectory

    found = representative(out, preset)
    if found is None:
        return {}
    label, folder = found
    trajectory, scenario = load_run(folder)
    title = f"{scenario.name} / {label} / seed {scenario.seed}"
    fig = plot_trajectory(trajectory, scenario)
    fig.axes[0].set_title(f"(a) trajectories: {title}")
    paths = {"fig7a.png": _save(fig, fig_dir / "fig7a.png")}
    fig = plot_formation_error(trajectory, scenario)
    fig.axes[0].set_title(f"(b) formation error: {title}")
    paths["fig7b.png"] = _save(fig, fig_dir / "fig7b.png")
    return paths


def save_fig8(out: Path, preset: Preset, fig_dir: Path) -> dict[str, Path]:
    """Write ``fig8.png``: the first deadlock scenario with runs, a panel per method."""
    from formula_mpc.viz import plot_trajectory

    for scenario in preset.deadlock_scenarios:
        panels = []
        for method in preset.deadlock_methods:
            folder = run_folder(out, scenario, method.label, preset.first_seed)
            if (folder / "metrics.json").is_file():
                panels.append((method.label, folder))
        if not panels:
            continue
        fig, axes = plt.subplots(1, len(panels), figsize=(5.5 * len(panels), 5.5), squeeze=False)
        for ax, (label, folder) in zip(axes[0], panels, strict=True):
            trajectory, resolved = load_run(folder)
            plot_trajectory(trajectory, resolved, ax=ax)
            ax.set_title(f"{resolved.name} / {label} / seed {resolved.seed}")
        return {"fig8.png": _save(fig, fig_dir / "fig8.png")}
    return {}


def plot_metric_boxes(
    rows: Sequence[dict[str, Any]], preset: Preset, key: str, label: str
) -> Figure:
    """Box plot of ``key`` per team scenario (x groups) and method (boxes) over seeds."""
    fig, ax = plt.subplots(figsize=(8, 3.6))
    methods = preset.methods
    width = 0.8 / max(1, len(methods))
    ticks, tick_labels = [], []
    for s_index, scenario in enumerate(preset.scenarios):
        for m_index, method in enumerate(methods):
            sample = [
                float(r[key])
                for r in cell_rows(rows, scenario, method.label)
                if isinstance(r.get(key), int | float)
            ]
            if not sample:
                continue
            position = s_index + (m_index - (len(methods) - 1) / 2) * width
            colour = METHOD_COLOURS[m_index % len(METHOD_COLOURS)]
            _box(ax, sample, position, 0.85 * width, colour)
        followers = next((r["followers"] for r in rows if r.get("scenario") == scenario), None)
        ticks.append(s_index)
        tick_labels.append(f"{scenario}\n({followers} followers)" if followers else scenario)
    for m_index, method in enumerate(methods):
        if any(r.get("method") == method.label for r in rows):
            colour = METHOD_COLOURS[m_index % len(METHOD_COLOURS)]
            ax.bar(0, 0, color=colour, label=method.label)
    ax.set_xticks(ticks, tick_labels)
    ax.set_xlim(-0.5, max(0.5, len(preset.scenarios) - 0.5))
    ax.set_ylabel(label)
    ax.grid(axis="y", alpha=0.3)
    ax.legend(fontsize=7, ncol=len(methods), loc="best")
    ax.set_title(f"{label}: per run, over seeds (preset {preset.name})")
    return fig


def plot_paired_differences(
    rows: Sequence[dict[str, Any]], preset: Preset, path: Path
) -> Path | None:
    """Write box plots of the per-layout differences ``method - reference`` to ``path``.

    One panel per metric of :data:`PAIRED_FIGURE_METRICS` that has a pair (rows) and team
    scenario (columns), y axes shared along a row; in each panel a box per method with a
    pair (in the preset's order and the per-metric box plots' colours) over the
    layouts both it and the reference ran (the white diamond: the mean difference, the
    tick label: the number of pairs), and the zero line.

    Args:
        rows: Result rows of the sweep.
        preset: Its preset (scenarios, methods, reference).
        path: The PNG to write.

    Returns:
        ``path``, or ``None`` (nothing written) when there is no pair.
    """
    differences = paired_differences(rows, preset, PAIRED_FIGURE_METRICS)
    if not differences:
        return None
    metrics = [m for m in PAIRED_FIGURE_METRICS if any(d.metric == m for d in differences)]
    colours = {
        m.label: METHOD_COLOURS[i % len(METHOD_COLOURS)] for i, m in enumerate(preset.methods)
    }  # as in the box plots per metric
    compared = {d.method for d in differences}
    methods = [m.label for m in preset.methods if m.label in compared]
    scenarios = list(preset.scenarios)
    fig, axes = plt.subplots(
        len(metrics),
        len(scenarios),
        figsize=(1.0 + max(3.2, 0.8 * len(methods)) * len(scenarios), 2.6 * len(metrics)),
        squeeze=False,
        sharey="row",
    )
    found = {(d.scenario, d.method, d.metric.key): d for d in differences}
    for r_index, metric in enumerate(metrics):
        bottom = r_index == len(metrics) - 1
        for c_index, scenario in enumerate(scenarios):
            ax = axes[r_index, c_index]
            ax.axhline(0.0, color="k", linewidth=0.8, linestyle="--", zorder=0)
            tick_labels = []
            for m_index, method in enumerate(methods):
                row = found.get((scenario, method, metric.key))
                count = "n=0" if row is None else f"n={row.n}"
                tick_labels.append(f"{method}\n{count}" if bottom else count)
                if row is None:
                    continue
                _box(ax, row.differences, m_index, 0.6, colours[method])
            ax.set_xticks(range(len(methods)))
            ax.set_xlim(-0.6, len(methods) - 0.4)
            if bottom:
                ax.set_xticklabels(tick_labels, rotation=30, ha="right", fontsize=8)
            else:
                ax.set_xticklabels(tick_labels, fontsize=6, color="0.35")
            ax.grid(axis="y", alpha=0.3)
            if r_index == 0:
                ax.set_title(scenario)
            if c_index == 0:
                ax.set_ylabel(f"Δ {metric.label}", fontsize=8)
    fig.suptitle(
        f"Per-layout difference method - {preset.reference} (preset {preset.name})",
        fontsize=10,
    )
    fig.tight_layout()
    return _save(fig, Path(path))


def plot_faults(cells: Sequence[FaultCell], preset: Preset, path: Path) -> Path | None:
    """Write ``faults.png`` (module docstring) to ``path``.

    Args:
        cells: The fault sweep's cells (:func:`~.fault_report.fault_cells`).
        preset: Its preset (factors, methods and their colours).
        path: The PNG to write.

    Returns:
        ``path``, or ``None`` (nothing written) when no cell has a run.
    """
    grid = preset.fault_grid
    if grid is None or not any(c.runs for c in cells):
        return None
    factors = grid.factors
    fig, axes = plt.subplots(
        3, len(factors), figsize=(3.4 * len(factors), 7.5), squeeze=False, sharey="row"
    )
    for col, factor in enumerate(factors):
        for m_index, method in enumerate(preset.methods):
            line = [c for c in cells if c.factor == factor.name and c.method == method.label]
            line = [c for c in line if c.runs]
            if not line:
                continue
            colour = METHOD_COLOURS[m_index % len(METHOD_COLOURS)]
            levels = [c.level for c in line]
            marker = "osD^v<>"[m_index % 7]
            style = {"color": colour, "marker": marker, "markersize": 5, "alpha": 0.85}
            axes[0, col].plot(
                levels, [c.safety_rate_mean for c in line], label=method.label, **style
            )
            axes[0, col].plot(levels, [c.safety_rate_min for c in line], ":", color=colour)
            axes[1, col].plot(levels, [c.collisions for c in line], **style)
            rates = [c.success_rate for c in line]
            low = [r - c.success_interval[0] for r, c in zip(rates, line, strict=True)]
            high = [c.success_interval[1] - r for r, c in zip(rates, line, strict=True)]
            axes[2, col].errorbar(levels, rates, yerr=[low, high], capsize=3, **style)
        axes[0, col].set_title(f"{factor.name} ({factor.scenario})", fontsize=9)
        axes[2, col].set_xlabel(factor.title)
        for row in range(3):
            axes[row, col].grid(alpha=0.3)
    axes[0, 0].set_ylabel("safety rate (mean; min dotted)")
    axes[1, 0].set_ylabel("collisions, summed [states]")
    axes[2, 0].set_ylabel("success rate [95% Wilson]")
    axes[2, 0].set_ylim(-0.05, 1.05)
    legend: dict[str, Any] = {}
    for ax in axes[0]:
        for handle, label in zip(*ax.get_legend_handles_labels(), strict=True):
            legend.setdefault(label, handle)
    fig.suptitle(f"Each factor alone (preset {preset.name}; seeds per level: {preset.seeds})")
    fig.tight_layout(rect=(0, 0.04, 1, 1))
    fig.legend(legend.values(), legend.keys(), loc="lower center", ncol=len(legend), fontsize=8)
    return _save(fig, Path(path))


def save_figures(out: Path, rows: Sequence[dict[str, Any]], preset: Preset) -> dict[str, Path]:
    """Write every sweep figure into ``out/figures``; returns the paths by file name."""
    fig_dir = Path(out) / "figures"
    paths = save_fig7(out, preset, fig_dir)
    paths.update(save_fig8(out, preset, fig_dir))
    team = [r for r in rows if r.get("group") == "team" and r.get("status") == "ok"]
    if team:
        for key, label in BOX_METRICS:
            if any(isinstance(r.get(key), int | float) for r in team):
                name = f"box_{key}.png"
                paths[name] = _save(plot_metric_boxes(team, preset, key, label), fig_dir / name)
        written = plot_paired_differences(team, preset, fig_dir / "paired_differences.png")
        if written is not None:
            paths["paired_differences.png"] = written
    return paths
