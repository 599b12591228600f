"""What a sweep runs: the methods as data and the named presets (``quick``, ``random``,
``full``, ``faults``).

A method of a sweep is a :class:`MethodSpec`: a label (the folder name and the table
row), the registry name it builds (:data:`formula_mpc.controllers.CONTROLLERS`) and
parameter overrides. A variant of a method is one more entry, not a code path; FORMULA
without its deadlock resolver is ``MethodSpec("formula-no-deadlock", "formula",
{"deadlock": {"enabled": False}})``. Methods and scenarios that are not registered yet
are skipped with a message when the sweep is planned, so a preset may name work that
other modules still have to deliver.

Example:
    >>> from formula_mpc.experiments import Preset
    >>> Preset.quick().seeds
    2
    >>> Preset.named("full").seeds
    100
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

from formula_mpc.experiments.fault_levels import FAULT_FACTORS, FaultGrid


@dataclass(frozen=True)
class MethodSpec:
    """One method of a sweep.

    Attributes:
        label: Name in folders, ``results.csv`` and tables (``[a-z0-9-]``).
        controller: Registered method it builds (``formula_mpc.controllers``).
        params: Parameter overrides by group, e.g. ``{"deadlock": {"enabled": False}}``.
        paper_name: The method's row name in the paper's Table I, if it has one.
    """

    label: str
    controller: str
    params: dict[str, Any] = field(default_factory=dict)
    paper_name: str | None = None

    def __post_init__(self) -> None:
        if not self.label or not all(c.isalnum() or c in "-_." for c in self.label):
            raise ValueError(f"MethodSpec.label {self.label!r}: use letters, digits and - _ .")
        if not isinstance(self.params, dict):
            raise ValueError(f"MethodSpec.params of {self.label!r} must be a dict")

    __hash__ = None  # type: ignore[assignment]  # params is a dict


APF = MethodSpec("apf", "apf", paper_name="APF")
MPC_CBF = MethodSpec("mpc-cbf", "mpc-cbf", paper_name="MPC-CBF")
CLF_CBF_QP = MethodSpec("clf-cbf-qp", "clf-cbf-qp", paper_name="CLF+CBF-QP")
FORMULA = MethodSpec("formula", "formula", paper_name="Proposed")
FORMULA_NO_DEADLOCK = MethodSpec("formula-no-deadlock", "formula", {"deadlock": {"enabled": False}})
FORMULA_ANALYTIC = MethodSpec("formula-analytic", "formula", {"barrier": {"kind": "analytic"}})
"""FORMULA with the analytic distance barrier in place of the learned one (ablation)."""

PAPER_OBJECTIVE: dict[str, Any] = {"safety": {"input_weight_omega": 1.0}}
"""The paper's safety-filter objective, the plain ``||u - u_hat||^2`` (IV-C): a turn-rate
deviation costs as much as an acceleration deviation. The default (tuned) objective makes
turning 1000x cheaper than braking (``BarrierFilterConfig.input_weight_omega``), so the
filter steers around an obstacle while the robot still has speed, instead of stopping."""
FORMULA_PAPER_OBJECTIVE = MethodSpec(
    "formula-paper-objective", "formula", PAPER_OBJECTIVE, paper_name="Proposed"
)
"""FORMULA with the paper's filter objective."""
CLF_CBF_QP_PAPER_OBJECTIVE = MethodSpec(
    "clf-cbf-qp-paper-objective", "clf-cbf-qp", PAPER_OBJECTIVE, paper_name="CLF+CBF-QP"
)
"""CLF+CBF-QP with the paper's filter objective."""

PAPER_METHODS = (APF, MPC_CBF, CLF_CBF_QP, FORMULA)
"""The four methods of the paper's Table I, in its row order (tuned filter objective)."""
TEAM_METHODS = (
    *PAPER_METHODS,
    FORMULA_ANALYTIC,
    CLF_CBF_QP_PAPER_OBJECTIVE,
    FORMULA_PAPER_OBJECTIVE,
)
"""The presets' team methods: the paper's four, FORMULA with the analytic barrier, and
the two filtered methods again with the paper's filter objective (MPC-CBF and APF have
no filter)."""
DEADLOCK_METHODS = (FORMULA, FORMULA_NO_DEADLOCK)
"""FORMULA with and without its deadlock resolver (paper IV-E, Fig. 8)."""
RANDOM_SCENARIOS = ("random-2", "random-4", "random-8")
"""Table I's random worlds like the paper's: 2, 4 and 8 followers among obstacles placed
anywhere, on the leader's path too, each world checked to be passable."""
CORRIDOR_SCENARIOS = ("paper-2", "paper-4", "paper-8")
"""The corridor family: 2, 4 and 8 followers in clutter around a free corridor on the
leader's path."""
TEAM_SCENARIOS = (*RANDOM_SCENARIOS, *CORRIDOR_SCENARIOS)
"""The Table I scenarios: both layout families."""
DEADLOCK_SCENARIOS = ("intersection", "head-on", "narrow-passage")
"""Scenarios built to provoke deadlock."""


@dataclass(frozen=True)
class Preset:
    """A named experiment: which scenarios, methods and seeds run, and how long.

    Every method sees exactly the same layouts: the layout of seed ``k`` is a function of
    the scenario and ``k`` only. A scenario without a seeded layout or perturbation is
    deterministic, so it runs once (seed ``first_seed``) whatever ``seeds`` says.

    Attributes:
        name: Preset name.
        seeds: Layout seeds per (team scenario, method) cell: ``first_seed`` onwards.
        scenarios: Team scenarios of Table I.
        methods: Methods run on every team scenario.
        deadlock_scenarios: Scenarios of the deadlock table and Fig. 8.
        deadlock_methods: Methods run on every deadlock scenario.
        deadlock_seeds: Seeds per deadlock cell (for deadlock scenarios with a seeded layout
            or perturbation; seed 0 is the exactly symmetric case).
        first_seed: The first layout seed.
        duration: Overrides every scenario's simulated time when set (short test sweeps)
            [s].
        plot_seed: Seed whose runs also write their PNG figures (``None``: none do).
        representative: ``(scenario, seed)`` of Fig. 7a/b.
        representative_methods: Method labels tried in order for Fig. 7a/b.
        ablation: Labels ``(method, variant)`` of ``ablation.md``, paired by layout
            (:mod:`formula_mpc.experiments.ablation`); ``None``: none.
        reference: Label of the method every other team method is compared with, layout
            by layout, in ``paired.md`` (:mod:`formula_mpc.experiments.paired`); a label
            that is not among ``methods`` writes no paired table.
        fault_grid: Factors and levels of a fault sweep, each (scenario, level) run with
            every method of ``methods`` (:mod:`formula_mpc.experiments.fault_levels`);
            ``None``: none.
    """

    name: str
    seeds: int
    scenarios: tuple[str, ...] = TEAM_SCENARIOS
    methods: tuple[MethodSpec, ...] = TEAM_METHODS
    deadlock_scenarios: tuple[str, ...] = DEADLOCK_SCENARIOS
    deadlock_methods: tuple[MethodSpec, ...] = DEADLOCK_METHODS
    deadlock_seeds: int = 1
    first_seed: int = 0
    duration: float | None = None
    plot_seed: int | None = 0
    representative: tuple[str, int] = ("random-4", 0)
    representative_methods: tuple[str, ...] = ("formula", "clf-cbf-qp", "apf")
    ablation: tuple[str, str] | None = ("formula", "formula-analytic")
    reference: str = "formula"
    fault_grid: FaultGrid | None = None

    def __post_init__(self) -> None:
        if self.seeds < 1 or self.deadlock_seeds < 1:
            raise ValueError(
                f"Preset {self.name!r}: seeds and deadlock_seeds must be >= 1, got "
                f"{self.seeds} and {self.deadlock_seeds}"
            )
        if self.first_seed < 0:
            raise ValueError(f"Preset {self.name!r}: first_seed must be >= 0")
        if self.duration is not None and not self.duration > 0:
            raise ValueError(
                f"Preset {self.name!r}: duration must be positive, got {self.duration}"
            )
        if not self.methods and not self.deadlock_methods:
            raise ValueError(f"Preset {self.name!r}: no methods")
        for group, methods in (
            ("methods", self.methods),
            ("deadlock_methods", self.deadlock_methods),
        ):
            labels = [m.label for m in methods]
            if len(set(labels)) != len(labels):
                raise ValueError(f"Preset {self.name!r}: {group} repeat a label: {labels}")
            controllers = {m.label: m.controller for m in (*self.methods, *self.deadlock_methods)}
            for m in methods:
                if controllers[m.label] != m.controller:
                    raise ValueError(
                        f"Preset {self.name!r}: label {m.label!r} names two different methods"
                    )
        for group, names in (
            ("scenarios", self.scenarios),
            ("deadlock_scenarios", self.deadlock_scenarios),
        ):
            if len(set(names)) != len(names):
                raise ValueError(f"Preset {self.name!r}: {group} repeat a name: {list(names)}")

    __hash__ = None  # type: ignore[assignment]  # holds MethodSpecs with dict params

    @classmethod
    def quick(cls) -> Preset:
        """Two seeds of everything: the whole sweep in minutes on a 2-core machine."""
        return cls(name="quick", seeds=2)

    @classmethod
    def random(cls) -> Preset:
        """The random-world family alone, without the deadlock scenarios (the README's
        Table I; ``--seeds`` sets its size)."""
        return cls(
            name="random",
            seeds=100,
            scenarios=RANDOM_SCENARIOS,
            deadlock_scenarios=(),
            deadlock_methods=(),
        )

    @classmethod
    def full(cls) -> Preset:
        """At least 100 seeds per cell: the numbers for the README."""
        return cls(name="full", seeds=100, deadlock_seeds=100)

    @classmethod
    def faults(cls) -> Preset:
        """The paper's four methods against each factor of :data:`FAULT_FACTORS` (position
        noise, message drop and delay on ``paper-4``, obstacle speed on
        ``moving-crossing``), one factor at a time, 100 seeds per level: ``faults.md``,
        ``faults.csv`` and ``figures/faults.png`` (docs/faults.md)."""
        return cls(
            name="faults",
            seeds=100,
            scenarios=(),
            methods=PAPER_METHODS,
            deadlock_scenarios=(),
            deadlock_methods=(),
            plot_seed=None,
            ablation=None,
            fault_grid=FAULT_FACTORS,
        )

    @classmethod
    def named(cls, name: str) -> Preset:
        """The preset called ``name`` (see :data:`PRESETS`).

        Raises:
            ValueError: for an unknown name.
        """
        if name not in PRESETS:
            raise ValueError(f"unknown preset {name!r}; choose one of {', '.join(PRESETS)}")
        return getattr(cls, PRESETS[name])()

    def with_seeds(self, seeds: int) -> Preset:
        """The same preset with ``seeds`` per team cell (deadlock cells capped likewise)."""
        return dataclasses.replace(
            self, seeds=seeds, deadlock_seeds=min(self.deadlock_seeds, seeds)
        )

    def to_dict(self) -> dict[str, Any]:
        """Plain data for ``sweep.json`` (the inverse of :meth:`from_dict`)."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Preset:
        """A preset from :meth:`to_dict` output (e.g. the ``preset`` of ``sweep.json``).

        Raises:
            ValueError: for unknown or missing fields.
        """
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"Preset: unknown field(s) {unknown}; known: {sorted(known)}")
        values = dict(data)
        try:
            for key in ("methods", "deadlock_methods"):
                if key in values:
                    values[key] = tuple(
                        m if isinstance(m, MethodSpec) else MethodSpec(**m) for m in values[key]
                    )
            for key in ("scenarios", "deadlock_scenarios", "representative_methods"):
                if key in values:
                    values[key] = tuple(values[key])
            if values.get("ablation") is not None:
                values["ablation"] = tuple(values["ablation"])
            if isinstance(values.get("fault_grid"), dict):
                values["fault_grid"] = FaultGrid.from_dict(values["fault_grid"])
            if "representative" in values:
                scenario, seed = values["representative"]
                values["representative"] = (str(scenario), int(seed))
            return cls(**values)
        except TypeError as exc:
            raise ValueError(f"Preset: {exc}") from None


PRESETS = {"quick": "quick", "full": "full", "random": "random", "faults": "faults"}
"""Preset name -> the :class:`Preset` class method that builds it."""
