"""Validation report of a learned barrier and its level-set figure.

Classification uses the analytic label at the training clearance, ``h_true >= 0`` safe.
A point is **false-safe** when its surface distance to the obstacle is below the safety
distance ``s`` (inside the unsafe set or within ``s`` of it) and the learned ``h >= 0``.
The report computes, with the run-time numpy barrier on the exported weights:

* ``heldout``: held-out samples (own seed, the stage-1 distribution), ``all`` of them and
  those in the certified ``domain`` (radius in ``domain_radius_range``, gap up to
  ``max_gap``);
* ``level_set``: the clearance of the learned zero level set for radii across the domain
  (the barrier depends on ``(||p - c||, r)`` only, so one curve is the whole level set);
* ``trajectories``: every (robot, circle) pair of held-out CLF+CBF-QP runs (own layout
  seeds), with the learned exponential-CBF row ``A u >= b``: ``infeasible_rate`` (no
  input in the box satisfies it), ``violation_rate`` (the loss's refined input
  ``u_check`` violates it) and ``applied_violation_rate`` (the analytic controller's
  applied input violates it), over all pairs and over pairs within 0.3 m of the boundary;
  the rates of the analytic barrier the controller enforced (clearance ``s + margin``) on
  the same pairs are given for reference.

These are samples; the proof over the whole domain is the certificate
(:mod:`formula_mpc.barriers.certificate`), which :func:`formula_mpc.training.train`
computes beside this report.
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


def zero_level_clearance(
    barrier: NeuralBarrier, radii: Array, max_gap: float, scan: float = 2.5e-3, refine: int = 16
) -> Array:
    """Surface clearance of the learned zero level set for each circle radius.

    The clearance is the outermost gap in ``[-(R + r), max_gap]`` at which ``h`` changes
    sign from negative to non-negative (so a spurious safe pocket further in would not
    hide it): a scan in steps of ``scan``, then ``refine`` bisections.

    Args:
        barrier: The network.
        radii: Circle radii, shape ``(k,)`` [m].
        max_gap: Outer end of the scan [m].

    Returns:
        Clearance per radius, shape ``(k,)`` [m]; ``-(R + r)`` where ``h >= 0`` along the
        whole scan, ``max_gap`` where ``h < 0`` at its end.
    """
    radii = np.asarray(radii, dtype=float).reshape(-1)
    R = barrier.robot_radius

    def h_at(gaps: Array) -> Array:
        """``h`` at gaps ``(k, m)`` for the radii (row by row)."""
        r = np.broadcast_to(radii[:, None], gaps.shape)
        d = np.maximum(gaps + R + r, 0.0)
        return barrier.value_at((d * d).ravel(), r.ravel()).reshape(gaps.shape)

    start = -(R + radii.max())
    gaps = np.arange(start, max_gap + scan / 2, scan)
    unsafe = h_at(np.broadcast_to(gaps, (len(radii), len(gaps)))) < 0
    last = len(gaps) - 1 - np.argmax(unsafe[:, ::-1], axis=1)
    lo = gaps[last]
    hi = np.minimum(lo + scan, max_gap)
    for _ in range(refine):
        mid = 0.5 * (lo + hi)
        neg = h_at(mid[:, None])[:, 0] < 0
        lo, hi = np.where(neg, mid, lo), np.where(neg, hi, mid)
    clearance = np.where(unsafe[:, -1], max_gap, hi)
    return np.where(unsafe.any(axis=1), clearance, -(R + radii))


def level_set_report(
    config: TrainConfig, barrier: NeuralBarrier, points: int = 201
) -> dict[str, Any]:
    """The learned zero level set's clearance over the domain's radii: its extremes, and
    its values at the figure's radii."""
    r0, r1 = config.domain_radius_range
    radii = np.linspace(r0, r1, points)
    clearance = zero_level_clearance(barrier, radii, config.max_gap)
    at = zero_level_clearance(barrier, np.array(config.grid_radii), config.max_gap)
    return {
        "radii": points,
        "min_clearance": float(clearance.min()),
        "max_clearance": float(clearance.max()),
        "radius_of_min": float(radii[np.argmin(clearance)]),
        "at_radii": {f"{r:g}": float(c) for r, c in zip(config.grid_radii, at, strict=True)},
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


def in_domain(config: TrainConfig, data: PairData) -> PairData:
    """Pairs inside the certified domain: radius in ``domain_radius_range``, gap up to
    ``max_gap``."""
    r0, r1 = config.domain_radius_range
    radius = data.circles[:, 2]
    gap = surface_gap(data.positions, data.circles, config.robot.radius)
    return data.take((radius >= r0) & (radius <= r1) & (gap <= config.max_gap))


def heldout_report(config: TrainConfig, barrier: NeuralBarrier, heldout: PairData) -> dict:
    """Classification of the held-out samples: all, and those in the certified domain."""
    inside = in_domain(config, heldout)
    return {
        name: classification(
            config, barrier.value(data.positions, data.circles), data.positions, data.circles
        )
        for name, data in (("all", heldout), ("domain", inside))
    }


def classification_summary(
    config: TrainConfig, barrier: NeuralBarrier, heldout: PairData
) -> dict[str, Any]:
    """Held-out classification and the level set only (the report after stage 1)."""
    return {
        "heldout": heldout_report(config, barrier, heldout),
        "level_set": level_set_report(config, barrier),
    }


def validation_report(
    config: TrainConfig, barrier: NeuralBarrier, heldout: PairData, runs: PairData
) -> dict[str, Any]:
    """The full report: ``heldout``, ``level_set`` and ``trajectories`` (module docstring)."""
    return {
        "heldout": heldout_report(config, barrier, heldout),
        "level_set": level_set_report(config, barrier),
        "trajectories": trajectory_report(config, barrier, runs),
    }


def plot_level_sets(
    config: TrainConfig,
    barrier: NeuralBarrier,
    path: Path,
    safe_clearance: float | None = None,
) -> Path:
    """Learned zero level set over the analytic one, and its clearance across radii.

    Top row, one panel per ``grid_radii`` entry (circle at the origin; the barrier is the
    same wherever the circle is): the obstacle, the false-safe limit at ``s`` (dotted),
    the analytic barrier's ``h = 0`` at the training clearance (dashed) and the learned
    ``h = 0`` (solid). Bottom: the surface clearance of the learned zero level set against
    the circle radius over the sampled radii, with ``s``, the filter's ``s + margin``, the
    training target, the certified domain's radii (shaded) and the certificate's proved
    clearance (``safe_clearance``, when given).
    """
    from matplotlib.figure import Figure

    radii = config.grid_radii
    robot = config.robot.radius
    fig = Figure(figsize=(max(3.6 * len(radii), 9.0), 7.6))
    grid = fig.add_gridspec(2, len(radii), height_ratios=(1.0, 0.8))
    span = np.linspace(-0.9, 0.9, 241)
    gx, gy = np.meshgrid(span, span)
    points = np.column_stack([gx.ravel(), gy.ravel()])
    angle = np.linspace(0.0, 2.0 * np.pi, 361)
    first = None
    for k, radius in enumerate(radii):
        ax = fig.add_subplot(grid[0, k])
        first = first or ax
        circles = np.broadcast_to([0.0, 0.0, radius], (len(points), 3))
        h = barrier.value(points, circles).reshape(gx.shape)
        ax.contour(gx, gy, h, levels=[0.0], colors="C0", linewidths=1.8)
        for reach, style, label in (
            (radius, "-", "obstacle"),
            (radius + robot + config.safety_distance, ":", "s (false-safe limit)"),
            (radius + robot + config.clearance, "--", "analytic h = 0 (target)"),
        ):
            ax.plot(
                reach * np.cos(angle),
                reach * np.sin(angle),
                style,
                color="k" if label != "obstacle" else "0.4",
                lw=1.0,
                label=label,
            )
        ax.plot([], [], "-", color="C0", lw=1.8, label="learned h = 0")
        ax.set_aspect("equal")
        ax.set_title(f"r = {radius:.2f} m")
        ax.set_xlabel("x - c_x [m]")
        if k == len(radii) - 1:
            ax.legend(loc="upper right", fontsize=7)
    if first is not None:
        first.set_ylabel("y - c_y [m] (robot centre)")
    ax = fig.add_subplot(grid[1, :])
    r_all = np.linspace(*config.obstacle_radius_range, 241)
    ax.plot(
        r_all,
        100.0 * zero_level_clearance(barrier, r_all, config.max_gap),
        "C0",
        lw=1.6,
        label="learned h = 0",
    )
    ax.axvspan(*config.domain_radius_range, color="C2", alpha=0.12, label="certified radii")
    lines = [
        (config.safety_distance, ":", "s: false-safe limit"),
        (config.safety_distance + config.filter.margin, "--", "filter s + margin"),
        (config.clearance, "-", "training target"),
    ]
    if safe_clearance is not None:
        lines.append((safe_clearance, "-.", "proved: called safe only above"))
    for value, style, label in lines:
        ax.axhline(100.0 * value, color="k", ls=style, lw=0.8, label=label)
    ax.set_xlabel("circle radius r [m]")
    ax.set_ylabel("clearance of learned h = 0 [cm]")
    ax.legend(fontsize=7, ncol=3, loc="lower center")
    fig.suptitle(f"Neural CBF zero level set (robot radius {robot:.2f} m)")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    return path


__all__ = [
    "classification",
    "classification_summary",
    "condition_rates",
    "heldout_report",
    "in_domain",
    "level_set_report",
    "plot_level_sets",
    "trajectory_report",
    "validation_report",
    "zero_level_clearance",
]
