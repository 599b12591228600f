"""Every default constant of formula-mpc, in one place (this package).

The paper does not give dt, horizon, beta, alpha, bounds, radii, s or sigma (SPEC.md,
"Unknown constants"). The values below are chosen for small indoor differential-drive
robots (TurtleBot3-class: 0.1 m radius, 0.5 m/s top speed) and are written into every
run's ``scenario.yaml``. Configurations are frozen dataclasses: build a variant with
``dataclasses.replace(cfg, field=value)``.

Physical fields carry their unit in brackets at the end of the docstring.

Modules: :mod:`~formula_mpc.config.core` (robot, simulation, leader, safety filter,
baselines, and :func:`config_from_dict` / :func:`config_to_dict`),
:mod:`~formula_mpc.config.mpc`, :mod:`~formula_mpc.config.training`,
:mod:`~formula_mpc.config.deadlock`. Import from ``formula_mpc.config``.
"""

from __future__ import annotations

from formula_mpc.config.core import (
    APFConfig,
    BarrierChoice,
    BarrierFilterConfig,
    ClfConfig,
    LeaderConfig,
    RobotParams,
    SimConfig,
    config_from_dict,
    config_to_dict,
)
from formula_mpc.config.deadlock import DeadlockConfig
from formula_mpc.config.mpc import MPCCBFConfig, MPCConfig
from formula_mpc.config.training import TrainConfig

__all__ = [
    "APFConfig",
    "BarrierChoice",
    "BarrierFilterConfig",
    "ClfConfig",
    "DeadlockConfig",
    "LeaderConfig",
    "MPCCBFConfig",
    "MPCConfig",
    "RobotParams",
    "SimConfig",
    "TrainConfig",
    "config_from_dict",
    "config_to_dict",
]
