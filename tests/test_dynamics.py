"""Unicycle model: Lie structure, integration accuracy and bounds."""

from __future__ import annotations

import numpy as np
import pytest

from formula_mpc.config import RobotParams
from formula_mpc.dynamics import Unicycle, f, g, rk4_step, wrap_angle, xdot

RNG = np.random.default_rng(7)


def random_states(n: int) -> np.ndarray:
    x = RNG.uniform(-3, 3, size=(n, 4))
    x[:, 2] = RNG.uniform(-np.pi, np.pi, n)
    x[:, 3] = RNG.uniform(0.0, 0.5, n)
    return x


def test_control_affine_split_reproduces_the_vector_field() -> None:
    x = random_states(50)
    u = RNG.normal(size=(50, 2))
    np.testing.assert_allclose(f(x) + np.einsum("nij,nj->ni", g(x), u), xdot(x, u), atol=1e-14)


def test_input_matrix_matches_finite_differences_of_the_vector_field() -> None:
    x = random_states(20)
    u = RNG.normal(size=(20, 2))
    eps = 1e-6
    for j in range(2):
        du = np.zeros(2)
        du[j] = eps
        fd = (xdot(x, u + du) - xdot(x, u - du)) / (2 * eps)
        np.testing.assert_allclose(fd, g(x)[:, :, j], atol=1e-8)


def test_drift_jacobian_matches_finite_differences() -> None:
    x = random_states(20)
    eps = 1e-6
    for j in range(4):
        dx = np.zeros(4)
        dx[j] = eps
        fd = (f(x + dx) - f(x - dx)) / (2 * eps)
        theta, v = x[:, 2], x[:, 3]
        exact = np.zeros((20, 4))
        if j == 2:
            exact[:, 0], exact[:, 1] = -v * np.sin(theta), v * np.cos(theta)
        if j == 3:
            exact[:, 0], exact[:, 1] = np.cos(theta), np.sin(theta)
        np.testing.assert_allclose(fd, exact, atol=1e-8)


def test_rk4_matches_the_exact_arc_for_constant_speed_and_turn_rate() -> None:
    x0 = np.array([0.3, -0.2, 0.4, 0.5])
    omega, dt = 1.3, 0.05
    x = x0.copy()
    for _ in range(40):
        x = rk4_step(x, np.array([0.0, omega]), dt)
    t = 40 * dt
    theta = x0[2] + omega * t
    px = x0[0] + x0[3] / omega * (np.sin(theta) - np.sin(x0[2]))
    py = x0[1] - x0[3] / omega * (np.cos(theta) - np.cos(x0[2]))
    np.testing.assert_allclose(x[:3], [px, py, theta], atol=1e-8)


def test_step_keeps_speed_inside_bounds_and_saturates_inputs() -> None:
    params = RobotParams()
    model = Unicycle(params)
    x = random_states(200)
    u = RNG.normal(scale=5.0, size=(200, 2))
    lower, upper = model.input_bounds(x, 0.05)
    assert np.all(lower <= upper)
    x_next = model.step(x, u, 0.05)
    assert np.all(x_next[:, 3] >= params.v_min - 1e-12)
    assert np.all(x_next[:, 3] <= params.v_max + 1e-12)
    applied = model.saturate(x, u, 0.05)
    assert np.all(np.abs(applied[:, 1]) <= params.omega_max)
    # The applied input reproduces the step exactly (idempotent saturation).
    np.testing.assert_allclose(model.step(x, applied, 0.05), x_next, atol=1e-15)


def test_wrap_angle_maps_into_half_open_interval() -> None:
    angles = np.array([-np.pi, np.pi, 3 * np.pi, -3 * np.pi + 1e-3, 0.5, 7.0])
    wrapped = wrap_angle(angles)
    assert np.all(wrapped > -np.pi)
    assert np.all(wrapped <= np.pi)
    np.testing.assert_allclose(np.cos(wrapped), np.cos(angles), atol=1e-12)
    np.testing.assert_allclose(np.sin(wrapped), np.sin(angles), atol=1e-12)


@pytest.mark.parametrize(
    "bad",
    [{"radius": 0.0}, {"v_min": 0.6}, {"a_min": 0.5}, {"omega_max": -1.0}, {"v_min": 0.1}],
)
def test_robot_params_reject_nonsense(bad: dict[str, float]) -> None:
    with pytest.raises(ValueError):
        RobotParams(**bad)
