"""Record whole closed-loop runs, for the test that the world loop replays them exactly.

Writes ``tests/data/simulate_regression.npz`` (``allow_pickle=False``), which
``tests/test_simulate_regression.py`` compares ``simulate()`` against bit for bit: a
rewrite of the loop (the :class:`formula_mpc.world.World` it steps) must not change a
run. Regenerate it only on purpose, when a run is meant to change::

    python scripts/make_simulate_regression.py

Contents: for each ``(scenario, seed, method)`` of :data:`RUNS`, the arrays of the
:class:`~formula_mpc.simulate.Trajectory` under ``"{scenario}.{seed}.{method}.{field}"``
(``times``, ``states``, ``inputs``, ``nominal_inputs``, ``filter_status``,
``barrier_fallbacks``, and ``extras.{name}`` for each deterministic extra: wall-clock
times such as ``solve_time_ms`` are left out).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from formula_mpc.controllers import make_controller
from formula_mpc.scenarios import load_scenario
from formula_mpc.simulate import Trajectory, simulate

RUNS = (("paper-4", 0, "formula"), ("paper-4", 0, "clf-cbf-qp"))
"""The recorded runs: scenario, layout seed, method (default parameters)."""

TIMING_EXTRAS = frozenset({"solve_time_ms"})
"""Extras that measure wall-clock time, different on every run."""

OUT = Path(__file__).resolve().parents[1] / "tests" / "data" / "simulate_regression.npz"


def run(scenario: str, seed: int, method: str) -> Trajectory:
    """``simulate()`` of one recorded run with default settings."""
    resolved = load_scenario(scenario, seed=seed)
    controller = make_controller(method, resolved.robot_params(), resolved.sim_config(), {})
    return simulate(resolved, controller)


def arrays(trajectory: Trajectory) -> dict[str, np.ndarray]:
    """The deterministic arrays of a trajectory, by field name."""
    out = {
        "times": trajectory.times,
        "states": trajectory.states,
        "inputs": trajectory.inputs,
        "nominal_inputs": trajectory.nominal_inputs,
        "filter_status": trajectory.filter_status,
        "barrier_fallbacks": trajectory.fallbacks(),
    }
    for name, value in trajectory.extras.items():
        if name not in TIMING_EXTRAS:
            out[f"extras.{name}"] = value
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=OUT)
    args = parser.parse_args()
    data: dict[str, np.ndarray] = {}
    for scenario, seed, method in RUNS:
        for name, value in arrays(run(scenario, seed, method)).items():
            data[f"{scenario}.{seed}.{method}.{name}"] = np.asarray(value)
    np.savez_compressed(args.out, **data)
    print(f"wrote {args.out} ({args.out.stat().st_size} bytes, {len(data)} arrays)")


if __name__ == "__main__":
    main()
