"""Event-triggered deadlock detection and resolution (paper III-C, SPEC "Deadlock indicator").

The paper's indicator ``E_i = sign(|J_CLF - L_CBF| + |v|) - sign(J_CLF)`` is negative only
on a measure-zero set. We implement its intent with explicit tolerances
(:class:`formula_mpc.config.DeadlockConfig`, all in physical units). Robot ``i`` is
**stalled** at a step when, at the same time,

* it is slow: ``v < speed_threshold`` [m/s];
* its safety filter materially changes its nominal input: against the nominal clipped to
  the input box (so that mere saturation, a robot turning in place at full rate, does not
  count), the filter cuts the acceleration by more than ``accel_cut_threshold`` [m/s^2]
  or changes the turn rate by more than ``turn_change_threshold`` [rad/s] (a slow robot
  can be held back both ways: braked in front of a circle, or kept from turning towards
  one while it creeps along it);
* its CLF cost stays high: it is farther than ``distance_threshold`` [m] from its slot
  (a follower: ``||p - p_hat||``, the unperturbed nominal) or from its goal (a leader).

The detector is a small state machine with hysteresis. It **fires** once the stall has
held for ``stall_window`` [s] without a break. It **releases** after at least
``min_active_time`` [s] once the conflict has cleared, that is once the robot has moved at
``release_speed`` (above ``speed_threshold``) for ``release_window`` [s] without a break,
or has come within ``distance_threshold`` of its target; and in any case after
``max_active_time`` [s]. After a release a full stall window must pass before it fires
again, so the flag never toggles on consecutive steps: two changes are at least
``min(stall_window, min_active_time)`` apart.

While the detector is active the resolver replaces the nominal state by paper eq.
(x_tilde)::

    x_tilde = T (x_hat - x) + x (+ [0, 0, -phi, 0] with rotate_heading),
    T = blockdiag(R(-phi), 1, 1),

``R(-phi)`` the clockwise planar rotation by ``phi = turn_angle``. In a robot-robot
conflict every robot turns the same way, to its right, like a traffic rule: two robots
that face each other swerve to opposite sides of the line between them and pass, instead
of mirroring each other into a new stalemate, and four robots at a crossing circulate
like a roundabout. Two exceptions (:func:`choose_turn`, decided when the detector fires
and kept for the event): a robot whose only close robots are lower-priority teammates
holds its nominal (``T = I``) while they yield, and a follower stalled by obstacles alone
turns towards the robots it follows (``R(+phi)``). With
``rotate_heading`` the nominal heading turns by ``-phi`` too, so a nominal trajectory
``(H + 1, 4)`` is rotated rigidly about the robot (its velocity rotates with it). The
perturbation is **bounded**: ``||p_tilde - p|| = ||p_hat - p||`` exactly (a rotation),
``v_tilde = v_hat``, and the nominal heading moves by exactly ``phi`` (or not at all); the
nominal position moves by ``2 sin(phi / 2) ||p_hat - p||``. The resolver changes only the
nominal; the safety filter is never relaxed.

Everything here is a pure function of explicit state (STYLE.md): :class:`DeadlockState`
is frozen, :func:`update` and :func:`resolver_step` return a new one.
:func:`replay` runs the same detector over a recorded trajectory (used by the metrics,
which must be computable from ``trajectory.csv`` and ``scenario.yaml``).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray

from formula_mpc.config import DeadlockConfig
from formula_mpc.dynamics import wrap_angle

Array = NDArray[np.float64]

_TIME_TOL = 1e-9
"""Round-off allowed when comparing accumulated times with a window [s]."""


@dataclass(frozen=True)
class DeadlockSignals:
    """What the detector sees at one step for one robot.

    Attributes:
        speed: Forward speed ``v`` [m/s].
        accel_cut: How much the safety filter cut the commanded acceleration,
            ``clip(a_nominal) - a_safe`` [m/s^2] (negative when it accelerated).
        turn_change: How much it changed the commanded turn rate,
            ``|clip(omega_nominal) - omega_safe|`` [rad/s].
        target_distance: Distance to the slot (follower) or goal (leader) [m].
    """

    speed: float
    accel_cut: float
    turn_change: float
    target_distance: float


@dataclass(frozen=True)
class DeadlockState:
    """Detector state of one robot.

    Attributes:
        active: The detector's flag (the paper's ``E_i < 0``): a controller with
            ``cfg.enabled`` perturbs its nominal state while it is set.
        stall_time: How long the stall condition has held without a break (inactive) [s].
        active_time: How long the detector has been active [s].
        clear_time: How long the conflict has been clear without a break (active) [s].
        events: Number of times the detector has fired.
        turn: The side the resolver turns to while active, chosen when it fired and kept
            for the whole event: ``+1`` clockwise (right), ``-1`` counter-clockwise,
            ``0`` none (a teammate yields to this robot). After a release it keeps the
            side of the event that ended.
        timed_out: The last event ended at ``max_active_time``, with the conflict not
            cleared (a robot whose hold timed out keeps right next time:
            :func:`formula_mpc.controllers.base.advance_detector`).
        angle: The event's rotation when it is an escape round a failed robot
            (:mod:`formula_mpc.escape`), clockwise positive [rad]; ``None``: the fixed
            ``turn * turn_angle``. Set when the detector fires, planned again at every step of
            the event (:func:`formula_mpc.controllers.base.escape_step`), dropped at the
            release.
    """

    active: bool = False
    stall_time: float = 0.0
    active_time: float = 0.0
    clear_time: float = 0.0
    events: int = 0
    turn: int = 1
    timed_out: bool = False
    angle: float | None = None


def filter_change(u_nominal: Array, u_safe: Array, lower: Array, upper: Array) -> Array:
    """How the safety filter changed the nominal input, against the box-clipped nominal.

    Clipping first means that an input box that merely saturates the nominal (a robot
    turning in place at full rate) does not count as an intervention of the filter.

    Args:
        u_nominal: Nominal inputs ``[a, omega]``, shape ``(..., 2)``.
        u_safe: Filtered inputs, shape ``(..., 2)``.
        lower: Input box lower corner, shape ``(..., 2)``.
        upper: Input box upper corner, shape ``(..., 2)``.

    Returns:
        ``[accel_cut, turn_change]`` per entry, shape ``(..., 2)`` [m/s^2, rad/s]:
        ``clip(a_nominal) - a_safe`` and ``|clip(omega_nominal) - omega_safe|``.
    """
    reference = np.clip(np.asarray(u_nominal, dtype=float), lower, upper)
    change = reference - np.asarray(u_safe, dtype=float)
    change[..., 1] = np.abs(change[..., 1])
    return change


def intervenes(cfg: DeadlockConfig, signals: DeadlockSignals) -> bool:
    """The filter materially changes the nominal input (either threshold exceeded)."""
    return bool(
        signals.accel_cut > cfg.accel_cut_threshold
        or signals.turn_change > cfg.turn_change_threshold
    )


def stalled(cfg: DeadlockConfig, signals: DeadlockSignals) -> bool:
    """The instantaneous stall condition: slow, held back by the filter, far from target."""
    return bool(
        signals.speed < cfg.speed_threshold
        and intervenes(cfg, signals)
        and signals.target_distance > cfg.distance_threshold
    )


def cleared(cfg: DeadlockConfig, signals: DeadlockSignals) -> bool:
    """The conflict is clear at this step: the robot moves freely, or is near its target."""
    moving_freely = signals.speed >= cfg.release_speed
    return bool(moving_freely or signals.target_distance <= cfg.distance_threshold)


def update(
    cfg: DeadlockConfig,
    state: DeadlockState,
    signals: DeadlockSignals,
    dt: float,
    turn: int = 1,
) -> tuple[bool, DeadlockState]:
    """Advance the detector by one step of length ``dt`` [s].

    Args:
        cfg: Thresholds and windows.
        state: Detector state before this step.
        signals: This step's speed, filter changes and target distance.
        dt: Control step [s].
        turn: The side to turn to if the detector fires at this step (:func:`choose_turn`);
            an active event keeps the side it fired with.

    Returns:
        ``(active, new_state)``: whether the resolver is active from the next step on.
    """
    if not state.active:
        stall_time = state.stall_time + dt if stalled(cfg, signals) else 0.0
        if stall_time >= cfg.stall_window - _TIME_TOL:
            return True, DeadlockState(active=True, events=state.events + 1, turn=turn)
        return False, replace(state, stall_time=stall_time)
    active_time = state.active_time + dt
    clear_time = state.clear_time + dt if cleared(cfg, signals) else 0.0
    clear = (
        active_time >= cfg.min_active_time - _TIME_TOL
        and clear_time >= cfg.release_window - _TIME_TOL
    )
    timed_out = active_time >= cfg.max_active_time - _TIME_TOL
    if clear or timed_out:
        released = DeadlockState(events=state.events, turn=state.turn, timed_out=not clear)
        return False, released
    return True, replace(state, active_time=active_time, clear_time=clear_time)


def resolver_step(
    cfg: DeadlockConfig,
    state: DeadlockState,
    *,
    speed: float,
    u_nominal: Array,
    u_safe: Array,
    bounds: tuple[Array, Array],
    target_distance: float,
    dt: float,
) -> tuple[bool, DeadlockState]:
    """The call a controller makes once per step, after its safety filter.

    Use the returned flag at the *next* step: if it is true (and ``cfg.enabled``), pass
    the nominal state through :func:`perturb_nominal` with ``new_state.turn`` before
    computing the nominal input. The side of a new event defaults to the right;
    :func:`formula_mpc.controllers.base.advance_detector` sets it with
    :func:`choose_turn` when the detector fires.

    Args:
        cfg: Detector and resolver settings.
        state: Detector state before this step.
        speed: Own forward speed ``v`` [m/s].
        u_nominal: This step's nominal input ``[a, omega]`` (computed from the perturbed
            nominal if the resolver was active), shape ``(2,)``.
        u_safe: The safety filter's output for it, shape ``(2,)``.
        bounds: The input box ``(lower, upper)`` the filter used, each ``(2,)``
            (``Unicycle.input_bounds(x, dt)``).
        target_distance: Distance to the (unperturbed) slot or, for a leader, the goal [m].
        dt: Control step [s].

    Returns:
        ``(active, new_state)``.
    """
    accel_cut, turn_change = filter_change(u_nominal, u_safe, *bounds)
    signals = DeadlockSignals(
        speed=float(speed),
        accel_cut=float(accel_cut),
        turn_change=float(turn_change),
        target_distance=float(target_distance),
    )
    return update(cfg, state, signals, dt)


def choose_turn(
    cfg: DeadlockConfig,
    x: Array,
    x_hat: Array,
    others: Array,
    guide: Array | None,
    yielding: Array | None = None,
) -> int:
    """How a robot turns when its detector fires: ``+1`` right, ``-1`` left, ``0`` not.

    Robot-robot conflicts keep one convention for everyone (right), so that neighbours do
    not mirror each other into a new stalemate, with one exception between teammates
    (``teammate_priority``): a robot whose only robots within ``crowd_radius`` are
    teammates of lower priority (``yielding``: higher index) holds its nominal, ``0``,
    because they yield to it; two followers wedged side by side in a doorway then pass one
    after the other instead of both backing off. A follower stalled by obstacles alone
    (``follow_sources``, no other robot's centre within ``crowd_radius``) turns towards the
    side of ``guide``, the robots it follows: they got past, so their side is open (a
    follower pushed along a wall away from a doorway turns back towards it).

    Args:
        cfg: ``follow_sources``, ``teammate_priority`` and ``crowd_radius``.
        x: Own state ``[px, py, theta, v]``, shape ``(4,)``.
        x_hat: Unperturbed nominal state, shape ``(4,)`` (``x_hat[0]`` of a horizon).
        others: Perceived robots' states, shape ``(q, 4)`` (positions used).
        guide: Mean position of the robots it follows, shape ``(2,)``; ``None`` for a
            leader or a robot outside any formation.
        yielding: States of the teammates it hears that yield to it (a higher index),
            shape ``(k, 4)``; ``None`` or empty if none.

    Returns:
        ``+1`` (clockwise), ``-1`` (counter-clockwise) or ``0`` (hold the nominal); ``+1``
        when the guide lies on the line to the nominal.
    """
    p = np.asarray(x, dtype=float)[:2]
    others = np.asarray(others, dtype=float).reshape(-1, 4)
    n_near = int(np.sum(np.hypot(*(others[:, :2] - p).T) < cfg.crowd_radius))
    if n_near:
        # Counting is enough: the teammates it hears are also sensed robots (the sensing
        # radius, 1.5 m by default, is far larger than crowd_radius), so as many close
        # yielding teammates as close robots means that every close robot yields.
        if cfg.teammate_priority and yielding is not None and len(yielding):
            mates = np.asarray(yielding, dtype=float).reshape(-1, 4)
            if int(np.sum(np.hypot(*(mates[:, :2] - p).T) < cfg.crowd_radius)) >= n_near:
                return 0
        return 1
    if not cfg.follow_sources or guide is None:
        return 1
    to_nominal = np.asarray(x_hat, dtype=float)[:2] - p
    to_guide = np.asarray(guide, dtype=float) - p
    cross = to_nominal[0] * to_guide[1] - to_nominal[1] * to_guide[0]
    return -1 if cross > 0 else 1


def _check_turn(turn: int) -> None:
    if turn not in (1, 0, -1):
        raise ValueError(
            f"turn must be +1 (clockwise), -1 (counter-clockwise) or 0 (none), got {turn}"
        )


def rotation_angle(cfg: DeadlockConfig, turn: int = 1, angle: float | None = None) -> float:
    """The resolver's clockwise rotation [rad]: ``angle`` if given (an escape,
    ``DeadlockState.angle``), else ``turn * turn_angle``."""
    _check_turn(turn)
    if angle is None:
        return turn * cfg.turn_angle
    if not np.isfinite(angle):
        raise ValueError(f"the resolver's angle must be finite, got {angle}")
    return float(angle)


def rotation_clockwise(cfg: DeadlockConfig, turn: int = 1, angle: float | None = None) -> Array:
    """``R(-turn * phi)``: the planar rotation by ``turn_angle`` to the right (``turn =
    +1``), to the left (``-1``) or none (``0``, the identity), or by ``angle`` clockwise
    when given (:func:`rotation_angle`), shape ``(2, 2)``."""
    phi = rotation_angle(cfg, turn, angle)
    c, s = np.cos(phi), np.sin(phi)
    return np.array([[c, s], [-s, c]])


def transformation(cfg: DeadlockConfig, turn: int = 1) -> Array:
    """The paper's ``T = blockdiag(R(-turn * phi), 1, 1)``, shape ``(4, 4)``."""
    T = np.eye(4)
    T[:2, :2] = rotation_clockwise(cfg, turn)
    return T


def perturb_nominal(
    cfg: DeadlockConfig, x: Array, x_hat: Array, turn: int = 1, angle: float | None = None
) -> Array:
    """Paper eq. (x_tilde): ``x_tilde = T (x_hat - x) + x`` (module docstring).

    Args:
        cfg: ``turn_angle`` and ``rotate_heading``.
        x: The robot's current state, shape ``(4,)`` (or broadcastable to ``x_hat``).
        x_hat: Nominal state ``(4,)`` or a nominal trajectory ``(..., 4)``, e.g. the
            MPC's ``(H + 1, 4)``; every row is rotated about the same current position.
        turn: ``+1`` turns to the right (clockwise, the default), ``-1`` to the left,
            ``0`` not at all (``DeadlockState.turn``, :func:`choose_turn`).
        angle: An escape's rotation in place of ``turn * turn_angle``, clockwise
            positive (``DeadlockState.angle``) [rad].

    Returns:
        ``x_tilde`` of the shape of ``x_hat``, heading wrapped to (-pi, pi].
    """
    x = np.asarray(x, dtype=float)
    x_hat = np.asarray(x_hat, dtype=float)
    if x.shape[-1] != 4 or x_hat.shape[-1] != 4:
        raise ValueError(
            f"perturb_nominal: x and x_hat need a last axis of 4, got {x.shape}, {x_hat.shape}"
        )
    x = np.broadcast_to(x, x_hat.shape)
    out = x_hat.copy()
    rotation = rotation_clockwise(cfg, turn, angle)
    out[..., :2] = x[..., :2] + (x_hat[..., :2] - x[..., :2]) @ rotation.T
    if cfg.rotate_heading:
        out[..., 2] = wrap_angle(x_hat[..., 2] - rotation_angle(cfg, turn, angle))
    return out


def perturb_velocity(
    cfg: DeadlockConfig, velocity: Array, turn: int = 1, angle: float | None = None
) -> Array:
    """The nominal planar velocity under the same rotation, ``R(-phi) p_hat_dot``.

    This is the time derivative of ``p_tilde`` with the pivot ``x`` held over the step (as
    a horizon holds it); a controller with a velocity feed-forward rotates it with the
    nominal position.

    Args:
        cfg: ``turn_angle``.
        velocity: Planar velocities, shape ``(..., 2)`` [m/s].
        turn: ``+1`` to the right, ``-1`` to the left, ``0`` none (as
            :func:`perturb_nominal`).
        angle: An escape's rotation (as :func:`perturb_nominal`) [rad].

    Returns:
        Rotated velocities, shape ``(..., 2)`` [m/s].
    """
    return np.asarray(velocity, dtype=float) @ rotation_clockwise(cfg, turn, angle).T


def replay(
    cfg: DeadlockConfig,
    speed: Array,
    change: Array,
    target_distance: Array,
    dt: float,
) -> NDArray[np.bool_]:
    """Run the detector over a recorded trajectory, every robot independently.

    Args:
        cfg: Thresholds and windows.
        speed: Speed at the start of each step, shape ``(T, N)`` [m/s].
        change: :func:`filter_change` of each step, shape ``(T, N, 2)``.
        target_distance: Distance to slot or goal at the start of each step, shape
            ``(T, N)`` [m].
        dt: Control step [s].

    Returns:
        ``active`` of shape ``(T, N)``: ``active[k, i]`` is the flag in force during step
        ``k`` (the state before the update with step ``k``'s signals, as a controller
        applies it).
    """
    speed = np.asarray(speed, dtype=float)
    change = np.asarray(change, dtype=float)
    if speed.ndim != 2 or np.shape(target_distance) != speed.shape:
        raise ValueError(
            "replay: speed and target_distance need the same shape (T, N), got "
            f"{speed.shape} and {np.shape(target_distance)}"
        )
    if change.shape != (*speed.shape, 2):
        raise ValueError(f"replay: change needs shape {(*speed.shape, 2)}, got {change.shape}")
    n_steps, n_robots = speed.shape
    active = np.zeros((n_steps, n_robots), dtype=bool)
    for i in range(n_robots):
        state = DeadlockState()
        for k in range(n_steps):
            active[k, i] = state.active
            signals = DeadlockSignals(
                float(speed[k, i]),
                float(change[k, i, 0]),
                float(change[k, i, 1]),
                float(target_distance[k, i]),
            )
            _, state = update(cfg, state, signals, dt)
    return active


def activations(active: NDArray[np.bool_]) -> NDArray[np.int64]:
    """Number of times each robot's flag switches on, from ``(T, N)`` flags; ``(N,)``."""
    active = np.asarray(active, dtype=bool)
    if active.size == 0:
        return np.zeros(active.shape[1:], dtype=np.int64)
    rising = active[1:] & ~active[:-1]
    return (rising.sum(axis=0) + active[0]).astype(np.int64)


__all__ = [
    "DeadlockConfig",
    "DeadlockSignals",
    "DeadlockState",
    "activations",
    "choose_turn",
    "cleared",
    "filter_change",
    "intervenes",
    "perturb_nominal",
    "perturb_velocity",
    "replay",
    "resolver_step",
    "rotation_angle",
    "rotation_clockwise",
    "stalled",
    "transformation",
]
