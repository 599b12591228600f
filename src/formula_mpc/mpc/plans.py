"""What robots communicate, and the horizon data built from it.

Communication choice (``docs/mpc.md``): every robot broadcasts the state trajectory it
planned at the previous step. A receiver shifts that plan by one step (the distributed-MPC
practice), re-anchors it on the sender's current state, and feeds the plans of its
sources through paper eq. (Eq.nominalstate) (``formation.nominal_state``) to get its
nominal trajectory ``x_hat_0 .. x_hat_H``. When a plan is missing (first step, a sender
without one) the sender's current state is extrapolated at constant speed and heading.
The same plans, as moving circles, give the MPC-CBF baseline its neighbour barriers.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from formula_mpc.dynamics import wrap_angle

Array = NDArray[np.float64]

_sum = np.add.reduce


def constant_velocity_plan(state: Array, steps: int, dt: float) -> Array:
    """Extrapolate a state at constant speed and heading.

    Args:
        state: State ``[px, py, theta, v]``, shape ``(..., 4)``.
        steps: Horizon ``H``.
        dt: Step [s].

    Returns:
        States at ``t, t + dt, .., t + H dt``, shape ``(..., H + 1, 4)``.
    """
    state = np.asarray(state, dtype=float)
    times = np.arange(steps + 1) * dt  # (H + 1,)
    out = np.repeat(state[..., None, :], steps + 1, axis=-2)
    speed = state[..., None, 3] * times
    out[..., 0] += speed * np.cos(state[..., None, 2])
    out[..., 1] += speed * np.sin(state[..., None, 2])
    return out


def shift_plan(plan: Array, dt: float, current: Array | None = None) -> Array:
    """Advance a broadcast plan by one step.

    The plan made at ``t - dt`` covers ``t - dt .. t + (H - 1) dt``; drop its first state
    and extend the last at constant speed and heading. With ``current`` (the sender's
    state now), the whole shifted plan is translated so that it starts there (position,
    heading and speed offsets; the heading offset wrapped), which keeps it consistent when
    the sender applied an input other than its plan's first (a safety filter).

    Args:
        plan: Planned states, shape ``(..., H + 1, 4)``.
        dt: Step [s].
        current: The sender's current state, shape ``(..., 4)``, or ``None``.

    Returns:
        Shifted plan, shape ``(..., H + 1, 4)``.
    """
    plan = np.asarray(plan, dtype=float)
    out = np.empty_like(plan)
    out[..., :-1, :] = plan[..., 1:, :]
    last = out[..., -1, :]
    last[...] = plan[..., -1, :]
    step = dt * last[..., 3]
    last[..., 0] += step * np.cos(last[..., 2])
    last[..., 1] += step * np.sin(last[..., 2])
    if current is not None:
        offset = np.asarray(current, dtype=float) - out[..., 0, :]
        offset[..., 2] = wrap_angle(offset[..., 2])
        out += offset[..., None, :]
    return out


def source_trajectories(
    source_states: Array, source_plans: Array | None, steps: int, dt: float
) -> Array:
    """Predicted trajectories of the robots a robot hears.

    Args:
        source_states: Their current states, shape ``(k, 4)``.
        source_plans: Their plans broadcast at the previous step, shape ``(k, H' + 1, 4)``,
            or ``None``. Used when ``H' = H``; rows holding NaN fall back too.
        steps: Horizon ``H``.
        dt: Step [s].

    Returns:
        Trajectories, shape ``(k, H + 1, 4)``: shifted, re-anchored plans, or
        constant-velocity extrapolation where a plan is missing.
    """
    source_states = np.asarray(source_states, dtype=float)
    if source_plans is None or np.shape(source_plans)[-2] != steps + 1:
        return constant_velocity_plan(source_states, steps, dt)
    out = shift_plan(source_plans, dt, current=source_states)
    if not math.isfinite(_sum(out, axis=None)):
        usable = np.isfinite(out).all(axis=(-1, -2))
        out[~usable] = constant_velocity_plan(source_states[~usable], steps, dt)
    return out


def frame_headings(frame_heading: float | Array, frame_plan: Array | None, steps: int) -> Array:
    """The leader's heading (the formation frame) along the horizon.

    Args:
        frame_heading: The leader's heading now, relayed through the graph [rad]; an
            array ``(...,)`` for a batch of robots.
        frame_plan: The leader's planned headings broadcast at the previous step, shape
            ``(..., H + 1)`` with the batch dimensions of ``frame_heading``, or ``None``
            (a plan of any other shape is ignored). A row holding NaN or inf is ignored
            on its own.
        steps: Horizon ``H``.

    Returns:
        Headings at ``t .. t + H dt``, shape ``(..., H + 1)`` [rad]: the shifted plan
        re-anchored on ``frame_heading``, or ``frame_heading`` held constant.
    """
    heading = np.asarray(frame_heading, dtype=float)
    out = np.empty((*heading.shape, steps + 1))
    out[...] = heading[..., None]
    if frame_plan is not None and np.shape(frame_plan) == out.shape:
        plan = np.asarray(frame_plan, dtype=float)
        shift = plan[..., 1:] - plan[..., 1:2]  # the shifted plan, relative to its first
        out[..., :-1] += shift
        out[..., -1] += shift[..., -1]
        bad = ~np.isfinite(_sum(shift, -1))
        if bad.any():  # a plan holding NaN or inf: that heading held constant
            out[bad] = heading[bad][..., None]
    return out


def nominal_trajectory(
    slot: Array,
    source_slots: Array,
    trajectories: Array,
    headings: Array | float,
    counts: Array | None = None,
) -> Array:
    """Paper eq. (Eq.nominalstate) along the horizon.

    The same equation as ``formation.nominal_state`` (which it matches to rounding),
    arranged for a horizon: the mean of the rotated offsets is the rotated mean offset,
    ``mean_j R(theta_t) (slot - slot_j) = R(theta_t) (slot - mean_j slot_j)``. Leading
    batch dimensions ``...`` (robots) are computed element by element.

    Args:
        slot: The robot's slot in the leader's body frame, shape ``(..., 2)`` [m].
        source_slots: Slots of the robots it hears, shape ``(..., k, 2)`` [m].
        trajectories: Their predicted trajectories, shape ``(..., k, H + 1, 4)``.
        headings: The formation frame's heading along the horizon, shape
            ``(..., H + 1)`` (see :func:`frame_headings`), or a scalar [rad].
        counts: For robots with different numbers of sources in one batch: each one's
            number, shape ``(...,)``, integers between 1 and ``k``; its first ``counts``
            sources are its own and the rest of the ``k`` axis is ignored (those entries,
            whatever they hold, enter the sums as zeros). ``None``: all ``k`` are every
            robot's.

    Returns:
        Nominal states ``x_hat_0 .. x_hat_H``, shape ``(..., H + 1, 4)``.
    """
    trajectories = np.asarray(trajectories, dtype=float)
    source_slots = np.asarray(source_slots, dtype=float)
    k = trajectories.shape[-3]
    if k == 0:
        raise ValueError("nominal_trajectory needs at least one source trajectory")
    own = None  # (..., k): which entries of the source axis are the robot's own
    per_slot: Array | int = k  # divisors of the source sums, broadcast to slots and states
    per_state: Array | int = k
    if counts is not None:
        number = np.asarray(counts)
        if (
            number.shape != trajectories.shape[:-3]
            or not np.issubdtype(number.dtype, np.integer)
            or not np.all((number >= 1) & (number <= k))
        ):
            raise ValueError(f"counts needs one integer in 1..{k} per robot")
        own = np.arange(k) < number[..., None]
        trajectories = np.where(own[..., None, None], trajectories, 0.0)
        source_slots = np.where(own[..., None], source_slots, 0.0)
        per_slot = number.astype(float)[..., None]
        per_state = per_slot[..., None]
    slot = np.asarray(slot, dtype=float)
    offset = slot - _sum(source_slots, -2) / per_slot  # (..., 2)
    out = np.empty(trajectories.shape[:-3] + trajectories.shape[-2:])
    np.divide(_sum(trajectories, -3), per_state, out=out)  # mean positions and speeds
    frame = np.broadcast_to(np.asarray(headings, dtype=float), out.shape[:-1])
    rotation = np.empty(offset.shape[:-1], dtype=complex)
    rotation.real, rotation.imag = offset[..., 0], offset[..., 1]
    rotated = np.exp(1j * frame) * rotation[..., None]  # R(theta_t) offset
    out[..., :2] += rotated.view(float).reshape((*out.shape[:-1], 2))
    headings_heard = trajectories[..., 2]
    sines, cosines = np.sin(headings_heard), np.cos(headings_heard)
    if own is not None:
        np.copyto(cosines, 0.0, where=~own[..., None])  # the sines of 0.0 are 0.0
    out[..., 2] = np.arctan2(_sum(sines, -2), _sum(cosines, -2))
    return out


def circles_over_horizon(
    obstacles: Array,
    others: Array,
    others_radius: Array,
    robot_radius: float,
    clearance: float,
    steps: int,
) -> tuple[Array, Array]:
    """Keep-out circles for the MPC-CBF rows: static obstacles and moving robots.

    Args:
        obstacles: Circular obstacles ``[x, y, r]``, shape ``(m, 3)`` [m].
        others: Other robots' predicted trajectories, shape ``(q, H + 1, 4)``.
        others_radius: Their radii, shape ``(q,)`` [m].
        robot_radius: Own radius [m].
        clearance: Safety distance plus margin, added to every keep-out radius [m].
        steps: Horizon ``H``.

    Returns:
        ``(centers, radii)`` of shapes ``(H + 1, m + q, 2)`` and ``(H + 1, m + q)``
        [m]; obstacles first, then robots. The keep-out radius is
        ``robot_radius + r + clearance``.
    """
    obstacles = np.asarray(obstacles, dtype=float).reshape(-1, 3)
    others = np.asarray(others, dtype=float).reshape(-1, steps + 1, 4)
    others_radius = np.asarray(others_radius, dtype=float).reshape(-1)
    m, q = len(obstacles), len(others)
    centers = np.empty((steps + 1, m + q, 2))
    centers[:, :m] = obstacles[:, :2]
    centers[:, m:] = np.swapaxes(others[..., :2], 0, 1)
    radii = np.empty((steps + 1, m + q))
    radii[:, :m] = obstacles[:, 2] + robot_radius + clearance
    radii[:, m:] = others_radius + robot_radius + clearance
    return centers, radii
