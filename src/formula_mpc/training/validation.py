"""Validation report of a learned barrier (issue 4, item 6) and its level-set figure.

Classification uses the analytic label at the training clearance, ``h_true >= 0`` safe.
A point is **false-safe** when its surface distance to the obstacle is below the safety
distance ``s`` (inside the unsafe set or within ``s`` of it) and the learned ``h >= 0``.
The report computes, with the run-time numpy barrier on the exported weights:

* ``heldout``: held-out samples (own seed, the stage-1 distribution), ``all`` of them and
  those in the ``operating`` domain (circle centre in the workspace, radius from the robot
  radius, a neighbour, to the largest grid radius);
* ``grid``: a dense grid over the workspace for each obstacle radius and centre of the
  config; ``min_gap_where_safe`` is the smallest surface distance of a grid point the
  network calls safe (false-safe count 0 exactly when it is ``>= s``);
* ``trajectories``: every (robot, circle) pair of held-out CLF+CBF-QP runs (own layout
  seeds), with the learned exponential-CBF row ``A u >= b``: ``infeasible_rate`` (no
  input in the box satisfies it), ``violation_rate`` (the loss's refined input
  ``u_check`` violates it) and ``applied_violation_rate`` (the analytic controller's
  applied input violates it), over all pairs and over pairs within 0.3 m of the boundary;
  the rates of the analytic barrier the controller enforced (clearance ``s + margin``) on
  the same pairs are given for reference.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from formula_mpc.barriers import Barrier, DistanceBarrier
from formula_mpc.barriers.neural import NeuralBarrier
from formula_mpc.config import TrainConfig
from formula_mpc.training.data import (
    PairData,
    analytic_h,
    best_margin,
    cbf_rows_batch,
    surface_gap,
)

Array = NDArray[np.float64]

NEAR_BAND = 0.3
"""Trajectory pairs within this surface distance of the boundary form the ``near`` subset [m]."""
BOUNDARY_BAND = 0.1
"""``band_accuracy`` counts pairs within this surface distance of the boundary [m]."""
ROW_TOL = 1.0e-6
"""Relative tolerance below which a CBF row counts as violated (round-off of active rows)."""
_CHUNK = 200_000


def classification(
    config: TrainConfig, h: Array, positions: Array, circles: Array
) -> dict[str, Any]:
    """Classification of learned values ``h (n,)`` at ``n`` pairs against the analytic label.

    Returns:
        ``points``; ``accuracy``; ``band_accuracy`` (pairs within ``BOUNDARY_BAND`` of the
        boundary); ``false_safe`` (count of pairs closer than ``s`` with ``h >= 0``) and
        ``false_safe_rate`` (that count over the pairs closer than ``s``);
        ``min_gap_where_safe`` and ``max_gap_where_unsafe``, the extreme surface distances
        the network calls safe and unsafe [m].
    """
    radius = config.robot.radius
    h_true = analytic_h(positions, circles, radius, config.clearance)
    gap = surface_gap(positions, circles, radius)
    learned_safe = h >= 0
    danger = gap < config.safety_distance
    band = np.abs(gap - config.clearance) <= BOUNDARY_BAND
    safe_gaps = gap[learned_safe]
    return {
        "points": len(h),
        "accuracy": float(np.mean(learned_safe == (h_true >= 0))),
        "band_accuracy": float(np.mean(learned_safe[band] == (h_true[band] >= 0)))
        if band.any()
        else None,
        "false_safe": int(np.sum(learned_safe & danger)),
        "false_safe_rate": float(np.sum(learned_safe & danger) / max(int(danger.sum()), 1)),
        "min_gap_where_safe": float(safe_gaps.min()) if len(safe_gaps) else None,
        "max_gap_where_unsafe": float(gap[~learned_safe].max()) if (~learned_safe).any() else None,
    }


def grid_report(config: TrainConfig, barrier: NeuralBarrier) -> dict[str, Any]:
    """Classification on the workspace grid for every radius and centre of the config."""
    x0, x1, y0, y1 = config.workspace
    xs = np.arange(x0, x1 + 1e-9, config.grid_spacing)
    ys = np.arange(y0, y1 + 1e-9, config.grid_spacing)
    grid = np.stack(np.meshgrid(xs, ys), axis=-1).reshape(-1, 2)
    cases = []
    for radius in config.grid_radii:
        for centre in config.grid_centres:
            circles = np.broadcast_to([*centre, radius], (len(grid), 3))
            h = np.concatenate(
                [
                    barrier.value(grid[i : i + _CHUNK], circles[i : i + _CHUNK])
                    for i in range(0, len(grid), _CHUNK)
                ]
            )
            cases.append(
                {"radius": radius, "centre": list(centre)}
                | classification(config, h, grid, circles)
            )
    points = sum(c["points"] for c in cases)
    safe_gaps = [c["min_gap_where_safe"] for c in cases if c["min_gap_where_safe"] is not None]
    return {
        "spacing": config.grid_spacing,
        "points": points,
        "accuracy": sum(c["accuracy"] * c["points"] for c in cases) / points,
        "false_safe": sum(c["false_safe"] for c in cases),
        "min_gap_where_safe": min(safe_gaps) if safe_gaps else None,
        "cases": cases,
    }


def _rows(barrier: Barrier, data: PairData, config: TrainConfig) -> tuple[Array, Array]:
    values = barrier.evaluate(data.positions, data.circles)
    return cbf_rows_batch(
        values,
        data.heading,
        data.speed,
        data.other_velocity,
        data.share,
        config.filter.alpha1,
        config.filter.alpha2,
    )


def condition_rates(barrier: Barrier, data: PairData, config: TrainConfig) -> dict[str, float]:
    """Infeasible, refined-input and applied-input violation rates of the CBF rows.

    A row counts as violated when ``A u - b < -ROW_TOL (1 + |b| + |A|_1)``: a row met with
    equality (the filter's active rows) is not a violation.
    """
    A, b = _rows(barrier, data, config)
    lo, hi = data.lower, data.upper
    tol = ROW_TOL * (1.0 + np.abs(b) + np.abs(A).sum(axis=1))
    best = best_margin(A, b, lo, hi)
    weights = np.array([1.0, config.filter.input_weight_omega])
    u0 = np.clip(data.u_hat, lo, hi)
    deficit = np.maximum(b - np.einsum("ni,ni->n", A, u0), 0.0)
    w_inv_a = A / weights
    step = deficit / (np.einsum("ni,ni->n", A, w_inv_a) + 1e-9)
    u_check = np.clip(u0 + step[:, None] * w_inv_a, lo, hi)
    refined = np.einsum("ni,ni->n", A, u_check) - b
    applied = np.einsum("ni,ni->n", A, data.u_applied) - b
    n = max(len(b), 1)
    return {
        "infeasible_rate": float(np.sum(best < -tol) / n),
        "violation_rate": float(np.sum(refined < -tol) / n),
        "applied_violation_rate": float(np.sum(applied < -tol) / n),
    }


def trajectory_report(
    config: TrainConfig, barrier: NeuralBarrier, runs: PairData
) -> dict[str, Any]:
    """CBF-condition rates along held-out runs, learned and analytic (module docstring)."""
    runs = runs.take(runs.h_true >= 0)
    gap = surface_gap(runs.positions, runs.circles, config.robot.radius)
    near = runs.take(gap - config.clearance <= NEAR_BAND)
    analytic = DistanceBarrier(config.robot.radius, config.safety_distance + config.filter.margin)
    return {
        "pairs": len(runs),
        "near_pairs": len(near),
        "all": condition_rates(barrier, runs, config),
        "near": condition_rates(barrier, near, config),
        "analytic_all": condition_rates(analytic, runs, config),
        "analytic_near": condition_rates(analytic, near, config),
    }


def operating_domain(config: TrainConfig, data: PairData) -> PairData:
    """Pairs whose circle lies in the workspace with a radius from the robot radius (a
    neighbour) to the largest grid radius: where the barrier is used."""
    x0, x1, y0, y1 = config.workspace
    c = data.circles
    keep = (
        (c[:, 0] >= x0)
        & (c[:, 0] <= x1)
        & (c[:, 1] >= y0)
        & (c[:, 1] <= y1)
        & (c[:, 2] >= config.robot.radius)
        & (c[:, 2] <= max(config.grid_radii))
    )
    return data.take(keep)


def heldout_report(config: TrainConfig, barrier: NeuralBarrier, heldout: PairData) -> dict:
    """Classification of the held-out samples: all, and those in the operating domain."""
    inside = operating_domain(config, heldout)
    return {
        name: classification(
            config, barrier.value(data.positions, data.circles), data.positions, data.circles
        )
        for name, data in (("all", heldout), ("operating", inside))
    }


def classification_summary(
    config: TrainConfig, barrier: NeuralBarrier, heldout: PairData
) -> dict[str, Any]:
    """Held-out and grid classification only (the report after stage 1)."""
    grid = grid_report(config, barrier)
    return {
        "heldout": heldout_report(config, barrier, heldout),
        "grid": {k: grid[k] for k in ("points", "accuracy", "false_safe", "min_gap_where_safe")},
    }


def validation_report(
    config: TrainConfig, barrier: NeuralBarrier, heldout: PairData, runs: PairData
) -> dict[str, Any]:
    """The full report: ``heldout``, ``grid`` and ``trajectories`` (module docstring)."""
    return {
        "heldout": heldout_report(config, barrier, heldout),
        "grid": grid_report(config, barrier),
        "trajectories": trajectory_report(config, barrier, runs),
    }


def zero_level_clearance(
    barrier: NeuralBarrier,
    centre: tuple[float, float],
    radius: float,
    robot_radius: float,
    angles: Array,
    reach: float = 0.5,
    scan: float = 5.0e-3,
    refine: int = 14,
) -> Array:
    """Surface clearance of the learned zero level set along rays from a circle's centre.

    Along each ray the clearance is the outermost surface distance in ``[-r, reach]`` at
    which ``h`` changes sign from negative to non-negative (so a spurious safe pocket
    further in would not hide it): a scan in steps of ``scan``, then ``refine`` bisections.

    Returns:
        Clearance per angle, shape ``(len(angles),)`` [m]; ``-r`` where ``h >= 0`` along the
        whole ray, ``reach`` where ``h < 0`` at its end.
    """
    direction = np.column_stack([np.cos(angles), np.sin(angles)])

    def h_at(gaps: Array) -> Array:
        """``h`` at surface distances ``gaps`` (n_angles, k) along each ray."""
        dist = robot_radius + radius + gaps
        points = (np.asarray(centre) + direction[:, None, :] * dist[..., None]).reshape(-1, 2)
        circles = np.broadcast_to([*centre, radius], (len(points), 3))
        return barrier.value(points, circles).reshape(gaps.shape)

    gaps = np.arange(-radius, reach + scan / 2, scan)
    unsafe = h_at(np.broadcast_to(gaps, (len(angles), len(gaps)))) < 0
    if not unsafe.any():
        return np.full(len(angles), -radius)
    last = len(gaps) - 1 - np.argmax(unsafe[:, ::-1], axis=1)
    lo = gaps[last]
    hi = np.minimum(lo + scan, reach)
    for _ in range(refine):
        mid = 0.5 * (lo + hi)
        neg = h_at(mid[:, None])[:, 0] < 0
        lo, hi = np.where(neg, mid, lo), np.where(neg, hi, mid)
    clearance = np.where(unsafe[:, -1], reach, hi)
    return np.where(unsafe.any(axis=1), clearance, -radius)


def plot_level_sets(
    config: TrainConfig,
    barrier: NeuralBarrier,
    path: Path,
    centre: tuple[float, float] = (5.0, 2.25),
) -> Path:
    """Learned zero level set over the analytic one, and its clearance around the circle.

    Top row, one panel per ``grid_radii`` entry at ``centre``: the obstacle, the false-safe
    limit at ``s`` (dotted), the analytic barrier's ``h = 0`` at the training clearance
    (dashed) and the learned ``h = 0`` (solid). Bottom: the surface clearance of the
    learned zero level set against the direction from the circle's centre, for every
    radius and grid centre, with ``s``, the analytic filter's clearance ``s + margin`` and
    the training target.
    """
    from matplotlib.figure import Figure

    radii = config.grid_radii
    robot = config.robot.radius
    fig = Figure(figsize=(max(3.6 * len(radii), 9.0), 7.6))
    grid = fig.add_gridspec(2, len(radii), height_ratios=(1.0, 0.8))
    span = np.linspace(-0.9, 0.9, 241)
    gx, gy = np.meshgrid(centre[0] + span, centre[1] + span)
    points = np.column_stack([gx.ravel(), gy.ravel()])
    angle = np.linspace(0.0, 2.0 * np.pi, 361)
    first = None
    for k, radius in enumerate(radii):
        ax = fig.add_subplot(grid[0, k])
        first = first or ax
        circles = np.broadcast_to([*centre, radius], (len(points), 3))
        h = barrier.value(points, circles).reshape(gx.shape)
        ax.contour(gx, gy, h, levels=[0.0], colors="C0", linewidths=1.8)
        for reach, style, label in (
            (radius, "-", "obstacle"),
            (radius + robot + config.safety_distance, ":", "s (false-safe limit)"),
            (radius + robot + config.clearance, "--", "analytic h = 0 (target)"),
        ):
            ax.plot(
                centre[0] + reach * np.cos(angle),
                centre[1] + reach * np.sin(angle),
                style,
                color="k" if label != "obstacle" else "0.4",
                lw=1.0,
                label=label,
            )
        ax.plot([], [], "-", color="C0", lw=1.8, label="learned h = 0")
        ax.set_aspect("equal")
        ax.set_title(f"r = {radius:.2f} m, centre {centre}")
        ax.set_xlabel("x [m]")
        if k == len(radii) - 1:
            ax.legend(loc="upper right", fontsize=7)
    if first is not None:
        first.set_ylabel("y [m] (robot centre)")
    ax = fig.add_subplot(grid[1, :])
    rays = np.linspace(-np.pi, np.pi, 361)
    for k, radius in enumerate(radii):
        for j, c in enumerate(config.grid_centres):
            clearance = zero_level_clearance(barrier, c, radius, robot, rays)
            ax.plot(
                np.degrees(rays),
                100.0 * clearance,
                color=f"C{k}",
                ls=("-", "--", "-.", ":")[j % 4],
                lw=1.0,
                label=f"r = {radius:.2f} m, centre {tuple(c)}",
            )
    for value, style, label in (
        (config.safety_distance, ":", "s: false-safe limit"),
        (config.safety_distance + config.filter.margin, "--", "analytic filter s + margin"),
        (config.clearance, "-", "training target"),
    ):
        ax.axhline(100.0 * value, color="k", ls=style, lw=0.8, label=label)
    ax.set_xlim(-180, 180)
    ax.set_xlabel("direction from the circle's centre [deg]")
    ax.set_ylabel("clearance of learned h = 0 [cm]")
    ax.legend(fontsize=6, ncol=3, loc="lower center")
    fig.suptitle(f"Neural CBF zero level set (robot radius {robot:.2f} m)")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    return path


__all__ = [
    "classification",
    "classification_summary",
    "condition_rates",
    "grid_report",
    "heldout_report",
    "operating_domain",
    "plot_level_sets",
    "trajectory_report",
    "validation_report",
    "zero_level_clearance",
]
