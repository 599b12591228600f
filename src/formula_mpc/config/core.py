"""Robot, simulation, leader, safety-filter and baseline settings, and the dict helpers."""

from __future__ import annotations

import math
import warnings
from dataclasses import asdict, dataclass, fields, replace
from typing import Any, ClassVar, TypeVar

T = TypeVar("T")


def check_signs(cfg: Any, non_negative: tuple[str, ...] = ()) -> None:
    """Require every numeric field of ``cfg`` to be finite and positive, or finite and
    >= 0 for the fields named in ``non_negative`` (switches, ``bool`` fields, are skipped).

    Raises:
        ValueError: naming the class, the field and the value.
    """
    for f in fields(cfg):
        value = getattr(cfg, f.name)
        if isinstance(value, bool):
            continue
        ok = math.isfinite(value) and (value >= 0 if f.name in non_negative else value > 0)
        if not ok:
            need = "finite and >= 0" if f.name in non_negative else "finite and positive"
            raise ValueError(f"{type(cfg).__name__}.{f.name} must be {need}, got {value}")


@dataclass(frozen=True)
class RobotParams:
    """Geometry and actuation limits of one unicycle robot (SPEC part 1)."""

    radius: float = 0.1
    """Footprint radius [m]."""
    v_min: float = 0.0
    """Lowest forward speed; 0 means the robot does not reverse [m/s]."""
    v_max: float = 0.5
    """Highest forward speed [m/s]."""
    a_min: float = -1.0
    """Strongest braking acceleration [m/s^2]."""
    a_max: float = 1.0
    """Strongest forward acceleration [m/s^2]."""
    omega_min: float = -2.0
    """Fastest clockwise turn rate [rad/s]."""
    omega_max: float = 2.0
    """Fastest counter-clockwise turn rate [rad/s]."""

    def __post_init__(self) -> None:
        if not self.radius > 0:
            raise ValueError(f"radius must be positive, got {self.radius}")
        for lo, hi in (("v_min", "v_max"), ("a_min", "a_max"), ("omega_min", "omega_max")):
            if not getattr(self, lo) < getattr(self, hi):
                raise ValueError(f"{lo} must be below {hi}")
        if not self.a_min < 0 < self.a_max:
            raise ValueError("a_min < 0 < a_max is required (the robot must be able to brake)")
        if not self.omega_min < 0 < self.omega_max:
            raise ValueError("omega_min < 0 < omega_max is required")
        if not self.v_min <= 0 < self.v_max:
            raise ValueError("v_min <= 0 < v_max is required (the robot must be able to stop)")


@dataclass(frozen=True)
class BarrierFilterConfig:
    """Safety filter: second-order (exponential) CBF rows in a small QP (SPEC part 5).

    For a position barrier h(p) the filter enforces
    ``h_ddot + (alpha1 + alpha2) h_dot + alpha1 alpha2 h >= 0``, which keeps
    ``psi1 = h_dot + alpha1 h >= 0`` and so ``h >= 0`` forward invariant.
    """

    alpha1: float = 2.0
    """Rate of the first barrier layer, psi1 = h_dot + alpha1 h [1/s]."""
    alpha2: float = 4.0
    """Rate of the second barrier layer [1/s]."""
    margin: float = 0.02
    """Extra clearance the filter keeps beyond the safety distance s, absorbing the
    error of applying a continuous-time condition with a zero-order hold [m]."""
    slack_weight: float = 1.0e4
    """Penalty on each barrier row's slack when the hard QP is infeasible [1]."""
    input_weight_omega: float = 0.001
    """Weight of the turn-rate deviation relative to the acceleration deviation in
    ``||u - u_ref||^2``; much cheaper than braking, so the filter steers around an
    obstacle while the robot still has speed to turn with, instead of stopping [m^2/s^2]."""

    obstacle_acceleration: float = 0.0
    """Bound on a moving obstacle's acceleration that the rows absorb, as a worst case
    ``|grad h| a_o`` on each row of an obstacle that moves; 0 trusts its velocity to stay
    constant over the step (docs/faults.md, "Moving obstacles") [m/s^2]."""
    obstacle_lookahead: float = 1.0
    """Time reserve against a moving obstacle: its circle is grown by this times its speed
    in the barrier (a static obstacle is unchanged), the distance it covers while the
    robot turns and drives off (docs/faults.md, "Moving obstacles") [s]."""
    evasion_horizon: float = 3.0
    """How far ahead a robot that perceives a moving obstacle checks its nominal input,
    and rolls out evasive manoeuvres when that input would bring it too close
    (``formula_mpc.evasion``); 0 turns evasion off [s]."""
    evasion_headings: int = 16
    """Directions in the fan of evasive manoeuvres [1]."""

    def __post_init__(self) -> None:
        check_signs(
            self,
            non_negative=(
                "margin",
                "obstacle_acceleration",
                "obstacle_lookahead",
                "evasion_horizon",
            ),
        )
        if self.evasion_headings < 1:
            raise ValueError(f"evasion_headings must be at least 1, got {self.evasion_headings}")


@dataclass(frozen=True)
class BarrierChoice:
    """Which position barrier FORMULA's safety filter uses (docs/neural_cbf.md)."""

    kind: str = "neural"
    """``"neural"`` (the learned barrier, paper III-B) or ``"analytic"`` (ablation)."""
    weights: str | None = None
    """Weights file of the neural barrier; ``None`` is the shipped default."""
    sha256: str | None = None
    """The weights file's sha256, if it must be that one: a run records the sha256 of the
    weights it used here, so its ``scenario.yaml`` replays with exactly those weights."""
    allow_uncertified: bool = False
    """Use the network without a valid certificate, on every circle (no domain guard): an
    explicit opt-out, recorded in ``scenario.yaml`` and ``metrics.json``."""


@dataclass(frozen=True)
class ClfConfig:
    """CLF formation controller of the CLF+CBF-QP baseline (paper IV-B iii)."""

    position_gain: float = 1.0
    """Desired planar velocity = slot velocity + position_gain * position error [1/s]."""
    heading_weight: float = 1.0
    """Weight of the squared heading error in V relative to the squared speed error
    [m^2/s^2/rad^2]."""
    beta: float = 4.0
    """Exponential decrease rate of V in the CLF condition V_dot + beta V <= delta [1/s]."""
    slack_weight: float = 10.0
    """Penalty on the CLF slack delta relative to ||u||^2 [1]."""
    omega_weight: float = 0.1
    """Weight of omega^2 relative to a^2 in the CLF-QP cost [m^2/s^2]."""
    turnaround_distance: float = 0.3
    """A robot less than this far past its slot stops instead of turning around [m]."""
    min_planar_speed: float = 0.05
    """Below this desired planar speed the desired heading blends into the nominal heading [m/s]."""

    def __post_init__(self) -> None:
        check_signs(self, non_negative=("turnaround_distance", "min_planar_speed"))


@dataclass(frozen=True)
class APFConfig:
    """Artificial potential field baseline (paper IV-B i); no safety filter."""

    influence_distance: float = 0.5
    """Obstacles and robots repel only when their clearance beyond s is below this [m]."""
    repulsion_gain: float = 0.05
    """Repulsive velocity = gain (1/rho - 1/rho_0) away from the circle, rho the clearance
    beyond s [m^2/s]."""
    min_clearance: float = 1e-3
    """Clearance used in place of smaller (or negative) ones, keeping the field finite [m]."""

    def __post_init__(self) -> None:
        check_signs(self)


@dataclass(frozen=True)
class LeaderConfig:
    """Reference the leader tracks: its straight path from start to goal
    (:mod:`formula_mpc.reference`)."""

    REMOVED_FIELDS: ClassVar[dict[str, str]] = {
        "lookahead": "it was never used (removed after 0.1.0)"
    }
    """Fields of earlier versions that ``config_from_dict`` drops with a warning."""

    cruise_speed: float = 0.3
    """Speed of the leader's reference along its path [m/s]."""
    slow_radius: float = 0.6
    """The reference speed ramps down linearly inside this distance to the goal [m]."""
    goal_capture: bool = True
    """Inside ``slow_radius`` of the goal, the MPC's horizon reference turns a leader that
    is off its path's line towards its goal (by at most 90 degrees), so a leader pushed
    aside near the goal drives to it instead of parking beside it (a unicycle cannot
    slide sideways; :func:`formula_mpc.reference.capture_heading`)."""
    heading_hold_radius: float = 0.05
    """A leader closer than this to its path's line keeps the path's heading; the turn
    towards the goal grows to its full size over the next ``heading_hold_radius`` [m]."""

    def __post_init__(self) -> None:
        check_signs(self)


@dataclass(frozen=True)
class SimConfig:
    """Simulation settings that every scenario can override."""

    dt: float = 0.05
    """Control and integration step [s]."""
    duration: float = 40.0
    """Simulated time [s]."""
    goal_tolerance: float = 0.15
    """A robot has reached its goal within this distance [m]."""
    safety_distance: float = 0.05
    """Minimum surface-to-surface clearance s between robots and obstacles [m]."""
    sensing_radius: float = 1.5
    """Obstacles and robots whose surface is within this distance are perceived [m]."""

    def __post_init__(self) -> None:
        check_signs(self, non_negative=("safety_distance",))


def config_to_dict(cfg: Any) -> dict[str, Any]:
    """Return a dataclass config as a plain dict (for YAML output)."""
    return asdict(cfg)


def config_from_dict(cls: type[T], data: dict[str, Any] | None, base: T | None = None) -> T:
    """Build a config dataclass from a dict, rejecting unknown keys with a clear message.

    Args:
        cls: The config class.
        data: Field overrides.
        base: A preset to override instead of the class defaults.

    A field the class lists in ``REMOVED_FIELDS`` (a field of an earlier version, as in a
    recorded run's ``scenario.yaml``) is dropped with a ``UserWarning``.

    Raises:
        ValueError: if ``data`` is not a mapping, names a field that ``cls`` does not have,
            or gives a field a value of the wrong type (a number for a flag, a string or
            ``null`` for a number, ``true`` for a number).
    """
    if data is not None and not isinstance(data, dict):
        raise ValueError(
            f"{cls.__name__} settings must be a mapping of field names to values, "
            f"got {type(data).__name__} {data!r}"
        )
    data = dict(data or {})
    removed: dict[str, str] = getattr(cls, "REMOVED_FIELDS", {})
    for name in sorted(set(data) & set(removed)):
        warnings.warn(
            f"{cls.__name__}.{name} is ignored: {removed[name]}", UserWarning, stacklevel=2
        )
        del data[name]
    known = {f.name for f in fields(cls)}  # type: ignore[arg-type]
    unknown = sorted(set(data) - known)
    if unknown:
        raise ValueError(
            f"unknown {cls.__name__} field(s) {unknown}; known fields: {sorted(known)}"
        )
    reference = base if base is not None else cls()
    annotations = {f.name: str(f.type) for f in fields(cls)}  # type: ignore[arg-type]
    for name, value in data.items():
        _check_type(cls.__name__, name, value, getattr(reference, name), annotations[name])
    data = {k: tuple(v) if isinstance(v, list) else v for k, v in data.items()}
    if base is not None:
        return replace(base, **data)  # type: ignore[type-var]
    return cls(**data)


def describe(value: Any) -> str:
    """A value as an error message shows it: ``NaN``, ``inf`` and ``-inf`` by name, other
    values as their ``repr`` (shortened past 60 characters)."""
    if isinstance(value, float) and not math.isfinite(value):
        return "NaN" if math.isnan(value) else ("inf" if value > 0 else "-inf")
    if isinstance(value, int) and not isinstance(value, bool) and abs(value) > 10**20:
        return f"an integer of about {int(value.bit_length() * 0.30103) + 1} digits"
    if isinstance(value, list | tuple):
        text = (
            "[" + ", ".join(describe(v) for v in value[:8]) + (", ...]" if len(value) > 8 else "]")
        )
    else:
        text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def _is_number(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)


def _is_finite(value: int | float) -> bool:
    """Whether a number is finite as a float (an integer beyond the float range is not)."""
    try:
        return math.isfinite(float(value))
    except OverflowError:
        return False


def _check_type(owner: str, name: str, value: Any, default: Any, annotation: str) -> None:
    """Reject a value whose type does not fit the field's default (bool, int, float, str,
    or a tuple of numbers or strings of the default's length, ``tuple[T, ...]`` of any
    length); a field annotated ``... | None`` (or defaulting to ``None``) takes ``None`` or
    what its annotation names (a number for ``float | None``, a string for ``str |
    None``). Numbers must be finite."""
    if value is None and "None" in annotation:
        return
    if default is None:
        if value is None:
            return
        if "float" in annotation or "int" in annotation:
            default = 0.0 if "float" in annotation else 0
        elif "str" in annotation:
            default = ""
        else:
            return
    if isinstance(default, tuple):
        _check_tuple(owner, name, value, default, annotation)
        return
    if isinstance(default, bool):
        ok, want = isinstance(value, bool), "true or false"
    elif isinstance(default, int):
        ok, want = isinstance(value, int) and not isinstance(value, bool), "an integer"
    elif isinstance(default, float):
        ok, want = _is_number(value), "a number"
    elif isinstance(default, str):
        ok, want = isinstance(value, str), "a string"
    else:
        return
    if not ok:
        raise ValueError(f"{owner}.{name} must be {want}, got {describe(value)}")
    if isinstance(default, float) and not _is_finite(value):
        raise ValueError(f"{owner}.{name} must be a finite number, got {describe(value)}")


def _check_tuple(
    owner: str, name: str, value: Any, default: tuple[Any, ...], annotation: str
) -> None:
    """A tuple field takes a list (or tuple) of the default's length (any length for
    ``tuple[T, ...]``) whose entries have the default entries' type."""
    strings = all(isinstance(v, str) for v in default) and "str" in annotation
    integers = "int" in annotation and "float" not in annotation
    kind = "strings" if strings else ("integers" if integers else "finite numbers")
    variadic = "..." in annotation
    length = "" if variadic else f"{len(default)} "
    want = f"a list of {length}{kind}"
    if not isinstance(value, list | tuple) or (not variadic and len(value) != len(default)):
        raise ValueError(f"{owner}.{name} must be {want}, got {describe(value)}")
    for entry in value:
        if strings:
            ok = isinstance(entry, str)
        elif integers:
            ok = isinstance(entry, int) and not isinstance(entry, bool)
        else:
            ok = _is_number(entry) and _is_finite(entry)
        if not ok:
            raise ValueError(f"{owner}.{name} must be {want}, got {describe(value)}")
