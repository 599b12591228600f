"""The learned barrier as the filter uses it: certified, kept inside its domain, and
calibrated to the run's clearance.

:func:`load_certified` reads a weights file and its sidecar, checks the sha256, and proves
the sidecar's certificate again on the loaded network (:func:`~formula_mpc.barriers.
certificate.certify`); weights without a certificate, with one for other weights or one
that does not hold are refused with a one-line :class:`CertificateError`.

:class:`LearnedBarrier` then evaluates every (robot, circle) pair. The certificate says
that the network calls a point safe only where the surface clearance is at least
``safe_clearance``. The run asks for ``clearance = s + margin`` (the filter's
``safety.margin``, as the analytic barrier keeps). Since the network depends on
``(||p - c||, r)`` only, evaluating it on the circle grown by
``shift = clearance - safe_clearance`` moves every learned level set out by ``shift``:

    h(p; c, r + shift) >= 0  =>  ||p - c|| - R - r - shift >= safe_clearance
                             =>  ||p - c|| - R - r >= clearance,

so every point the filter keeps ``h >= 0`` at has the run's clearance (``shift`` may be
negative, when the network is more conservative than the run needs). A pair whose grown
radius lies outside the certified radius range, or whose gap lies beyond the domain's
``max_gap``, is evaluated by the analytic barrier at ``clearance`` instead, and marked in
:attr:`BarrierValues.fallback` so that every run counts them.

Without a certificate (the explicit opt-out ``barrier.allow_uncertified``), the network
is used on every pair and the shift is taken from the training target's clearance
instead: the margin still moves the level sets, but nothing is proved.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from formula_mpc.barriers.analytic import DistanceBarrier
from formula_mpc.barriers.base import BarrierValues
from formula_mpc.barriers.certificate import (
    RESOLUTION_RANGE,
    Certificate,
    CertificateError,
    Domain,
    certify,
)
from formula_mpc.barriers.neural import DEFAULT_WEIGHTS, NeuralBarrier
from formula_mpc.barriers.weights_file import WeightsError, read_sidecar

Array = NDArray[np.float64]

CLEARANCE_TOLERANCE = 1e-9
"""Round-off allowed when comparing a recorded certificate's clearances with the re-proof [m]."""


@dataclass(frozen=True, eq=False)
class LearnedBarrier:
    """A network kept to its certified domain, at the run's clearance (module docstring).

    Attributes:
        network: The learned barrier.
        certificate: Its certificate (passed, for the network's robot radius), or ``None``
            for an uncertified network used by explicit opt-out.
        clearance: Surface clearance the run requires, ``s + margin`` [m].
    """

    network: NeuralBarrier
    certificate: Certificate | None
    clearance: float

    def __post_init__(self) -> None:
        if self.certificate is not None and not self.certificate.passed:
            raise CertificateError(f"{self.network.source}: {self.certificate.reason}")
        object.__setattr__(
            self, "_analytic", DistanceBarrier(self.network.robot_radius, self.clearance)
        )

    @property
    def certified(self) -> bool:
        """Whether a certificate backs the barrier."""
        return self.certificate is not None

    @property
    def shift(self) -> float:
        """Growth of every circle's radius before the network sees it [m]."""
        if self.certificate is None:
            return self.clearance - self.network.clearance
        return self.clearance - self.certificate.safe_clearance

    @property
    def robot_radius(self) -> float:
        """Radius of the robot the barrier protects [m]."""
        return self.network.robot_radius

    @property
    def sha256(self) -> str | None:
        """The weights file's sha256."""
        return self.network.sha256

    def in_domain(self, positions: Array, circles: Array) -> NDArray[np.bool_]:
        """Pairs the network evaluates, shape ``(n,)``: grown radius inside the certified
        range and surface gap (to the grown circle) at most ``max_gap`` (every pair
        without a certificate)."""
        if self.certificate is None:
            return np.ones(len(circles), dtype=bool)
        domain = self.certificate.domain
        grown = circles[:, 2] + self.shift
        distance = np.hypot(positions[:, 0] - circles[:, 0], positions[:, 1] - circles[:, 1])
        gap = distance - self.robot_radius - grown
        lo, hi = domain.radius_range
        return (grown >= lo) & (grown <= hi) & (gap <= domain.max_gap)

    def evaluate(self, positions: Array, circles: Array) -> BarrierValues:
        """Values and derivatives of ``n`` pairs; see :class:`formula_mpc.barriers.Barrier`.

        Returns:
            The values, with ``fallback`` marking the pairs the analytic barrier took.
        """
        positions = np.asarray(positions, dtype=float).reshape(-1, 2)
        circles = np.asarray(circles, dtype=float).reshape(-1, 3)
        inside = self.in_domain(positions, circles)
        if inside.all():
            grown = circles.copy()
            grown[:, 2] += self.shift
            values = self.network.evaluate(positions, grown)
            return BarrierValues(values.h, values.grad, values.hess, ~inside)
        values = self._analytic.evaluate(positions, circles)  # type: ignore[attr-defined]
        if inside.any():
            grown = circles[inside].copy()
            grown[:, 2] += self.shift
            learned = self.network.evaluate(positions[inside], grown)
            values.h[inside] = learned.h
            values.grad[inside] = learned.grad
            values.hess[inside] = learned.hess
        return BarrierValues(values.h, values.grad, values.hess, ~inside)


def weights_path(weights: str | Path | None) -> Path:
    """The weights file a :class:`~formula_mpc.config.BarrierChoice` names (``None``: the
    shipped default)."""
    return DEFAULT_WEIGHTS if weights is None else Path(weights)


def load_certified(weights: str | Path | None = None) -> tuple[NeuralBarrier, Certificate]:
    """Load weights and prove their sidecar's certificate again on the loaded network.

    Cached per file (path, size and modification time), so a process proves a file once.

    Raises:
        WeightsError: for a missing, damaged or mismatched file (sha256).
        CertificateError: when the sidecar has no certificate, has one for other weights
            or another domain, or the re-proof fails or disagrees with the record.
    """
    path = weights_path(weights).resolve()
    if not path.is_file():
        raise WeightsError(f"{path}: weights file not found")
    stat = path.stat()
    return _load_certified(str(path), stat.st_size, stat.st_mtime_ns)


@functools.lru_cache(maxsize=8)
def _load_certified(path: str, size: int, mtime_ns: int) -> tuple[NeuralBarrier, Certificate]:
    network = NeuralBarrier.load(path)
    record = read_sidecar(Path(path)).get("certificate")
    if not isinstance(record, dict):
        raise CertificateError(
            f"{path}: the sidecar has no certificate; certify the weights by training them "
            "with `formula train`, or pass barrier.allow_uncertified = true (recorded)"
        )
    if record.get("sha256") != network.sha256:
        raise CertificateError(f"{path}: the sidecar's certificate is for other weights")
    try:
        domain = Domain.from_dict(record.get("domain"))
        resolution = float(record["resolution"])
        claimed = float(record["safe_clearance"]), float(record["unsafe_clearance"])
    except (KeyError, TypeError, ValueError) as exc:
        raise CertificateError(f"{path}: invalid certificate in the sidecar ({exc})") from None
    low, high = RESOLUTION_RANGE
    if not (math.isfinite(resolution) and low <= resolution <= high):
        raise CertificateError(
            f"{path}: certificate resolution {resolution} m is not in [{low}, {high}]"
        )
    if abs(domain.robot_radius - network.robot_radius) > 1e-12:
        raise CertificateError(
            f"{path}: the certificate is for robot radius {domain.robot_radius} m, the "
            f"weights for {network.robot_radius} m"
        )
    try:
        proof = certify(network, domain, resolution=resolution)
    except (ValueError, MemoryError) as exc:
        raise CertificateError(
            f"{path}: the sidecar's certificate cannot be checked ({exc})"
        ) from None
    if not proof.passed:
        raise CertificateError(f"{path}: certificate {proof.reason}")
    proved = proof.safe_clearance, proof.unsafe_clearance
    if not all(abs(a - b) <= CLEARANCE_TOLERANCE for a, b in zip(claimed, proved, strict=True)):
        raise CertificateError(
            f"{path}: the sidecar claims clearances {claimed[0]:.6f} / {claimed[1]:.6f} m, the "
            f"re-proof gives {proved[0]:.6f} / {proved[1]:.6f} m (edited sidecar?)"
        )
    return network, proof


def certified_barrier(
    weights: str | Path | None, robot_radius: float, clearance: float
) -> LearnedBarrier:
    """The certified barrier of ``weights`` for robots of ``robot_radius`` keeping
    ``clearance = s + margin``.

    Raises:
        CertificateError: (also) when the certificate is for another robot radius, or the
            run's clearance moves the neighbour circles (the robot radius) out of the
            certified radii.
    """
    network, certificate = load_certified(weights)
    source = network.source
    if abs(robot_radius - network.robot_radius) > 1e-9:
        raise CertificateError(
            f"{source}: certified for robot radius {network.robot_radius} m, the scenario's "
            f"robots have {robot_radius} m; retrain (formula train), use barrier.kind = "
            "analytic, or pass barrier.allow_uncertified = true (recorded)"
        )
    barrier = LearnedBarrier(network, certificate, clearance)
    lo, hi = certificate.domain.radius_range
    if not lo <= robot_radius + barrier.shift <= hi:
        raise CertificateError(
            f"{source}: a clearance of {clearance} m (s + margin) needs circles grown by "
            f"{barrier.shift:+.4f} m, which takes neighbours (radius {robot_radius} m) out of "
            f"the certified radii [{lo}, {hi}] m; retrain for this s, or use barrier.kind = "
            "analytic"
        )
    return barrier


__all__ = [
    "LearnedBarrier",
    "certified_barrier",
    "load_certified",
    "weights_path",
]
