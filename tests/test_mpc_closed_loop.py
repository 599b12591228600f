"""MPC-CLF and MPC-CBF in closed loop: the CLI on every paper scenario, MPC-CBF's safety.

The MPC-CLF alone (no barrier) is not expected to be safe; the MPC-CBF baseline must never
collide on ``paper-2/4/8`` (10 seeds each). That sweep runs every scenario to its full
duration (about 2.5 min of CPU time on the project's 2-core machines) and is marked
``slow``; the CLI checks use a 2-s variant of each scenario and take a few seconds.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from formula_mpc.cli import main
from formula_mpc.run import run
from formula_mpc.scenarios import load_scenario
from formula_mpc.scenarios.registry import scenario_to_yaml

PAPER = ("paper-2", "paper-4", "paper-8")
SEEDS = range(10)


def short_variant(name: str, duration: float = 2.0):
    """The seed-0 scenario, resolved, with a shorter duration."""
    scenario = load_scenario(name, seed=0)
    return type(scenario).model_validate({**scenario.to_yaml_dict(), "duration": duration})


@pytest.mark.parametrize("controller", ["mpc-clf", "mpc-cbf"])
@pytest.mark.parametrize("name", PAPER)
def test_formula_run_works_for_the_mpc_methods_on_every_paper_scenario(
    tmp_path, capsys, name: str, controller: str
) -> None:
    scenario_file = tmp_path / f"{name}.yaml"
    scenario_file.write_text(scenario_to_yaml(short_variant(name)))
    out = tmp_path / "run"
    argv = ["run", "--scenario", str(scenario_file), "--controller", controller]
    assert main([*argv, "--out", str(out), "--no-plots", "--quiet"]) == 0
    assert f"with {controller}" in capsys.readouterr().out
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["steps"] == 40  # 2 s at dt = 0.05 s: nobody settles that fast
    assert np.isfinite(metrics["avg_formation_error"])
    assert (out / "scenario.yaml").exists() and (out / "trajectory.csv").exists()


@pytest.mark.parametrize("controller", ["mpc-clf", "mpc-cbf"])
def test_mpc_runs_report_their_solves_and_stay_finite(controller: str) -> None:
    trajectory = run(short_variant("paper-4"), controller, plots=False).trajectory
    assert np.isfinite(trajectory.states).all() and np.isfinite(trajectory.inputs).all()
    for key in ("cost", "slack_total", "iterations", "status", "solve_time_ms"):
        values = trajectory.extras[key]
        assert values.shape == trajectory.filter_status.shape and np.isfinite(values).all()
    assert (trajectory.extras["status"] <= 1).all()  # converged or iteration limit: no fallback


@pytest.mark.slow
@pytest.mark.parametrize("name", PAPER)
def test_mpc_cbf_never_collides_on_the_paper_scenarios(name: str) -> None:
    for seed in SEEDS:
        metrics = run(name, "mpc-cbf", seed=seed, plots=False).metrics
        assert metrics["collisions"] == 0, (name, seed, metrics["min_distance"])
        assert metrics["min_distance"] > 0.0, (name, seed)
