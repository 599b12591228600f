"""Environments for learning users: PettingZoo and Gymnasium over a
:class:`~formula_mpc.world.World`, and the safety filter as a shield (docs/world.md).

Needs the ``env`` extra (``pip install formula-mpc[env]``: pettingzoo, gymnasium);
``import formula_mpc`` does not. Importing this package registers with Gymnasium:

* ``formula_mpc/Formation-v0``: :class:`FormationEnv`, one learning follower among
  FORMULA teammates on ``paper-4``;
* ``formula_mpc/ShieldedFormation-v0``: the same with the analytic-barrier shield.

Example:
    >>> import gymnasium
    >>> import formula_mpc.envs
    >>> env = gymnasium.make("formula_mpc/Formation-v0")
    >>> observation, info = env.reset(seed=0)
"""

from __future__ import annotations

import gymnasium

from formula_mpc.envs.parallel import FormationParallelEnv
from formula_mpc.envs.shield import BARRIERS, Shield, TeamStep, team_step
from formula_mpc.envs.single import FormationEnv
from formula_mpc.envs.spaces import EnvConfig, RewardConfig
from formula_mpc.envs.wrappers import ShieldedEnv, ShieldedParallelEnv

ENV_IDS = ("formula_mpc/Formation-v0", "formula_mpc/ShieldedFormation-v0")
"""The names this package registers with Gymnasium."""

if ENV_IDS[0] not in gymnasium.registry:
    gymnasium.register(ENV_IDS[0], entry_point="formula_mpc.envs.single:FormationEnv")
    gymnasium.register(
        ENV_IDS[1],
        entry_point="formula_mpc.envs.single:FormationEnv",
        kwargs={"shield": "analytic"},
    )

__all__ = [
    "BARRIERS",
    "ENV_IDS",
    "EnvConfig",
    "FormationEnv",
    "FormationParallelEnv",
    "RewardConfig",
    "Shield",
    "ShieldedEnv",
    "ShieldedParallelEnv",
    "TeamStep",
    "team_step",
]
