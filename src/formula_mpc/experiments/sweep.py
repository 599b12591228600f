"""The sweep: a task list of (scenario, method, seed) runs, executed serially or on Dask.

Each task writes its run folder ``OUT/runs/<scenario>/<method>/seed-<k>/`` through
:func:`formula_mpc.run.run` (``metrics.json`` last) and then its result row, atomically,
as ``result.json`` in the same folder. ``result.json`` is the task's completion marker:
it carries the task's identity hash (package version, scenario, registry name,
parameters, seed, duration), so a rerun of the same command skips every task whose
``result.json`` matches and redoes every other one from an empty folder. Killing the
sweep at any point and rerunning it therefore gives the same ``results.csv`` as an
uninterrupted run.

A finished record is checked before it is reused (:func:`inspect_result`): its row must
describe the task and hold every key of the folder's ``metrics.json`` with the same value,
and ``scenario.yaml``, ``trajectory.csv`` and ``metrics.json`` must match the sha256
digests ``result.json`` recorded when they were written. A damaged folder (a file
missing, truncated or edited, a gutted row) is rerun, and the sweep reports it.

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

import hashlib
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

from formula_mpc import controllers
from formula_mpc._version import __version__
from formula_mpc.barriers.weights_file import sha256_file
from formula_mpc.errors import InputError
from formula_mpc.experiments.presets import MethodSpec, Preset
from formula_mpc.experiments.results import TASK_COLUMNS
from formula_mpc.run_output import read_trajectory_csv, write_atomic
from formula_mpc.scenarios import Scenario, ScenarioError, load_scenario, read_scenario

RESULT_FILE = "result.json"
"""Name of a task's completion marker inside its run folder."""
RESULT_SCHEMA = 2
"""Version of the ``result.json`` layout (2 adds the files' digests and the time limit)."""
RUN_FILES = ("scenario.yaml", "trajectory.csv", "metrics.json")
"""The contract files of a run folder whose digests ``result.json`` records."""
STATUSES = ("ok", "error", "timeout")
"""A result row's ``status``: finished, raised, or stopped by its wall-clock limit."""
TEAM = "team"
"""Task group of the Table I scenarios."""
DEADLOCK = "deadlock"
"""Task group of the deadlock scenarios."""


class SweepError(InputError):
    """A sweep that cannot start (bad workers, Dask missing); the message is one line."""


@dataclass(frozen=True)
class Task:
    """One run of a sweep.

    Attributes:
        scenario: Registered scenario name.
        method: The method and its parameter overrides.
        seed: Layout seed.
        group: :data:`TEAM` (Table I) or :data:`DEADLOCK`.
        followers: Number of followers in the scenario.
        n_robots: Number of robots in the scenario.
        duration: Simulated time override [s]; ``None`` keeps the scenario's.
        plots: Also write the run's PNG figures.
        max_wall_time: Wall-clock limit of the run [s]; ``None``: none. Not part of
            :attr:`task_id` (module docstring).
    """

    scenario: str
    method: MethodSpec
    seed: int
    group: str
    followers: int
    n_robots: int
    duration: float | None = None
    plots: bool = False
    max_wall_time: float | None = None

    @property
    def relpath(self) -> Path:
        """Run folder relative to the sweep's output folder."""
        return Path("runs") / self.scenario / self.method.label / f"seed-{self.seed}"

    @property
    def task_id(self) -> str:
        """Hash of everything that determines the run's result (not ``plots`` nor
        ``max_wall_time``).

        The package version is part of it: results of another release are not reused.
        """
        identity = {
            "version": __version__,
            "scenario": self.scenario,
            "label": self.method.label,
            "controller": self.method.controller,
            "params": self.method.params,
            "seed": self.seed,
            "duration": self.duration,
        }
        weights = _learned_weights(self.method)
        if weights is not None:
            identity["barrier_sha256"] = weights
        text = json.dumps(identity, sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(text.encode()).hexdigest()[:16]


def _learned_weights(method: MethodSpec) -> str | None:
    """sha256 of the learned barrier's weights file a FORMULA method will load (``None``
    for every other method): part of a task's identity, so that a sweep resumed after
    retraining does not reuse runs made with other weights."""
    if method.controller != "formula":
        return None
    choice = method.params.get("barrier") or {}
    if choice.get("kind", "neural") != "neural":
        return None
    from formula_mpc.barriers.certified import weights_path

    path = weights_path(choice.get("weights"))
    return sha256_file(path) if path.is_file() else f"missing:{path}"


@dataclass(frozen=True)
class Plan:
    """The tasks of a preset and what was left out.

    Attributes:
        tasks: Every task, in table order (scenario, method, seed).
        skipped: One message per method or scenario that is not registered yet.
        missing_methods: Labels of the methods that were skipped.
        missing_scenarios: Names of the scenarios that were skipped.
    """

    tasks: tuple[Task, ...]
    skipped: tuple[str, ...]
    missing_methods: tuple[str, ...]
    missing_scenarios: tuple[str, ...]


def plan(preset: Preset) -> Plan:
    """The task list of ``preset``; unregistered methods and scenarios are skipped.

    Args:
        preset: What to run.

    Returns:
        The tasks in a fixed order and a message for everything skipped.
    """
    registered = set(controllers.CONTROLLERS)
    skipped: list[str] = []
    missing_methods: list[str] = []
    missing_scenarios: list[str] = []
    tasks: list[Task] = []
    for m in (*preset.methods, *preset.deadlock_methods):
        if m.controller not in registered and m.label not in missing_methods:
            missing_methods.append(m.label)
            skipped.append(
                f"method {m.label!r} skipped: controller {m.controller!r} is not registered "
                f"(registered: {', '.join(sorted(registered))})"
            )
    groups = (
        (TEAM, preset.scenarios, preset.methods, preset.seeds),
        (DEADLOCK, preset.deadlock_scenarios, preset.deadlock_methods, preset.deadlock_seeds),
    )
    for group, names, methods, n_seeds in groups:
        for name in names:
            try:
                scenario = read_scenario(name)
            except ScenarioError as exc:
                missing_scenarios.append(name)
                skipped.append(f"scenario {name!r} skipped: {exc}")
                continue
            followers = scenario.roles().count("follower")
            seeded = scenario.layout is not None or scenario.perturbation is not None
            count = n_seeds if seeded else 1
            seeds = range(preset.first_seed, preset.first_seed + count)
            for m in methods:
                if m.label in missing_methods:
                    continue
                tasks.extend(
                    Task(
                        scenario=name,
                        method=m,
                        seed=seed,
                        group=group,
                        followers=followers,
                        n_robots=scenario.n_robots,
                        duration=preset.duration,
                        plots=seed == preset.plot_seed,
                    )
                    for seed in seeds
                )
    return Plan(tuple(tasks), tuple(skipped), tuple(missing_methods), tuple(missing_scenarios))


def with_duration(scenario: Scenario, duration: float | None) -> Scenario:
    """``scenario`` with its simulated time replaced (validated again) [s]."""
    if duration is None:
        return scenario
    return Scenario.model_validate({**scenario.model_dump(), "duration": float(duration)})


def _row(task: Task) -> dict[str, Any]:
    return {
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
        scenario = with_duration(load_scenario(task.scenario, seed=task.seed), task.duration)
        result = run(
            scenario,
            task.method.controller,
            out=run_dir,
            params=json.loads(json.dumps(task.method.params)),
            plots=task.plots,
            max_wall_time=task.max_wall_time,
        )
        row.update({k: v for k, v in result.metrics.items() if k not in row})
        files = {name: sha256_file(run_dir / name) for name in RUN_FILES}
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


def _files_damage(record: dict[str, Any], row: dict[str, Any], run_dir: Path) -> str | None:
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
    if record.get("schema", 1) >= 2:
        if not isinstance(files, dict) or set(files) != set(RUN_FILES):
            return "result.json lacks the files' digests"
        for name in RUN_FILES:
            try:
                digest = sha256_file(run_dir / name)
            except OSError:
                return f"{name} is missing"
            if digest != files[name]:
                return f"{name} does not match its digest"
        return None
    try:  # an older record, without digests: the trajectory must read back whole
        trajectory = read_trajectory_csv(run_dir / "trajectory.csv")
    except (OSError, ValueError, IndexError):
        return "trajectory.csv is missing or unreadable"
    if trajectory.n_steps != row.get("steps") or not (run_dir / "scenario.yaml").is_file():
        return "trajectory.csv does not have the recorded steps"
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
        row.get(key) != expected[key] for key in ("scenario", "method", "controller", "seed")
    ):
        return Recorded(None, "result.json's row does not describe this task")
    status = row.get("status")
    if status not in STATUSES:
        return Recorded(None, f"result.json's row has status {status!r}")
    if status == "error":
        return Recorded(row)
    if status == "timeout" and record.get("max_wall_time") != task.max_wall_time:
        return Recorded(None)  # stopped by another limit: run again under this one
    damage = _files_damage(record, row, run_dir)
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
        bar.set_postfix_str(f"{task.scenario} {task.method.label} seed {task.seed}; {errors} err")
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
