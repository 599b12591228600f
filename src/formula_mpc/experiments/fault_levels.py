"""What the ``faults`` preset varies: one factor at a time, its levels, and the margin rule.

A :class:`FaultFactor` names one parameter of the world, the scenario it is varied on and
its levels; :class:`FaultGrid` holds the factors and the robust-margin rule, and is the
preset's single definition of both (:data:`FAULT_FACTORS`). Each level is a
:class:`Variant` of the factor's registered scenario:

* ``position_std``: ``faults: {sensing: {position_std: level}}`` [m];
* ``drop``: ``faults: {comms: {drop: level}}`` [1];
* ``delay_s``: ``faults: {comms: {delay_s: level}}`` (rounded to whole steps) [s];
* ``obstacle_speed``: every moving obstacle of the scenario moves at ``level``: a
  ``constant-velocity`` one keeps its direction with its velocity rescaled to that norm, a
  ``waypoints`` or ``random-walk`` one gets ``speed: level``; static obstacles stay [m/s].

Level 0 of a fault parameter is the scenario itself, fault-free (no variant): factors on the
same scenario share that one run. Every ``obstacle_speed`` level is a variant, 0 included
(obstacles that have a motion and stand still).

The margin rule: a method whose controller is in :attr:`FaultGrid.margin_controllers` (the
methods built on the shared safety filter, FORMULA and CLF+CBF-QP) gets
``safety.margin = robust_margin(level's faults, base, k)`` at every level
(:func:`formula_mpc.faults.robust_margin`; ``base`` is the method's own ``safety.margin``,
else :class:`~formula_mpc.config.BarrierFilterConfig`'s default). Only sensing noise raises
it; at every other level it is ``base``. Every other method runs with its parameters as
they are.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from dataclasses import dataclass
from typing import Any

from formula_mpc.config import BarrierFilterConfig
from formula_mpc.faults import ROBUST_K, Faults, robust_margin
from formula_mpc.scenarios import Scenario
from formula_mpc.scenarios.motion import MAX_OBSTACLE_SPEED

FAULT_PARAMETERS = ("position_std", "drop", "delay_s", "obstacle_speed")
"""Parameters a :class:`FaultFactor` may vary (module docstring)."""
_SECTION = {
    "position_std": ("sensing", "position_std"),
    "drop": ("comms", "drop"),
    "delay_s": ("comms", "delay_s"),
}
"""Fault parameter -> its place in a scenario's ``faults:`` section."""


def _level_text(level: float) -> str:
    return format(float(level), "g")


@dataclass(frozen=True)
class Variant:
    """One level of one factor: how a scenario is changed.

    Attributes:
        parameter: One of :data:`FAULT_PARAMETERS`.
        level: Its value, in the parameter's unit (module docstring).
    """

    parameter: str
    level: float

    def __post_init__(self) -> None:
        if self.parameter not in FAULT_PARAMETERS:
            raise ValueError(
                f"Variant.parameter {self.parameter!r}: choose one of {', '.join(FAULT_PARAMETERS)}"
            )
        if not (math.isfinite(self.level) and self.level >= 0):
            raise ValueError(f"Variant {self.parameter}: level must be >= 0, got {self.level}")

    @property
    def label(self) -> str:
        """Folder name and ``variant`` cell of its runs, e.g. ``position_std-0.02``."""
        return f"{self.parameter}-{_level_text(self.level)}"

    def faults(self) -> Faults | None:
        """The ``faults:`` section of the variant (``None`` for an obstacle speed)."""
        if self.parameter not in _SECTION:
            return None
        group, key = _SECTION[self.parameter]
        return Faults.model_validate({group: {key: float(self.level)}})

    def apply(self, scenario: Scenario) -> Scenario:
        """``scenario`` with this level applied (validated again).

        Raises:
            ScenarioError: (a ``ValueError``) if the result is not a valid scenario, e.g.
                an obstacle speed for a scenario whose obstacles do not move.
        """
        data = scenario.model_dump()
        faults = self.faults()
        if faults is not None:
            data["faults"] = faults.model_dump()
        else:
            if not scenario.moving():
                raise ValueError(f"{scenario.name}: obstacle_speed needs moving obstacles")
            data["obstacles"] = [_at_speed(o, self.level) for o in data["obstacles"]]
        return Scenario.model_validate(data)


def _at_speed(obstacle: dict[str, Any], speed: float) -> dict[str, Any]:
    """An obstacle's dumped data with its motion at ``speed`` [m/s] (module docstring)."""
    motion = obstacle.get("motion")
    if motion is None:
        return obstacle
    motion = dict(motion)
    if motion["kind"] == "constant-velocity":
        vx, vy = motion["velocity"]
        norm = math.hypot(vx, vy)
        if norm == 0.0 and speed > 0.0:
            raise ValueError(
                "obstacle_speed: a constant-velocity obstacle at rest has no direction"
            )
        scale = 0.0 if norm == 0.0 else speed / norm
        motion["velocity"] = (float(vx * scale), float(vy * scale))
    else:
        motion["speed"] = float(speed)
    return {**obstacle, "motion": motion}


@dataclass(frozen=True)
class FaultFactor:
    """One factor of the ``faults`` preset.

    Attributes:
        name: Name in tables, ``faults.csv`` and the figure (``[a-z0-9-]``).
        parameter: What it varies, one of :data:`FAULT_PARAMETERS`.
        scenario: Registered scenario it is varied on.
        levels: Increasing levels, in the parameter's unit (module docstring).
        title: Axis label of the figure, with the unit.
    """

    name: str
    parameter: str
    scenario: str
    levels: tuple[float, ...]
    title: str

    def __post_init__(self) -> None:
        if not self.name or not all(c.isalnum() or c == "-" for c in self.name):
            raise ValueError(f"FaultFactor.name {self.name!r}: use letters, digits and -")
        if self.parameter not in FAULT_PARAMETERS:
            raise ValueError(
                f"FaultFactor {self.name!r}: parameter {self.parameter!r} is not one of "
                f"{', '.join(FAULT_PARAMETERS)}"
            )
        levels = [float(v) for v in self.levels]
        if not levels or any(not math.isfinite(v) or v < 0 for v in levels):
            raise ValueError(f"FaultFactor {self.name!r}: levels must be finite and >= 0")
        if any(b <= a for a, b in itertools.pairwise(levels)):
            raise ValueError(f"FaultFactor {self.name!r}: levels must increase, got {levels}")
        if self.parameter == "drop" and levels[-1] >= 1.0:
            raise ValueError(f"FaultFactor {self.name!r}: a drop probability must be < 1")
        if self.parameter == "obstacle_speed" and levels[-1] > MAX_OBSTACLE_SPEED:
            raise ValueError(
                f"FaultFactor {self.name!r}: speeds must be <= {MAX_OBSTACLE_SPEED} m/s"
            )
        object.__setattr__(self, "levels", tuple(levels))

    def variant(self, level: float) -> Variant | None:
        """The variant of ``level``; ``None`` for the fault-free scenario itself (level 0
        of a fault parameter, shared by the factors on that scenario)."""
        if level == 0.0 and self.parameter in _SECTION:
            return None
        return Variant(self.parameter, float(level))


@dataclass(frozen=True)
class FaultGrid:
    """The factors of the ``faults`` preset and its margin rule (module docstring).

    Attributes:
        factors: The factors, each varied alone with the others at zero.
        margin_controllers: Registered controllers whose ``safety.margin`` follows the
            robust-margin rule.
        margin_k: Standard deviations of relative-position error the margin absorbs [1].
    """

    factors: tuple[FaultFactor, ...]
    margin_controllers: tuple[str, ...] = ("formula", "clf-cbf-qp")
    margin_k: float = ROBUST_K

    def __post_init__(self) -> None:
        names = [f.name for f in self.factors]
        if not names or len(set(names)) != len(names):
            raise ValueError(f"FaultGrid: factors must be given once each, got {names}")
        if not (math.isfinite(self.margin_k) and self.margin_k >= 0):
            raise ValueError(f"FaultGrid.margin_k must be >= 0, got {self.margin_k}")

    def cells(self) -> list[tuple[str, Variant | None]]:
        """Every distinct ``(scenario, variant)`` to run, in factor and level order; the
        fault-free scenario once however many factors share it."""
        out: list[tuple[str, Variant | None]] = []
        for factor in self.factors:
            for level in factor.levels:
                cell = (factor.scenario, factor.variant(level))
                if cell not in out:
                    out.append(cell)
        return out

    def margin(self, params: dict[str, Any], variant: Variant | None) -> float:
        """The robust margin of ``variant`` for a method with ``params`` [m]."""
        safety = params.get("safety") or {}
        base = float(safety.get("margin", BarrierFilterConfig().margin))
        return robust_margin(None if variant is None else variant.faults(), base, self.margin_k)

    def method_params(
        self, controller: str, params: dict[str, Any], variant: Variant | None
    ) -> dict[str, Any]:
        """A method's parameters at ``variant``: ``safety.margin`` set by the rule for a
        controller of :attr:`margin_controllers`, ``params`` unchanged otherwise."""
        if controller not in self.margin_controllers:
            return params
        safety = {**(params.get("safety") or {}), "margin": self.margin(params, variant)}
        return {**params, "safety": safety}

    def to_dict(self) -> dict[str, Any]:
        """Plain data (the inverse of :meth:`from_dict`)."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> FaultGrid:
        """A grid from :meth:`to_dict` output.

        Raises:
            ValueError: for unknown or missing fields.
        """
        try:
            values = dict(data)
            values["factors"] = tuple(
                f
                if isinstance(f, FaultFactor)
                else FaultFactor(**{**f, "levels": tuple(f["levels"])})
                for f in values["factors"]
            )
            if "margin_controllers" in values:
                values["margin_controllers"] = tuple(values["margin_controllers"])
            return cls(**values)
        except (TypeError, KeyError) as exc:
            raise ValueError(f"FaultGrid: {exc}") from None


FAULT_FACTORS = FaultGrid(
    factors=(
        FaultFactor(
            "position-noise",
            "position_std",
            "paper-4",
            (0.0, 0.01, 0.02, 0.04),
            "position noise sigma [m]",
        ),
        FaultFactor(
            "message-drop", "drop", "paper-4", (0.0, 0.1, 0.2, 0.4), "message drop probability"
        ),
        FaultFactor("delay", "delay_s", "paper-4", (0.0, 0.05, 0.1, 0.2), "message delay [s]"),
        FaultFactor(
            "obstacle-speed",
            "obstacle_speed",
            "moving-crossing",
            (0.0, 0.1, 0.2, 0.3),
            "obstacle speed [m/s]",
        ),
    )
)
"""The ``faults`` preset's factors and levels: zero, the targets of docs/faults.md (2 cm,
20 %, 100 ms, 0.3 m/s), and levels below them (and above, for the three faults)."""

__all__ = ["FAULT_FACTORS", "FAULT_PARAMETERS", "FaultFactor", "FaultGrid", "Variant"]
