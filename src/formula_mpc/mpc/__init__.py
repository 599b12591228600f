"""Per-robot horizon MPC: MPC-CLF (paper eq. 3) and the MPC-CBF baseline (paper IV-B ii).

Pure functions over arrays, with the solver state explicit::

    solver = make_solver(MPCConfig())            # "fast" SQP/RTI, or "reference" (IPOPT)
    sols = solve_clf(solver, states, x_hats, robot, cfg, dt, warms)   # one per robot
    u, plan, warm = sols[i].u, sols[i].states, sols[i].warm_start     # apply, broadcast

Layout: ``model`` (RK4 rollout and analytic sensitivities), ``problem`` (the NLP as
data), ``evaluation`` (scoring input sequences against it), ``terms`` (its linearisation
as QP data), ``assemble`` (the QPs of a batch), ``qp`` (the QP layout and daqp), ``sqp``
(the fast solver, over a batch), ``reference`` (CasADi + IPOPT, imported lazily),
``plans`` (communicated plans, nominal trajectories, moving circles), ``solution``
(results, warm starts, fallback). Everything is batch-first: a robot alone is a batch of
one.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from formula_mpc.config import MPCCBFConfig, MPCConfig, RobotParams
from formula_mpc.mpc.builders import cbf_problem, cbf_problems, clf_problem, clf_problems
from formula_mpc.mpc.evaluation import Evaluation, evaluate
from formula_mpc.mpc.plans import (
    circles_over_horizon,
    constant_velocity_plan,
    frame_headings,
    nominal_trajectory,
    shift_plan,
    source_trajectories,
)
from formula_mpc.mpc.problem import CbfRows, ClfRows, HorizonProblem
from formula_mpc.mpc.solution import MPCSolution, SolveStatus, WarmStart
from formula_mpc.mpc.sqp import SQPOptions, solve_batch, solve_sqp

Array = NDArray[np.float64]


class HorizonSolver(Protocol):
    """Anything that solves a batch of :class:`HorizonProblem` from warm starts."""

    def solve_batch(
        self, problems: Sequence[HorizonProblem], warms: Sequence[WarmStart | None]
    ) -> list[MPCSolution]:
        """Return each robot's plan and diagnostics, in order; never raises on a failed
        solve."""
        ...

    def solve(self, problem: HorizonProblem, warm: WarmStart | None) -> MPCSolution:
        """One robot: a batch of one."""
        ...


@dataclass(frozen=True)
class FastSolver:
    """The condensed SQP / real-time iteration with daqp (``sqp.py``), batch-first.

    Attributes:
        options: Iteration settings.
    """

    options: SQPOptions

    def solve_batch(
        self, problems: Sequence[HorizonProblem], warms: Sequence[WarmStart | None]
    ) -> list[MPCSolution]:
        """Every robot's problem in lockstep batches (:func:`~formula_mpc.mpc.sqp.solve_batch`)."""
        return solve_batch(problems, warms, self.options)

    def solve(self, problem: HorizonProblem, warm: WarmStart | None) -> MPCSolution:
        """One robot: a batch of one (:func:`~formula_mpc.mpc.sqp.solve_sqp`)."""
        return solve_sqp(problem, warm, self.options)


def make_solver(cfg: MPCConfig | MPCCBFConfig, solver: str | None = None) -> HorizonSolver:
    """Build the solver a configuration names.

    Args:
        cfg: Method configuration (its ``solver`` field and solver settings).
        solver: ``"fast"`` or ``"reference"``, overriding ``cfg.solver``.

    Raises:
        ValueError: for an unknown solver name.
        ImportError: for ``"reference"`` without CasADi installed.
    """
    name = cfg.solver if solver is None else solver
    if name == "fast":
        return FastSolver(SQPOptions.from_config(cfg))
    if name == "reference":
        from formula_mpc.mpc.reference import ReferenceSolver, import_casadi

        import_casadi()
        return ReferenceSolver.from_config(cfg)
    raise ValueError(f"unknown MPC solver {name!r}; choose 'fast' or 'reference'")


def solve_clf(
    solver: HorizonSolver,
    states: Array,
    x_hats: Sequence[Array],
    robot: RobotParams,
    cfg: MPCConfig,
    dt: float,
    warms: Sequence[WarmStart | None],
) -> list[MPCSolution]:
    """One MPC-CLF step (paper eq. 3) for every robot of a team: the problems built in a
    few batched calls (:func:`clf_problems`) and solved in one batch.

    Args:
        solver: From :func:`make_solver`.
        states: The robots' states, shape ``(B, 4)``.
        x_hats: Each robot's nominal states, shape ``(H + 1, 4)``.
        robot: Limits (the team's).
        cfg: MPC-CLF configuration.
        dt: Control step [s].
        warms: Each robot's previous ``warm_start``, or ``None``.

    Returns:
        One :class:`MPCSolution` per robot, in order (apply ``u``, broadcast ``states``,
        keep ``warm_start``).
    """
    inputs = [None if warm is None else warm.inputs for warm in warms]
    return solver.solve_batch(clf_problems(states, x_hats, robot, cfg, dt, inputs), warms)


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
    "cbf_problems",
    "circles_over_horizon",
    "clf_problem",
    "clf_problems",
    "constant_velocity_plan",
    "evaluate",
    "frame_headings",
    "make_solver",
    "nominal_trajectory",
    "shift_plan",
    "solve_batch",
    "solve_clf",
    "solve_sqp",
    "source_trajectories",
]
