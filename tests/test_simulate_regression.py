"""``simulate()`` replays recorded runs bit for bit.

``tests/data/simulate_regression.npz`` holds whole trajectories of ``paper-4`` (seed 0)
with FORMULA and CLF+CBF-QP, recorded before the loop was rebuilt on
:class:`formula_mpc.world.World` (``scripts/make_simulate_regression.py``): the world loop
must give the same run, every state, input, status and diagnostic identical.
"""

from __future__ import annotations

from functools import cache
from pathlib import Path

import numpy as np
import pytest

from formula_mpc.controllers import make_controller
from formula_mpc.scenarios import load_scenario
from formula_mpc.simulate import Trajectory, simulate

DATA = Path(__file__).parent / "data" / "simulate_regression.npz"
TIMING_EXTRAS = frozenset({"solve_time_ms"})


@cache
def recorded() -> dict[tuple[str, int, str], dict[str, np.ndarray]]:
    runs: dict[tuple[str, int, str], dict[str, np.ndarray]] = {}
    with np.load(DATA, allow_pickle=False) as npz:
        for key in npz.files:
            scenario, seed, method, name = key.split(".", 3)
            runs.setdefault((scenario, int(seed), method), {})[name] = npz[key]
    return runs


def fields(trajectory: Trajectory) -> dict[str, np.ndarray]:
    out = {
        "times": trajectory.times,
        "states": trajectory.states,
        "inputs": trajectory.inputs,
        "nominal_inputs": trajectory.nominal_inputs,
        "filter_status": trajectory.filter_status,
        "barrier_fallbacks": trajectory.fallbacks(),
    }
    out.update({f"extras.{k}": v for k, v in trajectory.extras.items() if k not in TIMING_EXTRAS})
    return out


@pytest.mark.parametrize("run", sorted(recorded()), ids=lambda r: f"{r[0]}-{r[1]}-{r[2]}")
def test_simulate_replays_the_recorded_run_exactly(run: tuple[str, int, str]) -> None:
    scenario_name, seed, method = run
    scenario = load_scenario(scenario_name, seed=seed)
    controller = make_controller(method, scenario.robot_params(), scenario.sim_config(), {})
    got = fields(simulate(scenario, controller))
    want = recorded()[run]
    assert sorted(got) == sorted(want)
    for name, value in want.items():
        assert got[name].shape == value.shape, name
        np.testing.assert_array_equal(got[name], value, err_msg=name)
