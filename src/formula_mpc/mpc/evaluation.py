"""Scoring input sequences against horizon problems: cost with the optimal slacks (the
exact-penalty merit), the slacks themselves and the hard-bound violations, for one robot
or a batch (every array carries the problem's leading dimensions)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from formula_mpc.mpc.model import rollout
from formula_mpc.mpc.problem import HorizonProblem, cbf_excess, clf_excess, stack

Array = NDArray[np.float64]


@dataclass(frozen=True)
class Evaluation:
    """An input sequence scored against a :class:`HorizonProblem`.

    Attributes:
        states: Predicted states, shape ``(H + 1, 4)``.
        cost: Objective with the optimal slacks for these inputs (the exact-penalty
            merit) [1].
        effort_cost: ``sum u^T R u dt`` [1].
        tracking_cost: ``sum e^T Q e`` [1].
        clf_slack: Slack each CLF row needs, ``delta_k``, shape ``(H,)``; zeros without
            CLF rows.
        cbf_slack: Slack each CBF row needs, ``sigma_kj``, shape ``(H, m)`` [m^2]; shape
            ``(H, 0)`` without CBF rows.
        input_violation: Largest excursion of an input outside its box [m/s^2, rad/s].
        speed_violation: Largest excursion of a predicted speed outside its band [m/s].
    """

    states: Array
    cost: float
    effort_cost: float
    tracking_cost: float
    clf_slack: Array
    cbf_slack: Array
    input_violation: float
    speed_violation: float

    @property
    def slack_total(self) -> float:
        """Sum of all slacks."""
        return float(self.clf_slack.sum() + self.cbf_slack.sum())

    @property
    def slack_max(self) -> float:
        """Largest slack."""
        return float(max(self.clf_slack.max(initial=0.0), self.cbf_slack.max(initial=0.0)))


class CostParts(NamedTuple):
    """The objective of input sequences, term by term, with their optimal slacks; each
    entry has the problem's leading (batch) dimensions."""

    effort: Array
    tracking: Array
    slack_cost: Array
    clf_slack: Array
    cbf_slack: Array

    @property
    def total(self) -> Array:
        """The objective (the exact-penalty merit)."""
        return self.effort + self.tracking + self.slack_cost


def cost_parts(problem: HorizonProblem, inputs: Array, states: Array) -> CostParts:
    """Objective terms and optimal slacks of ``inputs`` (shape ``(..., H, 2)``) with their
    rollout ``states`` (shape ``(..., H + 1, 4)``)."""
    lead = inputs.shape[:-2]
    n = problem.horizon_steps
    effort = problem.dt * ((inputs * inputs).sum(axis=-2) @ problem.input_weights)
    tracking = np.zeros(lead)
    if problem.has_tracking:
        err = states[..., 1:, :] - problem.x_ref[..., 1:, :]
        tracking = (err * err * problem.tracking_weights).sum(axis=(-2, -1))
    slack_cost = np.zeros(lead)
    clf, cbf = problem.clf, problem.cbf
    clf_slack = np.zeros((*lead, n))
    if clf is not None:
        clf_slack = np.maximum(clf_excess(problem, states), 0.0)
        slack_cost = slack_cost + (
            clf.slack_weight * clf_slack.sum(axis=-1)
            + clf.slack_quadratic_weight * (clf_slack * clf_slack).sum(axis=-1)
        )
    cbf_slack = np.zeros((*lead, n, 0))
    if cbf is not None and cbf.n_circles:
        cbf_slack = np.maximum(cbf_excess(problem, states), 0.0)
        slack_cost = slack_cost + (
            cbf.slack_weight * cbf_slack.sum(axis=(-2, -1))
            + cbf.slack_quadratic_weight * (cbf_slack * cbf_slack).sum(axis=(-2, -1))
        )
    return CostParts(effort, tracking, slack_cost, clf_slack, cbf_slack)


def merit(problem: HorizonProblem, inputs: Array, states: Array) -> float:
    """Cost of one robot's input sequence with its optimal slacks (the exact-penalty merit).

    Args:
        problem: The horizon problem.
        inputs: Inputs, shape ``(H, 2)``.
        states: Their rollout, shape ``(H + 1, 4)``.
    """
    return float(cost_parts(problem, inputs, states).total)


def bound_violations(problem: HorizonProblem, inputs: Array, states: Array) -> tuple[Array, Array]:
    """Largest excursions outside the input box and the speed band.

    Args:
        problem: The horizon problem (one robot, or a batch).
        inputs: Inputs, shape ``(..., H, 2)``.
        states: Their rollout, shape ``(..., H + 1, 4)``.

    Returns:
        ``(input_violation, speed_violation)``, each with the leading dimensions, zero
        where within bounds.
    """
    speeds = states[..., 1:, 3]
    inputs_out = np.maximum(inputs - problem.u_upper, problem.u_lower - inputs).max(axis=(-2, -1))
    speeds_out = np.maximum(speeds - problem.v_upper, problem.v_lower - speeds).max(axis=-1)
    return np.maximum(inputs_out, 0.0), np.maximum(speeds_out, 0.0)


def evaluations(
    problem: HorizonProblem, inputs: Array, states: Array, parts: CostParts
) -> list[Evaluation]:
    """:class:`Evaluation` of every robot of a batched problem, in order.

    Args:
        problem: A batched problem (:func:`stack`).
        inputs: Inputs, shape ``(B, H, 2)``.
        states: Their rollouts, shape ``(B, H + 1, 4)``.
        parts: Their :func:`cost_parts`.
    """
    input_violation, speed_violation = bound_violations(problem, inputs, states)
    totals = parts.total.tolist()
    efforts, trackings = parts.effort.tolist(), parts.tracking.tolist()
    inputs_out, speeds_out = input_violation.tolist(), speed_violation.tolist()
    return [
        Evaluation(
            states=states[r].copy(),
            cost=totals[r],
            effort_cost=efforts[r],
            tracking_cost=trackings[r],
            clf_slack=parts.clf_slack[r].copy(),
            cbf_slack=parts.cbf_slack[r].copy(),
            input_violation=inputs_out[r],
            speed_violation=speeds_out[r],
        )
        for r in range(len(inputs))
    ]


def evaluate(problem: HorizonProblem, inputs: Array, states: Array | None = None) -> Evaluation:
    """Score one robot's input sequence: cost with optimal slacks, slacks, hard-bound
    violations.

    Args:
        problem: The horizon problem (one robot).
        inputs: Inputs, shape ``(H, 2)``.
        states: Their rollout, shape ``(H + 1, 4)``, if already computed.

    Returns:
        The :class:`Evaluation`.
    """
    inputs = np.asarray(inputs, dtype=float)
    if states is None:
        states = rollout(problem.x0, inputs, problem.dt)
    batch = stack([problem])
    parts = cost_parts(batch, inputs[None], states[None])
    return evaluations(batch, inputs[None], states[None], parts)[0]
