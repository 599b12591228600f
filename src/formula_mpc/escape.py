"""The way round a blockage: the first leg of the shortest free path through what a robot
perceives, as a rotation of its nominal (the deadlock resolver's escape).

The fixed rotation of the deadlock resolver (:mod:`formula_mpc.deadlock`) is a traffic
rule between robots that all yield. A failed robot does not yield: a follower wedged
between it and an obstacle, or sent round it by a relayed slot, can keep turning into the
same blocked half-plane. :func:`escape_angle` instead looks at the free space.

It lays a square grid of ``cell`` over the disk of radius ``reach`` around the robot. A
cell is free when the robot's footprint there keeps ``clearance`` from every perceived
circle (obstacles and robots) and wall; near the robot, a barrier it already stands closer
to than that bounds the cells by its present gap instead (so a robot touching a barrier
can step away along it, but not into it). A Dijkstra search over the free cells
(8-connected) gives each its path length ``g`` from the robot. The best exit is the free
cell on the disk's rim, or within ``target_tolerance`` of the target, with the least
``g + |cell - target|`` (beyond the rim the straight line is the optimistic remainder).
The escape heading points at the farthest point of the path, at most ``lookahead`` along
it, that a free straight line reaches (round a corner it is the tangent). The angle
returned is the clockwise rotation that turns the robot's bearing to its target onto that
heading, ``wrap(bearing - heading)`` (the resolver's ``phi``, with sign).

A pure function of numpy arrays; a few milliseconds on the default grid (about 2,800
cells), computed when the detector fires for a robot that knows of a failure and at
every step of the escape that follows (:func:`formula_mpc.controllers.base.escape_step`).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra

from formula_mpc.dynamics import wrap_angle

Array = NDArray[np.float64]

_NEIGHBOURS = ((1, 0), (-1, 0), (0, 1), (0, -1), (1, 1), (1, -1), (-1, 1), (-1, -1))


def free_cells(
    points: Array,
    position: Array,
    circles: Array,
    walls: Array,
    radius: float,
    clearance: float,
    near: float = 0.15,
) -> NDArray[np.bool_]:
    """Which of ``points`` (shape ``(n, 2)``) a footprint of ``radius`` may stand on.

    Args:
        points: Cell centres, shape ``(n, 2)`` [m].
        position: The robot's position, shape ``(2,)`` [m].
        circles: Perceived circles ``[x, y, r]`` (obstacles and robots), shape ``(m, 3)``.
        walls: Wall rows ``[nx, ny, offset]`` (inside: ``n . p <= offset``), shape ``(w, 3)``.
        radius: The robot's footprint radius [m].
        clearance: Gap to keep from every circle and wall [m].
        near: Within this distance of the robot, a barrier it already stands closer to
            than ``clearance`` bounds the cells by its present gap instead [m].

    Returns:
        Shape ``(n,)``: free cells (module docstring).
    """
    free = np.ones(len(points), dtype=bool)
    close = (np.hypot(*(points - position).T) <= near)[:, None]
    circles = np.asarray(circles, dtype=float).reshape(-1, 3)
    if len(circles):
        need = circles[:, 2] + radius + clearance
        now = np.hypot(*(position - circles[:, :2]).T)
        bound = np.where(close, np.minimum(need, now - 1e-9)[None, :], need[None, :])
        gaps = np.hypot(
            points[:, None, 0] - circles[None, :, 0], points[:, None, 1] - circles[None, :, 1]
        )
        free &= np.all(gaps >= bound, axis=1)
    walls = np.asarray(walls, dtype=float).reshape(-1, 3)
    if len(walls):
        need = radius + clearance
        now = walls[:, 2] - walls[:, :2] @ position
        bound = np.where(close, np.minimum(need, now - 1e-9)[None, :], need)
        gaps = walls[None, :, 2] - points @ walls[:, :2].T
        free &= np.all(gaps >= bound, axis=1)
    return free


def escape_path(
    position: Array,
    target: Array,
    circles: Array,
    walls: Array,
    radius: float,
    clearance: float,
    *,
    reach: float = 1.5,
    cell: float = 0.05,
    target_tolerance: float = 0.15,
) -> Array | None:
    """The shortest free path from ``position`` towards ``target`` within ``reach``.

    Args:
        position: The robot's position, shape ``(2,)`` [m].
        target: Where it should go (its slot or goal; may lie beyond ``reach``), ``(2,)``.
        circles, walls, radius, clearance: As :func:`free_cells`.
        reach: Radius of the searched disk, the sensing radius [m].
        cell: Grid spacing [m].
        target_tolerance: Cells this close to ``target`` are exits too [m].

    Returns:
        Path points from the robot to the chosen exit, shape ``(n, 2)`` [m] (the first row
        is ``position``), or ``None`` when no exit is reachable.
    """
    p = np.asarray(position, dtype=float)[:2]
    goal = np.asarray(target, dtype=float)[:2]
    if not (reach > 0 and cell > 0 and reach / cell <= 200):
        raise ValueError(f"escape_path: need 0 < cell, reach <= 200 cells; got {cell}, {reach}")
    if not (np.all(np.isfinite(p)) and np.all(np.isfinite(goal))):
        return None
    half = int(np.floor(reach / cell))
    ij = np.stack(np.meshgrid(np.arange(-half, half + 1), np.arange(-half, half + 1)), -1)
    ij = ij.reshape(-1, 2)
    ij = ij[np.hypot(ij[:, 0], ij[:, 1]) * cell <= reach]
    points = p + cell * ij
    free = free_cells(points, p, circles, walls, radius, clearance)
    origin = int(np.flatnonzero((ij[:, 0] == 0) & (ij[:, 1] == 0))[0])
    free[origin] = True
    index = np.full((2 * half + 1, 2 * half + 1), -1, dtype=np.int64)
    index[ij[:, 0] + half, ij[:, 1] + half] = np.arange(len(ij))
    rows, cols, weights = [], [], []
    on_rim = np.zeros(len(ij), dtype=bool)
    for di, dj in _NEIGHBOURS:
        ni, nj = ij[:, 0] + di, ij[:, 1] + dj
        inside = (np.abs(ni) <= half) & (np.abs(nj) <= half)
        other = np.full(len(ij), -1, dtype=np.int64)
        other[inside] = index[ni[inside] + half, nj[inside] + half]
        on_rim |= other < 0
        ok = (other >= 0) & free
        ok[ok] &= free[other[ok]]
        rows.append(np.flatnonzero(ok))
        cols.append(other[ok])
        weights.append(np.full(int(ok.sum()), cell * np.hypot(di, dj)))
    graph = coo_matrix(
        (np.concatenate(weights), (np.concatenate(rows), np.concatenate(cols))),
        shape=(len(ij), len(ij)),
    ).tocsr()
    g, previous = dijkstra(graph, indices=origin, return_predecessors=True)
    remainder = np.hypot(*(points - goal).T)
    exits = np.isfinite(g) & free & (on_rim | (remainder <= target_tolerance))
    if not exits.any():
        return None
    best = int(np.argmin(np.where(exits, g + remainder, np.inf)))
    path = [best]
    while path[-1] != origin:
        path.append(int(previous[path[-1]]))
    return points[path[::-1]]


def escape_angle(
    position: Array,
    target: Array,
    circles: Array,
    walls: Array,
    radius: float,
    clearance: float,
    *,
    reach: float = 1.5,
    cell: float = 0.05,
    lookahead: float = 0.5,
) -> float | None:
    """The clockwise rotation [rad] that points the bearing to ``target`` along the first
    leg of :func:`escape_path` (module docstring), in ``(-pi, pi]``; ``None`` without a
    path, or when the robot stands on its target."""
    p = np.asarray(position, dtype=float)[:2]
    goal = np.asarray(target, dtype=float)[:2]
    to_target = goal - p
    if not np.hypot(*to_target) > cell:
        return None
    path = escape_path(p, goal, circles, walls, radius, clearance, reach=reach, cell=cell)
    if path is None or len(path) < 2:
        return None
    along = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(path, axis=0).T))])
    last = min(int(np.searchsorted(along, lookahead)), len(path) - 1)
    aim = path[1] - p
    for point in path[last:1:-1]:  # the farthest point within reach of a free straight line
        steps = np.linspace(0.0, 1.0, max(2, int(np.ceil(np.hypot(*(point - p)) / cell * 2))))
        line = p + steps[:, None] * (point - p)
        if free_cells(line, p, circles, walls, radius, clearance).all():
            aim = point - p
            break
    bearing = np.arctan2(to_target[1], to_target[0])
    return float(wrap_angle(bearing - np.arctan2(aim[1], aim[0])))


def escape_heading(position: Array, target: Array, angle: float) -> float:
    """The heading an escape of ``angle`` (clockwise, :func:`escape_angle`) points a robot
    at ``position`` along, its bearing to ``target`` turned by ``-angle`` [rad]."""
    to_target = np.asarray(target, dtype=float)[:2] - np.asarray(position, dtype=float)[:2]
    return float(wrap_angle(np.arctan2(to_target[1], to_target[0]) - angle))


def turn_in_place(
    state: Array,
    heading: float,
    u: Array,
    omega_range: tuple[float, float],
    a_min: float,
    dt: float,
    align: float,
) -> Array:
    """``u`` unchanged once the robot faces within ``align`` of ``heading``; before that,
    the input that brakes it and turns it towards ``heading`` as fast as the turn-rate
    range allows (a unicycle at rest cannot be steered by driving on), shape ``(2,)``.

    Args:
        state: ``[px, py, theta, v]``, shape ``(4,)``.
        heading: The heading to face [rad].
        u: The nominal input ``[a, omega]``, shape ``(2,)``.
        omega_range: ``(omega_min, omega_max)`` [rad/s].
        a_min: Strongest braking [m/s^2].
        dt: Step [s].
        align: Heading error below which ``u`` is kept [rad].
    """
    error = float(wrap_angle(heading - state[2]))
    if abs(error) <= align:
        return np.asarray(u, dtype=float)
    brake = max(-float(state[3]) / dt, a_min)
    return np.array([brake, float(np.clip(error / dt, *omega_range))])


def approach(
    state: Array,
    target: Array,
    speed: float,
    omega_range: tuple[float, float],
    accel_range: tuple[float, float],
    dt: float,
    align: float,
) -> Array:
    """Park on a target at rest: turn in place to face it, then drive at most ``speed``
    towards it, slowing as it comes (``v = min(speed, distance / 1 s)``), shape ``(2,)``.

    A unicycle a few centimetres beside a slot at rest is where a CLF on the state error
    has its blind spot: every first move, a turn or a push, raises ``V`` (Brockett's
    condition), so the MPC-CLF holds still. This input does what a driver does.

    Args:
        state: ``[px, py, theta, v]``, shape ``(4,)``.
        target: The position to park on, shape ``(2,)`` [m].
        speed: Top approach speed [m/s].
        omega_range: ``(omega_min, omega_max)`` [rad/s].
        accel_range: ``(a_min, a_max)`` [m/s^2].
        dt: Step [s].
        align: Heading error above which it turns in place first [rad].
    """
    to_target = np.asarray(target, dtype=float)[:2] - np.asarray(state, dtype=float)[:2]
    heading = float(np.arctan2(to_target[1], to_target[0]))
    turned = turn_in_place(state, heading, np.zeros(2), omega_range, accel_range[0], dt, align)
    error = float(wrap_angle(heading - state[2]))
    if abs(error) > align:
        return turned
    v_goal = min(speed, float(np.hypot(*to_target)) / 1.0)
    a = float(np.clip((v_goal - float(state[3])) / dt, *accel_range))
    return np.array([a, float(np.clip(error / dt, *omega_range))])


__all__ = [
    "approach",
    "escape_angle",
    "escape_heading",
    "escape_path",
    "free_cells",
    "turn_in_place",
]
