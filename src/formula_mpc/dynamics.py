"""Unicycle with a speed state (paper eq. (1)-(2), SPEC part 1).

State ``x = [px, py, theta, v]`` (m, m, rad, m/s), input ``u = [a, omega]``
(m/s^2, rad/s). Every function is batched over leading axes: ``x`` has shape
``(..., 4)`` and ``u`` shape ``(..., 2)``.

Integration: classical fourth-order Runge-Kutta over one step with the input held
constant (zero-order hold). Before integrating, the acceleration is clipped so that the
speed stays inside ``[v_min, v_max]`` at the end of the step; because ``v`` is linear in
``a`` under a constant input, this keeps the speed bound exactly and the recorded applied
input reproduces the recorded trajectory.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from formula_mpc.config import RobotParams

Array = NDArray[np.float64]

STATE_DIM = 4
INPUT_DIM = 2


def wrap_angle(angle: Array | float) -> Array:
    """Wrap angles to the interval (-pi, pi] [rad]."""
    wrapped = np.mod(np.asarray(angle, dtype=float) + np.pi, 2.0 * np.pi) - np.pi
    return np.where(wrapped == -np.pi, np.pi, wrapped)


def f(x: Array) -> Array:
    """Drift ``f(x)`` of paper eq. (2); shape ``(..., 4)``."""
    x = np.asarray(x, dtype=float)
    out = np.zeros_like(x)
    out[..., 0] = x[..., 3] * np.cos(x[..., 2])
    out[..., 1] = x[..., 3] * np.sin(x[..., 2])
    return out


def g(x: Array) -> Array:
    """Input matrix ``g(x)`` of paper eq. (2); shape ``(..., 4, 2)``."""
    x = np.asarray(x, dtype=float)
    out = np.zeros((*x.shape[:-1], STATE_DIM, INPUT_DIM))
    out[..., 2, 1] = 1.0
    out[..., 3, 0] = 1.0
    return out


def xdot(x: Array, u: Array) -> Array:
    """Vector field ``f(x) + g(x) u``; shape ``(..., 4)``."""
    x = np.asarray(x, dtype=float)
    u = np.asarray(u, dtype=float)
    out = f(x)
    out[..., 2] = u[..., 1]
    out[..., 3] = u[..., 0]
    return out


@dataclass(frozen=True)
class Unicycle:
    """Batched unicycle dynamics with input and speed bounds.

    Attributes:
        params: Radius and actuation limits.
    """

    params: RobotParams = field(default_factory=RobotParams)

    f = staticmethod(f)
    g = staticmethod(g)
    xdot = staticmethod(xdot)

    def input_bounds(self, x: Array, dt: float) -> tuple[Array, Array]:
        """Admissible input box at state ``x`` for one step of length ``dt``.

        The acceleration box is narrowed so that ``v + a dt`` stays in
        ``[v_min, v_max]``; the result always contains ``a = 0`` clipped into the box.

        Returns:
            ``(lower, upper)``, each of shape ``(..., 2)`` [m/s^2, rad/s].
        """
        p = self.params
        v = np.asarray(x, dtype=float)[..., 3]
        a_lo = np.maximum(p.a_min, (p.v_min - v) / dt)
        a_hi = np.minimum(p.a_max, (p.v_max - v) / dt)
        # A speed already outside the bounds (only possible in a hand-made state) is
        # driven back at full authority rather than giving an empty box.
        a_lo = np.minimum(a_lo, p.a_max)
        a_hi = np.maximum(a_hi, np.maximum(a_lo, p.a_min))
        lower = np.empty((*np.shape(v), 2))
        upper = np.empty_like(lower)
        lower[..., 0], lower[..., 1] = a_lo, p.omega_min
        upper[..., 0], upper[..., 1] = a_hi, p.omega_max
        return lower, upper

    def saturate(self, x: Array, u: Array, dt: float) -> Array:
        """Clip ``u`` into :meth:`input_bounds`; shape ``(..., 2)``."""
        lower, upper = self.input_bounds(x, dt)
        return np.clip(np.asarray(u, dtype=float), lower, upper)

    def step(self, x: Array, u: Array, dt: float) -> Array:
        """Advance ``x`` by ``dt`` under the saturated input held constant (RK4).

        Args:
            x: States, shape ``(..., 4)``.
            u: Inputs, shape ``(..., 2)``; saturated before use.
            dt: Step length [s].

        Returns:
            Next states, shape ``(..., 4)``, with headings wrapped to (-pi, pi].
        """
        u = self.saturate(x, u, dt)
        x_next = rk4_step(np.asarray(x, dtype=float), u, dt)
        x_next[..., 2] = wrap_angle(x_next[..., 2])
        # The speed is linear in time under constant a: clip only float round-off.
        x_next[..., 3] = np.clip(x_next[..., 3], self.params.v_min, self.params.v_max)
        return x_next


def rk4_step(x: Array, u: Array, dt: float) -> Array:
    """One classical Runge-Kutta step of ``xdot`` with ``u`` held constant."""
    k1 = xdot(x, u)
    k2 = xdot(x + 0.5 * dt * k1, u)
    k3 = xdot(x + 0.5 * dt * k2, u)
    k4 = xdot(x + dt * k3, u)
    return x + (dt / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
