"""A PettingZoo ``ParallelEnv`` over a :class:`~formula_mpc.world.World`: one agent per
robot (docs/world.md; observation, reward and episode end in
:mod:`formula_mpc.envs.spaces`)."""

from __future__ import annotations

from pathlib import Path
from typing import Any, ClassVar

import numpy as np
from gymnasium import spaces
from numpy.typing import NDArray
from pettingzoo import ParallelEnv

from formula_mpc.envs.render import RgbRendering, SceneRenderer
from formula_mpc.envs.shield import Shield, team_step
from formula_mpc.envs.spaces import EnvConfig, action_bounds, episode_end, observe, outcome
from formula_mpc.scenarios import Scenario
from formula_mpc.world import World

Array = NDArray[np.float64]


class FormationParallelEnv(RgbRendering, ParallelEnv):
    """Every robot of a scenario is an agent, named as in the scenario (``L``, ``F1``, ...).

    Args:
        scenario: A registered name, a YAML path or a :class:`Scenario`; ``reset(seed=...)``
            picks its layout seed.
        config: Observation size, reward weights, episode length.
        shield: ``"analytic"`` or ``"neural"``: project every action onto FORMULA's barrier
            rows before the world steps (:class:`~formula_mpc.envs.shield.Shield`);
            ``None``: apply the actions as they are.
        render_mode: ``"rgb_array"`` or ``None``.
    """

    metadata: ClassVar[dict[str, Any]] = {
        "render_modes": ["rgb_array"],
        "name": "formula_formation_v0",
    }

    def __init__(
        self,
        scenario: str | Path | Scenario = "paper-4",
        config: EnvConfig | None = None,
        shield: str | None = None,
        render_mode: str | None = None,
    ) -> None:
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.world = World(scenario)
        self.config = config or EnvConfig()
        self.render_mode = render_mode
        self._shield_barrier = shield
        self.shield: Shield | None = None
        self._rng = np.random.default_rng()
        self.world.reset(seed=None if isinstance(scenario, Scenario) else 0)
        names = self.world.scenario.names()
        self.possible_agents = list(names)
        self.agents: list[str] = []
        low, high = action_bounds(self.world)
        size = self.config.observation_size()
        self._observation_spaces = {
            a: spaces.Box(-np.inf, np.inf, shape=(size,), dtype=np.float32) for a in names
        }
        self._action_spaces = {a: spaces.Box(low, high, dtype=np.float32) for a in names}
        self._renderer: SceneRenderer | None = None
        self._observations: list[Any] = []

    def observation_space(self, agent: str) -> spaces.Box:
        """The observation box of ``agent`` (:mod:`formula_mpc.envs.spaces`)."""
        return self._observation_spaces[agent]

    def action_space(self, agent: str) -> spaces.Box:
        """``[a, omega]`` within the robot's input limits [m/s^2, rad/s]."""
        return self._action_spaces[agent]

    def reset(
        self, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, NDArray[np.float32]], dict[str, dict[str, Any]]]:
        """Start an episode on the scenario's layout ``seed`` (``None``: a layout seed
        drawn from the seed of the last seeded reset)."""
        if seed is not None:
            self._rng = np.random.default_rng(seed)
            layout = seed
        else:
            layout = int(self._rng.integers(2**31 - 1))
        self._observations = self.world.reset(seed=layout)
        if self._shield_barrier is not None and self.shield is None:
            self.shield = Shield.for_scenario(self.world.scenario, self._shield_barrier)
        self.agents = list(self.possible_agents)
        return self._all_observations(), {a: {"layout_seed": layout} for a in self.agents}

    def _all_observations(self) -> dict[str, NDArray[np.float32]]:
        return {a: observe(self.world, self.config, i) for i, a in enumerate(self.possible_agents)}

    def step(
        self, actions: dict[str, Any]
    ) -> tuple[
        dict[str, NDArray[np.float32]],
        dict[str, float],
        dict[str, bool],
        dict[str, bool],
        dict[str, dict[str, Any]],
    ]:
        """Apply every agent's ``[a, omega]`` (an agent left out brakes with no turn)."""
        if not self.agents:
            raise RuntimeError("FormationParallelEnv: the episode is over; call reset()")
        world = self.world
        by_robot = {
            i: np.asarray(actions.get(a, (world.dynamics.params.a_min, 0.0)), dtype=float)
            for i, a in enumerate(self.possible_agents)
        }
        chosen = team_step(world, self._observations, by_robot, shield=self.shield)
        before = world.states
        self._observations, step = world.step(chosen.inputs, chosen.infos)
        result = outcome(world, self.config.reward, before, step.states)
        terminated, truncated = episode_end(self.config, result, step)
        names = self.possible_agents
        infos = {
            a: {
                "clearance": float(result.clearance[i]),
                "filter_status": int(chosen.infos[i].filter_status),
                "applied_action": step.inputs[i].copy(),
            }
            for i, a in enumerate(names)
        }
        observations = self._all_observations()
        rewards = {a: float(result.rewards[i]) for i, a in enumerate(names)}
        terminations = dict.fromkeys(names, terminated)
        truncations = dict.fromkeys(names, truncated)
        if terminated or truncated:
            self.agents = []
        return observations, rewards, terminations, truncations, infos

    def state(self) -> Array:
        """The team's states, shape ``(N, 4)``."""
        return self.world.states
