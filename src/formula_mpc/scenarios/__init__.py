"""Scenarios: validated data loaded from YAML files; obstacle layouts are functions of a seed.

Example:
    >>> from formula_mpc.scenarios import load_scenario
    >>> scenario = load_scenario("paper-4", seed=3)
    >>> scenario.start_states().shape
    (5, 4)
"""

from formula_mpc.scenarios.errors import ScenarioError, format_validation_error
from formula_mpc.scenarios.generators import (
    LAYOUTS,
    corridor_clearance,
    corridor_clutter,
    resolve_scenario,
    rigid_sweep_clearance,
)
from formula_mpc.scenarios.layouts import (
    CorridorClutterLayout,
    RandomClutterLayout,
    StartGoalPerturbation,
)
from formula_mpc.scenarios.parts import Obstacle, RobotEntry, RobotLimits, Workspace
from formula_mpc.scenarios.random_clutter import passable, passage, random_clutter
from formula_mpc.scenarios.registry import (
    SCENARIOS,
    ScenarioEntry,
    load_scenario,
    parse_scenario_yaml,
    read_scenario,
    read_scenario_file,
    record_status,
    scenario_descriptions,
    scenario_names,
    scenario_to_yaml,
)
from formula_mpc.scenarios.schema import Scenario, scenario_from_dict

__all__ = [
    "LAYOUTS",
    "SCENARIOS",
    "CorridorClutterLayout",
    "Obstacle",
    "RandomClutterLayout",
    "RobotEntry",
    "RobotLimits",
    "Scenario",
    "ScenarioEntry",
    "ScenarioError",
    "StartGoalPerturbation",
    "Workspace",
    "corridor_clearance",
    "corridor_clutter",
    "format_validation_error",
    "load_scenario",
    "parse_scenario_yaml",
    "passable",
    "passage",
    "random_clutter",
    "read_scenario",
    "read_scenario_file",
    "record_status",
    "resolve_scenario",
    "rigid_sweep_clearance",
    "scenario_descriptions",
    "scenario_from_dict",
    "scenario_names",
    "scenario_to_yaml",
]
