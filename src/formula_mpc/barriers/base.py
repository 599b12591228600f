"""The barrier interface the safety filter consumes."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]


@dataclass(frozen=True)
class BarrierValues:
    """Barrier value and derivatives for ``n`` (position, circle) pairs.

    Attributes:
        h: Values, shape ``(n,)``; ``h >= 0`` on the safe side [m^2 for the analytic
            barrier].
        grad: Gradients with respect to the robot position, shape ``(n, 2)``.
        hess: Hessians with respect to the robot position, shape ``(n, 2, 2)``.
        fallback: Pairs a learned barrier left to the analytic one because they lie
            outside its certified domain, shape ``(n,)``; ``None`` when there are none
            to report (an analytic barrier).
    """

    h: Array
    grad: Array
    hess: Array
    fallback: NDArray[np.bool_] | None = None


class Barrier(Protocol):
    """A smooth position barrier against circular obstacles."""

    def evaluate(self, positions: Array, circles: Array) -> BarrierValues:
        """Evaluate ``n`` pairs.

        Args:
            positions: Robot positions, shape ``(n, 2)`` [m].
            circles: Circles ``[x, y, r]``, shape ``(n, 3)`` [m]; a neighbouring robot
                enters as a circle of its radius at its position (SPEC).

        Returns:
            Values and derivatives of every pair.
        """
        ...
