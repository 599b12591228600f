"""Fault models of a run: sensing noise, actuation faults and robot failures (docs/faults.md).

A scenario's optional ``faults:`` section (:class:`Faults`) declares them; the
:class:`~formula_mpc.world.World` applies them, and no controller knows of them (SPEC "The
world loop"). Communication faults (drop and delay of broadcast states and plans) live in
:mod:`formula_mpc.bus`.

* **Sensing**: every step, each robot's estimate of its own state is its true state plus
  independent Gaussian noise per axis (``position_std`` on x and y, ``heading_std``,
  ``speed_std``); that estimate is what it acts on and what it broadcasts. Each robot's
  view of every robot it perceives is perturbed the same way, drawn per (observer,
  observed) pair, and each perceived obstacle's centre by ``obstacle_std`` per axis, per
  (observer, obstacle) pair; radii are exact. Who and what is perceived is decided on the
  true positions; the recording and the metrics hold the truth.
* **Actuation**: the input applied is ``u + n + d`` (``n`` Gaussian with ``input_std``
  per component, ``d`` the constant ``disturbance``), then saturated to the admissible box.
* **Failures**: from step ``round(at_s / dt)`` on, a failed robot applies its failure
  input (``stop``: the strongest braking the box allows, no turn, until it stands;
  ``drift``: zero input, it rolls on at its speed and heading), stops broadcasting, and is
  perceived by the others as a robot that takes no part in the barrier conditions (share 1,
  its acceleration known). Its followers re-attach to the robots it followed
  (:func:`relay_sources`, :func:`relayed_nominal_state`).

Every draw comes from a generator of its own, ``numpy.random.default_rng([seed,
FAULT_STREAM, stream])``, so that faults never change the layout or the perturbation of a
scenario; the seed is the run's (recorded in ``scenario.yaml``) unless the section gives
its own.
"""

from __future__ import annotations

import math
from typing import Annotated, Literal, Self

import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field, model_validator

from formula_mpc.dynamics import wrap_angle
from formula_mpc.formation import Formation, nominal_state

Array = NDArray[np.float64]

FAULT_STREAM = 0x0FA17
"""Second entry of every fault generator's seed sequence: keeps fault draws apart from the
layout and perturbation streams of the same seed."""
SENSING, COMMS, ACTUATION = 0, 1, 2
"""Third entry of the seed sequence, one per fault stream."""
ROBUST_K = 3.0
"""Default number of standard deviations of relative-position error that
:func:`robust_margin` adds to the filter's margin [1]."""

_NonNegative = Annotated[float, Field(strict=True, allow_inf_nan=False, ge=0)]
_Pair = tuple[
    Annotated[float, Field(strict=True, allow_inf_nan=False)],
    Annotated[float, Field(strict=True, allow_inf_nan=False)],
]
_NonNegativePair = tuple[_NonNegative, _NonNegative]


class _Frozen(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class SensingNoise(_Frozen):
    """Gaussian perception noise, independent per axis, per step and per pair."""

    position_std: _NonNegative = 0.0
    """Standard deviation of each position axis of a perceived robot state, own included [m]."""
    heading_std: _NonNegative = 0.0
    """Standard deviation of a perceived heading [rad]."""
    speed_std: _NonNegative = 0.0
    """Standard deviation of a perceived speed [m/s]."""
    obstacle_std: _NonNegative = 0.0
    """Standard deviation of each axis of a perceived obstacle centre [m]."""

    @property
    def state_std(self) -> Array:
        """Per-component standard deviation of a robot state, shape ``(4,)``."""
        p = self.position_std
        return np.array([p, p, self.heading_std, self.speed_std])


class DelayRange(_Frozen):
    """A delay drawn uniformly per message."""

    min: _NonNegative
    """Shortest delay [s]."""
    max: _NonNegative
    """Longest delay [s]."""

    @model_validator(mode="after")
    def _ordered(self) -> Self:
        if self.max < self.min:
            raise ValueError(f"delay max {self.max} is below min {self.min}")
        return self


class CommsFaults(_Frozen):
    """Drop and delay of every broadcast message (states and plans; :mod:`formula_mpc.bus`)."""

    drop: Annotated[float, Field(strict=True, allow_inf_nan=False, ge=0, lt=1)] = 0.0
    """Probability that a message to one receiver is lost, independently per message [1]."""
    delay_s: _NonNegative | DelayRange = 0.0
    """Transport delay, fixed or drawn per message from ``{min, max}``, rounded to whole
    steps [s]."""

    def delay_steps(self, dt: float) -> tuple[int, int]:
        """Shortest and longest delay in whole steps (rounded to the nearest)."""
        if isinstance(self.delay_s, DelayRange):
            return round(self.delay_s.min / dt), round(self.delay_s.max / dt)
        steps = round(self.delay_s / dt)
        return steps, steps

    @property
    def active(self) -> bool:
        """Some message may be lost or late."""
        if isinstance(self.delay_s, DelayRange):
            return self.drop > 0 or self.delay_s.max > 0
        return self.drop > 0 or self.delay_s > 0


class ActuationFaults(_Frozen):
    """Additive input noise and a constant input disturbance."""

    input_std: _NonNegativePair = (0.0, 0.0)
    """Standard deviation of the noise on ``[a, omega]`` [m/s^2, rad/s]."""
    disturbance: _Pair = (0.0, 0.0)
    """Constant offset added to ``[a, omega]`` [m/s^2, rad/s]."""


class Failure(_Frozen):
    """One robot that fails during the run."""

    robot: Annotated[str, Field(strict=True, min_length=1)]
    """Name of the failing robot."""
    at_s: _NonNegative
    """Time of the failure [s]."""
    mode: Literal["stop", "drift"] = "stop"
    """``stop``: brakes to a standstill; ``drift``: zero input, rolls on."""


class Faults(_Frozen):
    """A scenario's ``faults:`` section; every part optional."""

    sensing: SensingNoise | None = None
    """Perception noise."""
    comms: CommsFaults | None = None
    """Message drop and delay."""
    actuation: ActuationFaults | None = None
    """Input noise and disturbance."""
    failures: tuple[Failure, ...] = ()
    """Robots that fail, each at most once."""
    seed: Annotated[int, Field(strict=True, ge=0)] | None = None
    """Seed of every fault draw; ``None``: the run's seed (``0`` without one)."""

    @model_validator(mode="after")
    def _unique(self) -> Self:
        names = [f.robot for f in self.failures]
        if len(set(names)) != len(names):
            raise ValueError(f"a robot may fail only once, got failures of {names}")
        return self


def robust_margin(faults: Faults | None, base: float = 0.02, k: float = ROBUST_K) -> float:
    """The safety filter's margin that absorbs ``k`` standard deviations of the
    relative-position error the sensing noise causes [m].

    Between two robots, each perceives the other with ``position_std`` per axis and itself
    with the same, so the error of their distance has standard deviation
    ``sqrt(2) position_std``; between a robot and an obstacle ``sqrt(position_std^2 +
    obstacle_std^2)``. The margin is ``base + k`` times the larger of the two.

    Args:
        faults: The run's faults (``None``: no noise).
        base: The fault-free margin (``BarrierFilterConfig.margin``) [m].
        k: Standard deviations to absorb [1].
    """
    if faults is None or faults.sensing is None:
        return base
    s = faults.sensing
    spread = max(math.sqrt(2.0) * s.position_std, math.hypot(s.position_std, s.obstacle_std))
    return base + k * spread


def fault_seed(faults: Faults, run_seed: int | None) -> int:
    """The seed of the fault generators: the section's own, else the run's, else 0."""
    if faults.seed is not None:
        return faults.seed
    return 0 if run_seed is None else int(run_seed)


def fault_rng(seed: int, stream: int) -> np.random.Generator:
    """The generator of one fault stream (module docstring)."""
    return np.random.default_rng([seed, FAULT_STREAM, stream])


def failure_steps(faults: Faults | None, names: tuple[str, ...], dt: float) -> NDArray[np.int64]:
    """Per robot, the step from which it has failed (a huge number where it never does),
    shape ``(N,)``."""
    out = np.full(len(names), np.iinfo(np.int64).max, dtype=np.int64)
    if faults is not None:
        index = {name: i for i, name in enumerate(names)}
        for f in faults.failures:
            out[index[f.robot]] = round(f.at_s / dt)
    return out


def failure_inputs(states: Array, modes: list[str], lower: Array, upper: Array, dt: float) -> Array:
    """The inputs of failed robots (module docstring), shape ``(F, 2)``.

    Args:
        states: Their states, shape ``(F, 4)``.
        modes: ``"stop"`` or ``"drift"`` per robot.
        lower: Lower input bounds at those states, shape ``(F, 2)``.
        upper: Upper input bounds, shape ``(F, 2)``.
        dt: Step [s].
    """
    u = np.zeros((len(modes), 2))
    for k, mode in enumerate(modes):
        if mode == "stop":
            u[k, 0] = -states[k, 3] / dt
    return np.clip(u, lower, upper)


def relay_sources(formation: Formation, receiver: int, source: int, failed: set[int]) -> list[int]:
    """The robots a failed source's place is taken by, for one receiver: the robots it
    followed, a failed one replaced in turn by those it followed, never the receiver nor a
    failed robot; the leader (if alive) when that leaves nobody; sorted.

    Args:
        formation: The scenario's formation.
        receiver: The follower whose source failed.
        source: The failed source.
        failed: Indices of every failed robot.
    """
    found: set[int] = set()
    seen = {source}
    queue = [source]
    while queue:
        j = queue.pop()
        heard = formation.sources(j) if j != formation.leader else ()
        for k in heard:
            if k in seen:
                continue
            seen.add(k)
            if k in failed:
                queue.append(k)
            elif k != receiver:
                found.add(k)
    if not found and formation.leader not in failed and formation.leader != receiver:
        found.add(formation.leader)
    return sorted(found)


def relayed_nominal_state(
    formation: Formation,
    receiver: int,
    source: int,
    failed: set[int],
    states: Array,
    frame_heading: Array | float,
) -> Array | None:
    """The state that stands in for a failed source: its nominal state (paper eq.
    (Eq.nominalstate)) from :func:`relay_sources`, so that the receiver's own nominal
    state follows those robots at its own slot; ``None`` when nobody is left.

    Args:
        formation: The scenario's formation.
        receiver: The follower whose source failed.
        source: The failed source.
        failed: Indices of every failed robot.
        states: Every robot's state as the receiver knows it, shape ``(..., N, 4)``.
        frame_heading: The formation frame's heading, shape ``(...)`` or scalar [rad].

    Returns:
        Shape ``(..., 4)``, or ``None``.
    """
    relay = relay_sources(formation, receiver, source, failed)
    if not relay:
        return None
    return nominal_state(
        formation.slots[source], formation.slots[relay], states[..., relay, :], frame_heading
    )


def nominal_states_with_failures(
    formation: Formation, states: Array, failed_from: NDArray[np.int64]
) -> Array:
    """Every follower's nominal state at every state of a run with failures, shape
    ``(T + 1, N, 4)``: paper eq. (Eq.nominalstate) over its sources, a failed source
    replaced by :func:`relayed_nominal_state` from the step it failed; NaN rows for
    robots that are not followers or have failed.

    Args:
        formation: The scenario's formation.
        states: True states, shape ``(T + 1, N, 4)``.
        failed_from: Per robot, the step it fails at (:func:`failure_steps`), shape ``(N,)``.
    """
    states = np.asarray(states, dtype=float)
    out = formation.nominal_states(states)
    steps = np.arange(len(states))
    for start in sorted({int(s) for s in failed_from if s < len(states)}):
        failed = {j for j, s in enumerate(failed_from) if s <= start}
        later = [int(s) for s in failed_from if start < s < len(states)]
        window = slice(start, min(later) if later else len(states))
        x = states[window]
        heading = x[:, formation.leader, 2]
        for i in formation.followers:
            if i in failed:
                continue
            src = list(formation.sources(i))
            if not failed.intersection(src):
                continue
            heard = x[:, src, :].copy()
            for k, j in enumerate(src):
                if j in failed:
                    relayed = relayed_nominal_state(formation, i, j, failed, x, heading)
                    if relayed is not None:
                        heard[:, k] = relayed
            out[window, i] = nominal_state(formation.slots[i], formation.slots[src], heard, heading)
    failed_rows = steps[:, None] >= failed_from[None, :]
    out[failed_rows] = np.nan
    return out


class SensorModel:
    """The sensing and actuation noise of one run, with its generators (module docstring).

    Args:
        faults: The run's faults.
        seed: :func:`fault_seed` of the run.
    """

    def __init__(self, faults: Faults, seed: int) -> None:
        self.sensing = faults.sensing
        self.actuation = faults.actuation
        self._sense = fault_rng(seed, SENSING)
        self._act = fault_rng(seed, ACTUATION)

    def own_estimates(self, states: Array) -> Array:
        """Each robot's estimate of its own state, shape ``(N, 4)``."""
        if self.sensing is None:
            return states.copy()
        return _noisy(states, self.sensing.state_std, self._sense)

    def perceived_states(self, states: Array) -> Array:
        """Robot states as seen by robots, shape ``(M, 4)`` from ``(M, 4)``."""
        if self.sensing is None or len(states) == 0:
            return states
        return _noisy(states, self.sensing.state_std, self._sense)

    def perceived_obstacles(self, obstacles: Array) -> Array:
        """Obstacles ``[x, y, r]`` as seen by one robot, shape ``(m, 3)``."""
        if self.sensing is None or self.sensing.obstacle_std == 0 or len(obstacles) == 0:
            return obstacles
        out = obstacles.copy()
        out[:, :2] += self._sense.normal(0.0, self.sensing.obstacle_std, (len(out), 2))
        return out

    def actuate(self, inputs: Array) -> Array:
        """The inputs with actuation noise and disturbance (before saturation), ``(N, 2)``."""
        if self.actuation is None:
            return inputs
        std = np.asarray(self.actuation.input_std, dtype=float)
        noise = self._act.normal(0.0, 1.0, inputs.shape) * std
        return inputs + noise + np.asarray(self.actuation.disturbance, dtype=float)


def _noisy(states: Array, std: Array, rng: np.random.Generator) -> Array:
    out = states + rng.normal(0.0, 1.0, states.shape) * std
    out[..., 2] = wrap_angle(out[..., 2])
    return out


__all__ = [
    "ACTUATION",
    "COMMS",
    "FAULT_STREAM",
    "ROBUST_K",
    "SENSING",
    "ActuationFaults",
    "CommsFaults",
    "DelayRange",
    "Failure",
    "Faults",
    "SensingNoise",
    "SensorModel",
    "failure_inputs",
    "failure_steps",
    "fault_rng",
    "fault_seed",
    "nominal_states_with_failures",
    "relay_sources",
    "relayed_nominal_state",
    "robust_margin",
]
