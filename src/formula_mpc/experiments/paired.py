"""``paired.md``: every team method against the preset's reference, paired by layout.

Every method of a sweep runs on the same seeded layouts (the layout of seed ``k`` is a
function of the scenario and ``k`` alone), so the comparison is paired: for a method ``m``,
the reference ``r`` (:attr:`~.presets.Preset.reference`, FORMULA by default) and a metric,
each layout ``k`` where both runs finished with ``status = ok`` and both values are finite
gives one difference ``d_k = m_k - r_k``. The table reports the mean of the ``n``
differences and the half-width of its two-sided 95% confidence interval from the paired
Student t test, ``t_{0.975, n-1} * s_d / sqrt(n)`` with ``s_d`` the sample standard
deviation of the differences (:func:`~.results.mean_ci`), and whether that interval
excludes 0: ``yes`` (the sweep resolves a difference), ``no``, or ``n/a`` with fewer than
two pairs. Pairing removes the layout-to-layout spread that two unpaired means carry.

Before the differences, a summary per scenario and method: runs, success rate with its
95% Wilson score interval (:func:`~.results.wilson_interval`), collisions summed over the
runs and the safety rate's mean and Student-t interval.

:func:`paired_differences` and :func:`method_summaries` return the numbers as data; the
markdown and :func:`~.figures.plot_paired_differences` are drawn from them.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple

from formula_mpc.experiments.presets import Preset
from formula_mpc.experiments.results import (
    Summary,
    cell_rows,
    mean_ci,
    total,
    values,
    wilson_interval,
)
from formula_mpc.experiments.table1 import md_row


class PairedMetric(NamedTuple):
    """A metric of the paired table."""

    key: str
    """Key in ``metrics.json`` and ``results.csv``."""
    title: str
    """Name in the table and on the figure's axes."""
    unit: str
    """Unit, ``""`` for a dimensionless one."""
    digits: int
    """Decimals shown."""

    @property
    def label(self) -> str:
        """``title [unit]``, or the title alone without a unit."""
        return f"{self.title} [{self.unit}]" if self.unit else self.title


PAIRED_METRICS = (
    PairedMetric("safety_rate", "Safety rate", "", 4),
    PairedMetric("collisions", "Collisions", "states + steps", 2),
    PairedMetric("success", "Success", "0/1", 3),
    PairedMetric("mission_time_s", "Mission time", "s", 2),
    PairedMetric("filter_infeasible_fraction", "Filter infeasible fraction", "", 4),
    PairedMetric("avg_formation_error", "Avg. form. err. (position)", "m", 4),
    PairedMetric("avg_formation_error_state", "Avg. form. err. (state)", "mixed", 4),
    PairedMetric("avg_min_distance", "Avg. min. dist. (team)", "m", 4),
    PairedMetric("avg_min_distance_robot", "Avg. min. dist. (per robot)", "m", 4),
)
"""The metrics of ``paired.md``, in table order (docs/output-format.md defines each)."""


def _finite(value: Any) -> float | None:
    if isinstance(value, bool):
        return float(value)
    if isinstance(value, int | float) and math.isfinite(float(value)):
        return float(value)
    return None


def paired_by_seed(
    rows: Sequence[dict[str, Any]], scenario: str, first: str, second: str, key: str
) -> dict[int, tuple[float, float]]:
    """Seed -> ``(first, second)`` values of ``key``, in seed order, on every layout where
    both methods ran ``ok`` and both values are finite (booleans as 0/1)."""

    def by_seed(label: str) -> dict[int, float]:
        out = {}
        for r in cell_rows(rows, scenario, label):
            value = _finite(r.get(key))
            if value is not None:
                out[int(r["seed"])] = value
        return out

    a, b = by_seed(first), by_seed(second)
    return {seed: (a[seed], b[seed]) for seed in sorted(a.keys() & b.keys())}


def paired(
    rows: Sequence[dict[str, Any]], scenario: str, first: str, second: str, key: str
) -> list[tuple[float, float]]:
    """``(first, second)`` values of ``key`` on every seed where both methods ran
    (:func:`paired_by_seed` without the seeds)."""
    return list(paired_by_seed(rows, scenario, first, second, key).values())


@dataclass(frozen=True)
class PairedDifference:
    """One row of the paired table: a method against the reference on one metric.

    Attributes:
        scenario: Team scenario.
        method: Label of the compared method.
        reference: Label of the reference method.
        metric: The metric.
        seeds: The paired layout seeds, increasing.
        reference_values: The reference's value on each of ``seeds``.
        method_values: The method's value on each of ``seeds``.
    """

    scenario: str
    method: str
    reference: str
    metric: PairedMetric
    seeds: tuple[int, ...]
    reference_values: tuple[float, ...]
    method_values: tuple[float, ...]

    @property
    def n(self) -> int:
        """Number of pairs."""
        return len(self.seeds)

    @property
    def differences(self) -> tuple[float, ...]:
        """``method - reference`` on each layout."""
        return tuple(m - r for m, r in zip(self.method_values, self.reference_values, strict=True))

    @property
    def difference(self) -> Summary:
        """Mean difference and its paired-t 95% interval (:func:`~.results.mean_ci`)."""
        return mean_ci(self.differences)

    @property
    def excludes_zero(self) -> str:
        """``yes`` when the 95% interval of the mean difference excludes 0, ``no`` when it
        contains it (a method identical to the reference: ``[0, 0]``), ``n/a`` for
        ``n < 2``."""
        summary = self.difference
        if summary.half_width is None:
            return "n/a"
        return "yes" if abs(summary.mean) > summary.half_width else "no"


def paired_differences(
    rows: Sequence[dict[str, Any]],
    preset: Preset,
    metrics: Sequence[PairedMetric] = PAIRED_METRICS,
) -> list[PairedDifference]:
    """Every (scenario, method, metric) comparison with the reference that has a pair.

    Args:
        rows: Result rows of the sweep.
        preset: Its preset: scenarios, methods and reference, in table order.
        metrics: The metrics to compare.

    Returns:
        One row per scenario x method (other than the reference) x metric with at least
        one pair, in the preset's order; empty when the reference is not a team method.
    """
    reference = preset.reference
    if reference not in {m.label for m in preset.methods}:
        return []
    out = []
    for scenario in preset.scenarios:
        for method in preset.methods:
            if method.label == reference:
                continue
            for metric in metrics:
                pairs = paired_by_seed(rows, scenario, reference, method.label, metric.key)
                if not pairs:
                    continue
                out.append(
                    PairedDifference(
                        scenario=scenario,
                        method=method.label,
                        reference=reference,
                        metric=metric,
                        seeds=tuple(pairs),
                        reference_values=tuple(r for r, _ in pairs.values()),
                        method_values=tuple(m for _, m in pairs.values()),
                    )
                )
    return out


@dataclass(frozen=True)
class MethodSummary:
    """One row of the per-method summary of ``paired.md``.

    Attributes:
        scenario: Team scenario.
        method: Method label.
        runs: Runs with ``status = ok``.
        successes: Of the runs with a ``success`` value, those that succeeded.
        success_runs: Runs with a ``success`` value.
        success_interval: 95% Wilson score interval of the success rate; ``None``
            without runs.
        collisions: Collisions summed over the runs [states + steps]; ``None`` if no run
            reports them.
        safety_rate: Mean and Student-t 95% interval of the safety rate.
    """

    scenario: str
    method: str
    runs: int
    successes: int
    success_runs: int
    success_interval: tuple[float, float] | None
    collisions: int | None
    safety_rate: Summary

    @property
    def success_rate(self) -> float | None:
        """``successes / success_runs``; ``None`` without runs."""
        return self.successes / self.success_runs if self.success_runs else None


def method_summaries(rows: Sequence[dict[str, Any]], preset: Preset) -> list[MethodSummary]:
    """A :class:`MethodSummary` per team scenario and method that has an ``ok`` run."""
    out = []
    for scenario in preset.scenarios:
        for method in preset.methods:
            ok = cell_rows(rows, scenario, method.label)
            if not ok:
                continue
            flags = [bool(r["success"]) for r in ok if isinstance(r.get("success"), bool)]
            out.append(
                MethodSummary(
                    scenario=scenario,
                    method=method.label,
                    runs=len(ok),
                    successes=sum(flags),
                    success_runs=len(flags),
                    success_interval=wilson_interval(sum(flags), len(flags)),
                    collisions=total(ok, "collisions"),
                    safety_rate=mean_ci(values(ok, "safety_rate")),
                )
            )
    return out


def _success_cell(summary: MethodSummary) -> str:
    if summary.success_interval is None or summary.success_rate is None:
        return "n/a"
    low, high = summary.success_interval
    return (
        f"{summary.success_rate:.3f} [{low:.3f}, {high:.3f}] "
        f"({summary.successes} of {summary.success_runs})"
    )


def render_paired(rows: Sequence[dict[str, Any]], preset: Preset) -> str | None:
    """The markdown of ``paired.md``; ``None`` when the preset's reference is not one of
    its team methods or no comparison has a pair."""
    differences = paired_differences(rows, preset)
    if not differences:
        return None
    reference = preset.reference
    lines = [
        f"# Paired comparison against `{reference}`",
        "",
        f"Preset `{preset.name}`. Every method runs on the same seeded layouts, so each "
        f"layout gives one difference **method - {reference}** per metric.",
        "",
        "## Per method",
        "",
        "Success rate: the fraction of runs that succeeded, with its 95% Wilson score "
        "interval `[low, high]`. Collisions: summed over the runs. Safety rate: mean ± 95% "
        "CI half-width (Student t, n - 1 degrees of freedom).",
        "",
    ]
    header = ["Scenario", "Method", "runs", "Success rate [95% Wilson]", "Collisions"]
    header.append("Safety rate")
    lines += [md_row(header), md_row(["---"] * len(header))]
    for summary in method_summaries(rows, preset):
        lines.append(
            md_row(
                [
                    summary.scenario,
                    summary.method,
                    str(summary.runs),
                    _success_cell(summary),
                    "n/a" if summary.collisions is None else str(summary.collisions),
                    summary.safety_rate.format(4),
                ]
            )
        )
    lines += [
        "",
        f"## Differences to `{reference}`, paired by layout",
        "",
        f"n: layouts where both runs finished and both values are finite. Difference: the "
        f"mean over those layouts of **method - {reference}** ± the half-width of its 95% "
        "confidence interval from the paired Student t test (n - 1 degrees of freedom). "
        "Excludes 0: whether that interval excludes 0 (`n/a` for n < 2). Success is 0/1 "
        "per run, so its difference is a difference of rates; mission time is compared "
        "only on layouts where both methods arrived.",
        "",
    ]
    header = [
        "Scenario",
        "Method",
        "Metric",
        "n",
        reference,
        "method",
        f"method - {reference} (paired t, 95%)",
        "Excludes 0",
    ]
    lines += [md_row(header), md_row(["---"] * len(header))]
    for row in differences:
        digits = row.metric.digits
        lines.append(
            md_row(
                [
                    row.scenario,
                    row.method,
                    row.metric.label,
                    str(row.n),
                    f"{mean_ci(row.reference_values).mean:.{digits}f}",
                    f"{mean_ci(row.method_values).mean:.{digits}f}",
                    row.difference.format(digits),
                    row.excludes_zero,
                ]
            )
        )
    return "\n".join(lines) + "\n"


__all__ = [
    "PAIRED_METRICS",
    "MethodSummary",
    "PairedDifference",
    "PairedMetric",
    "method_summaries",
    "paired",
    "paired_by_seed",
    "paired_differences",
    "render_paired",
]
