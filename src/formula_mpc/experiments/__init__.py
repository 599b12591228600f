"""Experiments: the paper's Table I, deadlock table and figures as one resumable sweep.

Example:
    >>> from formula_mpc.experiments import reproduce
    >>> result = reproduce("quick", "runs/reproduce", workers=2)  # doctest: +SKIP
    >>> print(result.paths["table1.md"].read_text())  # doctest: +SKIP
"""

from formula_mpc.experiments.presets import (
    DEADLOCK_METHODS,
    FORMULA,
    FORMULA_NO_DEADLOCK,
    PAPER_METHODS,
    PRESETS,
    MethodSpec,
    Preset,
)
from formula_mpc.experiments.reproduce import ReproduceResult, reproduce, write_reports
from formula_mpc.experiments.results import (
    TIMING_COLUMNS,
    Summary,
    mean_ci,
    read_results_csv,
    results_csv,
)
from formula_mpc.experiments.sweep import (
    SweepError,
    execute,
    execute_task,
    load_result,
    run_sweep,
)
from formula_mpc.experiments.table1 import PAPER_CITATION, PAPER_TABLE_I, PaperRow
from formula_mpc.experiments.tasks import Plan, Task, plan

__all__ = [
    "DEADLOCK_METHODS",
    "FORMULA",
    "FORMULA_NO_DEADLOCK",
    "PAPER_CITATION",
    "PAPER_METHODS",
    "PAPER_TABLE_I",
    "PRESETS",
    "TIMING_COLUMNS",
    "MethodSpec",
    "PaperRow",
    "Plan",
    "Preset",
    "ReproduceResult",
    "Summary",
    "SweepError",
    "Task",
    "execute",
    "execute_task",
    "load_result",
    "mean_ci",
    "plan",
    "read_results_csv",
    "reproduce",
    "results_csv",
    "run_sweep",
    "write_reports",
]
