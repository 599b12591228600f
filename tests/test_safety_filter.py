"""Analytic barrier derivatives and the QP safety filter's answers."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from formula_mpc.barriers import DistanceBarrier
from formula_mpc.config import BarrierFilterConfig, RobotParams
from formula_mpc.controllers.base import FilterStatus
from formula_mpc.dynamics import Unicycle, rk4_step
from formula_mpc.safety_filter import SafetyFilter, cbf_rows, project, wall_gaps, wall_planes

RNG = np.random.default_rng(3)
BARRIER = DistanceBarrier(robot_radius=0.1, clearance=0.07)
FILTER = SafetyFilter(BARRIER, Unicycle(RobotParams()), BarrierFilterConfig(), dt=0.05)


def test_barrier_gradient_and_hessian_match_finite_differences() -> None:
    p = RNG.uniform(-2, 2, size=(30, 2))
    circles = np.column_stack([RNG.uniform(-2, 2, size=(30, 2)), RNG.uniform(0.1, 0.4, 30)])
    values = BARRIER.evaluate(p, circles)
    eps = 1e-6
    for j in range(2):
        dp = np.zeros(2)
        dp[j] = eps
        up, down = BARRIER.evaluate(p + dp, circles), BARRIER.evaluate(p - dp, circles)
        np.testing.assert_allclose((up.h - down.h) / (2 * eps), values.grad[:, j], atol=1e-7)
        np.testing.assert_allclose(
            (up.grad - down.grad) / (2 * eps), values.hess[:, :, j], atol=1e-7
        )


def test_barrier_is_zero_exactly_at_the_required_clearance() -> None:
    circle = np.array([[1.0, 0.0, 0.3]])
    on_boundary = np.array([[1.0 - (0.3 + 0.1 + 0.07), 0.0]])
    assert abs(BARRIER.evaluate(on_boundary, circle).h[0]) < 1e-12


def _second_derivative_by_finite_differences(state, u, circle, eps=1e-4):
    """d^2/dt^2 of h along the flow under constant u, by central differences."""

    def h_of(x):
        return BARRIER.evaluate(x[None, :2], circle[None]).h[0]

    forward, backward = rk4_step(state, u, eps), rk4_step(state, u, -eps)
    return (h_of(forward) - 2 * h_of(state) + h_of(backward)) / eps**2


def test_cbf_row_is_the_exact_second_time_derivative_of_h() -> None:
    # The row encodes h_ddot + (r + a2) h_dot + r a2 h = A u - b/share, with r = alpha1
    # raised to -h_dot / h where psi1 < 0 (module docstring); compare with the flow.
    for _ in range(10):
        state = np.array(
            [*RNG.uniform(-1, 1, 2), RNG.uniform(-np.pi, np.pi), RNG.uniform(0.1, 1.0)]
        )
        circle = np.array([*RNG.uniform(-1, 1, 2), 0.2])
        u = RNG.normal(size=2)
        values = BARRIER.evaluate(state[None, :2], circle[None])
        A, b = cbf_rows(
            state,
            values.h,
            values.grad,
            values.hess,
            np.zeros((1, 2)),
            np.ones(1),
            alpha1=0.0,
            alpha2=0.0,
        )
        h, h_dot = (
            values.h[0],
            values.grad[0] @ (state[3] * np.array([np.cos(state[2]), np.sin(state[2])])),
        )
        rate = -h_dot / h if h > 0 and h_dot < 0 else 0.0
        h_ddot = (A @ u - b)[0] - rate * h_dot
        expected = _second_derivative_by_finite_differences(state, u, circle)
        np.testing.assert_allclose(h_ddot, expected, rtol=1e-3, atol=1e-4)


def _obstacle_rows(state: np.ndarray, obstacles: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The filter's rows for static obstacles, as :func:`cbf_rows` builds them."""
    values = BARRIER.evaluate(np.repeat(state[None, :2], len(obstacles), axis=0), obstacles)
    m = len(obstacles)
    cfg = FILTER.config
    return cbf_rows(
        state,
        values.h,
        values.grad,
        values.hess,
        np.zeros((m, 2)),
        np.ones(m),
        cfg.alpha1,
        cfg.alpha2,
    )


def test_filter_returns_reference_input_when_no_row_is_active() -> None:
    state = np.array([0.0, 0.0, 0.0, 0.3])
    u_ref = np.array([0.2, -0.4])
    far = np.array([[5.0, 5.0, 0.3]])
    result = FILTER.certify_one(state, u_ref, far, np.zeros((0, 4)), np.zeros(0))
    assert result.status == FilterStatus.INACTIVE
    np.testing.assert_array_equal(result.u, u_ref)


def test_filter_brakes_in_front_of_a_close_obstacle() -> None:
    state = np.array([0.0, 0.0, 0.0, 0.5])
    ahead = np.array([[0.75, 0.0, 0.2]])
    result = FILTER.certify_one(state, np.array([0.5, 0.0]), ahead, np.zeros((0, 4)), np.zeros(0))
    assert result.status in (FilterStatus.ACTIVE, FilterStatus.INFEASIBLE)
    assert result.u[0] < 0.0


@settings(max_examples=200, deadline=None)
@given(
    px=st.floats(-1, 1),
    py=st.floats(-1, 1),
    theta=st.floats(-np.pi, np.pi),
    v=st.floats(0, 0.5),
    a_ref=st.floats(-3, 3),
    w_ref=st.floats(-5, 5),
    n_obs=st.integers(1, 6),
    seed=st.integers(0, 10_000),
)
def test_certified_input_satisfies_every_row_and_the_box(
    px, py, theta, v, a_ref, w_ref, n_obs, seed
) -> None:
    rng = np.random.default_rng(seed)
    state = np.array([px, py, theta, v])
    obstacles = np.column_stack([rng.uniform(-2.5, 2.5, (n_obs, 2)), rng.uniform(0.1, 0.4, n_obs)])
    clearance = np.linalg.norm(obstacles[:, :2] - state[:2], axis=1) - obstacles[:, 2] - 0.17
    obstacles = obstacles[clearance > 0.05]
    u_ref = np.array([a_ref, w_ref])
    result = FILTER.certify_one(state, u_ref, obstacles, np.zeros((0, 4)), np.zeros(0))
    lower, upper = FILTER.dynamics.input_bounds(state, FILTER.dt)
    assert np.all(np.isfinite(result.u))
    assert np.all(result.u >= lower - 1e-12) and np.all(result.u <= upper + 1e-12)
    A, b = _obstacle_rows(state, obstacles)
    if result.status != FilterStatus.INFEASIBLE:
        assert np.all(A @ result.u >= b - 1e-6 * (1 + np.abs(b)))


def test_filter_is_optimal_against_a_brute_force_grid() -> None:
    state = np.array([0.0, 0.0, 0.3, 0.4])
    obstacles = np.array([[0.7, 0.2, 0.25], [0.5, -0.45, 0.2]])
    u_ref = np.array([0.8, 0.0])
    result = FILTER.certify_one(state, u_ref, obstacles, np.zeros((0, 4)), np.zeros(0))
    A, b = _obstacle_rows(state, obstacles)
    lower, upper = FILTER.dynamics.input_bounds(state, FILTER.dt)
    grid = np.stack(
        np.meshgrid(np.linspace(lower[0], upper[0], 401), np.linspace(lower[1], upper[1], 401)), -1
    ).reshape(-1, 2)
    feasible = grid[np.all(grid @ A.T >= b, axis=1)]
    w = np.array([1.0, FILTER.config.input_weight_omega])
    best = np.min(((feasible - u_ref) ** 2 * w).sum(1))
    ours = float(((result.u - u_ref) ** 2 * w).sum())
    assert ours <= best + 1e-9


def test_infeasible_rows_give_a_bounded_answer_and_a_status() -> None:
    A = np.array([[1.0, 0.0], [-1.0, 0.0]])
    b = np.array([2.0, 2.0])  # a >= 2 and a <= -2: empty
    lower, upper = np.array([-1.0, -2.0]), np.array([1.0, 2.0])
    u, status, _ = project(np.zeros(2), A, b, lower, upper, np.ones(2), 1e4)
    assert status == FilterStatus.INFEASIBLE
    assert np.all(np.isfinite(u)) and np.all(u >= lower) and np.all(u <= upper)


def test_nan_rows_never_reach_the_solver_and_give_braking() -> None:
    A = np.array([[np.nan, 0.0]])
    b = np.array([0.0])
    lower, upper = np.array([-1.0, -2.0]), np.array([1.0, 2.0])
    u, status, _ = project(np.array([0.5, 0.5]), A, b, lower, upper, np.ones(2), 1e4)
    assert status == FilterStatus.INFEASIBLE
    np.testing.assert_array_equal(u, [-1.0, 0.0])


def test_head_on_pair_each_take_half_and_together_satisfy_the_condition() -> None:
    left = np.array([0.0, 0.0, 0.0, 0.4])
    right = np.array([0.6, 0.0, np.pi, 0.4])
    radius = np.array([0.1])
    cfg = FILTER.config
    ul = FILTER.certify_one(left, np.array([0.0, 0.0]), np.zeros((0, 3)), right[None], radius).u
    ur = FILTER.certify_one(right, np.array([0.0, 0.0]), np.zeros((0, 3)), left[None], radius).u
    # Pair condition on h(p_l - p_r): h_ddot + k1 h_dot + k0 h >= 0 with both inputs.
    d = left[:2] - right[:2]
    vl = left[3] * np.array([np.cos(left[2]), np.sin(left[2])])
    vr = right[3] * np.array([np.cos(right[2]), np.sin(right[2])])
    al = ul[0] * np.array([np.cos(left[2]), np.sin(left[2])])
    ar = ur[0] * np.array([np.cos(right[2]), np.sin(right[2])])
    h = d @ d - (0.2 + 0.07) ** 2
    h_dot = 2 * d @ (vl - vr)
    h_ddot = 2 * (vl - vr) @ (vl - vr) + 2 * d @ (al - ar)
    rate = max(cfg.alpha1, -h_dot / h)  # alpha1 raised where psi1 < 0 (module docstring)
    assert h_ddot + (rate + cfg.alpha2) * h_dot + rate * cfg.alpha2 * h >= -1e-9
    assert ul[0] < 0 and ur[0] < 0  # symmetric: both brake
    np.testing.assert_allclose(ul, ur, atol=1e-9)


def _team_scene(rng: np.random.Generator, robots: int) -> tuple:
    """Robots at random poses among obstacles and each other (some with nothing in range),
    with random nominal inputs: some leave the rows inactive, others make them bind."""
    states = np.column_stack(
        [rng.uniform(-1.5, 1.5, (robots, 2)), rng.uniform(-np.pi, np.pi, robots)]
    )
    states = np.column_stack([states, rng.uniform(0.0, 0.5, robots)])
    u_refs = rng.normal(scale=[0.5, 1.0], size=(robots, 2))
    obstacles, others, radii = [], [], []
    for i in range(robots):
        m = int(rng.integers(0, 5))
        obstacles.append(np.column_stack([rng.uniform(-2, 2, (m, 2)), rng.uniform(0.05, 0.4, m)]))
        near = [j for j in range(robots) if j != i and rng.random() < 0.5]
        others.append(states[near])
        radii.append(np.full(len(near), 0.1))
    return states, u_refs, obstacles, others, radii


def test_a_team_is_certified_as_each_robot_alone() -> None:
    rng = np.random.default_rng(11)
    statuses = set()
    for robots in (1, 3, 9, 14):
        scene = _team_scene(rng, robots)
        team = FILTER.certify(*scene)
        for i, got in enumerate(team):
            alone = FILTER.certify_one(*(part[i] for part in scene))
            np.testing.assert_allclose(got.u, alone.u, rtol=0, atol=1e-12)
            assert got.status == alone.status and got.n_rows == alone.n_rows
            np.testing.assert_allclose(got.max_violation, alone.max_violation, rtol=0, atol=1e-12)
            np.testing.assert_allclose(got.bounds, alone.bounds, rtol=0, atol=1e-12)
            statuses.add(got.status)
    assert statuses >= {FilterStatus.INACTIVE, FilterStatus.ACTIVE}
    assert FILTER.certify(np.zeros((0, 4)), np.zeros((0, 2)), [], [], []) == []


def test_a_robot_with_non_finite_data_brakes_alone_in_a_team() -> None:
    states, u_refs, obstacles, others, radii = _team_scene(np.random.default_rng(5), 6)
    obstacles[1] = np.array([[np.nan, 0.0, 0.2], *obstacles[1]])  # NaN rows
    obstacles[2] = np.array([[np.inf, 0.0, 0.2], *obstacles[2]])  # inf rows
    u_refs[3] = [np.inf, 0.0]  # a non-finite nominal input (inside the box once clipped)
    obstacles[4], others[4], radii[4] = np.zeros((0, 3)), np.zeros((0, 4)), np.zeros(0)
    u_refs[4] = [np.nan, 0.0]  # and one without any row
    team = FILTER.certify(states, u_refs, obstacles, others, radii)
    for i, got in enumerate(team):
        alone = FILTER.certify_one(states[i], u_refs[i], obstacles[i], others[i], radii[i])
        np.testing.assert_allclose(got.u, alone.u, rtol=0, atol=1e-12)
        assert got.status == alone.status
        np.testing.assert_allclose(got.max_violation, alone.max_violation, rtol=0, atol=1e-12)
    for i in (1, 2, 3, 4):
        lower, _ = team[i].bounds
        assert team[i].status == FilterStatus.INFEASIBLE
        np.testing.assert_array_equal(team[i].u, [lower[0], 0.0])  # full braking, no turn
    assert all(np.isfinite(r.u).all() for r in team)


def test_a_team_takes_neighbour_radii_in_any_shape_certify_does() -> None:
    states, u_refs, obstacles, others, radii = _team_scene(np.random.default_rng(6), 5)
    radii = [0.1 if k % 2 else np.full((1, len(r)), 0.1) for k, r in enumerate(radii)]
    team = FILTER.certify(states, u_refs, obstacles, others, radii)
    for i, got in enumerate(team):
        alone = FILTER.certify_one(states[i], u_refs[i], obstacles[i], others[i], radii[i])
        np.testing.assert_allclose(got.u, alone.u, rtol=0, atol=1e-12)
        assert got.status == alone.status and got.n_rows == alone.n_rows


def test_reported_violation_is_the_least_row_margin_of_the_answer() -> None:
    """``max_violation`` is ``-min(A u - b)`` of the returned input (negative: every row
    holds with that much to spare), whether the QP ran or the boxed input passed."""
    rng = np.random.default_rng(7)
    lower, upper = np.array([-1.0, -2.0]), np.array([1.0, 2.0])
    seen = set()
    for _ in range(200):
        A = rng.normal(size=(4, 2))
        b = rng.normal(scale=0.3, size=4) - 0.5
        u, status, violation = project(
            rng.normal(size=2), A, b, lower, upper, np.array([1.0, 0.5]), 1e4
        )
        seen.add(status)
        np.testing.assert_allclose(violation, -np.min(A @ u - b), rtol=1e-12, atol=1e-15)
    assert {FilterStatus.INACTIVE, FilterStatus.ACTIVE} <= seen


def test_a_team_with_the_neural_barrier_is_certified_as_alone_to_rounding() -> None:
    """The network's matrix products round differently for other batch sizes (which is
    why ``Formula`` certifies robot by robot); the certified inputs agree to rounding."""
    from formula_mpc.barriers.neural import NeuralBarrier

    neural = SafetyFilter(
        NeuralBarrier.load(), Unicycle(RobotParams()), BarrierFilterConfig(), dt=0.05
    )
    rng = np.random.default_rng(12)
    for robots in (3, 9):
        scene = _team_scene(rng, robots)
        for i, got in enumerate(neural.certify(*scene)):
            alone = neural.certify_one(*(part[i] for part in scene))
            np.testing.assert_allclose(got.u, alone.u, rtol=0, atol=1e-9)
            assert got.n_rows == alone.n_rows


def test_certify_team_rejects_mismatched_team_sizes() -> None:
    states, u_refs, obstacles, others, radii = _team_scene(np.random.default_rng(1), 3)
    with pytest.raises(ValueError, match="one entry per robot"):
        FILTER.certify(states, u_refs[:2], obstacles, others, radii)


def test_a_wall_ahead_is_a_barrier_row_that_brakes_the_robot() -> None:
    walls = wall_planes(0.0, 2.0, -1.0, 1.0)
    state = np.array([1.5, 0.0, 0.0, 0.4])  # 0.4 m of surface clearance to x = 2
    result = FILTER.certify_one(
        state, np.array([1.0, 0.0]), np.zeros((0, 3)), np.zeros((0, 4)), 0.1, walls=walls
    )
    assert result.n_rows == 4 and result.status == FilterStatus.ACTIVE
    # h = 0.4 - margin = 0.38, h_dot = -0.4: -a + 6 h_dot + 8 h >= 0, so a <= 0.64.
    np.testing.assert_allclose(result.u, [0.64, 0.0], atol=1e-9)
    free = FILTER.certify_one(state, np.array([1.0, 0.0]), np.zeros((0, 3)), np.zeros((0, 4)), 0.1)
    assert free.status == FilterStatus.INACTIVE
    np.testing.assert_allclose(wall_gaps(state, walls, 0.1), [1.4, 0.4, 0.9, 0.9])


def test_a_neighbour_that_cannot_cooperate_leaves_this_robot_the_whole_condition() -> None:
    # The right robot drives on at full speed (its filter failed): with share 1 and its
    # known acceleration the left robot alone keeps the pair condition.
    left = np.array([0.0, 0.0, 0.0, 0.3])
    right = np.array([0.7, 0.0, np.pi, 0.3])
    a_right = np.array([0.0, 0.0])  # constant velocity
    cfg = FILTER.config
    ul = FILTER.certify_one(
        left,
        np.array([0.5, 0.0]),
        np.zeros((0, 3)),
        right[None],
        np.array([0.1]),
        others_share=np.array([1.0]),
        others_acceleration=a_right[None],
    ).u
    d = left[:2] - right[:2]
    vl = left[3] * np.array([np.cos(left[2]), np.sin(left[2])])
    vr = right[3] * np.array([np.cos(right[2]), np.sin(right[2])])
    cl = np.array([np.cos(left[2]), np.sin(left[2])])
    al = ul[0] * cl + left[3] * ul[1] * np.array([-cl[1], cl[0]])
    h = d @ d - (0.2 + 0.07) ** 2
    h_dot = 2 * d @ (vl - vr)
    h_ddot = 2 * (vl - vr) @ (vl - vr) + 2 * d @ (al - a_right)
    rate = max(cfg.alpha1, -h_dot / h)
    assert h_ddot + (rate + cfg.alpha2) * h_dot + rate * cfg.alpha2 * h >= -1e-9
    half = FILTER.certify_one(
        left, np.array([0.5, 0.0]), np.zeros((0, 3)), right[None], np.array([0.1])
    ).u
    assert ul[0] < half[0]  # taking the whole condition brakes harder than half of it


def test_a_step_that_starts_inside_the_safety_distance_is_reported_infeasible() -> None:
    robot = RobotParams()
    guarded = SafetyFilter(BARRIER, Unicycle(robot), BarrierFilterConfig(), 0.05, 0.05)
    obstacle = np.array([[0.4, 0.0, 0.25]])  # surface clearance 0.01 m < s
    state = np.array([0.04, 0.0, np.pi, 0.0])  # facing away: the QP itself is feasible
    result = guarded.certify_one(state, np.zeros(2), obstacle, np.zeros((0, 4)), 0.1)
    assert result.status == FilterStatus.INFEASIBLE
    assert FILTER.certify_one(state, np.zeros(2), obstacle, np.zeros((0, 4)), 0.1).status != (
        FilterStatus.INFEASIBLE
    )


def test_the_inactive_status_is_np_allclose_of_the_boxed_and_nominal_inputs() -> None:
    """``reference_status`` writes ``np.allclose`` out for two entries; it must agree with
    it everywhere, at the tolerances' edges and on infinite and NaN inputs too."""
    from formula_mpc.filter_qp import FilterStatus, reference_status

    rng = np.random.default_rng(11)
    values = [0.0, 1.0, -1.0, 1e-9, 1e-8, 2e-8, 1.00001, 1.0000099, 0.99999, np.inf, -np.inf]
    values.append(np.nan)
    for _ in range(5000):
        a = rng.choice(values, 2) + (rng.random(2) < 0.3) * rng.normal(0.0, 1e-6, 2)
        if rng.random() < 0.5:
            b = rng.choice(values, 2)
        else:
            b = a + (rng.random(2) < 0.5) * rng.normal(0.0, 1e-6, 2)
        want = FilterStatus.INACTIVE if np.allclose(a, b) else FilterStatus.ACTIVE
        assert reference_status(a, b) == want, (a, b)
