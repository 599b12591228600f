"""QP safety filter over a team: barrier rows for every perceived circle and wall, one small
QP per robot (SPEC part 5).

The rows are :mod:`formula_mpc.barrier_rows` (second-order exponential-CBF rows, sound for
the unicycle, moving circles included); the QP and its fallbacks are
:mod:`formula_mpc.filter_qp`. :class:`SafetyFilter` evaluates the barrier for every
(robot, circle) pair of a batch at once, builds the rows, and certifies each robot. A
robot at rest that a moving obstacle would reach gets an evasive reference
(:mod:`formula_mpc.evasion`, ``BarrierFilterConfig.evasion_horizon``) in place of its
nominal input, which the rows then certify like any other.

**Responsibility.** The split is sound only while both robots keep their half. A robot
whose own QP was infeasible, or that runs no filter, does not: then its neighbour takes
the whole condition (``share = 1``) with the other robot's known acceleration
``a_other`` in the row, ``b = -(p_rel_dot^T H p_rel_dot + k1 h_dot + k0 h) + grad h .
a_other`` (the world passes both on in a second round of the step,
:func:`formula_mpc.simulate.simulate`).

**Initial conditions.** The exponential CBF keeps ``h >= 0`` only if ``psi1 = h_dot +
alpha1 h >= 0`` holds already; a robot that starts (or finds itself) moving fast towards
a circle violates it while ``h > 0``. For such a row the filter raises ``alpha1`` to
``-h_dot / h``, the least rate with ``psi1 >= 0``: ``h`` then still cannot reach zero
while the rows hold, and a state that no admissible input can keep safe shows up as an
infeasible QP at once, not as an unsafe step reported feasible.

**Unsafe starts.** A robot that begins a step already closer than ``s`` to something it
perceives (or across a wall) is outside every safe set; the filter still returns its best
input, but reports ``INFEASIBLE``: no step that starts unsafe is recorded as feasible.

**Walls.** The workspace's edges enter as linear barriers ``h = offset - n . p - R -
margin`` (outward normal ``n``; :func:`wall_planes`), with the same rows (``H = 0``),
for the walls within the sensing radius.

The filter solves ``min (u - u_ref)^T W (u - u_ref)`` subject to these rows and the input
box, with daqp. If the rows cannot all hold inside the box, it solves the same QP with a
penalised slack on every row (always feasible) and reports ``FilterStatus.INFEASIBLE``;
it never returns NaN and never leaves the box.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from formula_mpc.barrier_rows import cbf_rows, pair_rows, wall_gaps, wall_planes
from formula_mpc.barriers.base import Barrier
from formula_mpc.config import BarrierFilterConfig
from formula_mpc.dynamics import Unicycle
from formula_mpc.evasion import drifting, evasive_references, surroundings
from formula_mpc.filter_pairs import (
    NEIGHBOUR_SHARE,
    inflated,
    team_pairs,
    with_obstacle_velocities,
)
from formula_mpc.filter_qp import (
    COOPERATING,
    FilterStatus,
    project,
    reference_status,
    row_residual,
    row_scale,
)

Array = NDArray[np.float64]


@dataclass(frozen=True)
class FilterResult:
    """Outcome of :meth:`SafetyFilter.certify`.

    Attributes:
        u: Certified input ``[a, omega]``, shape ``(2,)``, inside the input box.
        status: Whether the filter was inactive, active or infeasible.
        max_violation: Largest ``b - A u`` over the barrier rows (``<= 0`` when every
            row holds) [barrier units / s^2].
        n_rows: Number of barrier rows.
        bounds: The input box ``(lower, upper)`` it certified against, each ``(2,)``
            (``Unicycle.input_bounds`` at the state), e.g. for the deadlock detector.
        fallbacks: Circles the barrier left to the analytic barrier (outside a learned
            barrier's certified domain).
    """

    u: Array
    status: FilterStatus
    max_violation: float
    n_rows: int
    bounds: tuple[Array, Array]
    fallbacks: int = 0


@dataclass(frozen=True)
class SafetyFilter:
    """Certifies robots' inputs against the circles and walls they perceive.

    Attributes:
        barrier: Position barrier (analytic or learned).
        dynamics: The robot model, for the input box.
        config: Barrier rates, margin, slack weight and input weights.
        dt: Control step, for the speed-aware input box [s].
        safety_distance: The safety distance ``s`` [m]. When set, a robot that starts its
            step closer than ``s`` to a circle it perceives, or across a wall, is reported
            ``INFEASIBLE`` whatever its QP: the barrier's guarantee holds only from a safe
            state, and the run's records must not call the step safe.
    """

    barrier: Barrier
    dynamics: Unicycle
    config: BarrierFilterConfig
    dt: float
    safety_distance: float | None = None

    def certify_one(
        self,
        state: Array,
        u_ref: Array,
        obstacles: Array,
        others: Array,
        others_radius: Array | float,
        *,
        walls: Array | None = None,
        others_share: Array | None = None,
        others_acceleration: Array | None = None,
        obstacles_velocity: Array | None = None,
    ) -> FilterResult:
        """:meth:`certify` for one robot (a batch of one): ``state`` ``(4,)``, ``u_ref``
        ``(2,)``, and what it perceives, each as one entry of :meth:`certify`'s lists."""
        return self.certify(
            np.asarray(state, dtype=float).reshape(1, 4),
            np.asarray(u_ref, dtype=float).reshape(1, 2),
            [obstacles],
            [others],
            [others_radius],
            walls=None if walls is None else [walls],
            others_share=None if others_share is None else [others_share],
            others_acceleration=None if others_acceleration is None else [others_acceleration],
            obstacles_velocity=None if obstacles_velocity is None else [obstacles_velocity],
        )[0]

    def certify(
        self,
        states: Array,
        u_refs: Array,
        obstacles: Sequence[Array],
        others: Sequence[Array],
        others_radius: Sequence[Array | float],
        *,
        walls: Sequence[Array | None] | None = None,
        others_share: Sequence[Array | None] | None = None,
        others_acceleration: Sequence[Array | None] | None = None,
        obstacles_velocity: Sequence[Array | None] | None = None,
        others_failed: Sequence[NDArray[np.bool_] | None] | None = None,
    ) -> list[FilterResult]:
        """Closest admissible inputs to ``u_refs`` that satisfy every barrier row, for
        ``B`` robots (a robot alone is a batch of one). Given ``obstacles_velocity`` (or
        ``others_failed``, for failed robots drifting on), a robot whose nominal input
        would bring it too close to a moving obstacle is projected from an evasive
        reference instead (:mod:`formula_mpc.evasion`; off with
        ``config.evasion_horizon = 0``), and its result is then ``ACTIVE`` even where no
        row binds.

        The barrier is evaluated once for every (robot, circle) pair of the batch and the
        rows of :func:`pair_rows` are built for all pairs at once; each robot's QP is then
        solved on its own. Never raises on infeasibility.

        Args:
            states: The robots' states, shape ``(B, 4)``.
            u_refs: Their nominal inputs, shape ``(B, 2)``.
            obstacles: Per robot, the obstacles it perceives, shape ``(m_i, 3)`` [m].
            others: Per robot, the robots it perceives, shape ``(q_i, 4)``.
            others_radius: Their radii, shape ``(q_i,)`` [m].
            walls: Per robot, its perceived walls (or ``None``); ``None``: no walls.
            others_share: Per robot, the fraction of each robot-robot condition it takes,
                shape ``(q_i,)`` (or ``None``: :data:`NEIGHBOUR_SHARE` for every robot).
            others_acceleration: Per robot, the known accelerations of the robots it
                perceives, shape ``(q_i, 2)`` [m/s^2], entering the rows whose whole
                condition it takes (or ``None``: zero).
            obstacles_velocity: Per robot, the velocities of the obstacles it perceives,
                shape ``(m_i, 2)`` [m/s] (or ``None``: static); ``None``: all static.
            others_failed: Per robot, which of the robots it perceives have failed, shape
                ``(q_i,)`` (or ``None``: none); a failed one that drifts on is evaded like a
                moving obstacle (:func:`formula_mpc.evasion.drifting`).

        Returns:
            One :class:`FilterResult` per robot, in order.
        """
        states = np.asarray(states, dtype=float).reshape(-1, 4)
        u_refs = np.asarray(u_refs, dtype=float).reshape(-1, 2)
        count = len(states)
        optional = [
            g
            for g in (walls, others_share, others_acceleration, obstacles_velocity)
            if g is not None
        ]
        sizes_given = {len(u_refs), len(obstacles), len(others), len(others_radius)}
        if sizes_given | {len(g) for g in optional} != {count}:
            raise ValueError(
                f"certify needs one entry per robot: {count} states, {len(u_refs)} "
                f"inputs, {len(obstacles)} obstacle sets, {len(others)} neighbour sets, "
                f"{len(others_radius)} radius sets"
            )
        references = u_refs
        anything_moves = obstacles_velocity is not None or others_failed is not None
        if anything_moves and self.config.evasion_horizon > 0.0:
            references = self._evasive(
                states,
                u_refs,
                obstacles,
                obstacles_velocity,
                others,
                others_radius,
                walls,
                others_failed,
                others_acceleration,
            )
        reserve = None
        if obstacles_velocity is not None and self.config.obstacle_lookahead > 0.0:
            obstacles, reserve = inflated(
                obstacles, obstacles_velocity, self.config.obstacle_lookahead
            )
        pairs = team_pairs(
            self.barrier,
            self.dynamics.params.radius,
            self.config.margin,
            self.safety_distance,
            states,
            obstacles,
            others,
            others_radius,
            walls,
            others_share,
            others_acceleration,
            reserve,
        )
        if obstacles_velocity is not None:
            pairs = with_obstacle_velocities(
                pairs, obstacles_velocity, self.config.obstacle_acceleration
            )
        ends = np.cumsum(pairs.sizes)
        if len(pairs.h):
            # Each robot's cosine and sine as cbf_rows takes them (math, not numpy).
            turns = np.array([(math.cos(t), math.sin(t)) for t in states[:, 2].tolist()])
            A, b = pair_rows(
                turns[pairs.owner, 0],
                turns[pairs.owner, 1],
                states[pairs.owner, 3],
                pairs.h,
                pairs.grad,
                pairs.hess,
                pairs.velocity,
                pairs.share,
                self.config.alpha1,
                self.config.alpha2,
                pairs.acceleration,
            )
        else:
            A, b = np.zeros((0, 2)), np.zeros(0)
        fallbacks = np.bincount(pairs.owner[pairs.fallback], minlength=count)
        unsafe_start = np.bincount(pairs.owner[pairs.unsafe], minlength=count) > 0
        lowers, uppers = self.dynamics.input_bounds(states, self.dt)
        boxes = list(zip(lowers, uppers, strict=True))
        screened = self._screen(references, boxes, A, b, ends - pairs.sizes, pairs.sizes)
        results = []
        for i, (lower, upper) in enumerate(boxes):
            start, stop = int(ends[i] - pairs.sizes[i]), int(ends[i])
            answer = screened[i]
            if answer is None:  # a row binds (or something is not finite): the QP
                answer = project(
                    references[i],
                    A[start:stop],
                    b[start:stop],
                    lower,
                    upper,
                    self._weights,
                    self.config.slack_weight,
                )
            u, status, violation = answer
            if status == FilterStatus.INACTIVE and references is not u_refs:
                status = reference_status(u, u_refs[i])
            if unsafe_start[i]:
                status = FilterStatus.INFEASIBLE
            results.append(
                FilterResult(
                    u=u,
                    status=status,
                    max_violation=violation,
                    n_rows=stop - start,
                    bounds=(lower, upper),
                    fallbacks=int(fallbacks[i]),
                )
            )
        return results

    def _evasive(
        self,
        states: Array,
        u_refs: Array,
        obstacles: Sequence[Array],
        velocities: Sequence[Array | None] | None,
        others: Sequence[Array],
        others_radius: Sequence[Array | float],
        walls: Sequence[Array | None] | None,
        others_failed: Sequence[NDArray[np.bool_] | None] | None,
        others_acceleration: Sequence[Array | None] | None,
    ) -> Array:
        """``u_refs`` with the evasive input of every robot that a moving obstacle it
        perceives would come too close to (:mod:`formula_mpc.evasion`), shape ``(B, 2)``.
        A moving obstacle is an obstacle with a velocity, or a robot that drifts
        (:func:`formula_mpc.evasion.drifting`). Only robots that perceive one are looked
        at; a count mismatch of obstacles and velocities is left to
        :func:`with_obstacle_velocities` to report."""
        looked_at, seen = [], []
        for i in range(len(states)):
            circles = np.asarray(obstacles[i], dtype=float).reshape(-1, 3)
            given = None if velocities is None else velocities[i]
            v = np.zeros((len(circles), 2)) if given is None else np.asarray(given, dtype=float)
            v = v.reshape(-1, 2)
            if len(v) != len(circles):
                continue
            neighbours = np.asarray(others[i], dtype=float).reshape(-1, 4)
            adrift = drifting(
                neighbours,
                None if others_failed is None else others_failed[i],
                None if others_acceleration is None else others_acceleration[i],
            )
            if not (np.any(v) or adrift.any()):
                continue
            w = None if walls is None else walls[i]
            looked_at.append(i)
            seen.append(surroundings(circles, v, neighbours, others_radius[i], w, adrift))
        if not looked_at:
            return u_refs
        references = np.array(u_refs, dtype=float, copy=True)
        references[looked_at], _ = evasive_references(
            states[looked_at],
            u_refs[looked_at],
            seen,
            self.dynamics.params,
            0.0 if self.safety_distance is None else self.safety_distance,
            self.config.margin,
            self.config.obstacle_lookahead,
            self.config.evasion_horizon,
            self.config.evasion_headings,
        )
        return references

    @staticmethod
    def _screen(
        u_refs: Array,
        boxes: Sequence[tuple[Array, Array]],
        A: Array,
        b: Array,
        starts: Array,
        sizes: Array,
    ) -> list[tuple[Array, FilterStatus, float] | None]:
        """:func:`project`'s answer for every robot whose rows its boxed nominal input
        already satisfies (most robots at most steps), for the team at once; ``None`` for
        the others. The arithmetic of :func:`project`, element by element.

        Args:
            u_refs: Nominal inputs, shape ``(B, 2)``.
            boxes: Each robot's input box ``(lower, upper)``.
            A: All robots' rows, shape ``(P, 2)``, robot by robot.
            b: Their bounds, shape ``(P,)``.
            starts: Each robot's first row, shape ``(B,)``.
            sizes: Its number of rows, shape ``(B,)``.
        """
        lower = np.array([box[0] for box in boxes]).reshape(-1, 2)
        upper = np.array([box[1] for box in boxes]).reshape(-1, 2)
        u_box = np.minimum(np.maximum(u_refs, lower), upper)
        finite = np.isfinite(u_refs).all(axis=1).tolist()
        out: list[tuple[Array, FilterStatus, float] | None] = [None] * len(u_refs)
        with_rows = np.flatnonzero(sizes)
        if len(with_rows):
            owner = np.repeat(np.arange(len(u_refs)), sizes)
            with np.errstate(invalid="ignore", over="ignore"):  # non-finite rows: project's
                residual = row_residual(A, b, u_box[owner, 0], u_box[owner, 1])
                margin = residual - row_scale(A, b)
            first = starts[with_rows]
            worst = np.full(len(u_refs), np.nan)  # min margin; NaN: no verdict
            worst[with_rows] = np.minimum.reduceat(margin, first)
            # Every margin finite (a row with NaN or inf goes to project for its verdict).
            bounded = np.zeros(len(u_refs), dtype=bool)
            bounded[with_rows] = np.maximum.reduceat(np.abs(margin), first) < np.inf
            lowest = np.zeros(len(u_refs))
            lowest[with_rows] = np.minimum.reduceat(residual, first)
            passes = ((worst >= 0.0) & bounded).tolist()
            for i in with_rows.tolist():
                if finite[i] and passes[i]:
                    u = u_box[i]
                    out[i] = (u, reference_status(u, u_refs[i]), float(-lowest[i]))
        for i in np.flatnonzero(sizes == 0).tolist():
            if finite[i]:
                out[i] = (u_box[i], reference_status(u_box[i], u_refs[i]), -np.inf)
        return out

    @functools.cached_property
    def _weights(self) -> Array:
        """Diagonal of the input weight ``W``, ``(1, input_weight_omega)``, shape ``(2,)``."""
        weights = np.array([1.0, self.config.input_weight_omega])
        weights.flags.writeable = False
        return weights


__all__ = [
    "COOPERATING",
    "NEIGHBOUR_SHARE",
    "FilterResult",
    "FilterStatus",
    "SafetyFilter",
    "cbf_rows",
    "pair_rows",
    "project",
    "wall_gaps",
    "wall_planes",
]
