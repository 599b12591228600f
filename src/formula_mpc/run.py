"""One simulation run from a scenario and a method name to the run folder (``formula run``)."""

from __future__ import annotations

import dataclasses
import math
import time
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from formula_mpc.config import MPCConfig
from formula_mpc.controllers import make_controller
from formula_mpc.errors import InputError
from formula_mpc.metrics import compute_metrics
from formula_mpc.run_output import output_dir, write_run
from formula_mpc.scenarios import Scenario, load_scenario, record_status
from formula_mpc.scenarios.record import RecordCheck
from formula_mpc.simulate import Trajectory, simulate

DEFAULT_CONTROLLER = "clf-cbf-qp"


@dataclass(frozen=True)
class RunResult:
    """What one run produced.

    Attributes:
        scenario: The resolved scenario.
        controller: Name of the method that ran.
        trajectory: The recorded trajectory.
        metrics: The contents of ``metrics.json``.
        paths: Written files by name (empty when nothing was written).
    """

    scenario: Scenario
    controller: str
    trajectory: Trajectory
    metrics: dict[str, Any]
    paths: dict[str, Path]

    @property
    def timed_out(self) -> bool:
        """Whether the wall-clock limit ended the run (``metrics["timed_out"]``)."""
        return bool(self.metrics.get("timed_out", False))


def run(
    scenario: str | Path | Scenario,
    controller: str | None = None,
    *,
    seed: int | None = None,
    out: str | Path | None = None,
    params: dict[str, Any] | None = None,
    overrides: dict[str, dict[str, Any]] | None = None,
    plots: bool = True,
    progress: bool = False,
    max_wall_time: float | None = None,
    allow_edited: bool = False,
) -> RunResult:
    """Simulate ``controller`` on ``scenario`` and write the run folder.

    Args:
        scenario: A registered name, a YAML path, or a resolved scenario.
        controller: A registered method name (see ``formula_mpc.controllers``); ``None``
            replays the method recorded in the scenario (a run's ``scenario.yaml``), or
            uses ``clf-cbf-qp``.
        seed: Layout seed for generated scenarios (default 0).
        out: Run folder; nothing is written when ``None``.
        params: Overrides of the method's configuration; ``None`` takes the recorded
            parameters when the recorded method is the one that runs.
        overrides: Fields set on top of the parameters (given or replayed), by group:
            ``{"deadlock": {"enabled": False}}`` is ``formula run --no-deadlock``.
        plots: Also write ``trajectory.png`` and ``formation_error.png``.
        progress: Show a progress bar.
        max_wall_time: Wall-clock limit of the run from this call, checked before each
            step: past it no new step starts, and the steps so far are written with
            ``timed_out: true`` in the metrics (``None``: no limit) [s].
        allow_edited: Replay a run record whose digest does not match (edited or
            damaged); the run is marked: ``edited_record: true`` in ``metrics.json`` and
            ``record.edited_from`` (the digest the record claimed) in ``scenario.yaml``.

    Returns:
        The scenario, trajectory, metrics and written paths.

    Raises:
        InputError: for a ``max_wall_time`` that is not a positive finite number.
    """
    deadline = None if max_wall_time is None else time.monotonic() + wall_limit(max_wall_time)
    edited: RecordCheck | None = None
    if isinstance(scenario, Scenario):
        resolved = scenario
    else:
        resolved = load_scenario(scenario, seed=seed, allow_edited=allow_edited)
        if allow_edited:
            check = record_status(scenario)
            edited = check if check.edited else None
    if edited is not None:
        warnings.warn(
            "replaying an edited or damaged run record (--allow-edited); the run is marked "
            "edited_record in metrics.json",
            UserWarning,
            stacklevel=2,
        )
    recorded = resolved.controller
    if controller is None:
        controller = recorded.name if recorded is not None else DEFAULT_CONTROLLER
    if params is None:
        replay = recorded is not None and recorded.name == controller
        params = _replayed(recorded.params) if recorded is not None and replay else {}
    params = _overridden(params, overrides or {})
    method = make_controller(controller, resolved.robot_params(), resolved.sim_config(), params)
    folder = None if out is None else output_dir(out)  # refused before simulating, not after
    trajectory = simulate(resolved, method, progress=progress, deadline=deadline)
    parameters = method.parameters()
    metrics = compute_metrics(trajectory, resolved, parameters)
    warn_fallbacks(metrics)
    record: dict[str, Any] = {}
    if edited is not None:
        metrics["edited_record"] = True
        record["edited_from"] = edited.claimed or "none"
    paths: dict[str, Path] = {}
    if folder is not None:
        if plots:
            from formula_mpc.viz import save_run_plots

            title = f"{resolved.name} / {controller} / seed {resolved.seed}"
            paths.update(save_run_plots(trajectory, resolved, folder, title=title))
        paths.update(
            write_run(folder, resolved, controller, parameters, trajectory, metrics, record)
        )
    return RunResult(
        scenario=resolved,
        controller=controller,
        trajectory=trajectory,
        metrics=metrics,
        paths=paths,
    )


def wall_limit(seconds: float) -> float:
    """A wall-clock limit, checked: a positive finite number of seconds [s].

    Raises:
        InputError: (one line) otherwise.
    """
    try:
        value = float(seconds)
    except (TypeError, ValueError):
        raise InputError(f"--max-wall-time: expected seconds, got {seconds!r}") from None
    if not math.isfinite(value) or value <= 0.0:
        raise InputError(
            f"--max-wall-time: must be a positive finite number of seconds, got {value}"
        )
    return value


def warn_fallbacks(metrics: dict[str, Any]) -> None:
    """Warn once per run when a learned barrier left circles to the analytic one."""
    count = metrics.get("barrier_fallbacks", 0)
    if count:
        warnings.warn(
            f"the learned barrier left {count} (step, robot, circle) evaluations outside its "
            "certified domain to the analytic barrier (barrier_fallbacks in metrics.json; "
            "docs/neural_cbf.md)",
            UserWarning,
            stacklevel=3,
        )


def _overridden(params: dict[str, Any], overrides: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """``params`` with the fields of ``overrides`` set, group by group.

    Raises:
        InputError: when a group to override is not a mapping.
    """
    merged = dict(params)
    for group, fields in overrides.items():
        current = merged.get(group, {})
        if not isinstance(current, dict):
            raise InputError(
                f"parameters: {group} must be a mapping of fields, got {type(current).__name__}"
            )
        merged[group] = {**current, **fields}
    return merged


RECORDED_BEFORE = {"restart_cost": None}
"""``MPCConfig`` fields that older records lack, at the value they had then: a record
without ``restart_cost`` was run without cold restarts."""


def _replayed(params: dict[str, Any]) -> dict[str, Any]:
    """A recorded run's parameters, for its replay. Records from versions that named the
    fast solver's arithmetic (``mpc.kernels``) replay with that key dropped: the
    arithmetic is an implementation detail, not part of the method. A whole ``MPCConfig``
    record (MPC-CLF, FORMULA) that lacks only fields of ``RECORDED_BEFORE`` predates them
    and takes their value of its time, not today's default."""
    mpc = params.get("mpc")
    if not isinstance(mpc, dict):
        return params
    mpc = {k: v for k, v in mpc.items() if k != "kernels"}
    missing = {f.name for f in dataclasses.fields(MPCConfig)} - mpc.keys()
    if missing and missing <= RECORDED_BEFORE.keys():
        mpc = {**{k: RECORDED_BEFORE[k] for k in missing}, **mpc}
    return {**params, "mpc": mpc}
