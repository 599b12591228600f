"""The sweep: a task list (:mod:`~.tasks`) executed serially or on Dask, and resumed.

Each task writes its run folder ``OUT/runs/<scenario>[/<variant>]/<method>/seed-<k>/`` through
:func:`formula_mpc.run.run` (``metrics.json`` last) and then its result row, atomically,
as ``result.json`` in the same folder. ``result.json`` is the task's completion marker:
it carries the task's identity hash (package version, scenario, variant, registry name,
parameters, seed, duration), so a rerun of the same command skips every task whose
``result.json`` matches and redoes every other one from an empty folder. Killing the
sweep at any point and rerunning it therefore gives the same ``results.csv`` as an
uninterrupted run.

A finished record is checked before it is reused (:func:`inspect_result`): its row must
describe the task and hold every key of the folder's ``metrics.json`` with the same value,
and ``scenario.yaml``, ``trajectory.csv``, ``metrics.json`` and, for a scenario with
moving obstacles, ``obstacles.csv`` must match the sha256 digests ``result.json`` recorded
when they were written (a record older than that digest must have an ``obstacles.csv``
that reads back with the recorded steps). A damaged folder (a file missing, truncated or
edited, a gutted row) is rerun, and the sweep reports it.

A task may have a wall-clock limit (``max_wall_time``, :func:`formula_mpc.run.run`): a run
that reaches it is recorded with ``status = "timeout"`` and the metrics of its recorded
steps. The limit is not part of the task's identity, since a run that finishes within it
is the same whatever the limit; a timed-out record is reused only by a sweep with the same
limit, and any other sweep runs the task again.

A task that raises is recorded (``status = "error"``, the exception and its traceback in
``result.json``) and the sweep goes on; it counts as complete, so a rerun does not
repeat a deterministic failure unless asked to (``retry_errors``). A task lost to the
execution engine itself (a worker killed, the scheduler gone) is reported in the table
but not persisted, so the next rerun runs it again.

Workers: ``workers = 1`` runs every task in this process, without Dask. More workers
start a ``dask.distributed.LocalCluster`` of single-threaded worker processes;
``scheduler = "tcp://HOST:PORT"`` uses an existing cluster instead (its workers must see
``OUT`` at the same path, e.g. on a shared file system). Every task is a pure function of
its description, so serial and parallel sweeps write identical results.
"""

from __future__ import annotations

import csv
import json
import os
import shutil
import time
import traceback
from collections.abc import Callable, Iterable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from tqdm import tqdm

from formula_mpc.barriers.weights_file import sha256_file
from formula_mpc.errors import InputError
from formula_mpc.experiments.presets import Preset
from formula_mpc.experiments.results import TASK_COLUMNS
from formula_mpc.experiments.tasks import FAULTS, Plan, Task, plan
from formula_mpc.run_output import read_obstacles_csv, read_trajectory_csv, write_atomic
from formula_mpc.scenarios import load_scenario

RESULT_FILE = "result.json"
"""Name of a task's completion marker inside its run folder."""
RESULT_SCHEMA = 3
"""Version of the ``result.json`` layout (2 adds the files' digests and the time limit,
3 the digest of ``obstacles.csv`` in a run with moving obstacles)."""
RUN_FILES = ("scenario.yaml", "trajectory.csv", "metrics.json")
"""The contract files of a run folder whose digests ``result.json`` records."""
OBSTACLES_FILE = "obstacles.csv"
"""The obstacles' recorded motion, in the folder of a run with moving obstacles."""
STATUSES = ("ok", "error", "timeout")
"""A result row's ``status``: finished, raised, or stopped by its wall-clock limit."""


class SweepError(InputError):
    """A sweep that cannot start (bad workers, Dask missing); the message is one line."""


def _row(task: Task) -> dict[str, Any]:
    row: dict[str, Any] = {
        "scenario": task.scenario,
        "group": task.group,
        "followers": task.followers,
        "n_robots": task.n_robots,
        "method": task.method.label,
        "controller": task.method.controller,
        "seed": task.seed,
        "status": "ok",
        "error": "",
        "wall_time_s": 0.0,
    }
    if task.group == FAULTS:  # "" for the scenario as registered
        row["variant"] = "" if task.variant is None else task.variant.label
    return row


def run_files(task: Task) -> tuple[str, ...]:
    """The files of ``task``'s run folder whose digests ``result.json`` records."""
    return (*RUN_FILES, OBSTACLES_FILE) if task.moving else RUN_FILES


def execute_task(task: Task, out: str | Path) -> dict[str, Any]:
    """Run one task, write its folder and ``result.json``; never raises for a failing run.

    Args:
        task: The run.
        out: The sweep's output folder.

    Returns:
        The result row: task columns, ``status`` (``ok`` or ``error``), ``error``,
        ``wall_time_s`` [s] and every metric of ``metrics.json``.
    """
    from formula_mpc.run import run

    run_dir = Path(out) / task.relpath
    if run_dir.exists():
        shutil.rmtree(run_dir)  # an incomplete run folder: start from nothing
    row = _row(task)
    trace = ""
    files: dict[str, str] = {}
    tic = time.perf_counter()
    try:
        scenario = task.scenario_of(load_scenario(task.scenario, seed=task.seed))
        result = run(
            scenario,
            task.method.controller,
            out=run_dir,
            params=json.loads(json.dumps(task.method.params)),
            plots=task.plots,
            max_wall_time=task.max_wall_time,
        )
        row.update({k: v for k, v in result.metrics.items() if k not in row})
        files = {name: sha256_file(run_dir / name) for name in run_files(task)}
        if result.timed_out:
            row["status"] = "timeout"
            row["error"] = (
                f"timed out after {task.max_wall_time:g} s of wall time "
                f"({result.metrics['steps']} steps simulated)"
            )
    except Exception as exc:
        row["status"] = "error"
        row["error"] = " ".join(f"{type(exc).__name__}: {exc}".split())
        trace = traceback.format_exc()
    row["wall_time_s"] = time.perf_counter() - tic
    record = {
        "schema": RESULT_SCHEMA,
        "task_id": task.task_id,
        "row": row,
        "traceback": trace,
        "files": files,
        "max_wall_time": task.max_wall_time,
    }
    text = json.dumps(record, indent=2) + "\n"
    write_atomic(run_dir / RESULT_FILE, text)
    return json.loads(text)["row"]  # exactly what a rerun will read back


@dataclass(frozen=True)
class Recorded:
    """What a task's folder holds.

    Attributes:
        row: The recorded row when it can be reused, else ``None`` (the task runs).
        damage: Why a record of this very task cannot be reused (a file missing or not
            matching, a gutted row); ``None`` when it can, or when there is no record of
            this task (never run, killed, another configuration or time limit).
    """

    row: dict[str, Any] | None
    damage: str | None = None


def _read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise
    except (OSError, ValueError) as exc:
        raise ValueError(f"{path.name} is unreadable ({type(exc).__name__})") from None


def _files_damage(
    record: dict[str, Any], row: dict[str, Any], run_dir: Path, task: Task
) -> str | None:
    """Why a finished run's files do not back its row, or ``None`` if they do."""
    try:
        metrics = _read_json(run_dir / "metrics.json")
    except FileNotFoundError:
        return "metrics.json is missing"
    except ValueError as exc:
        return str(exc)
    if not isinstance(metrics, dict):
        return "metrics.json is not a mapping"
    for key, value in metrics.items():
        if key not in TASK_COLUMNS and (key not in row or row[key] != value):
            return f"result.json's {key} does not match metrics.json"
    files = record.get("files")
    schema = record.get("schema", 1)
    if schema >= 2:
        expected = run_files(task) if schema >= 3 else RUN_FILES
        if not isinstance(files, dict) or set(files) != set(expected):
            return "result.json lacks the files' digests"
        for name in expected:
            try:
                digest = sha256_file(run_dir / name)
            except OSError:
                return f"{name} is missing"
            if digest != files[name]:
                return f"{name} does not match its digest"
    else:  # an older record, without digests: the trajectory must read back whole
        try:
            trajectory = read_trajectory_csv(run_dir / "trajectory.csv")
        except (OSError, ValueError, IndexError):
            return "trajectory.csv is missing or unreadable"
        if trajectory.n_steps != row.get("steps") or not (run_dir / "scenario.yaml").is_file():
            return "trajectory.csv does not have the recorded steps"
    if task.moving and schema < 3:  # no digest of obstacles.csv: it must read back whole
        return _obstacles_damage(run_dir / OBSTACLES_FILE, row.get("steps"))
    return None


def _obstacles_damage(path: Path, steps: Any) -> str | None:
    """Why ``obstacles.csv`` does not hold ``steps + 1`` recorded states, or ``None``."""
    if not path.is_file():
        return f"{OBSTACLES_FILE} is missing"
    if not isinstance(steps, int):
        return f"{OBSTACLES_FILE} cannot be checked: the row has no steps"
    try:
        read_obstacles_csv(path, steps + 1)
    except (OSError, ValueError, IndexError, UnicodeDecodeError, csv.Error) as exc:
        return f"{OBSTACLES_FILE} is damaged ({type(exc).__name__})"
    return None


def inspect_result(task: Task, out: str | Path) -> Recorded:
    """The task's recorded row if it can be reused, or why it cannot (module docstring)."""
    run_dir = Path(out) / task.relpath
    try:
        record = _read_json(run_dir / RESULT_FILE)
    except FileNotFoundError:
        return Recorded(None)
    except ValueError as exc:
        return Recorded(None, str(exc))
    if not isinstance(record, dict) or "task_id" not in record:
        return Recorded(None, "result.json has no task id")
    if record["task_id"] != task.task_id:
        return Recorded(None)  # another configuration's run: replaced, not damaged
    row = record.get("row")
    expected = _row(task)
    if not isinstance(row, dict) or any(
        row.get(key) != expected.get(key)
        for key in ("scenario", "method", "controller", "seed", "variant")
    ):
        return Recorded(None, "result.json's row does not describe this task")
    status = row.get("status")
    if status not in STATUSES:
        return Recorded(None, f"result.json's row has status {status!r}")
    if status == "error":
        return Recorded(row)
    if status == "timeout" and record.get("max_wall_time") != task.max_wall_time:
        return Recorded(None)  # stopped by another limit: run again under this one
    damage = _files_damage(record, row, run_dir, task)
    return Recorded(None, damage) if damage else Recorded(row)


def load_result(task: Task, out: str | Path) -> dict[str, Any] | None:
    """The recorded row of a complete task, or ``None`` if it must run (again)."""
    return inspect_result(task, out).row


def lost_row(task: Task, exc: BaseException) -> dict[str, Any]:
    """The row of a task the execution engine lost (not persisted: a rerun retries it)."""
    row = _row(task)
    row["status"] = "error"
    row["error"] = " ".join(f"not run by the engine: {type(exc).__name__}: {exc}".split())
    return row


def default_workers() -> int:
    """Worker count when none is given: every CPU if Dask is installed, else 1."""
    try:
        import distributed  # noqa: F401
    except ImportError:
        return 1
    return max(1, os.cpu_count() or 1)


def execute(
    tasks: Iterable[Task],
    out: str | Path,
    *,
    workers: int = 1,
    scheduler: str | None = None,
    on_done: Callable[[Task, dict[str, Any]], None] | None = None,
) -> dict[str, dict[str, Any]]:
    """Run ``tasks`` and return their rows by task id.

    Args:
        tasks: Tasks to run (complete ones should be filtered out before).
        out: The sweep's output folder (absolute on a remote cluster's shared file system).
        workers: 1 runs in this process; more start a local Dask cluster.
        scheduler: Address of an existing Dask scheduler; overrides ``workers``.
        on_done: Called after each task with its row (progress bars).

    Raises:
        SweepError: for ``workers < 1`` or when Dask is needed but not installed.
    """
    tasks = list(tasks)
    if workers < 1:
        raise SweepError(f"workers must be >= 1, got {workers}")
    rows: dict[str, dict[str, Any]] = {}
    if not tasks:
        return rows
    if scheduler is None and workers == 1:
        for task in tasks:
            rows[task.task_id] = execute_task(task, out)
            if on_done is not None:
                on_done(task, rows[task.task_id])
        return rows
    try:
        from distributed import Client, LocalCluster, as_completed
    except ImportError as exc:
        raise SweepError(
            "parallel sweeps need Dask: pip install 'formula-mpc[dist]' (or use --workers 1)"
        ) from exc
    out = str(Path(out).resolve())
    if scheduler is not None:
        client = Client(scheduler)
        cluster = None
    else:
        cluster = LocalCluster(
            n_workers=min(workers, len(tasks)),
            threads_per_worker=1,
            processes=True,
            dashboard_address=None,
        )
        client = Client(cluster)
    try:
        # largest teams first (longest runs first shortens the makespan); order of the
        # results does not depend on it
        futures = {
            client.submit(
                execute_task,
                task,
                out,
                key=f"{task.method.label}-{task.task_id}",
                priority=task.n_robots,
            ): task
            for task in tasks
        }
        for future in as_completed(futures):
            task = futures[future]
            try:
                row = future.result()
            except Exception as exc:  # the engine lost the task, not the run's own error
                row = lost_row(task, exc)
            rows[task.task_id] = row
            if on_done is not None:
                on_done(task, row)
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
    return rows


@dataclass(frozen=True)
class SweepOutcome:
    """What :func:`run_sweep` did.

    Attributes:
        plan: The planned tasks and skipped items.
        rows: One row per task, in plan order.
        reused: Tasks found complete and skipped.
        ran: Tasks run now.
        damaged: ``"<run folder>: <what was wrong>"`` for each finished run that was
            found damaged and ran again.
    """

    plan: Plan
    rows: tuple[dict[str, Any], ...]
    reused: int
    ran: int
    damaged: tuple[str, ...] = ()


def run_sweep(
    preset: Preset,
    out: str | Path,
    *,
    workers: int = 1,
    scheduler: str | None = None,
    progress: bool = True,
    retry_errors: bool = False,
    max_wall_time: float | None = None,
) -> SweepOutcome:
    """Run every incomplete task of ``preset`` and collect every task's row.

    Args:
        preset: What to run.
        out: Output folder; task folders go under ``out/runs``.
        workers: 1 runs serially in this process; more use a local Dask cluster.
        scheduler: Address of an existing Dask scheduler (``tcp://HOST:PORT``).
        progress: Show a progress bar over runs.
        retry_errors: Also rerun tasks whose recorded status is ``error`` or ``timeout``.
        max_wall_time: Wall-clock limit of each task [s]; ``None``: none.

    Returns:
        The plan, the rows in plan order, how many tasks were reused and run, and the
        damaged runs that ran again.
    """
    out = Path(out)
    the_plan = plan(preset)
    if max_wall_time is not None:
        the_plan = replace(
            the_plan, tasks=tuple(replace(t, max_wall_time=max_wall_time) for t in the_plan.tasks)
        )
    done: dict[str, dict[str, Any]] = {}
    todo: list[Task] = []
    damaged: list[str] = []
    for task in the_plan.tasks:
        recorded = inspect_result(task, out)
        row = recorded.row
        if recorded.damage is not None:
            damaged.append(f"{task.relpath.as_posix()}: {recorded.damage}")
        if row is None or (retry_errors and row.get("status") != "ok"):
            todo.append(task)
        else:
            done[task.task_id] = row
    bar = tqdm(
        total=len(the_plan.tasks),
        initial=len(done),
        desc="reproduce",
        unit="run",
        disable=not progress,
    )
    errors = 0

    def tick(task: Task, row: dict[str, Any]) -> None:
        nonlocal errors
        errors += row.get("status") != "ok"
        where = task.scenario if task.variant is None else f"{task.scenario} {task.variant.label}"
        bar.set_postfix_str(f"{where} {task.method.label} seed {task.seed}; {errors} err")
        bar.update()

    try:
        done.update(execute(todo, out, workers=workers, scheduler=scheduler, on_done=tick))
    finally:
        bar.close()
    rows = tuple(done[task.task_id] for task in the_plan.tasks)
    return SweepOutcome(
        plan=the_plan,
        rows=rows,
        reused=len(the_plan.tasks) - len(todo),
        ran=len(todo),
        damaged=tuple(damaged),
    )
