"""A Gymnasium ``Env`` for one learning robot among FORMULA-controlled teammates
(docs/world.md; observation, reward and episode end in :mod:`formula_mpc.envs.spaces`)."""

from __future__ import annotations

from pathlib import Path
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from numpy.typing import NDArray

from formula_mpc.controllers import make_controller
from formula_mpc.envs.render import RgbRendering, SceneRenderer
from formula_mpc.envs.shield import Shield, team_step
from formula_mpc.envs.spaces import EnvConfig, action_bounds, episode_end, observe, outcome
from formula_mpc.scenarios import Scenario
from formula_mpc.world import World


class FormationEnv(RgbRendering, gym.Env):
    """One robot learns; the others run a library method (FORMULA by default).

    Args:
        scenario: A registered name, a YAML path or a :class:`Scenario`; ``reset(seed=...)``
            picks its layout seed.
        robot: Index of the learning robot (``None``: the first follower).
        teammates: Registered method of the other robots.
        config: Observation size, reward weights, episode length.
        shield: ``"analytic"`` or ``"neural"``: project the action onto FORMULA's barrier
            rows before the world steps; ``None``: apply it as it is.
        render_mode: ``"rgb_array"`` or ``None``.
    """

    metadata: ClassVar[dict[str, Any]] = {"render_modes": ["rgb_array"], "render_fps": 20}

    def __init__(
        self,
        scenario: str | Path | Scenario = "paper-4",
        robot: int | None = None,
        teammates: str = "formula",
        config: EnvConfig | None = None,
        shield: str | None = None,
        render_mode: str | None = None,
    ) -> None:
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.world = World(scenario)
        self.config = config or EnvConfig()
        self.render_mode = render_mode
        self._given = isinstance(scenario, Scenario)
        self.world.reset(seed=None if self._given else 0)
        world = self.world
        if robot is None:
            roles = world.scenario.roles()
            robot = roles.index("follower") if "follower" in roles else 0
        if not 0 <= robot < world.n_robots:
            raise ValueError(f"robot must be in [0, {world.n_robots}), got {robot}")
        self.robot = robot
        self.teammates = make_controller(
            teammates, world.scenario.robot_params(), world.scenario.sim_config()
        )
        self._shield_barrier = shield
        self.shield: Shield | None = None
        low, high = action_bounds(world)
        self.action_space = spaces.Box(low, high, dtype=np.float32)
        size = self.config.observation_size()
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(size,), dtype=np.float32)
        self._renderer: SceneRenderer | None = None
        self._observations: list[Any] = []
        self._teammate_states: dict[int, Any] = {}

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[NDArray[np.float32], dict[str, Any]]:
        """Start an episode on the scenario's layout ``seed`` (``None``: a layout seed drawn
        from the environment's generator, itself seeded by the last seeded reset)."""
        super().reset(seed=seed)
        layout = seed if seed is not None else int(self.np_random.integers(2**31 - 1))
        self._observations = self.world.reset(seed=layout)
        if self._shield_barrier is not None and self.shield is None:
            self.shield = Shield.for_scenario(self.world.scenario, self._shield_barrier)
        self._teammate_states = {
            i: self.teammates.init(spec)
            for i, spec in enumerate(self.world.specs)
            if i != self.robot
        }
        return observe(self.world, self.config, self.robot), {"layout_seed": layout}

    def step(
        self, action: NDArray[np.float32]
    ) -> tuple[NDArray[np.float32], float, bool, bool, dict[str, Any]]:
        """Apply the learner's ``[a, omega]``; the teammates act on their observations."""
        world = self.world
        chosen = team_step(
            world,
            self._observations,
            {self.robot: np.asarray(action, dtype=float)},
            shield=self.shield,
            teammates=self.teammates,
            teammate_states=self._teammate_states,
        )
        self._teammate_states = chosen.teammate_states
        before = world.states
        self._observations, step = world.step(chosen.inputs, chosen.infos)
        result = outcome(world, self.config.reward, before, step.states)
        terminated, truncated = episode_end(self.config, result, step)
        info = {
            "clearance": float(result.clearance[self.robot]),
            "team_clearance": float(result.clearance.min()),
            "filter_status": int(chosen.infos[self.robot].filter_status),
            "applied_action": step.inputs[self.robot].copy(),
        }
        observation = observe(world, self.config, self.robot)
        reward = float(result.rewards[self.robot])
        return observation, reward, terminated, truncated, info
