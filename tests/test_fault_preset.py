"""The ``faults`` preset: one factor at a time, level 0 run once, the robust margin where
the shared filter is, and a table and plot that are the runs' own numbers."""

from __future__ import annotations

import csv
import dataclasses
import itertools
import json
import math
from pathlib import Path

import numpy as np
import pytest

from formula_mpc.experiments import Preset, plan, reproduce
from formula_mpc.experiments.fault_levels import FAULT_FACTORS, FaultFactor, FaultGrid
from formula_mpc.experiments.presets import APF, CLF_CBF_QP, PAPER_METHODS
from formula_mpc.experiments.results import wilson_interval
from formula_mpc.experiments.sweep import RESULT_FILE
from formula_mpc.faults import Faults, robust_margin
from formula_mpc.run import run
from formula_mpc.run_output import read_trajectory_csv
from formula_mpc.scenarios import load_scenario, read_scenario_file
from formula_mpc.scenarios.motion import top_speed

DEFAULT_MARGIN = 0.02
"""``BarrierFilterConfig.margin``, the fault-free filter margin [m]."""


def tiny_faults_preset() -> Preset:
    """Two factors on paper-4 sharing level 0, one obstacle speed; two fast methods."""
    grid = FaultGrid(
        factors=(
            FaultFactor("position-noise", "position_std", "paper-4", (0.0, 0.02), "sigma [m]"),
            FaultFactor("message-drop", "drop", "paper-4", (0.0, 0.2), "drop"),
            FaultFactor(
                "obstacle-speed", "obstacle_speed", "moving-crossing", (0.1,), "speed [m/s]"
            ),
        )
    )
    return Preset(
        name="tiny-faults",
        seeds=1,
        scenarios=(),
        methods=(APF, CLF_CBF_QP),
        deadlock_scenarios=(),
        deadlock_methods=(),
        duration=0.5,
        plot_seed=None,
        ablation=None,
        fault_grid=grid,
    )


@pytest.fixture(scope="module")
def fault_out(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("faults")
    result = reproduce(tiny_faults_preset(), out, workers=1, progress=False)
    assert (result.ran, result.errors) == (8, 0)
    return out


def _active_faults(scenario_faults: Faults | None) -> dict[str, float]:
    """The fault parameters of a section that are not zero."""
    if scenario_faults is None:
        return {}
    found = {}
    if scenario_faults.sensing is not None and scenario_faults.sensing.position_std > 0:
        found["position_std"] = scenario_faults.sensing.position_std
    if scenario_faults.comms is not None:
        if scenario_faults.comms.drop > 0:
            found["drop"] = scenario_faults.comms.drop
        if scenario_faults.comms.delay_s != 0:
            found["delay_s"] = scenario_faults.comms.delay_s
    return found


def test_the_preset_varies_one_factor_at_a_time_and_runs_level_zero_once() -> None:
    preset = Preset.named("faults").with_seeds(2)
    tasks = plan(preset).tasks
    cells = {(t.scenario, t.variant) for t in tasks}
    assert len(cells) == len(FAULT_FACTORS.cells()) == 1 + 3 * 3 + 4
    assert len(tasks) == len(cells) * len(PAPER_METHODS) * 2
    assert len({t.relpath for t in tasks}) == len({t.task_id for t in tasks}) == len(tasks)
    resolved = {key: load_scenario(*key) for key in {(t.scenario, t.seed) for t in tasks}}
    for task in tasks:
        scenario = task.scenario_of(resolved[task.scenario, task.seed])
        active = _active_faults(scenario.faults)
        if task.scenario == "paper-4":
            assert len(active) == (task.variant is not None)  # one factor, the others at 0
            if task.variant is not None:
                assert active == {task.variant.parameter: task.variant.level}
        else:  # the obstacle-speed factor: no fault, every moving obstacle at the level
            assert task.moving and scenario.faults is None
            speeds = [top_speed(o.motion) for o in scenario.obstacles if o.motion is not None]
            assert speeds and np.allclose(speeds, task.variant.level, atol=1e-12)
    round_trip = Preset.from_dict(json.loads(json.dumps(preset.to_dict())))
    assert round_trip == preset
    assert [t.task_id for t in plan(round_trip).tasks] == [t.task_id for t in tasks]


def test_the_shared_filter_methods_get_the_robust_margin_and_the_others_their_own() -> None:
    tasks = plan(Preset.named("faults").with_seeds(1)).tasks
    margins: dict[float, float] = {}
    for task in tasks:
        sigma = 0.0
        if task.variant is not None and task.variant.parameter == "position_std":
            sigma = task.variant.level
        if task.method.controller in ("formula", "clf-cbf-qp"):
            margin = task.method.params["safety"]["margin"]
            noise = Faults.model_validate({"sensing": {"position_std": sigma}})
            assert margin == pytest.approx(robust_margin(noise))
            # 3 sigma of a robot-robot distance error (two noisy positions) above the base
            assert margin == pytest.approx(DEFAULT_MARGIN + 3 * math.sqrt(2) * sigma)
            margins[sigma] = margin
        else:
            assert task.method.params == {}
    levels = sorted(margins)
    assert levels == [0.0, 0.01, 0.02, 0.04]
    assert all(margins[a] < margins[b] for a, b in itertools.pairwise(levels))


def test_a_factor_refuses_levels_that_are_not_a_physical_increasing_range() -> None:
    with pytest.raises(ValueError, match="increase"):
        FaultFactor("x", "drop", "paper-4", (0.2, 0.1), "drop")
    with pytest.raises(ValueError, match="< 1"):
        FaultFactor("x", "drop", "paper-4", (0.0, 1.0), "drop")
    with pytest.raises(ValueError, match=">= 0"):
        FaultFactor("x", "delay_s", "paper-4", (-0.05,), "delay [s]")
    with pytest.raises(ValueError, match="m/s"):
        FaultFactor("x", "obstacle_speed", "moving-crossing", (0.3, 2.5), "speed")
    with pytest.raises(ValueError, match="parameter"):
        FaultFactor("x", "wind", "paper-4", (0.0,), "wind")


def _metrics(out: Path, scenario: str, variant: str, method: str) -> list[dict]:
    folder = out / "runs" / scenario / (variant or "fault-free")
    return [
        json.loads(p.read_text()) for p in sorted((folder / method).glob("seed-*/metrics.json"))
    ]


def test_a_tiny_fault_sweep_tabulates_and_plots_its_runs_own_metrics(fault_out: Path) -> None:
    with open(fault_out / "faults.csv", newline="") as handle:
        table = list(csv.DictReader(handle))
    preset = tiny_faults_preset()
    assert len(table) == sum(len(f.levels) for f in preset.fault_grid.factors) * 2
    for row in table:
        metrics = _metrics(fault_out, row["scenario"], row["variant"], row["method"])
        assert int(row["runs"]) == len(metrics) == 1
        collisions = [m["collisions"] for m in metrics]
        rates = [m["safety_rate"] for m in metrics]
        wins = sum(bool(m["success"]) for m in metrics)
        assert int(row["collisions"]) == sum(collisions)
        assert int(row["runs_with_collision"]) == sum(c > 0 for c in collisions)
        assert float(row["safety_rate_mean"]) == pytest.approx(np.mean(rates), abs=1e-12)
        assert float(row["safety_rate_min"]) == pytest.approx(min(rates), abs=1e-12)
        assert 0.0 <= float(row["safety_rate_min"]) <= float(row["safety_rate_mean"]) <= 1.0
        assert int(row["successes"]) == wins
        low, high = wilson_interval(wins, len(metrics))
        assert (float(row["success_low"]), float(row["success_high"])) == pytest.approx((low, high))
    level_zero = [r for r in table if r["variant"] == "" and r["method"] == "apf"]
    assert {r["factor"] for r in level_zero} == {"position-noise", "message-drop"}
    shared = {
        tuple(v for k, v in r.items() if k not in ("factor", "parameter")) for r in level_zero
    }
    assert len(shared) == 1
    assert not (fault_out / "runs" / "paper-4" / "drop-0").exists()  # level 0 ran once
    text = (fault_out / "faults.md").read_text()
    for factor in preset.fault_grid.factors:
        assert f"## {factor.name}" in text
    assert "| clf-cbf-qp | 0.02 | 0.1049 |" in text and "| apf | 0.02 | - |" in text
    figure = fault_out / "figures" / "faults.png"
    assert figure.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert not (fault_out / "table1.md").exists()


def test_a_fault_run_records_its_faults_and_margin_and_replays_exactly(fault_out: Path) -> None:
    folder = fault_out / "runs/paper-4/position_std-0.02/clf-cbf-qp/seed-0"
    recorded = read_scenario_file(folder / "scenario.yaml")
    assert recorded.faults is not None and recorded.faults.sensing.position_std == 0.02
    assert recorded.controller.params["safety"]["margin"] == pytest.approx(
        robust_margin(recorded.faults)
    )
    replay = run(folder / "scenario.yaml", plots=False)
    np.testing.assert_array_equal(
        replay.trajectory.states, read_trajectory_csv(folder / "trajectory.csv").states
    )
    moving = read_scenario_file(
        fault_out / "runs/moving-crossing/obstacle_speed-0.1/apf/seed-0/scenario.yaml"
    )
    assert [top_speed(o.motion) for o in moving.obstacles] == pytest.approx([0.1] * 4)


def test_a_resumed_fault_sweep_reuses_its_finished_runs(fault_out: Path) -> None:
    recorded = json.loads((fault_out / "sweep.json").read_text())["preset"]
    preset = Preset.from_dict(recorded)
    assert preset == tiny_faults_preset()
    table = (fault_out / "faults.csv").read_text()
    again = reproduce(preset, fault_out, workers=1, progress=False)
    assert (again.ran, again.reused) == (0, 8)
    (fault_out / "runs/paper-4/drop-0.2/apf/seed-0" / RESULT_FILE).unlink()  # killed mid-run
    resumed = reproduce(preset, fault_out, workers=1, progress=False, figures=False)
    assert (resumed.ran, resumed.reused) == (1, 7)
    assert (fault_out / "faults.csv").read_text() == table


def test_a_fault_grid_beside_table_i_never_shares_a_run_folder() -> None:
    """The grid's fault-free level is a task of its own (with the margin written for the
    filter methods); two tasks never write one folder."""
    preset = dataclasses.replace(Preset.quick(), fault_grid=FAULT_FACTORS)
    tasks = plan(preset).tasks
    assert len({t.relpath for t in tasks}) == len(tasks)
    grid = [t for t in tasks if t.group == "faults" and t.variant is None]
    assert grid and all(t.relpath.parts[2] == "fault-free" for t in grid)
