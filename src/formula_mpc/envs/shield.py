"""The library's safety filter as a shield for any policy (docs/world.md, "Shield").

A :class:`Shield` projects a policy's action ``[a, omega]`` onto the barrier rows FORMULA's
filter builds (:meth:`formula_mpc.safety_filter.SafetyFilter.certify`, with the analytic
or the neural barrier): the closest input, in the filter's weighted norm, that keeps every
perceived circle and wall safe. :func:`team_step` applies it to the learning robots of a
step, runs teammate controllers on theirs, and then the step's second rounds
(:func:`formula_mpc.simulate.second_rounds`): a robot whose QP was infeasible, or that
has no filter, leaves the whole of each shared condition to the robots around it, as in
:func:`formula_mpc.simulate.simulate`.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from formula_mpc.controllers import Controller, make_controller
from formula_mpc.controllers.base import Observation, StepInfo, certify_observations
from formula_mpc.safety_filter import FilterResult, SafetyFilter
from formula_mpc.scenarios import Scenario
from formula_mpc.simulate import second_rounds
from formula_mpc.world import World

Array = NDArray[np.float64]

BARRIERS = ("analytic", "neural")
"""The barriers a shield can filter with."""


@dataclass(frozen=True)
class Shield:
    """Projects actions onto the safety filter's barrier rows.

    Attributes:
        safety_filter: The filter (FORMULA's, as :meth:`for_scenario` builds it).
    """

    safety_filter: SafetyFilter

    @classmethod
    def for_scenario(cls, scenario: Scenario, barrier: str = "analytic") -> Shield:
        """FORMULA's filter for ``scenario``'s robots with ``barrier`` (one of
        :data:`BARRIERS`; ``"neural"`` is the shipped learned barrier with its analytic
        fallback outside the certified domain).

        Raises:
            ValueError: for another barrier.
        """
        if barrier not in BARRIERS:
            raise ValueError(f"shield barrier must be one of {BARRIERS}, got {barrier!r}")
        formula: Any = make_controller(
            "formula",
            scenario.robot_params(),
            scenario.sim_config(),
            {"barrier": {"kind": barrier}},
        )
        return cls(formula.safety_filter)

    def project(self, observations: Sequence[Observation], actions: Array) -> list[FilterResult]:
        """The certified inputs of robots with these observations and actions ``(B, 2)``."""
        return certify_observations(self.safety_filter, observations, actions)

    def act(self, obs: Observation, action: Array) -> tuple[Array, Array, StepInfo]:
        """One robot's shielded step, as a controller's ``(u, state, info)``: the state is
        the policy's action (so that a second round projects it again)."""
        return _shielded(action, self.project([obs], np.reshape(action, (1, 2)))[0])


def _shielded(action: Array, result: FilterResult) -> tuple[Array, Array, StepInfo]:
    info = StepInfo(
        u_nominal=action, filter_status=result.status, barrier_fallbacks=result.fallbacks
    )
    return result.u, action, info


@dataclass(frozen=True)
class TeamStep:
    """The inputs of one step and how they came about.

    Attributes:
        inputs: Every robot's input, shape ``(N, 2)``.
        infos: Per robot, its :class:`StepInfo` (for :meth:`World.step`).
        teammate_states: The teammates' controller states after the step, by robot.
    """

    inputs: Array
    infos: list[StepInfo]
    teammate_states: dict[int, Any]


def team_step(
    world: World,
    observations: Sequence[Observation],
    actions: Mapping[int, Array],
    shield: Shield | None = None,
    teammates: Controller | None = None,
    teammate_states: Mapping[int, Any] | None = None,
) -> TeamStep:
    """One step's inputs: the learners' ``actions`` (by robot; shielded when ``shield``
    is set), the teammates' ``act_team``, then the second rounds (module docstring).

    Args:
        world: The world, at the step's snapshot.
        observations: Every robot's observation now.
        actions: The learning robots' actions ``[a, omega]``, by robot index.
        shield: The shield, or ``None`` (actions applied as they are, status ``NONE``).
        teammates: The controller of every robot not in ``actions``.
        teammate_states: Their controller states, by robot index.

    Returns:
        The inputs, infos and the teammates' new states.
    """
    n = world.n_robots
    results: list[Any] = [None] * n
    learners = sorted(actions)
    raw = {i: np.asarray(actions[i], dtype=float).reshape(2) for i in learners}
    if shield is not None and learners:
        certified = shield.project(
            [observations[i] for i in learners], np.stack(list(raw.values()))
        )
        for i, result in zip(learners, certified, strict=True):
            results[i] = _shielded(raw[i], result)
    else:
        for i in learners:
            results[i] = (raw[i], raw[i], StepInfo(u_nominal=raw[i]))
    states = dict(teammate_states or {})
    others = [i for i in range(n) if i not in raw]
    if others:
        if teammates is None:
            raise ValueError(f"robots {others} have no action and there is no teammate controller")
        team = getattr(teammates, "act_team", None)
        chosen = (
            team([observations[i] for i in others], [states[i] for i in others])
            if team is not None
            else [teammates.act(observations[i], states[i]) for i in others]
        )
        for i, result in zip(others, chosen, strict=True):
            results[i] = result

    def again(i: int, obs: Observation) -> tuple[Array, Any, StepInfo]:
        if i in raw:
            assert shield is not None  # only robots with a filter act again
            return shield.act(obs, raw[i])
        assert teammates is not None
        return teammates.act(obs, states[i])

    second_rounds(
        again,
        list(observations),
        [world.neighbours(i) for i in range(n)],
        results,
        np.zeros(n),
        world.dynamics,
        world.sim.dt,
    )
    return TeamStep(
        inputs=np.array([u for u, _, _ in results], dtype=float).reshape(n, 2),
        infos=[info for _, _, info in results],
        teammate_states={i: results[i][1] for i in others},
    )
