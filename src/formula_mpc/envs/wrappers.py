"""Shield wrappers: any policy's action projected onto FORMULA's barrier rows before the
world steps (:class:`~formula_mpc.envs.shield.Shield`).

The projection runs inside the wrapped environment's team step, not before it: a robot
whose QP turns out infeasible must leave the whole of each shared condition to its
neighbours in the same step (the second rounds of :func:`formula_mpc.envs.team_step`),
which an action transform alone could not do. The applied action is in
``info["applied_action"]``, the filter's verdict in ``info["filter_status"]``.
"""

from __future__ import annotations

import gymnasium as gym
from pettingzoo.utils.wrappers import BaseParallelWrapper

from formula_mpc.envs.parallel import FormationParallelEnv
from formula_mpc.envs.shield import Shield
from formula_mpc.envs.single import FormationEnv


class ShieldedParallelEnv(BaseParallelWrapper):
    """A :class:`FormationParallelEnv` whose every agent is shielded.

    Args:
        env: The environment (possibly wrapped).
        barrier: ``"analytic"`` or ``"neural"``.
    """

    def __init__(self, env: FormationParallelEnv, barrier: str = "analytic") -> None:
        super().__init__(env)
        base = env.unwrapped
        if not isinstance(base, FormationParallelEnv):
            raise TypeError(f"expected a FormationParallelEnv, got {type(base).__name__}")
        base.shield = Shield.for_scenario(base.world.scenario, barrier)


class ShieldedEnv(gym.Wrapper):
    """A :class:`FormationEnv` whose learning robot is shielded.

    Args:
        env: The environment (possibly wrapped).
        barrier: ``"analytic"`` or ``"neural"``.
    """

    def __init__(self, env: gym.Env, barrier: str = "analytic") -> None:
        super().__init__(env)
        base = env.unwrapped
        if not isinstance(base, FormationEnv):
            raise TypeError(f"expected a FormationEnv, got {type(base).__name__}")
        base.shield = Shield.for_scenario(base.world.scenario, barrier)
