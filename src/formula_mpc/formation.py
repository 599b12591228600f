"""Leader-follower formation: nominal states and formation error (paper III-A, SPEC part 2).

Follower ``i`` with graph neighbours ``j`` (``c_ij = 1``) and leader link ``s_i`` has the
nominal state of paper eq. (Eq.nominalstate)::

    x_hat_i = (sum_j c_ij (x_j + Delta_ij) + s_i (x_r + Delta_ir)) / (sum_j c_ij + s_i)

Offsets are slots in the leader's body frame: ``slot_i`` is where robot ``i`` should sit
relative to the leader (the leader's slot is the origin), so the position part of
``Delta_ij`` is ``R(theta_r) (slot_i - slot_j)`` with ``theta_r`` the leader's heading,
and its heading and speed parts are zero. The leader's heading is the one number every
follower needs beyond its neighbours' states; it is relayed through the communication graph
(paper Assumption 1: delay-free). The nominal heading is the circular mean of the headings
the robot hears (SPEC: "Angles").
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from formula_mpc.dynamics import wrap_angle

Array = NDArray[np.float64]


def rotation(theta: Array) -> Array:
    """Planar rotation matrices; ``theta`` shape ``(...)`` -> ``(..., 2, 2)``."""
    theta = np.asarray(theta, dtype=float)
    out = np.empty((*theta.shape, 2, 2))
    np.cos(theta, out=out[..., 0, 0])
    np.sin(theta, out=out[..., 1, 0])
    np.negative(out[..., 1, 0], out=out[..., 0, 1])
    out[..., 1, 1] = out[..., 0, 0]
    return out


def circular_mean(angles: Array, weights: Array | None = None, axis: int = -1) -> Array:
    """Weighted mean of angles on the circle [rad], reduced over ``axis``."""
    angles = np.asarray(angles, dtype=float)
    if weights is None:  # unit weights: w * sin = sin exactly
        return np.arctan2(np.sin(angles).sum(axis), np.cos(angles).sum(axis))
    w = np.broadcast_to(weights, angles.shape)
    return np.arctan2((w * np.sin(angles)).sum(axis), (w * np.cos(angles)).sum(axis))


def nominal_state(
    slot: Array, ref_slots: Array, ref_states: Array, frame_heading: Array | float
) -> Array:
    """Paper eq. (Eq.nominalstate) for one robot from the states it hears.

    Args:
        slot: The robot's own slot in the leader's body frame, shape ``(2,)`` [m].
        ref_slots: Slots of the ``k`` robots it hears (graph neighbours and, if
            ``s_i = 1``, the leader), shape ``(k, 2)`` [m].
        ref_states: Their states, shape ``(..., k, 4)``; leading axes (for example a
            prediction horizon) are kept.
        frame_heading: Heading of the leader's body frame, shape ``(...)`` or scalar
            [rad].

    Returns:
        Nominal state ``x_hat``, shape ``(..., 4)``.
    """
    ref_states = np.asarray(ref_states, dtype=float)
    ref_slots = np.asarray(ref_slots, dtype=float)
    if ref_states.shape[-2] == 0:
        raise ValueError("nominal_state needs at least one communicated state")
    rot = rotation(np.broadcast_to(frame_heading, ref_states.shape[:-2]))  # (..., 2, 2)
    delta_body = np.asarray(slot, dtype=float) - ref_slots  # (k, 2)
    delta_world = np.einsum("...ab,kb->...ka", rot, delta_body)  # (..., k, 2)
    out = np.empty((*ref_states.shape[:-2], 4))
    out[..., :2] = (ref_states[..., :2] + delta_world).mean(axis=-2)
    out[..., 2] = circular_mean(ref_states[..., 2], axis=-1)
    out[..., 3] = ref_states[..., 3].mean(axis=-1)
    return out


def formation_error(x: Array, x_hat: Array) -> Array:
    """``e = x - x_hat`` with the heading part wrapped to (-pi, pi]; shape ``(..., 4)``."""
    e = np.asarray(x, dtype=float) - np.asarray(x_hat, dtype=float)
    e[..., 2] = wrap_angle(e[..., 2])
    return e


def lyapunov(e: Array) -> Array:
    """``V = e^T e`` over the last axis; shape ``(...)``."""
    e = np.asarray(e, dtype=float)
    return np.einsum("...i,...i->...", e, e)


@dataclass(frozen=True)
class Formation:
    """Formation shape and communication graph, as data.

    Attributes:
        slots: Desired position of each robot in the leader's body frame, shape
            ``(N, 2)``; the leader's row is the origin [m].
        leader: Index of the leader.
        neighbors: ``neighbors[i]`` lists the robots follower ``i`` hears (``c_ij = 1``);
            empty for the leader and for robots outside the formation.
        hears_leader: ``hears_leader[i]`` is ``s_i``.
        members: Which robots belong to the formation (followers and the leader).
    """

    slots: Array
    leader: int
    neighbors: tuple[tuple[int, ...], ...]
    hears_leader: tuple[bool, ...]
    members: tuple[bool, ...]

    def __post_init__(self) -> None:
        n = len(self.slots)
        if np.shape(self.slots) != (n, 2):
            raise ValueError(f"slots must have shape (N, 2), got {np.shape(self.slots)}")
        if not (len(self.neighbors) == len(self.hears_leader) == len(self.members) == n):
            raise ValueError("neighbors, hears_leader and members need one entry per robot")
        for i in self.followers:
            if not self.neighbors[i] and not self.hears_leader[i]:
                raise ValueError(f"follower {i} hears nobody: give it neighbours or s_i = 1")
            if i in self.neighbors[i]:
                raise ValueError(f"follower {i} lists itself as a neighbour")

    @property
    def n_robots(self) -> int:
        """Number of robots ``N``."""
        return len(self.slots)

    @property
    def followers(self) -> tuple[int, ...]:
        """Indices of the formation's followers."""
        return tuple(i for i in range(self.n_robots) if self.members[i] and i != self.leader)

    def sources(self, i: int) -> tuple[int, ...]:
        """Robots whose states enter follower ``i``'s nominal state (neighbours, leader)."""
        heard = list(self.neighbors[i])
        if self.hears_leader[i] and self.leader not in heard:
            heard.append(self.leader)
        return tuple(heard)

    def links(self) -> tuple[tuple[int, int], ...]:
        """The communication graph's edges: each follower with every robot it hears
        (:meth:`sources`), as pairs ``(i, j)`` with ``i < j``, each once, sorted."""
        pairs = {(min(i, j), max(i, j)) for i in self.followers for j in self.sources(i)}
        return tuple(sorted(pairs))

    def nominal_states(self, states: Array) -> Array:
        """Nominal state of every follower; shape ``(..., N, 4)`` from ``(..., N, 4)``.

        Rows of robots that are not followers are NaN.
        """
        states = np.asarray(states, dtype=float)
        out = np.full(states.shape, np.nan)
        for i in self.followers:
            src = list(self.sources(i))
            out[..., i, :] = nominal_state(
                self.slots[i], self.slots[src], states[..., src, :], states[..., self.leader, 2]
            )
        return out
