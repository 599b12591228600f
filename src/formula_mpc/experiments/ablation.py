"""``ablation.md``: FORMULA's learned barrier against the analytic one, paired by layout.

Both methods of the ablation run on the same seeded layouts, so each layout gives one
difference ``analytic - learned`` per metric; the table reports the mean difference and its
95% confidence interval (paired Student t, ``n - 1`` degrees of freedom over the layouts
where both runs finished; :func:`~.results.mean_ci`), beside each method's mean. An
interval that excludes 0 is a difference the sweep resolves.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from formula_mpc.experiments.paired import paired
from formula_mpc.experiments.presets import Preset
from formula_mpc.experiments.results import cell_rows, mean_ci, total
from formula_mpc.experiments.table1 import md_row

ABLATION_METRICS = (
    ("safety_rate", "Safety rate", 4),
    ("unsafe_feasible_steps", "Unsafe feasible states", 2),
    ("collisions", "Collisions [states]", 2),
    ("avg_formation_error", "Avg. form. err. [m]", 4),
    ("avg_min_distance", "Avg. min. dist. [m]", 4),
    ("min_distance", "Min. dist. [m]", 4),
    ("filter_infeasible", "Filter infeasible [robot-steps]", 2),
    ("success", "Success", 3),
)
"""Metric key, title and digits of the paired table."""


def render_ablation(rows: Sequence[dict[str, Any]], preset: Preset) -> str | None:
    """The markdown of ``ablation.md``, or ``None`` when the preset has no ablation pair
    (or no run of it)."""
    if preset.ablation is None:
        return None
    first, second = preset.ablation
    if not any(r.get("method") in (first, second) for r in rows):
        return None
    lines = [
        f"# Ablation: `{second}` against `{first}`",
        "",
        f"Preset `{preset.name}`. Per layout seed, the difference `{second} - {first}`; "
        "mean and 95% CI half-width (paired Student t over the n layouts both finished). "
        "Success is a 0/1 value per run, so its mean difference is a difference of rates.",
        "",
    ]
    header = ["Scenario", "Metric", "n", first, second, "difference (paired)"]
    lines += [md_row(header), md_row(["---"] * len(header))]
    for scenario in preset.scenarios:
        for key, title, digits in ABLATION_METRICS:
            pairs = paired(rows, scenario, first, second, key)
            if not pairs:
                continue
            a = mean_ci(p[0] for p in pairs)
            b = mean_ci(p[1] for p in pairs)
            diff = mean_ci(p[1] - p[0] for p in pairs)
            lines.append(
                md_row(
                    [
                        scenario,
                        title,
                        str(len(pairs)),
                        f"{a.mean:.{digits}f}",
                        f"{b.mean:.{digits}f}",
                        diff.format(digits),
                    ]
                )
            )
    fallbacks = [
        (scenario, total(cell_rows(rows, scenario, first), "barrier_fallbacks"))
        for scenario in preset.scenarios
    ]
    lines += [
        "",
        f"Evaluations `{first}`'s learned barrier left to the analytic one (outside its "
        "certified domain), summed over the runs: "
        + ", ".join(f"{s} {'n/a' if n is None else n}" for s, n in fallbacks)
        + ".",
    ]
    return "\n".join(lines) + "\n"


__all__ = ["ABLATION_METRICS", "paired", "render_ablation"]
