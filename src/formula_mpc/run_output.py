"""The run output contract (SPEC.md): ``scenario.yaml``, ``trajectory.csv``, ``metrics.json``.

Every file is written atomically (a temporary file in the same folder, then
``os.replace``), and ``metrics.json`` is written last, so a folder that has it is
complete and an interrupted run never leaves a half-written file that looks finished.

``trajectory.csv`` has one row per robot per recorded state, time-major, with columns::

    t, robot, role, px, py, theta, v, a, omega, a_nominal, omega_nominal,
    filter_status, control_time_ms, barrier_fallbacks

``a, omega`` are the inputs applied from ``t`` to ``t + dt``; the final state of each robot
has no input and its input columns are empty. ``filter_status`` is the integer code of
:class:`formula_mpc.controllers.base.FilterStatus` (0 none, 1 inactive, 2 active,
3 infeasible). ``barrier_fallbacks`` counts the circles the robot's learned barrier left
to the analytic one at that step (outside its certified domain; 0 for every other
barrier); files written before it existed lack the column and read back as zeros. Floats
are written with 17 significant digits, so reading the file back
reproduces the arrays bit for bit.

A run with moving obstacles also writes ``obstacles.csv`` (before ``metrics.json``), one
row per obstacle per recorded state, time-major, every obstacle (static ones too)::

    t, obstacle, x, y, r

with ``obstacle`` the index in ``scenario.yaml``'s ``obstacles``; the metrics of such a
run are measured against these positions. A run without moving obstacles has no
``obstacles.csv``: its obstacles are ``scenario.yaml``'s.
"""

from __future__ import annotations

import csv
import functools
import io
import json
import os
import tempfile
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from formula_mpc._version import __version__
from formula_mpc.errors import InputError
from formula_mpc.scenarios.record import record_yaml
from formula_mpc.simulate import Trajectory

if TYPE_CHECKING:
    from formula_mpc.scenarios import Scenario

CSV_COLUMNS = (
    "t",
    "robot",
    "role",
    "px",
    "py",
    "theta",
    "v",
    "a",
    "omega",
    "a_nominal",
    "omega_nominal",
    "filter_status",
    "control_time_ms",
    "barrier_fallbacks",
)
OBSTACLE_COLUMNS = ("t", "obstacle", "x", "y", "r")
"""Columns of ``obstacles.csv`` (a run with moving obstacles)."""
REQUIRED_COLUMNS = CSV_COLUMNS[:-1]
"""The columns every readable ``trajectory.csv`` has (``barrier_fallbacks`` came later)."""


def output_dir(path: str | Path, what: str = "--out") -> Path:
    """An output folder, checked before any work is done: created if missing.

    Raises:
        InputError: (one line) for an empty path, a path that is a file or lies under
            one, or a folder that cannot be created or written.
    """
    text = str(path)
    if not text.strip():
        raise InputError(f"{what}: the output folder must not be empty")
    folder = Path(text)
    if folder.exists() and not folder.is_dir():
        raise InputError(f"{what}: {folder} exists and is not a folder")
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(f"{what}: cannot create {folder} ({exc.strerror or exc})") from None
    if not os.access(folder, os.W_OK | os.X_OK):
        raise InputError(f"{what}: {folder} is not writable")
    return folder


@functools.cache
def _umask() -> int:
    """The process's file-mode creation mask, read once (reading it means setting it)."""
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def write_atomic(path: Path, text: str | bytes) -> None:
    """Write ``text`` to ``path`` through a temporary file and a rename.

    The file gets the mode an ordinary ``open`` would give it (``0o666`` less the umask,
    0644 under the usual 022), not the temporary file's private 0600.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    data = text.encode() if isinstance(text, str) else text
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        os.fchmod(fd, 0o666 & ~_umask())
        with os.fdopen(fd, "wb") as handle:
            handle.write(data)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _num(value: float) -> str:
    return format(float(value), ".17g")


def trajectory_to_csv(trajectory: Trajectory, roles: tuple[str, ...]) -> str:
    """Render a trajectory in the ``trajectory.csv`` format."""
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(CSV_COLUMNS)
    n_steps = trajectory.n_steps
    fallbacks = trajectory.fallbacks()
    for k, t in enumerate(trajectory.times):
        for i, role in enumerate(roles):
            x = trajectory.states[k, i]
            row = [_num(t), i, role, *(_num(value) for value in x)]
            if k < n_steps:
                row += [
                    *(_num(value) for value in trajectory.inputs[k, i]),
                    *(_num(value) for value in trajectory.nominal_inputs[k, i]),
                    int(trajectory.filter_status[k, i]),
                    _num(trajectory.control_time[k, i] * 1e3),
                    int(fallbacks[k, i]),
                ]
            else:
                row += ["", "", "", "", "", "", ""]
            writer.writerow(row)
    return buffer.getvalue()


def obstacles_to_csv(times: np.ndarray, obstacles: np.ndarray) -> str:
    """Render obstacles at every state, shape ``(T + 1, M, 3)``, as ``obstacles.csv``."""
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(OBSTACLE_COLUMNS)
    for k, t in enumerate(times):
        for j, (x, y, r) in enumerate(obstacles[k]):
            writer.writerow([_num(t), j, _num(x), _num(y), _num(r)])
    return buffer.getvalue()


def read_obstacles_csv(path: Path, n_states: int) -> np.ndarray:
    """Read ``obstacles.csv`` back, shape ``(T + 1, M, 3)`` with ``T + 1 = n_states``.

    Raises:
        ValueError: if the header or the row layout does not match.
    """
    with open(path, newline="") as handle:
        reader = csv.reader(handle)
        header = tuple(next(reader, ()))
        if header != OBSTACLE_COLUMNS:
            raise ValueError(f"{path}: header {header} is not {OBSTACLE_COLUMNS}")
        rows = list(reader)
    if n_states <= 0 or len(rows) % n_states:
        raise ValueError(f"{path}: {len(rows)} rows do not split into {n_states} states")
    if any(len(row) != len(OBSTACLE_COLUMNS) for row in rows):
        raise ValueError(f"{path}: a row does not have {len(OBSTACLE_COLUMNS)} columns")
    table = np.array([[float(v) for v in row[2:5]] for row in rows], dtype=float)
    return table.reshape(n_states, len(rows) // n_states, 3)


def read_trajectory_csv(path: Path) -> Trajectory:
    """Read a ``trajectory.csv`` back into a :class:`Trajectory` (without extras).

    Raises:
        ValueError: if the header or the row layout does not match the contract.
    """
    with open(path, newline="") as handle:
        reader = csv.reader(handle)
        header = tuple(next(reader, ()))
        if header[: len(REQUIRED_COLUMNS)] != REQUIRED_COLUMNS:
            raise ValueError(f"{path}: header {header} does not start with {REQUIRED_COLUMNS}")
        with_fallbacks = header[: len(CSV_COLUMNS)] == CSV_COLUMNS
        rows = list(reader)
    width = len(CSV_COLUMNS) if with_fallbacks else len(REQUIRED_COLUMNS)
    short = next((k for k, row in enumerate(rows) if len(row) < width), None)
    if short is not None:
        raise ValueError(f"{path}: row {short + 2} has {len(rows[short])} of {width} columns")
    robots = sorted({int(row[1]) for row in rows})
    n = len(robots)
    if n == 0 or len(rows) % n:
        raise ValueError(f"{path}: {len(rows)} rows do not split into {n} robots")
    n_states = len(rows) // n
    table = np.array([[float(v) if v != "" else np.nan for v in row[3:13]] for row in rows])
    table = table.reshape(n_states, n, 10)
    times = np.array([float(rows[k * n][0]) for k in range(n_states)])
    fallbacks = None
    if with_fallbacks:
        counts = [int(row[13]) if row[13] != "" else 0 for row in rows]
        fallbacks = np.array(counts, dtype=np.int64).reshape(n_states, n)[:-1].copy()
    return Trajectory(
        times=times,
        states=table[:, :, 0:4].copy(),
        inputs=table[:-1, :, 4:6].copy(),
        nominal_inputs=table[:-1, :, 6:8].copy(),
        filter_status=table[:-1, :, 8].astype(np.int8),
        control_time=table[:-1, :, 9] * 1e-3,
        barrier_fallbacks=fallbacks,
    )


def scenario_document(
    scenario: Scenario, controller_name: str, controller_params: dict[str, Any]
) -> dict[str, Any]:
    """The fully resolved scenario plus the controller and every parameter value."""
    document = scenario.to_yaml_dict()
    document["controller"] = {"name": controller_name, "params": controller_params}
    return document


def write_run(
    out_dir: Path,
    scenario: Scenario,
    controller_name: str,
    controller_params: dict[str, Any],
    trajectory: Trajectory,
    metrics: dict[str, Any],
    record: dict[str, Any] | None = None,
) -> dict[str, Path]:
    """Write the three contract files of one run; ``metrics.json`` last.

    ``scenario.yaml`` is a run record (:mod:`formula_mpc.scenarios.record`): a ``record``
    header with the package version, ``record`` (extra header entries, e.g.
    ``edited_from``) and the digest of the content.

    Returns:
        The written paths by file name.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "metrics.json").unlink(missing_ok=True)  # the folder is incomplete again
    (out_dir / "obstacles.csv").unlink(missing_ok=True)  # only a moving run has one
    paths = {
        "scenario.yaml": out_dir / "scenario.yaml",
        "trajectory.csv": out_dir / "trajectory.csv",
        "metrics.json": out_dir / "metrics.json",
    }
    document = scenario_document(scenario, controller_name, controller_params)
    header = {"version": __version__, **(record or {})}
    write_atomic(paths["scenario.yaml"], record_yaml(document, header))
    write_atomic(paths["trajectory.csv"], trajectory_to_csv(trajectory, scenario.roles()))
    if trajectory.obstacles is not None:
        paths["obstacles.csv"] = out_dir / "obstacles.csv"
        write_atomic(
            paths["obstacles.csv"], obstacles_to_csv(trajectory.times, trajectory.obstacles)
        )
    write_atomic(paths["metrics.json"], json.dumps(metrics, indent=2) + "\n")
    return paths


def read_run(run_dir: str | Path) -> tuple[Trajectory, Scenario]:
    """The trajectory and scenario of a run folder, for tools that draw or convert it.

    The folder needs ``scenario.yaml`` and ``trajectory.csv``; ``metrics.json`` is not
    needed (a run stopped before it still has both files, each written whole). The
    record's digest is not enforced: a tool that only reads the files may show an
    edited record.

    Raises:
        InputError: (one line) for a missing folder or file, a damaged file, or files
            that disagree on the number of robots.
    """
    from formula_mpc.scenarios import read_scenario_file

    folder = Path(run_dir)
    if not folder.is_dir():
        raise InputError(f"{folder}: no such run folder")
    for name in ("scenario.yaml", "trajectory.csv"):
        if not (folder / name).is_file():
            raise InputError(f"{folder}: no {name}, not a run folder")
    scenario = read_scenario_file(folder / "scenario.yaml", allow_edited=True)
    try:
        trajectory = read_trajectory_csv(folder / "trajectory.csv")
    except (ValueError, IndexError, UnicodeDecodeError, csv.Error) as exc:
        raise InputError(f"trajectory.csv is damaged: {exc}") from None
    except OSError as exc:
        raise InputError(f"trajectory.csv: cannot read: {exc.strerror or exc}") from None
    n_robots = trajectory.states.shape[1]
    if n_robots != scenario.n_robots:
        raise InputError(f"trajectory.csv has {n_robots} robots, scenario.yaml {scenario.n_robots}")
    if not np.isfinite(trajectory.states).all():
        raise InputError("trajectory.csv is damaged: a state is empty or not finite")
    if (folder / "obstacles.csv").is_file():
        try:
            moving = read_obstacles_csv(folder / "obstacles.csv", len(trajectory.times))
        except (ValueError, UnicodeDecodeError, csv.Error) as exc:
            raise InputError(f"obstacles.csv is damaged: {exc}") from None
        if moving.shape[1] != len(scenario.obstacles):
            raise InputError(
                f"obstacles.csv has {moving.shape[1]} obstacles, scenario.yaml "
                f"{len(scenario.obstacles)}"
            )
        trajectory = replace(trajectory, obstacles=moving)
    elif scenario.moving():
        raise InputError(f"{folder}: the scenario has moving obstacles but no obstacles.csv")
    return trajectory, scenario
