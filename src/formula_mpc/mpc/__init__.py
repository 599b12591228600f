"""Per-robot horizon MPC: MPC-CLF (paper eq. 3) and the MPC-CBF baseline (paper IV-B ii).

Pure functions over arrays, with the solver state explicit::

    solver = make_solver(MPCConfig())            # "fast" SQP/RTI, or "reference" (IPOPT)
    sol = solve_clf(solver, x0, x_hat, robot, cfg, dt, warm=None)
    u, plan, warm = sol.u, sol.states, sol.warm_start   # apply u, broadcast plan

Layout: ``model`` (RK4 rollout and analytic sensitivities), ``problem`` (the NLP as
data and its evaluation), ``terms`` (its linearisation as QP data), ``sqp`` (the fast
solver), ``reference`` (CasADi + IPOPT, imported lazily), ``plans`` (communicated plans,
nominal trajectories, moving circles), ``solution`` (results, warm starts, fallback),
``team`` (a team's MPC-CLF problems in one batch, the same answers as one by one).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from formula_mpc.config import MPCCBFConfig, MPCConfig, RobotParams
from formula_mpc.mpc.builders import cbf_problem, clf_problem, clf_problems
from formula_mpc.mpc.plans import (
    circles_over_horizon,
    constant_velocity_plan,
    frame_headings,
    nominal_trajectory,
    shift_plan,
    source_trajectories,
)
from formula_mpc.mpc.problem import (
    CbfRows,
    ClfRows,
    Evaluation,
    HorizonProblem,
    evaluate,
)
from formula_mpc.mpc.solution import MPCSolution, SolveStatus, WarmStart
from formula_mpc.mpc.sqp import SQPOptions, solve_sqp, with_kernels_resolved, with_restart
from formula_mpc.mpc.team import solve_alone, solve_sqp_team

Array = NDArray[np.float64]


class HorizonSolver(Protocol):
    """Anything that solves a :class:`HorizonProblem` from a warm start."""

    def solve(self, problem: HorizonProblem, warm: WarmStart | None) -> MPCSolution:
        """Return the plan and its diagnostics; never raises on a failed solve."""
        ...


@dataclass(frozen=True)
class FastSolver:
    """The condensed SQP / real-time iteration with daqp (``sqp.py``).

    Attributes:
        options: Iteration settings.
    """

    options: SQPOptions

    def solve(self, problem: HorizonProblem, warm: WarmStart | None) -> MPCSolution:
        """Solve ``problem`` from ``warm`` (see :func:`~formula_mpc.mpc.sqp.solve_sqp`),
        from a cold start too where ``options.restart_cost`` asks for it
        (:func:`~formula_mpc.mpc.sqp.with_restart`)."""
        first = solve_alone(problem, warm, self.options)  # solve_sqp, or compiled
        return with_restart(problem, warm, first, self.options)

    def solve_team(
        self, problems: Sequence[HorizonProblem], warms: Sequence[WarmStart | None]
    ) -> list[MPCSolution]:
        """Every robot's problem in one batch, with the answers of :meth:`solve`
        (:func:`~formula_mpc.mpc.team.solve_sqp_team`; cold restarts one by one)."""
        firsts = solve_sqp_team(problems, warms, self.options)
        if self.options.restart_cost is None:
            return firsts
        return [
            with_restart(problem, warm, first, self.options)
            for problem, warm, first in zip(problems, warms, firsts, strict=True)
        ]


def solve_all(
    solver: HorizonSolver,
    problems: Sequence[HorizonProblem],
    warms: Sequence[WarmStart | None],
) -> list[MPCSolution]:
    """Solve a team's problems: in one batch where the solver can (the fast solver's
    ``solve_team``, the same answers), else one by one."""
    team = getattr(solver, "solve_team", None)
    if team is not None:
        return list(team(problems, warms))
    return [solver.solve(p, w) for p, w in zip(problems, warms, strict=True)]


def make_solver(cfg: MPCConfig | MPCCBFConfig, solver: str | None = None) -> HorizonSolver:
    """Build the solver a configuration names.

    Args:
        cfg: Method configuration (its ``solver`` field and solver settings).
        solver: ``"fast"`` or ``"reference"``, overriding ``cfg.solver``.

    Raises:
        ValueError: for an unknown solver name.
        ImportError: for ``"reference"`` without CasADi installed, or
            ``kernels="numba"`` without numba.
    """
    name = cfg.solver if solver is None else solver
    if name == "fast":
        fast = FastSolver(SQPOptions.from_config(cfg))
        if fast.options.kernels == "numba":  # compile outside any timed solve
            from formula_mpc.mpc.compiled import warm_up

            warm_up()
        return fast
    if name == "reference":
        from formula_mpc.mpc.reference import ReferenceSolver, _import_casadi

        _import_casadi()
        return ReferenceSolver.from_config(cfg)
    raise ValueError(f"unknown MPC solver {name!r}; choose 'fast' or 'reference'")


def solve_clf(
    solver: HorizonSolver,
    x0: Array,
    x_hat: Array,
    robot: RobotParams,
    cfg: MPCConfig,
    dt: float,
    warm: WarmStart | None = None,
) -> MPCSolution:
    """One MPC-CLF step (paper eq. 3) for one robot.

    Args:
        solver: From :func:`make_solver`.
        x0: Own state, shape ``(4,)``.
        x_hat: Nominal states over the horizon, shape ``(H + 1, 4)``.
        robot: Limits.
        cfg: MPC-CLF configuration.
        dt: Control step [s].
        warm: Previous solution's ``warm_start``, or ``None``.

    Returns:
        The :class:`MPCSolution` (apply ``u``, broadcast ``states``, keep ``warm_start``).
    """
    problem = clf_problem(x0, x_hat, robot, cfg, dt, None if warm is None else warm.inputs)
    return solver.solve(problem, warm)


def solve_clf_team(
    solver: HorizonSolver,
    states: Array,
    x_hats: Sequence[Array],
    robot: RobotParams,
    cfg: MPCConfig,
    dt: float,
    warms: Sequence[WarmStart | None],
) -> list[MPCSolution]:
    """:func:`solve_clf` for every robot of a team, the same answers: the problems built in
    a few batched calls (:func:`clf_problems`) and solved in one batch where the solver
    can (:func:`solve_all`).

    Args:
        solver: From :func:`make_solver`.
        states: The robots' states, shape ``(B, 4)``.
        x_hats: Each robot's nominal states, shape ``(H + 1, 4)``.
        robot: Limits (the team's).
        cfg: MPC-CLF configuration.
        dt: Control step [s].
        warms: Each robot's previous ``warm_start``, or ``None``.

    Returns:
        One :class:`MPCSolution` per robot, in order.
    """
    inputs = [None if warm is None else warm.inputs for warm in warms]
    return solve_all(solver, clf_problems(states, x_hats, robot, cfg, dt, inputs), warms)


def solve_cbf(
    solver: HorizonSolver,
    x0: Array,
    x_ref: Array,
    centers: Array,
    radii: Array,
    gammas: Array,
    robot: RobotParams,
    cfg: MPCCBFConfig,
    dt: float,
    warm: WarmStart | None = None,
) -> MPCSolution:
    """One MPC-CBF step (paper IV-B ii) for one robot; circles from
    :func:`~formula_mpc.mpc.plans.circles_over_horizon`.

    Args:
        solver: From :func:`make_solver`.
        x0: Own state, shape ``(4,)``.
        x_ref: States to track, shape ``(H + 1, 4)``.
        centers: Circle centres, shape ``(H + 1, m, 2)`` [m].
        radii: Keep-out radii, shape ``(H + 1, m)`` [m].
        gammas: Per-circle CBF decay, shape ``(m,)`` [1].
        robot: Limits.
        cfg: MPC-CBF configuration.
        dt: Control step [s].
        warm: Previous solution's ``warm_start``, or ``None``.

    Returns:
        The :class:`MPCSolution`.
    """
    problem = cbf_problem(
        x0, x_ref, centers, radii, gammas, robot, cfg, dt, None if warm is None else warm.inputs
    )
    return solver.solve(problem, warm)


__all__ = [
    "CbfRows",
    "ClfRows",
    "Evaluation",
    "FastSolver",
    "HorizonProblem",
    "HorizonSolver",
    "MPCSolution",
    "SQPOptions",
    "SolveStatus",
    "WarmStart",
    "cbf_problem",
    "circles_over_horizon",
    "clf_problem",
    "clf_problems",
    "constant_velocity_plan",
    "evaluate",
    "frame_headings",
    "make_solver",
    "nominal_trajectory",
    "shift_plan",
    "solve_all",
    "solve_cbf",
    "solve_clf",
    "solve_clf_team",
    "solve_sqp",
    "solve_sqp_team",
    "source_trajectories",
    "with_kernels_resolved",
    "with_restart",
]
