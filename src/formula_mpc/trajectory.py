"""A recorded run: every state, input and filter status over time (time-major arrays)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]


@dataclass(frozen=True)
class Trajectory:
    """A recorded run, time-major.

    Attributes:
        times: Sample times, shape ``(T + 1,)`` [s].
        states: States, shape ``(T + 1, N, 4)``.
        inputs: Applied inputs from ``t_k`` to ``t_k + dt``, shape ``(T, N, 2)``.
        nominal_inputs: Inputs before the safety filter, shape ``(T, N, 2)``.
        filter_status: :class:`formula_mpc.safety_filter.FilterStatus` codes, shape
            ``(T, N)``.
        control_time: Each robot's control time, shape ``(T, N)`` [s]: its share of the
            team's batched step (the step's time divided by the number of robots), or
            its own ``act`` call's time with ``simulate(..., team_step=False)``.
        barrier_fallbacks: Circles each robot's learned barrier left to the analytic one
            (outside its certified domain), shape ``(T, N)``; ``None`` reads as zeros.
        extras: Per-step scalar diagnostics by name, each of shape ``(T, N)`` (NaN where
            a robot did not report it).
        obstacles: Obstacles ``[x, y, r]`` at every sample time, shape ``(T + 1, M, 3)``
            [m], for a run with moving obstacles; ``None``: every obstacle static (the
            scenario's).
    """

    times: Array
    states: Array
    inputs: Array
    nominal_inputs: Array
    filter_status: NDArray[np.int8]
    control_time: Array
    barrier_fallbacks: NDArray[np.int64] | None = None
    extras: dict[str, Array] = field(default_factory=dict)
    obstacles: Array | None = None

    def fallbacks(self) -> NDArray[np.int64]:
        """:attr:`barrier_fallbacks`, zeros when not recorded, shape ``(T, N)``."""
        if self.barrier_fallbacks is None:
            return np.zeros(self.filter_status.shape, dtype=np.int64)
        return self.barrier_fallbacks

    @property
    def n_steps(self) -> int:
        """Number of control steps ``T``."""
        return len(self.inputs)


__all__ = ["Trajectory"]
