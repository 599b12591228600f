"""Position barriers against circles: analytic now, neural later (SPEC parts 4, 7).

A barrier maps pairs (robot position, circle) to the value ``h``, its gradient and its
Hessian with respect to the robot position. The safety filter only sees these arrays, so
analytic and learned barriers are interchangeable (STYLE.md).
"""

from formula_mpc.barriers.analytic import DistanceBarrier
from formula_mpc.barriers.base import Barrier, BarrierValues

__all__ = ["Barrier", "BarrierValues", "DistanceBarrier"]
