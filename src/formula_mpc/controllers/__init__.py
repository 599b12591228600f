"""Registry of control methods, chosen by name.

Each entry names a ``build(robot, sim, params) -> Controller`` function; modules are
imported only when their method is asked for, so a method's optional dependencies never
load for another method.
"""

from __future__ import annotations

import importlib
from collections.abc import Mapping
from types import MappingProxyType
from typing import Any

from formula_mpc.config import RobotParams, SimConfig
from formula_mpc.controllers.base import (
    Controller,
    FilterStatus,
    Observation,
    RobotSpec,
    StepInfo,
)
from formula_mpc.errors import InputError

CONTROLLERS: Mapping[str, str] = MappingProxyType(
    {
        "apf": "formula_mpc.controllers.apf:build",
        "clf": "formula_mpc.controllers.clf_cbf_qp:build_unfiltered",
        "clf-cbf-qp": "formula_mpc.controllers.clf_cbf_qp:build",
        "formula": "formula_mpc.controllers.formula:build",
        "mpc-clf": "formula_mpc.controllers.mpc_clf:build",
        "mpc-cbf": "formula_mpc.controllers.mpc_cbf:build",
    }
)
"""Method name -> ``module:function`` that builds it."""


def controller_names() -> tuple[str, ...]:
    """Names of every registered method."""
    return tuple(CONTROLLERS)


def make_controller(
    name: str,
    robot: RobotParams,
    sim: SimConfig,
    params: Mapping[str, Any] | None = None,
) -> Controller:
    """Build the method registered as ``name``.

    Args:
        name: A key of :data:`CONTROLLERS`.
        robot: Robot limits shared by the whole team.
        sim: Simulation settings (step, safety distance, sensing radius).
        params: Overrides of the method's configuration fields.

    Raises:
        InputError: for an unknown name, an unknown parameter or a value the method's
            configuration rejects.
    """
    if name not in CONTROLLERS:
        raise InputError(f"unknown controller {name!r}; choose one of {sorted(CONTROLLERS)}")
    module_name, function_name = CONTROLLERS[name].split(":")
    build = getattr(importlib.import_module(module_name), function_name)
    try:
        return build(robot, sim, dict(params or {}))
    except InputError:
        raise
    except ValueError as exc:  # the configuration's own checks of the user's parameters
        raise InputError(f"parameters of {name!r}: {exc}") from exc


__all__ = [
    "CONTROLLERS",
    "Controller",
    "FilterStatus",
    "Observation",
    "RobotSpec",
    "StepInfo",
    "controller_names",
    "make_controller",
]
