"""``table1.md`` (the paper's Table I with our means and CIs beside it) and ``deadlock.md``.

The paper's numbers are data here, cited: Xie, Zhan and Chin, "FORMULA: FORmation MPC
with neUral barrier Learning for safety Assurance", Table I. The paper reports each entry
from "one representative rollout"; ours are the mean and the 95% confidence interval
half-width (Student t, ``n - 1`` degrees of freedom; :func:`~.results.mean_ci`) over
``n`` seeded layouts that every method shares.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any, NamedTuple

from formula_mpc.config import LeaderConfig
from formula_mpc.experiments.presets import MethodSpec, Preset
from formula_mpc.experiments.results import (
    cell_rows,
    mean_ci,
    median,
    total,
    values,
    wilson_interval,
)
from formula_mpc.metrics import mission_time as last_arrival
from formula_mpc.scenarios import ScenarioError, read_scenario

PAPER_CITATION = (
    'Q. Xie, W. Zhan and P. Chin, "FORMULA: FORmation MPC with neUral barrier Learning '
    'for safety Assurance", Table I ("each entry is averaged over one representative rollout")'
)


class PaperRow(NamedTuple):
    """One row of the paper's Table I."""

    safety_rate: float
    """Fraction of time steps with every distance >= s."""
    avg_formation_error: float
    """Time- and follower-averaged formation error [m]."""
    avg_min_distance: float
    """Average minimum distance [m]."""


PAPER_TABLE_I: dict[int, dict[str, PaperRow]] = {
    2: {
        "APF": PaperRow(0.297, 1.090, 0.059),
        "MPC-CBF": PaperRow(0.755, 1.129, 0.417),
        "CLF+CBF-QP": PaperRow(0.717, 0.787, 0.409),
        "Proposed": PaperRow(0.863, 0.705, 0.490),
    },
    4: {
        "APF": PaperRow(0.220, 0.925, 0.078),
        "MPC-CBF": PaperRow(0.456, 1.045, 0.353),
        "CLF+CBF-QP": PaperRow(0.637, 0.823, 0.429),
        "Proposed": PaperRow(0.788, 0.715, 0.463),
    },
    8: {
        "APF": PaperRow(0.169, 0.896, 0.071),
        "MPC-CBF": PaperRow(0.361, 1.041, 0.334),
        "CLF+CBF-QP": PaperRow(0.479, 0.911, 0.402),
        "Proposed": PaperRow(0.716, 0.844, 0.389),
    },
}
"""Followers -> paper method name -> published values (the paper's Table I)."""

PAPER_COLUMNS = (
    ("safety_rate", "Safety rate ↑"),
    ("avg_formation_error", "Avg. form. err. [m] ↓"),
    ("avg_min_distance", "Avg. min. dist. [m] ↑"),
)
"""Metric key and header of the three columns of the paper's Table I."""


def paper_value(followers: int, method: MethodSpec, key: str) -> float | None:
    """The paper's published value of ``key`` for ``method`` with ``followers``, if any."""
    row = PAPER_TABLE_I.get(followers, {}).get(method.paper_name or "")
    return None if row is None else float(getattr(row, key))


def _team_cells(
    rows: Sequence[dict[str, Any]], preset: Preset
) -> list[tuple[str, int | None, MethodSpec, list[dict[str, Any]]]]:
    cells = []
    for scenario in preset.scenarios:
        followers = _followers(rows, scenario)
        for method in preset.methods:
            cells.append(
                (scenario, followers, method, cell_rows(rows, scenario, method.label, None))
            )
    return cells


def _followers(rows: Sequence[dict[str, Any]], scenario: str) -> int | None:
    found = next((r["followers"] for r in rows if r.get("scenario") == scenario), None)
    if found is not None:
        return int(found)
    try:
        return read_scenario(scenario).roles().count("follower")
    except ScenarioError:
        return None


def _why_missing(
    method: MethodSpec,
    scenario: str,
    skipped: Sequence[str],
    cell: Sequence[dict[str, Any]] = (),
) -> str:
    """A short reason for an empty cell (the full messages are listed under the table)."""
    if cell:
        return f"all {len(cell)} runs failed"
    if any(f"method {method.label!r}" in message for message in skipped):
        return f"not run: {method.controller!r} not registered yet"
    if any(f"scenario {scenario!r}" in message for message in skipped):
        return f"not run: scenario {scenario!r} not registered yet"
    return "not run"


def render_table1(
    rows: Sequence[dict[str, Any]], preset: Preset, skipped: Sequence[str] = ()
) -> str:
    """The markdown of ``table1.md``.

    Args:
        rows: Every result row of the sweep.
        preset: The preset that produced them (fixes row order and methods).
        skipped: Messages for unregistered methods and scenarios.

    Returns:
        Table I (ours beside the paper's), then a table of per-cell details.
    """
    cells = _team_cells(rows, preset)
    lines = [
        "# Table I, reproduced",
        "",
        f"Preset `{preset.name}`. **ours**: mean ± 95% confidence-interval half-width "
        "(Student t, n - 1 degrees of freedom) over n seeded layouts, the same layouts for "
        "every method; `(n=1)`: a single run, no interval. **paper**: the published value, "
        f"from one representative rollout ({PAPER_CITATION}).",
        "",
        "Our formation error is the position part `||p_i - p_hat_i||` (see "
        "docs/output-format.md); distances are surface to surface.",
        "",
    ]
    header = ["Scenario", "Followers", "Method", "n"]
    for _, title in PAPER_COLUMNS:
        header += [f"{title} ours", "paper"]
    lines += [md_row(header), md_row(["---"] * len(header))]
    for scenario, followers, method, cell in cells:
        ok = [r for r in cell if r.get("status") == "ok"]
        shown = "?" if followers is None else str(followers)
        label = method.label + (f" ({method.paper_name})" if method.paper_name else "")
        row = [scenario, shown, label, str(len(ok))]
        for index, (key, _) in enumerate(PAPER_COLUMNS):
            paper = paper_value(followers or -1, method, key)
            if ok:
                ours = mean_ci(values(ok, key)).format()
            else:
                ours = _why_missing(method, scenario, skipped, cell) if index == 0 else "-"
            row += [ours, "-" if paper is None else f"{paper:.3f}"]
        lines.append(md_row(row))
    lines += ["", "## Beyond the paper's columns", ""]
    lines += [
        "Success: runs without collision in which the whole team arrived, with the 95% "
        "Wilson score interval; time to goal: when the last robot arrived, over the runs "
        "that succeeded; the full-state formation error is the norm of the whole 4-vector "
        "`e_i` (the paper's `||e_i||`); the per-robot minimum distance averages each "
        "robot's nearest surface, where the team-wide one above takes the team's minimum "
        "and so shrinks with team size (docs/output-format.md). Mean ± 95% CI half-width "
        "(Student t) otherwise.",
        "",
    ]
    extra = [
        "Scenario",
        "Method",
        "Success",
        "Time to goal [s]",
        "Filter infeasible [fraction of robot-steps]",
        "Full-state form. err. ↓",
        "Per-robot min. dist. [m] ↑",
    ]
    lines += [md_row(extra), md_row(["---"] * len(extra))]
    for scenario, _, method, cell in cells:
        ok = [r for r in cell if r.get("status") == "ok"]
        if not ok:
            continue
        arrived = [r.get("mission_time_s") for r in ok if r.get("success")]
        lines.append(
            md_row(
                [
                    scenario,
                    method.label,
                    success_cell(ok),
                    mean_ci(arrived).format(1),
                    mean_ci(values(ok, "filter_infeasible_fraction")).format(4),
                    mean_ci(values(ok, "avg_formation_error_state")).format(),
                    mean_ci(values(ok, "avg_min_distance_robot")).format(),
                ]
            )
        )
    lines += ["", "## Details per cell", ""]
    detail = [
        "Scenario",
        "Followers",
        "Method",
        "runs ok / error",
        "Safety rate at feasible steps",
        "Collisions [states, total]",
        "Runs with a collision",
        "Filter infeasible [robot-steps, total]",
        "Goal reached",
        "Control time per step, median [ms]",
    ]
    lines += [md_row(detail), md_row(["---"] * len(detail))]
    for scenario, followers, method, cell in cells:
        ok = [r for r in cell if r.get("status") == "ok"]
        errors = len(cell) - len(ok)
        shown = "?" if followers is None else str(followers)
        if not ok:
            lines.append(
                md_row([scenario, shown, method.label, f"0 / {errors}"] + ["-"] * (len(detail) - 4))
            )
            continue
        collisions = total(ok, "collisions")
        hit = sum(1 for r in ok if (r.get("collisions") or 0) > 0)
        infeasible = total(ok, "filter_infeasible")
        control = median(ok, "control_time_ms_median")
        lines.append(
            md_row(
                [
                    scenario,
                    shown,
                    method.label,
                    f"{len(ok)} / {errors}",
                    mean_ci(values(ok, "safety_rate_feasible")).format(),
                    "n/a" if collisions is None else str(collisions),
                    f"{hit} of {len(ok)}",
                    "n/a" if infeasible is None else str(infeasible),
                    f"{sum(1 for r in ok if r.get('goal_reached'))} of {len(ok)}",
                    "n/a" if control is None else f"{control:.3f}",
                ]
            )
        )
    lines += [
        "",
        "Control time: the median over runs of each run's median time of one robot's "
        "control call (nominal controller + safety filter), wall clock on the machine that "
        "ran the sweep.",
    ]
    errors = [r for r in rows if r.get("status") != "ok"]
    if errors:
        lines += ["", "## Runs that failed", ""]
        lines += [
            f"- `{r['scenario']}` / `{r['method']}` / seed {r['seed']}: {r.get('error', '')}"
            for r in errors
        ]
    if skipped:
        lines += ["", "## Not run", ""] + [f"- {message}" for message in skipped]
    return "\n".join(lines) + "\n"


DEADLOCK_COLUMNS = (
    ("success", "Success", 0),
    ("goal_reached", "Goal reached", 0),
    ("time_to_goal_s", "Time to goal [s]", 2),
    ("unobstructed_s", "Unobstructed [s]", 1),
    ("deadlock_events", "Deadlock events", 2),
    ("time_in_deadlock_s", "Time in deadlock [s]", 2),
    ("min_distance", "Min. distance [m]", 3),
    ("collisions", "Collisions [states]", 2),
)
"""Metric key, header and digits of the deadlock table; absent metrics are left out."""


def mission_time(row: dict[str, Any]) -> float | None:
    """When the last robot of a run arrived, from its ``time_to_goal_s`` list [s];
    ``None`` if one never did (or the run has no such metric;
    :func:`formula_mpc.metrics.mission_time`)."""
    return last_arrival(row.get("time_to_goal_s"))


def unobstructed_time(scenario: str) -> float | None:
    """The mission's unobstructed straight-line time: the longest start-goal distance of a
    robot with a goal over the leaders' default cruise speed (``LeaderConfig``) [s];
    ``None`` for an unreadable scenario or one without goals."""
    try:
        robots = read_scenario(scenario).robots
    except ScenarioError:
        return None
    speed = LeaderConfig().cruise_speed
    lengths = [math.dist(r.start[:2], r.goal) for r in robots if r.start is not None and r.goal]
    return max(lengths) / speed if lengths else None


def render_deadlock_table(
    rows: Sequence[dict[str, Any]], preset: Preset, skipped: Sequence[str] = ()
) -> str | None:
    """The markdown of ``deadlock.md``, or ``None`` when no deadlock run exists.

    Columns are the deadlock metrics that at least one run reports (``success``,
    ``time_to_goal_s``, ``deadlock_events``, ``time_in_deadlock_s`` come from the
    resolver's metrics; ``goal_reached``, ``min_distance`` and ``collisions`` always
    exist), and the unobstructed straight-line time (:func:`unobstructed_time`). Success
    and goal reached are counts of runs; every other cell is a mean ± 95% CI half-width;
    time to goal is when the last robot arrived (:func:`mission_time`), over the runs
    that succeeded.
    """
    mine = [r for r in rows if r.get("group") == "deadlock"]
    if not mine:
        return None
    present = [
        c
        for c in DEADLOCK_COLUMNS
        if c[0] == "unobstructed_s" or any(r.get(c[0]) is not None for r in mine)
    ]
    header = ["Scenario", "Method", "n", *(title for _, title, _ in present)]
    lines = [
        "# Deadlock scenarios",
        "",
        f"Preset `{preset.name}`: mean ± 95% CI half-width (Student t) over n runs; "
        "`(n=1)` for a single run. A scenario without a seeded layout or perturbation runs once.",
        "",
        md_row(header),
        md_row(["---"] * len(header)),
    ]
    for scenario in preset.deadlock_scenarios:
        for method in preset.deadlock_methods:
            cell = cell_rows(rows, scenario, method.label, None)
            ok = [r for r in cell if r.get("status") == "ok"]
            if not cell:
                if any(f"{scenario!r}" in m for m in skipped):
                    continue
                reason = _why_missing(method, scenario, skipped)
                lines.append(md_row([scenario, method.label, "0", reason]))
                continue
            failed = len(cell) - len(ok)
            row = [scenario, method.label, f"{len(ok)}" + (f" (+{failed} error)" if failed else "")]
            for key, _, digits in present:
                if key in ("success", "goal_reached"):
                    hits = sum(1 for r in ok if r.get(key))
                    row.append(f"{hits} of {len(ok)}")
                    continue
                if key == "unobstructed_s":
                    straight = unobstructed_time(scenario)
                    row.append("n/a" if straight is None else f"{straight:.{digits}f}")
                    continue
                if key == "time_to_goal_s":
                    arrived = [r for r in ok if r.get("success", r.get("goal_reached"))]
                    times = [mission_time(r) for r in arrived]
                    row.append(mean_ci(times).format(digits))
                    continue
                row.append(mean_ci(values(ok, key)).format(digits))
            lines.append(md_row(row))
    return "\n".join(lines) + "\n"


def success_cell(rows: Sequence[dict[str, Any]]) -> str:
    """``k of n [low, high]``: the runs that succeeded and the 95% Wilson interval of the
    success rate (:func:`~.results.wilson_interval`); ``n/a`` when no run reports it."""
    flags = [bool(r["success"]) for r in rows if isinstance(r.get("success"), bool)]
    interval = wilson_interval(sum(flags), len(flags))
    if interval is None:
        return "n/a"
    return f"{sum(flags)} of {len(flags)} [{interval[0]:.2f}, {interval[1]:.2f}]"


def md_row(cells: Sequence[str]) -> str:
    """One markdown table row of ``cells`` (``|`` inside a cell escaped)."""
    return "| " + " | ".join(str(c).replace("|", "\\|") for c in cells) + " |"
