"""What a sweep runs: its tasks, each one run ``(scenario, variant, method, seed)``.

:func:`plan` turns a :class:`~.presets.Preset` into its task list: the Table I scenarios
(group :data:`TEAM`), the deadlock scenarios (:data:`DEADLOCK`), and, for a preset with a
:class:`~.fault_levels.FaultGrid`, every cell of the grid (:data:`FAULTS`): the factor's
scenario with one level applied (:class:`~.fault_levels.Variant`; the fault-free scenario
once, shared by the factors on it), each method with its robust margin
(:meth:`~.fault_levels.FaultGrid.method_params`). A task is a pure description; running it
is :mod:`formula_mpc.experiments.sweep`'s.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, replace
from pathlib import Path

from formula_mpc import controllers
from formula_mpc._version import __version__
from formula_mpc.barriers.weights_file import sha256_file
from formula_mpc.experiments.fault_levels import Variant
from formula_mpc.experiments.presets import MethodSpec, Preset
from formula_mpc.scenarios import Scenario, ScenarioError, read_scenario

TEAM = "team"
"""Task group of the Table I scenarios."""
DEADLOCK = "deadlock"
"""Task group of the deadlock scenarios."""
FAULTS = "faults"
"""Task group of a fault grid's cells."""


@dataclass(frozen=True)
class Task:
    """One run of a sweep.

    Attributes:
        scenario: Registered scenario name.
        method: The method and its parameter overrides.
        seed: Layout seed.
        group: :data:`TEAM` (Table I), :data:`DEADLOCK` or :data:`FAULTS`.
        followers: Number of followers in the scenario.
        n_robots: Number of robots in the scenario.
        duration: Simulated time override [s]; ``None`` keeps the scenario's.
        plots: Also write the run's PNG figures.
        max_wall_time: Wall-clock limit of the run [s]; ``None``: none. Not part of
            :attr:`task_id` (module docstring of :mod:`~.sweep`).
        moving: The scenario has moving obstacles, so the run folder holds
            ``obstacles.csv`` (checked before a finished run is reused).
        variant: The fault level applied to the scenario; ``None``: the scenario as
            registered.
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
    moving: bool = False
    variant: Variant | None = None

    @property
    def relpath(self) -> Path:
        """Run folder relative to the sweep's output folder:
        ``runs/<scenario>[/<variant>]/<method>/seed-<k>``; a fault grid's fault-free level
        has the variant ``fault-free``, apart from the same scenario's Table I runs (whose
        parameters differ: the grid writes its margin)."""
        scenario = Path("runs") / self.scenario
        if self.variant is not None:
            scenario = scenario / self.variant.label
        elif self.group == FAULTS:
            scenario = scenario / "fault-free"
        return scenario / self.method.label / f"seed-{self.seed}"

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
        if self.variant is not None:
            identity["variant"] = {"parameter": self.variant.parameter, "level": self.variant.level}
        weights = _learned_weights(self.method)
        if weights is not None:
            identity["barrier_sha256"] = weights
        text = json.dumps(identity, sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(text.encode()).hexdigest()[:16]

    def scenario_of(self, scenario: Scenario) -> Scenario:
        """The resolved registered ``scenario`` as this task runs it: the duration
        override and the variant applied."""
        if self.variant is not None:
            scenario = self.variant.apply(scenario)
        return with_duration(scenario, self.duration)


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


def _cells(preset: Preset) -> list[tuple[str, str, Variant | None, tuple[MethodSpec, ...], int]]:
    """``(group, scenario, variant, methods, seeds)`` of every cell of ``preset``."""
    cells: list[tuple[str, str, Variant | None, tuple[MethodSpec, ...], int]] = []
    cells += [(TEAM, name, None, preset.methods, preset.seeds) for name in preset.scenarios]
    cells += [
        (DEADLOCK, name, None, preset.deadlock_methods, preset.deadlock_seeds)
        for name in preset.deadlock_scenarios
    ]
    grid = preset.fault_grid
    if grid is not None:
        for name, variant in grid.cells():
            methods = tuple(
                replace(m, params=grid.method_params(m.controller, m.params, variant))
                for m in preset.methods
            )
            cells.append((FAULTS, name, variant, methods, preset.seeds))
    return cells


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
    for group, name, variant, methods, n_seeds in _cells(preset):
        if name in missing_scenarios:
            continue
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
                    moving=scenario.moving(),
                    variant=variant,
                )
                for seed in seeds
            )
    return Plan(tuple(tasks), tuple(skipped), tuple(missing_methods), tuple(missing_scenarios))


def with_duration(scenario: Scenario, duration: float | None) -> Scenario:
    """``scenario`` with its simulated time replaced (validated again) [s]."""
    if duration is None:
        return scenario
    return Scenario.model_validate({**scenario.model_dump(), "duration": float(duration)})


__all__ = ["DEADLOCK", "FAULTS", "TEAM", "Plan", "Task", "plan", "with_duration"]
