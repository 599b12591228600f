"""Fixtures shared by the MPC tests: the SQP's iteration paths and warm-started MPC-CLF
instances."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import pytest

from formula_mpc.config import MPCConfig, RobotParams
from formula_mpc.mpc import clf_problem, make_solver

ROBOT, DT = RobotParams(), 0.05


@pytest.fixture(
    params=[
        {},
        {"line_search": False},
        {"clf_curvature": "rows"},
        {"clf_curvature": "none"},
        {"max_iterations": 3, "transient_iterations": 0},
        {"transient_iterations": 6, "max_backtracks": 1},
    ],
    ids=["default", "no-line-search", "row-curvature", "gauss-newton", "converging", "long"],
)
def iteration_change(request: pytest.FixtureRequest) -> dict[str, Any]:
    """Changes of ``SQPOptions`` that take the SQP along each of its paths."""
    return dict(request.param)


def make_warm_problems(count: int, seed: int = 0) -> tuple[MPCConfig, list[Any], list[Any]]:
    """``count`` robots 0.3-1 m off a slot moving along +x at 0.3 m/s, each with the
    one-step-old plan of a cold solve as its warm start: ``(config, problems, warms)``."""
    rng = np.random.default_rng(seed)
    cfg = MPCConfig()
    solver = make_solver(cfg)
    problems, warms = [], []
    for _ in range(count):
        x0 = np.array([*rng.uniform(-1, 1, 2), rng.uniform(-np.pi, np.pi), rng.uniform(0, 0.4)])
        x_hat = np.zeros((cfg.horizon_steps + 1, 4))
        x_hat[:, 0] = 0.3 * DT * np.arange(cfg.horizon_steps + 1)
        x_hat[:, 3] = 0.3
        first = solver.solve(clf_problem(x0, x_hat, ROBOT, cfg, DT), None)
        problems.append(clf_problem(x0, x_hat, ROBOT, cfg, DT, first.warm_start.inputs))
        warms.append(first.warm_start)
    return cfg, problems, warms


@pytest.fixture
def warm_problems() -> Callable[..., tuple[MPCConfig, list[Any], list[Any]]]:
    """:func:`make_warm_problems`."""
    return make_warm_problems
