"""Nominal states (paper eq. Eq.nominalstate) and formation error: known answers."""

from __future__ import annotations

import numpy as np
import pytest

from formula_mpc.formation import (
    Formation,
    circular_mean,
    formation_error,
    lyapunov,
    nominal_state,
)


def test_follower_of_the_leader_sits_at_its_rotated_slot() -> None:
    leader = np.array([[2.0, 1.0, np.pi / 2, 0.3]])
    x_hat = nominal_state(np.array([-0.5, 0.4]), np.zeros((1, 2)), leader, np.pi / 2)
    # Body frame (-0.5, 0.4) rotated by +90 deg is (-0.4, -0.5).
    np.testing.assert_allclose(x_hat, [1.6, 0.5, np.pi / 2, 0.3], atol=1e-12)


def test_nominal_state_averages_neighbour_estimates() -> None:
    slots = np.array([[0.0, 0.0], [-1.0, 0.0]])
    states = np.array([[1.0, 0.0, 0.0, 0.2], [0.0, 0.2, 0.0, 0.4]])
    x_hat = nominal_state(np.array([-1.0, 1.0]), slots, states, 0.0)
    # Estimates: (0, 1) from the leader and (0, 1.2) from the rear neighbour.
    np.testing.assert_allclose(x_hat, [0.0, 1.1, 0.0, 0.3], atol=1e-12)


def test_headings_are_averaged_on_the_circle_across_pi() -> None:
    states = np.array([[0, 0, np.pi - 0.1, 0], [0, 0, -np.pi + 0.1, 0]], dtype=float)
    x_hat = nominal_state(np.zeros(2), np.zeros((2, 2)), states, 0.0)
    assert abs(abs(x_hat[2]) - np.pi) < 1e-12  # not 0, the arithmetic mean
    assert abs(circular_mean(np.array([0.1, -0.1]))) < 1e-12


def test_formation_error_wraps_the_heading() -> None:
    e = formation_error(np.array([0, 0, np.pi - 0.05, 0]), np.array([0, 0, -np.pi + 0.05, 0]))
    np.testing.assert_allclose(e, [0, 0, -0.1, 0], atol=1e-12)
    assert lyapunov(e) == pytest.approx(0.01)


def test_nominal_state_keeps_leading_horizon_axis() -> None:
    plan = np.zeros((5, 1, 4))
    plan[:, 0, 0] = np.linspace(0, 1, 5)
    x_hat = nominal_state(np.array([-0.5, 0.0]), np.zeros((1, 2)), plan, plan[:, 0, 2])
    assert x_hat.shape == (5, 4)
    np.testing.assert_allclose(x_hat[:, 0], np.linspace(0, 1, 5) - 0.5)


def test_formation_in_its_shape_has_zero_error() -> None:
    slots = np.array([[0.0, 0.0], [-0.5, 0.5], [-0.5, -0.5]])
    formation = Formation(
        slots=slots,
        leader=0,
        neighbors=((), (2,), (1,)),
        hears_leader=(False, True, True),
        members=(True, True, True),
    )
    theta = 0.7
    rot = np.array([[np.cos(theta), -np.sin(theta)], [np.sin(theta), np.cos(theta)]])
    states = np.zeros((3, 4))
    states[:, :2] = np.array([3.0, 1.0]) + slots @ rot.T
    states[:, 2] = theta
    states[:, 3] = 0.25
    nominal = formation.nominal_states(states)
    assert np.all(np.isnan(nominal[0]))
    np.testing.assert_allclose(formation_error(states[1:], nominal[1:]), 0.0, atol=1e-12)


def test_formation_rejects_a_follower_that_hears_nobody() -> None:
    with pytest.raises(ValueError, match="hears nobody"):
        Formation(
            slots=np.zeros((2, 2)),
            leader=0,
            neighbors=((), ()),
            hears_leader=(False, False),
            members=(True, True),
        )


def test_offsets_rotate_with_the_leader_heading_not_the_neighbours() -> None:
    # A neighbour turned sideways does not rotate the frame: only the leader's heading does.
    slots = np.array([[-0.5, -0.5]])
    neighbour = np.array([[0.5, -0.5, 1.2, 0.0]])
    x_hat = nominal_state(np.array([-0.5, 0.5]), slots, neighbour, 0.0)
    np.testing.assert_allclose(x_hat[:2], [0.5, 0.5], atol=1e-12)
