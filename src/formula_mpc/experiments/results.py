"""The tidy results table (``results.csv``) and its aggregation with 95% confidence intervals.

``results.csv`` has one row per run, in the sweep's task order (scenario, method, seed as
the preset lists them). The first columns describe the task (:data:`TASK_COLUMNS`), the
rest are every key of the runs' ``metrics.json`` in the order the metrics module writes
them; a key that only some methods report is empty for the others. Floats are written in
their shortest round-trip form, booleans as ``true``/``false``, missing values empty,
lists and mappings as JSON. The columns in :data:`TIMING_COLUMNS` are wall-clock
measurements; every other cell is a deterministic function of the task.

A cell of a table is summarised by :func:`mean_ci`: the sample mean and the half-width of
the two-sided 95% confidence interval of the mean from Student's t distribution with
``n - 1`` degrees of freedom, ``t_{0.975, n-1} * s / sqrt(n)``, with ``s`` the sample
standard deviation (``ddof = 1``). A proportion (success rate) is summarised by the Wilson
score interval (:func:`wilson_interval`).
"""

from __future__ import annotations

import csv
import io
import json
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from scipy import stats

from formula_mpc.run_output import write_atomic

TASK_COLUMNS = (
    "scenario",
    "group",
    "followers",
    "n_robots",
    "method",
    "controller",
    "seed",
    "status",
    "error",
    "wall_time_s",
)
"""Leading columns of ``results.csv``: what ran, whether it worked, and how long it took."""
TEXT_COLUMNS = ("scenario", "group", "method", "controller", "status", "error")
"""Columns read back as strings."""
TIMING_COLUMNS = ("wall_time_s", "control_time_ms_median", "control_time_ms_p95")
"""Wall-clock columns: they differ between otherwise identical sweeps."""


def columns(rows: Iterable[dict[str, Any]]) -> list[str]:
    """The task columns, then every other key in the order first seen over ``rows``."""
    names = list(TASK_COLUMNS)
    seen = set(names)
    for row in rows:
        for key in row:
            if key not in seen:
                seen.add(key)
                names.append(key)
    return names


def _cell(value: Any) -> str:
    if value is None:
        return ""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return repr(value) if math.isfinite(value) else str(value)
    if isinstance(value, int | str):
        return str(value)
    return json.dumps(value, sort_keys=True)


def results_csv(rows: Sequence[dict[str, Any]]) -> str:
    """Render rows as the text of ``results.csv``."""
    names = columns(rows)
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(names)
    for row in rows:
        writer.writerow([_cell(row.get(name)) for name in names])
    return buffer.getvalue()


def write_results_csv(rows: Sequence[dict[str, Any]], path: Path) -> Path:
    """Write ``results.csv`` atomically; returns its path."""
    write_atomic(Path(path), results_csv(rows))
    return Path(path)


def _parse(text: str) -> Any:
    if text == "":
        return None
    if text in ("true", "false"):
        return text == "true"
    for kind in (int, float):
        try:
            return kind(text)
        except ValueError:
            pass
    if text[:1] in "[{":
        try:
            return json.loads(text)
        except ValueError:
            pass
    return text


def read_results_csv(path: Path) -> list[dict[str, Any]]:
    """Read ``results.csv`` back into typed rows (the inverse of :func:`results_csv`)."""
    with open(path, newline="") as handle:
        reader = csv.DictReader(handle)
        return [
            {key: (text if key in TEXT_COLUMNS else _parse(text)) for key, text in row.items()}
            for row in reader
        ]


@dataclass(frozen=True)
class Summary:
    """Mean and 95% confidence interval of one cell.

    Attributes:
        n: Number of finite values.
        mean: Sample mean (``nan`` when ``n = 0``).
        half_width: Half-width of the 95% CI of the mean; ``None`` when ``n < 2``.
        std: Sample standard deviation (``ddof = 1``); ``None`` when ``n < 2``.
    """

    n: int
    mean: float
    half_width: float | None
    std: float | None

    def format(self, digits: int = 3) -> str:
        """``mean ± half-width``, or the mean alone with ``(n=1)``; ``n/a`` when empty."""
        if self.n == 0:
            return "n/a"
        if self.half_width is None:
            return f"{self.mean:.{digits}f} (n=1)"
        return f"{self.mean:.{digits}f} ± {self.half_width:.{digits}f}"


def mean_ci(values: Iterable[Any], confidence: float = 0.95) -> Summary:
    """Mean and the Student-t confidence interval half-width of ``values``.

    Non-numeric, ``None`` and non-finite values are left out (booleans count as 0/1).

    Args:
        values: Samples.
        confidence: Two-sided confidence level.

    Returns:
        The summary; ``half_width = t_{(1 + confidence)/2, n-1} * s / sqrt(n)``.
    """
    xs = [
        float(v)
        for v in values
        if isinstance(v, int | float) and v is not None and math.isfinite(float(v))
    ]
    n = len(xs)
    if n == 0:
        return Summary(0, math.nan, None, None)
    mean = math.fsum(xs) / n
    if n < 2:
        return Summary(1, mean, None, None)
    std = math.sqrt(math.fsum((x - mean) ** 2 for x in xs) / (n - 1))
    t = float(stats.t.ppf(0.5 + confidence / 2.0, n - 1))
    return Summary(n, mean, t * std / math.sqrt(n), std)


def wilson_interval(successes: int, n: int, confidence: float = 0.95) -> tuple[float, float] | None:
    """The Wilson score interval of a proportion ``successes / n``.

    With ``p = successes / n`` and ``z`` the two-sided normal quantile of ``confidence``
    (1.959964 for 95%), the interval is
    ``(p + z^2 / 2n -+ z * sqrt(p (1 - p) / n + z^2 / 4n^2)) / (1 + z^2 / n)``
    (Wilson 1927; Agresti and Coull 1998): unlike ``p -+ z sqrt(p (1 - p) / n)`` it stays
    inside [0, 1] and is not empty at ``p = 0`` or ``p = 1``.

    Args:
        successes: Number of successes, ``0 <= successes <= n``.
        n: Number of trials.
        confidence: Two-sided confidence level.

    Returns:
        ``(low, high)``; ``None`` when ``n = 0``.

    Raises:
        ValueError: for counts outside ``0 <= successes <= n``.
    """
    if not 0 <= successes <= n:
        raise ValueError(f"wilson_interval: need 0 <= successes <= n, got {successes}, {n}")
    if n == 0:
        return None
    p = successes / n
    z = float(stats.norm.ppf(0.5 + confidence / 2.0))
    scale = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / scale
    half = z * math.sqrt(p * (1.0 - p) / n + z * z / (4 * n * n)) / scale
    return max(0.0, centre - half), min(1.0, centre + half)


def cell_rows(
    rows: Iterable[dict[str, Any]], scenario: str, method: str, status: str | None = "ok"
) -> list[dict[str, Any]]:
    """The rows of one (scenario, method) cell, optionally only those with ``status``."""
    return [
        r
        for r in rows
        if r.get("scenario") == scenario
        and r.get("method") == method
        and (status is None or r.get("status") == status)
    ]


def values(rows: Iterable[dict[str, Any]], key: str) -> list[Any]:
    """The ``key`` column of ``rows`` (``None`` where missing)."""
    return [r.get(key) for r in rows]


def total(rows: Iterable[dict[str, Any]], key: str) -> int | None:
    """Sum of an integer column, ``None`` if no row has it."""
    present = [r[key] for r in rows if isinstance(r.get(key), int | float)]
    return int(sum(present)) if present else None


def median(rows: Iterable[dict[str, Any]], key: str) -> float | None:
    """Median of a numeric column over rows, ``None`` if no row has it."""
    present = sorted(
        float(r[key])
        for r in rows
        if isinstance(r.get(key), int | float) and math.isfinite(float(r[key]))
    )
    if not present:
        return None
    mid = len(present) // 2
    return present[mid] if len(present) % 2 else 0.5 * (present[mid - 1] + present[mid])
