"""Building a :class:`~formula_mpc.mpc.problem.HorizonProblem` from what a robot knows.

:func:`clf_problem` (MPC-CLF, paper eq. 3) and :func:`cbf_problem` (the MPC-CBF baseline)
turn a state, a nominal or reference trajectory, the robot's limits and the method's
configuration into the problem both solvers read; the headings of the reference are
unwrapped towards the warm start's predicted headings (:func:`unwrap_reference`).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from formula_mpc.config import MPCCBFConfig, MPCConfig, RobotParams
from formula_mpc.mpc.model import speed_band
from formula_mpc.mpc.problem import CbfRows, ClfRows, HorizonProblem

Array = NDArray[np.float64]


def unwrap_reference(x_ref: Array, headings: Array) -> Array:
    """Copy of ``x_ref`` with headings shifted by multiples of 2 pi towards ``headings``.

    Args:
        x_ref: Reference states, shape ``(..., H + 1, 4)``.
        headings: Predicted headings, shape ``(..., H + 1)`` [rad].

    Returns:
        ``x_ref`` with ``theta_ref_k = headings_k - wrap(headings_k - theta_ref_k)``.
    """
    out = np.array(x_ref, dtype=float)
    # headings - wrap_angle(headings - theta_ref), with wrap_angle's arithmetic in place.
    offset = headings - out[..., 2]
    offset += np.pi
    np.mod(offset, 2.0 * np.pi, out=offset)
    offset -= np.pi
    offset[offset == -np.pi] = np.pi
    np.subtract(headings, offset, out=out[..., 2])
    return out


def predicted_headings(x0: Array, inputs: Array | None, n: int, dt: float) -> Array:
    """Headings ``theta_0 .. theta_H`` of an input sequence (constant without one) [rad]."""
    headings = np.full(n + 1, float(x0[2]))
    if inputs is not None:
        headings[1:] += dt * np.add.accumulate(np.asarray(inputs, dtype=float)[:, 1])
    return headings


@functools.lru_cache(maxsize=16)
def _tracking_weights(
    stage: tuple[float, float, float, float], terminal: float, n: int, dt: float
) -> Array:
    """``Q_k dt`` for ``k = 1..H``, the last times ``terminal``; shape ``(n, 4)``
    (memoised, read-only)."""
    weights = np.tile(stage, (n, 1)) * dt
    weights[-1] *= terminal
    weights.flags.writeable = False
    return weights


@functools.lru_cache(maxsize=16)
def _no_tracking(n: int) -> Array:
    """Zero tracking weights, shape ``(n, 4)`` (memoised, read-only)."""
    zeros = np.zeros((n, 4))
    zeros.flags.writeable = False
    return zeros


def _constant(values: tuple[float, ...]) -> Array:
    """``np.array(values, dtype=float)``, memoised and read-only: the weights and input
    bounds that every problem of a configuration shares (one array, so that the team solve
    compares them by identity)."""
    return _constant_of(_key(values))


def _key(values: Sequence[float]) -> tuple[str, ...]:
    """A memo key of numbers that tells -0.0 from 0.0 (and NaN from NaN)."""
    return tuple(float(v).hex() for v in values)


@functools.lru_cache(maxsize=64)
def _constant_of(key: tuple[str, ...]) -> Array:
    out = np.array([float.fromhex(v) for v in key])
    out.flags.writeable = False
    return out


def _bounds(x0: Array, robot: RobotParams, n: int, dt: float) -> dict[str, Array]:
    v0 = float(x0[3])
    if not math.isfinite(v0):
        v0 = 0.0
    v_lower, v_upper = speed_band(v0, n, robot.v_min, robot.v_max, robot.a_min, robot.a_max, dt)
    return {
        "u_lower": _constant((robot.a_min, robot.omega_min)),
        "u_upper": _constant((robot.a_max, robot.omega_max)),
        "v_lower": v_lower,
        "v_upper": v_upper,
    }


def _check_trajectory(name: str, value: Array, n: int) -> Array:
    value = np.asarray(value, dtype=float)
    if value.shape != (n + 1, 4):
        raise ValueError(f"{name} must have shape (H + 1, 4) = ({n + 1}, 4), got {value.shape}")
    return value


def clf_problem(
    x0: Array,
    x_hat: Array,
    robot: RobotParams,
    cfg: MPCConfig,
    dt: float,
    warm_inputs: Array | None = None,
) -> HorizonProblem:
    """MPC-CLF problem of paper eq. (3) for one robot.

    Args:
        x0: Current state, shape ``(4,)``.
        x_hat: Nominal states over the horizon, ``x_hat_0 .. x_hat_H``, shape ``(H + 1, 4)``
            (``formation.nominal_state`` over neighbours' plans, or the leader reference).
        robot: Input and speed limits.
        cfg: Horizon, ``beta``, weights and slack penalties.
        dt: Step of the horizon, the simulator's [s].
        warm_inputs: The warm start's inputs, shape ``(H, 2)``, used to unwrap headings.

    Returns:
        The :class:`HorizonProblem` (non-finite entries are kept, to be reported by the
        solver as ``INVALID_INPUT``).
    """
    n = cfg.horizon_steps
    x0 = np.asarray(x0, dtype=float).reshape(4)
    x_hat = _check_trajectory("x_hat", x_hat, n)
    headings = predicted_headings(x0, warm_inputs, n, dt)
    return HorizonProblem(
        x0=x0,
        x_ref=unwrap_reference(x_hat, headings),
        dt=float(dt),
        input_weights=_constant(tuple(cfg.input_weights)),
        tracking_weights=_no_tracking(n),
        clf=_clf_rows(cfg, float(dt)),
        **_bounds(x0, robot, n, dt),
    )


def _clf_rows(cfg: MPCConfig, dt: float) -> ClfRows:
    """The CLF rows' data of a configuration, shared by its problems (memoised on the
    numbers: a configuration read from a file may hold lists, which do not hash)."""
    return _clf_rows_of(
        _key(cfg.error_weights),
        1.0 - cfg.beta * dt,
        float(cfg.slack_weight),
        float(cfg.slack_quadratic_weight),
    )


@functools.lru_cache(maxsize=16)
def _clf_rows_of(
    error_weights: tuple[str, ...], decay: float, slack_weight: float, slack_quadratic_weight: float
) -> ClfRows:
    return ClfRows(_constant_of(error_weights), decay, slack_weight, slack_quadratic_weight)


def clf_problems(
    states: Array,
    x_hats: Sequence[Array],
    robot: RobotParams,
    cfg: MPCConfig,
    dt: float,
    warm_inputs: Sequence[Array | None],
) -> list[HorizonProblem]:
    """:func:`clf_problem` for ``B`` robots, bit for bit, in a few batched calls.

    Args:
        states: Current states, shape ``(B, 4)``.
        x_hats: Each robot's nominal states, shape ``(H + 1, 4)``.
        robot: Input and speed limits (the team's).
        cfg: Horizon, ``beta``, weights and slack penalties.
        dt: Step of the horizon [s].
        warm_inputs: Each robot's warm-start inputs, shape ``(H, 2)``, or ``None``.

    Returns:
        One :class:`HorizonProblem` per robot, in order.
    """
    n = cfg.horizon_steps
    x0 = np.array(states, dtype=float).reshape(-1, 4)
    count = len(x0)
    if not len(x_hats) == len(warm_inputs) == count:
        raise ValueError(
            f"clf_problems needs one entry per robot: {count} states, {len(x_hats)} nominal "
            f"trajectories, {len(warm_inputs)} warm starts"
        )
    x_hat = np.array([_check_trajectory("x_hat", x, n) for x in x_hats]).reshape(count, n + 1, 4)
    # predicted_headings, for the batch
    headings = np.empty((count, n + 1))
    headings[:] = x0[:, 2:3]
    warm = [r for r, inputs in enumerate(warm_inputs) if inputs is not None]
    if warm:
        turns = np.array([np.asarray(warm_inputs[r], dtype=float)[:, 1] for r in warm])
        headings[warm, 1:] += dt * np.add.accumulate(turns, axis=1)
    x_ref = unwrap_reference(x_hat, headings)
    # _bounds: the speed band from each robot's speed (0 where it is not finite)
    v0 = x0[:, 3].copy()
    v0[~np.isfinite(v0)] = 0.0
    v_lower, v_upper = speed_band(
        v0[:, None], n, robot.v_min, robot.v_max, robot.a_min, robot.a_max, dt
    )
    u_lower = _constant((robot.a_min, robot.omega_min))
    u_upper = _constant((robot.a_max, robot.omega_max))
    input_weights = _constant(tuple(cfg.input_weights))
    clf = _clf_rows(cfg, float(dt))
    return [
        HorizonProblem(
            x0=x0[r],
            x_ref=x_ref[r],
            dt=float(dt),
            input_weights=input_weights,
            tracking_weights=_no_tracking(n),
            clf=clf,
            u_lower=u_lower,
            u_upper=u_upper,
            v_lower=v_lower[r],
            v_upper=v_upper[r],
        )
        for r in range(count)
    ]


def cbf_problem(
    x0: Array,
    x_ref: Array,
    centers: Array,
    radii: Array,
    gammas: Array,
    robot: RobotParams,
    cfg: MPCCBFConfig,
    dt: float,
    warm_inputs: Array | None = None,
) -> HorizonProblem:
    """MPC-CBF baseline problem (paper IV-B ii) for one robot.

    Args:
        x0: Current state, shape ``(4,)``.
        x_ref: States to track (formation slot or leader reference), shape ``(H + 1, 4)``.
        centers: Circle centres along the horizon, shape ``(H + 1, m, 2)`` [m]
            (see ``plans.circles_over_horizon``).
        radii: Keep-out radii (robot + circle + safety distance + margin),
            shape ``(H + 1, m)`` [m].
        gammas: Per-step CBF decay ``gamma_j`` of each circle, shape ``(m,)`` [1].
        robot: Input and speed limits.
        cfg: Horizon, weights and slack penalties.
        dt: Step of the horizon, the simulator's [s].
        warm_inputs: The warm start's inputs, shape ``(H, 2)``, used to unwrap headings.

    Returns:
        The :class:`HorizonProblem`.
    """
    n = cfg.horizon_steps
    x0 = np.asarray(x0, dtype=float).reshape(4)
    x_ref = _check_trajectory("x_ref", x_ref, n)
    centers = np.asarray(centers, dtype=float)
    radii = np.asarray(radii, dtype=float)
    if centers.ndim != 3 or centers.shape[0] != n + 1 or radii.shape != centers.shape[:2]:
        raise ValueError(
            f"centers must have shape (H + 1, m, 2) and radii (H + 1, m) with H = {n}, got "
            f"{centers.shape} and {radii.shape}"
        )
    weights = _tracking_weights(
        (cfg.position_weight, cfg.position_weight, cfg.heading_weight, cfg.speed_weight),
        cfg.terminal_weight,
        n,
        float(dt),
    )
    headings = predicted_headings(x0, warm_inputs, n, dt)
    return HorizonProblem(
        x0=x0,
        x_ref=unwrap_reference(x_ref, headings),
        dt=float(dt),
        input_weights=_constant(tuple(cfg.input_weights)),
        tracking_weights=weights,
        cbf=CbfRows(
            centers=centers,
            radii=radii,
            decay=1.0 - np.asarray(gammas, dtype=float).reshape(radii.shape[1]),
            slack_weight=cfg.slack_weight,
            slack_quadratic_weight=cfg.slack_quadratic_weight,
        ),
        **_bounds(x0, robot, n, dt),
    )
