"""Building a :class:`~formula_mpc.mpc.problem.HorizonProblem` from what a robot knows.

:func:`clf_problems` (MPC-CLF, paper eq. 3) and :func:`cbf_problems` (the MPC-CBF
baseline), and their single-robot forms :func:`clf_problem` and :func:`cbf_problem`, turn
states, nominal or reference trajectories, the robot's limits and the method's
configuration into the problems both solvers read; the headings of the reference are
unwrapped towards the warm start's predicted headings (:func:`unwrap_reference`).
"""

from __future__ import annotations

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


def predicted_headings(
    x0: Array, inputs: Sequence[Array | None] | Array | None, n: int, dt: float
) -> Array:
    """Headings ``theta_0 .. theta_H`` of input sequences (constant without one) [rad].

    Args:
        x0: States, shape ``(..., 4)``.
        inputs: One robot's inputs ``(H, 2)`` or ``None``; for a batch ``(B, 4)`` of
            states, one entry per robot (each ``(H, 2)`` or ``None``).
        n: Horizon ``H``.
        dt: Step [s].

    Returns:
        Headings, shape ``(..., H + 1)``.
    """
    x0 = np.asarray(x0, dtype=float)
    headings = np.empty((*x0.shape[:-1], n + 1))
    headings[...] = x0[..., 2:3]
    if x0.ndim == 1:
        inputs = [inputs]  # type: ignore[list-item]
    flat = headings.reshape(-1, n + 1)
    warm = [r for r, u in enumerate(inputs) if u is not None]  # type: ignore[union-attr, arg-type]
    if warm:
        turns = np.array([np.asarray(inputs[r], dtype=float)[:, 1] for r in warm])  # type: ignore[index]
        flat[warm, 1:] += dt * np.add.accumulate(turns, axis=1)
    return headings


def _tracking_weights(
    stage: tuple[float, float, float, float], terminal: float, n: int, dt: float
) -> Array:
    """``Q_k dt`` for ``k = 1..H``, the last times ``terminal``; shape ``(n, 4)``."""
    weights = np.tile(np.asarray(stage, dtype=float), (n, 1)) * dt
    weights[-1] *= terminal
    return weights


def _pair(values: Sequence[float]) -> Array:
    return np.array([float(v) for v in values])


def _bounds(x0: Array, robot: RobotParams, n: int, dt: float) -> dict[str, Array]:
    """Input box and speed band of robots at states ``x0`` (``(..., 4)``); the band from
    each robot's speed, 0 where it is not finite."""
    v0 = np.array(x0[..., 3:4], dtype=float)
    v0[~np.isfinite(v0)] = 0.0
    v_lower, v_upper = speed_band(v0, n, robot.v_min, robot.v_max, robot.a_min, robot.a_max, dt)
    return {
        "u_lower": _pair((robot.a_min, robot.omega_min)),
        "u_upper": _pair((robot.a_max, robot.omega_max)),
        "v_lower": v_lower,
        "v_upper": v_upper,
    }


def _check_trajectory(name: str, value: Array, n: int) -> Array:
    value = np.asarray(value, dtype=float)
    if value.shape != (n + 1, 4):
        raise ValueError(f"{name} must have shape (H + 1, 4) = ({n + 1}, 4), got {value.shape}")
    return value


def _team_start(
    caller: str,
    name: str,
    what: str,
    states: Array,
    trajectories: Sequence[Array],
    warm_inputs: Sequence[Array | None],
    robot: RobotParams,
    n: int,
    dt: float,
) -> tuple[Array, Array, dict[str, Array]]:
    """What both problem builders take from a batch: the states ``(B, 4)``, the
    trajectories to follow ``(B, H + 1, 4)`` with headings unwrapped towards each robot's
    warm start, and the input box and speed bands (:func:`_bounds`). ``caller``, ``name``
    (of one trajectory) and ``what`` (of the list) word the error messages."""
    x0 = np.array(states, dtype=float).reshape(-1, 4)
    count = len(x0)
    if not len(trajectories) == len(warm_inputs) == count:
        raise ValueError(
            f"{caller} needs one entry per robot: {count} states, {len(trajectories)} "
            f"{what}, {len(warm_inputs)} warm starts"
        )
    stacked = np.array([_check_trajectory(name, x, n) for x in trajectories])
    x_ref = unwrap_reference(
        stacked.reshape(count, n + 1, 4), predicted_headings(x0, warm_inputs, n, dt)
    )
    return x0, x_ref, _bounds(x0, robot, n, dt)


def clf_problem(
    x0: Array,
    x_hat: Array,
    robot: RobotParams,
    cfg: MPCConfig,
    dt: float,
    warm_inputs: Array | None = None,
) -> HorizonProblem:
    """MPC-CLF problem of paper eq. (3) for one robot: :func:`clf_problems` for a batch of
    one.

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
    return clf_problems(
        np.asarray(x0, dtype=float).reshape(1, 4), [x_hat], robot, cfg, dt, [warm_inputs]
    )[0]


def _clf_rows(cfg: MPCConfig, dt: float) -> ClfRows:
    """The CLF rows' data of a configuration."""
    return ClfRows(
        _pair(cfg.error_weights),
        1.0 - cfg.beta * dt,
        float(cfg.slack_weight),
        float(cfg.slack_quadratic_weight),
    )


def clf_problems(
    states: Array,
    x_hats: Sequence[Array],
    robot: RobotParams,
    cfg: MPCConfig,
    dt: float,
    warm_inputs: Sequence[Array | None],
) -> list[HorizonProblem]:
    """MPC-CLF problems of paper eq. (3) for ``B`` robots, in a few batched calls.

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
    x0, x_ref, bounds = _team_start(
        "clf_problems", "x_hat", "nominal trajectories", states, x_hats, warm_inputs, robot, n, dt
    )
    count = len(x0)
    input_weights = _pair(cfg.input_weights)
    clf = _clf_rows(cfg, float(dt))
    no_tracking = np.zeros((n, 4))
    return [
        HorizonProblem(
            x0=x0[r],
            x_ref=x_ref[r],
            dt=float(dt),
            input_weights=input_weights,
            tracking_weights=no_tracking,
            clf=clf,
            u_lower=bounds["u_lower"],
            u_upper=bounds["u_upper"],
            v_lower=bounds["v_lower"][r],
            v_upper=bounds["v_upper"][r],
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
    """MPC-CBF baseline problem (paper IV-B ii) for one robot: :func:`cbf_problems` for a
    batch of one.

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
    centers = np.asarray(centers, dtype=float)
    radii = np.asarray(radii, dtype=float)
    if centers.ndim != 3 or centers.shape[0] != n + 1 or radii.shape != centers.shape[:2]:
        raise ValueError(
            f"centers must have shape (H + 1, m, 2) and radii (H + 1, m) with H = {n}, got "
            f"{centers.shape} and {radii.shape}"
        )
    return cbf_problems(
        np.asarray(x0, dtype=float).reshape(1, 4),
        [x_ref],
        centers[None],
        radii[None],
        np.asarray(gammas, dtype=float).reshape(1, radii.shape[1]),
        robot,
        cfg,
        dt,
        [warm_inputs],
    )[0]


def cbf_problems(
    states: Array,
    x_refs: Sequence[Array],
    centers: Array,
    radii: Array,
    gammas: Array,
    robot: RobotParams,
    cfg: MPCCBFConfig,
    dt: float,
    warm_inputs: Sequence[Array | None],
) -> list[HorizonProblem]:
    """MPC-CBF baseline problems (paper IV-B ii) for ``B`` robots with ``m`` circles each,
    in a few batched calls.

    Args:
        states: Current states, shape ``(B, 4)``.
        x_refs: Each robot's states to track, shape ``(H + 1, 4)``.
        centers: Circle centres along the horizon, shape ``(B, H + 1, m, 2)`` [m].
        radii: Keep-out radii, shape ``(B, H + 1, m)`` [m].
        gammas: CBF decays, shape ``(B, m)`` [1].
        robot: Input and speed limits (the team's).
        cfg: Horizon, weights and slack penalties.
        dt: Step of the horizon [s].
        warm_inputs: Each robot's warm-start inputs, shape ``(H, 2)``, or ``None``.

    Returns:
        One :class:`HorizonProblem` per robot, in order.
    """
    n = cfg.horizon_steps
    x0, x_ref, bounds = _team_start(
        "cbf_problems", "x_ref", "references", states, x_refs, warm_inputs, robot, n, dt
    )
    count = len(x0)
    centers = np.asarray(centers, dtype=float)
    radii = np.asarray(radii, dtype=float)
    gammas = np.asarray(gammas, dtype=float)
    if (
        centers.ndim != 4
        or centers.shape[:2] != (count, n + 1)
        or centers.shape[3] != 2
        or radii.shape != centers.shape[:3]
        or gammas.shape != (count, centers.shape[2])
    ):
        raise ValueError(
            f"centers must have shape (B, H + 1, m, 2), radii (B, H + 1, m) and gammas (B, m) "
            f"with B = {count}, H = {n}, got {centers.shape}, {radii.shape} and {gammas.shape}"
        )
    weights = _tracking_weights(
        (cfg.position_weight, cfg.position_weight, cfg.heading_weight, cfg.speed_weight),
        cfg.terminal_weight,
        n,
        float(dt),
    )
    input_weights = _pair(cfg.input_weights)
    decay = 1.0 - gammas
    return [
        HorizonProblem(
            x0=x0[r],
            x_ref=x_ref[r],
            dt=float(dt),
            input_weights=input_weights,
            tracking_weights=weights,
            cbf=CbfRows(
                centers=centers[r],
                radii=radii[r],
                decay=decay[r],
                slack_weight=cfg.slack_weight,
                slack_quadratic_weight=cfg.slack_quadratic_weight,
            ),
            u_lower=bounds["u_lower"],
            u_upper=bounds["u_upper"],
            v_lower=bounds["v_lower"][r],
            v_upper=bounds["v_upper"][r],
        )
        for r in range(count)
    ]
