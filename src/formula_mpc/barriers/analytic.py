"""Analytic distance barrier of the CLF+CBF-QP baseline (paper IV-B iii).

``h(p) = ||p - c||^2 - (R_rob + r + s)^2`` with gradient ``2 (p - c)`` and Hessian ``2 I``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from formula_mpc.barriers.base import BarrierValues

Array = NDArray[np.float64]

_TWO_I = 2.0 * np.eye(2)[None]
"""The barrier's Hessian ``2 I``, shape ``(1, 2, 2)`` (repeated per pair, never mutated)."""
_TWO_I.flags.writeable = False


@dataclass(frozen=True)
class DistanceBarrier:
    """Squared-distance barrier with a required clearance.

    Attributes:
        robot_radius: Radius of the robot that the barrier protects [m].
        clearance: Surface-to-surface distance to keep; the safety distance s plus any
            filter margin [m].
    """

    robot_radius: float
    clearance: float

    def evaluate(self, positions: Array, circles: Array) -> BarrierValues:
        """Paper eq. (h) for ``n`` pairs; see :class:`formula_mpc.barriers.Barrier`."""
        positions = np.asarray(positions, dtype=float).reshape(-1, 2)
        circles = np.asarray(circles, dtype=float).reshape(-1, 3)
        diff = positions - circles[:, :2]
        reach = self.robot_radius + circles[:, 2]
        reach += self.clearance
        reach *= reach
        dx, dy = diff[:, 0], diff[:, 1]
        h = dx * dx
        h += dy * dy
        h -= reach
        diff *= 2.0
        return BarrierValues(h=h, grad=diff, hess=np.repeat(_TWO_I, len(h), axis=0))
