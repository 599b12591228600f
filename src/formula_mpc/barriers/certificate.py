"""A proof over the whole declared domain that the learned barrier never calls an unsafe
point safe (and is not vacuous), by interval bound propagation over a box partition.

The learned barrier is a function of two numbers only, the surface gap between robot and
circle ``g = ||p - c|| - R_rob - r`` (through ``q = ||p - c||^2``) and the radius ``r``
(:mod:`formula_mpc.barriers.neural`). So a statement over every robot position and every
circle of the domain is a statement over the rectangle

    g in [-(R_rob + r_max), max_gap],   r in [r_min, r_max]

(``g = -(R_rob + r)`` is the circle's centre). :func:`certify` covers that rectangle with
boxes; for each box, interval arithmetic through the network
(:mod:`formula_mpc.barriers.intervals`) bounds ``h`` from below and above. A box with
``h < 0`` everywhere is *called unsafe*, one with ``h > 0`` *called safe*; a box with both
signs in its bounds is split in four until its sides reach ``resolution``. At every split
the network is evaluated at the box centres, so a counterexample ends the search at once.
What it proves:

* ``safe_clearance``: every point the network may call safe (``h >= 0``) has surface
  clearance ``g >= safe_clearance``. The domain's requirement is
  ``safe_clearance >= s + margin``: no false-safe point, with ``margin`` to spare.
* ``unsafe_clearance``: every point the network may call unsafe has ``g <=
  unsafe_clearance``. The requirement ``unsafe_clearance <= live_clearance`` refuses a
  network that calls everything unsafe (random, or barely trained, weights): a robot
  with that barrier could never move.

Both bounds are sound for the float64 arithmetic of the run-time barrier up to a slack on
``h`` (:data:`FLOAT_SLACK`, scaled with the output weights); the partition is
deterministic, so the same weights and domain give the same certificate.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from formula_mpc.barriers.intervals import box_bounds
from formula_mpc.barriers.neural import NeuralBarrier
from formula_mpc.barriers.weights_file import WeightsError
from formula_mpc.moved import moved_names

Array = NDArray[np.float64]

FLOAT_SLACK = 1.0e-9
"""A box is proved negative only if its upper bound is below ``-slack`` (and positive only
above ``+slack``), with ``slack = FLOAT_SLACK * max(1, sum |w3| + |b3|)``: float64
round-off of the output layer's sums, scaled with the output weights [m^2]."""
RESOLUTION_RANGE = (1.0e-5, 0.01)
"""Smallest box sides a certificate may use [m]: finer costs unbounded time, coarser
proves little."""
ROOT_CELL = 0.04
"""Side of the first boxes [m]."""
CHUNK = 16_384
"""Boxes bounded per vectorised pass (memory: about 10 arrays of ``CHUNK x 64`` floats)."""


class CertificateError(WeightsError):
    """Weights whose certificate is missing, fails, or does not cover the run; one line."""


@dataclass(frozen=True)
class Domain:
    """Where a learned barrier is trained, certified and used.

    Attributes:
        robot_radius: Radius of the robot the barrier protects [m].
        safety_distance: The safety distance ``s`` [m].
        margin: Clearance beyond ``s`` the certificate must prove at the least [m].
        radius_range: ``(r_min, r_max)`` of the circles covered [m].
        max_gap: Largest surface gap covered; farther pairs are outside the domain [m].
        live_clearance: Every point with clearance at least this must be called safe [m].
    """

    robot_radius: float
    safety_distance: float
    margin: float
    radius_range: tuple[float, float]
    max_gap: float
    live_clearance: float

    def __post_init__(self) -> None:
        r0, r1 = self.radius_range
        values = (self.robot_radius, self.safety_distance, self.margin, r0, r1, self.max_gap)
        if not all(math.isfinite(v) for v in (*values, self.live_clearance)):
            raise ValueError(f"Domain: every field must be finite, got {self}")
        if not (self.robot_radius > 0 and 0 < r0 < r1 and self.safety_distance >= 0):
            raise ValueError(f"Domain: need robot_radius > 0, 0 < r_min < r_max, s >= 0: {self}")
        if not (self.margin >= 0 and self.required < self.live_clearance <= self.max_gap):
            raise ValueError(
                f"Domain: need margin >= 0 and s + margin < live_clearance <= max_gap: {self}"
            )

    @property
    def required(self) -> float:
        """``s + margin``: the least clearance a point called safe may have [m]."""
        return self.safety_distance + self.margin

    def to_dict(self) -> dict[str, Any]:
        """Plain data for the sidecar."""
        data = asdict(self)
        data["radius_range"] = list(self.radius_range)
        return data

    @classmethod
    def from_dict(cls, data: Any) -> Domain:
        """The domain a sidecar records.

        Raises:
            ValueError: for a missing, unknown or non-numeric field.
        """
        if not isinstance(data, dict):
            raise ValueError(f"domain must be a mapping, got {type(data).__name__}")
        names = {
            "robot_radius",
            "safety_distance",
            "margin",
            "radius_range",
            "max_gap",
            "live_clearance",
        }
        if set(data) != names:
            raise ValueError(f"domain must have exactly the fields {sorted(names)}")
        try:
            lo, hi = (float(v) for v in data["radius_range"])
            values = {k: float(data[k]) for k in names - {"radius_range"}}
        except (TypeError, ValueError):
            raise ValueError("domain fields must be numbers") from None
        return cls(radius_range=(lo, hi), **values)


@dataclass(frozen=True)
class Certificate:
    """What :func:`certify` proved about one network on one domain.

    Attributes:
        domain: The domain.
        passed: ``safe_clearance >= s + margin`` and ``unsafe_clearance <=
            live_clearance``, both proved.
        safe_clearance: Every point called safe has at least this clearance [m].
        unsafe_clearance: Every point called unsafe has at most this clearance [m].
        boxes: Boxes of the final partition.
        bounded: Boxes bounded in all (the partition's refinements included).
        resolution: Smallest box side [m].
        counterexample: A point that refutes the certificate, ``{"kind", "gap", "radius",
            "h"}`` (``kind``: ``"false-safe"`` or ``"never-safe"``), or ``None``.
        reason: One line: what was proved, or why it failed.
        sha256: The weights file the certificate is for (``None`` for arrays).
    """

    domain: Domain
    passed: bool
    safe_clearance: float
    unsafe_clearance: float
    boxes: int
    bounded: int
    resolution: float
    counterexample: dict[str, Any] | None
    reason: str
    sha256: str | None = None

    @property
    def proved_margin(self) -> float:
        """``safe_clearance - s``: the clearance beyond ``s`` proved [m]."""
        return self.safe_clearance - self.domain.safety_distance

    def to_dict(self) -> dict[str, Any]:
        """Plain data for the sidecar (``certificate``)."""
        data = asdict(self)
        data["domain"] = self.domain.to_dict()
        data["proved_margin"] = self.proved_margin
        return data


def _bounds(barrier: NeuralBarrier, boxes: Array, robot_radius: float) -> tuple[Array, Array]:
    """:func:`box_bounds` of boxes ``[g_lo, g_hi, r_lo, r_hi]`` (shape ``(n, 4)``), in chunks."""
    lows, highs = [], []
    for start in range(0, len(boxes), CHUNK):
        g_lo, g_hi, r_lo, r_hi = boxes[start : start + CHUNK].T
        d_lo = np.maximum(g_lo + robot_radius + r_lo, 0.0)
        d_hi = np.maximum(g_hi + robot_radius + r_hi, 0.0)
        low, high = box_bounds(barrier, (d_lo * d_lo, d_hi * d_hi), (r_lo, r_hi))
        lows.append(low)
        highs.append(high)
    return np.concatenate(lows), np.concatenate(highs)


def _points(
    barrier: NeuralBarrier, gap: Array, radius: Array, robot_radius: float
) -> tuple[Array, Array]:
    """``(gap, h)`` at points ``(gap, radius)``; a gap below the circle's centre is moved to
    it (``-(R + r)``), so every point is a real (robot, circle) placement."""
    gap = np.maximum(gap, -(robot_radius + radius))
    distance = gap + robot_radius + radius
    return gap, barrier.value_at(distance * distance, radius)


def _counterexample(
    barrier: NeuralBarrier,
    domain: Domain,
    boxes: Array,
    negative: NDArray[np.bool_],
    positive: NDArray[np.bool_],
) -> dict[str, Any] | None:
    """A point of these boxes that refutes the certificate, if one is found.

    Boxes proved safe are refuted at their lowest gap when it lies below ``s + margin``,
    boxes proved unsafe at their highest gap when it reaches ``live_clearance``; the
    others are tried at their centres."""
    R = domain.robot_radius
    radius = 0.5 * (boxes[:, 2] + boxes[:, 3])
    at = np.where(
        positive, boxes[:, 0], np.where(negative, boxes[:, 1], 0.5 * (boxes[:, 0] + boxes[:, 1]))
    )
    gap, h = _points(barrier, at, radius, R)
    for kind, found in (
        ("false-safe", (h >= 0.0) & (gap < domain.required)),
        ("never-safe", (h < 0.0) & (gap >= domain.live_clearance)),
    ):
        if found.any():
            index = np.flatnonzero(found)
            k = int(
                index[np.argmin(gap[index])]
                if kind == "false-safe"
                else index[np.argmax(gap[index])]
            )
            return {
                "kind": kind,
                "gap": float(gap[k]),
                "radius": float(radius[k]),
                "h": float(h[k]),
            }
    return None


def _split(boxes: Array, resolution: float) -> Array:
    """Each box halved along every side longer than ``resolution`` (2 or 4 children)."""
    g_lo, g_hi, r_lo, r_hi = boxes.T
    g_mid = np.where(g_hi - g_lo > resolution, 0.5 * (g_lo + g_hi), g_hi)
    r_mid = np.where(r_hi - r_lo > resolution, 0.5 * (r_lo + r_hi), r_hi)
    children = [
        np.column_stack([g_lo, g_mid, r_lo, r_mid]),
        np.column_stack([g_mid, g_hi, r_lo, r_mid]),
        np.column_stack([g_lo, g_mid, r_mid, r_hi]),
        np.column_stack([g_mid, g_hi, r_mid, r_hi]),
    ]
    out = np.concatenate(children)
    return out[(out[:, 1] > out[:, 0]) & (out[:, 3] > out[:, 2])]


def certify(
    barrier: NeuralBarrier,
    domain: Domain,
    *,
    resolution: float = 5.0e-4,
    max_bounded: int = 2_000_000,
) -> Certificate:
    """Prove the two clearances of the module docstring over ``domain``.

    Args:
        barrier: The network (its ``robot_radius`` must be the domain's).
        domain: The declared domain.
        resolution: Boxes whose sign the bounds cannot settle are split down to this
            side [m]; the clearances are then proved to within about this much.
        max_bounded: Give up (not passed) after bounding this many boxes.

    Returns:
        The certificate; ``passed`` says whether it holds.
    """
    if abs(barrier.robot_radius - domain.robot_radius) > 1e-12:
        raise ValueError(
            f"the network is for robot radius {barrier.robot_radius} m, the domain for "
            f"{domain.robot_radius} m"
        )
    R = domain.robot_radius
    r_min, r_max = domain.radius_range
    g_min = -(R + r_max)
    n_g = max(1, math.ceil((domain.max_gap - g_min) / ROOT_CELL))
    n_r = max(1, math.ceil((r_max - r_min) / ROOT_CELL))
    too_large = n_g * n_r > max_bounded  # refused before anything is allocated
    slack = FLOAT_SLACK * max(1.0, float(np.abs(barrier.w3).sum() + abs(barrier.b3)))
    if too_large:
        boxes = np.zeros((0, 4))
    else:
        g_edges = np.linspace(g_min, domain.max_gap, n_g + 1)
        r_edges = np.linspace(r_min, r_max, n_r + 1)
        gg, rr = np.meshgrid(np.arange(n_g), np.arange(n_r), indexing="ij")
        gg, rr = gg.ravel(), rr.ravel()
        boxes = np.column_stack([g_edges[gg], g_edges[gg + 1], r_edges[rr], r_edges[rr + 1]])
    safe_clearance, unsafe_clearance = math.inf, -math.inf
    leaves = bounded = 0
    counterexample: dict[str, Any] | None = None
    while len(boxes):
        bounded += len(boxes)
        if bounded > max_bounded:
            break
        low, high = _bounds(barrier, boxes, R)
        negative = high < -slack
        positive = low > slack
        counterexample = _counterexample(barrier, domain, boxes, negative, positive)
        if counterexample is not None:
            break
        mixed = ~(negative | positive)
        if negative.any():
            unsafe_clearance = max(unsafe_clearance, float(boxes[negative, 1].max()))
        if positive.any():
            safe_clearance = min(safe_clearance, float(boxes[positive, 0].min()))
        leaves += int(negative.sum() + positive.sum())
        open_boxes = boxes[mixed]
        small = (open_boxes[:, 1] - open_boxes[:, 0] <= resolution) & (
            open_boxes[:, 3] - open_boxes[:, 2] <= resolution
        )
        if small.any():
            safe_clearance = min(safe_clearance, float(open_boxes[small, 0].min()))
            unsafe_clearance = max(unsafe_clearance, float(open_boxes[small, 1].max()))
            leaves += int(small.sum())
        boxes = _split(open_boxes[~small], resolution)
    unsafe_clearance = max(unsafe_clearance, g_min)
    safe_clearance = min(safe_clearance, domain.max_gap)
    if too_large:
        reason = f"undecided: the domain needs {n_g * n_r} first boxes, more than {max_bounded}"
        passed = False
    elif counterexample is not None:
        what = (
            "calls a point safe"
            if counterexample["kind"] == "false-safe"
            else "calls a point unsafe"
        )
        reason = (
            f"refuted: the network {what} at clearance {counterexample['gap']:.4f} m, radius "
            f"{counterexample['radius']:.4f} m (h = {counterexample['h']:.3g} m^2)"
        )
        passed = False
    elif len(boxes):
        reason = f"undecided: more than {max_bounded} boxes without a proof"
        passed = False
    else:
        passed = safe_clearance >= domain.required and unsafe_clearance <= domain.live_clearance
        reason = (
            f"proved: called safe only at clearance >= {safe_clearance:.4f} m (need >= "
            f"{domain.required:.4f}), called unsafe only at clearance <= "
            f"{unsafe_clearance:.4f} m (need <= {domain.live_clearance:.4f})"
        )
        if not passed:
            reason = "not proved: " + reason.split(": ", 1)[1]
    return Certificate(
        domain=domain,
        passed=bool(passed),
        safe_clearance=float(safe_clearance),
        unsafe_clearance=float(unsafe_clearance),
        boxes=leaves,
        bounded=bounded,
        resolution=resolution,
        counterexample=counterexample,
        reason=reason,
        sha256=barrier.sha256,
    )


__all__ = [
    "FLOAT_SLACK",
    "RESOLUTION_RANGE",
    "Certificate",
    "CertificateError",
    "Domain",
    "certify",
]


__getattr__ = moved_names(
    __name__,
    {
        "formula_mpc.barriers.intervals": (
            "interval_bounds",
            "slope_bounds",
            "silu_interval",
            "silu_slope_interval",
            "SILU_ARGMIN",
            "SILU_MIN",
            "SILU_SLOPE_ARGMAX",
            "SILU_SLOPE_MAX",
            "SILU_SLOPE_MIN",
        ),
    },
)
