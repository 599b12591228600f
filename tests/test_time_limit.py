"""``--max-wall-time``: a run ends cleanly at its limit, marked, with what it has."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from formula_mpc.cli import main
from formula_mpc.metrics import compute_metrics
from formula_mpc.run import run
from formula_mpc.run_output import read_trajectory_csv
from formula_mpc.scenarios import read_scenario_file

SHORT = Path(__file__).parent / "data" / "short-run.yaml"  # 5 s at dt 0.05: 100 steps


def test_a_run_past_its_limit_writes_the_steps_so_far_marked_timed_out(tmp_path: Path) -> None:
    result = run(SHORT, "clf-cbf-qp", out=tmp_path, plots=False, max_wall_time=0.05)
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    assert result.timed_out and metrics["timed_out"] is True
    assert 0 <= metrics["steps"] < 100 and metrics["goal_reached"] is False
    assert metrics["success"] is False
    trajectory = read_trajectory_csv(tmp_path / "trajectory.csv")
    assert len(trajectory.states) == metrics["steps"] + 1
    # the mark is a function of the files, like every other metric
    scenario = read_scenario_file(tmp_path / "scenario.yaml")
    assert scenario.controller is not None
    assert compute_metrics(trajectory, scenario, scenario.controller.params) == metrics


def test_a_limit_already_spent_gives_the_start_state_alone(tmp_path: Path) -> None:
    result = run(SHORT, "apf", out=tmp_path, plots=False, max_wall_time=1e-9)
    assert result.timed_out and result.metrics["steps"] == 0
    assert result.metrics["collisions"] == 0 and result.metrics["control_time_ms_median"] == 0.0
    assert len(read_trajectory_csv(tmp_path / "trajectory.csv").states) == 1


def test_a_run_within_its_limit_is_the_run_without_one() -> None:
    free = run(SHORT, "apf", plots=False)
    limited = run(SHORT, "apf", plots=False, max_wall_time=600.0)
    assert not limited.timed_out and limited.metrics["timed_out"] is False
    np.testing.assert_array_equal(limited.trajectory.states, free.trajectory.states)


def test_cli_run_reports_the_time_out_and_exits_cleanly(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    argv = ["run", "--scenario", str(SHORT), "--controller", "apf", "--out", str(tmp_path)]
    assert main([*argv, "--no-plots", "--quiet", "--max-wall-time", "1e-9"]) == 0
    assert "timed out after 1e-09 s" in capsys.readouterr().out
    assert json.loads((tmp_path / "metrics.json").read_text())["timed_out"] is True


@pytest.mark.parametrize("value", ["0", "-1", "nan", "inf"])
def test_cli_run_refuses_a_limit_that_is_not_a_positive_time(
    value: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    argv = ["run", "--scenario", str(SHORT), "--out", str(tmp_path / "out"), "--quiet"]
    assert main([*argv, f"--max-wall-time={value}"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--max-wall-time" in err
    assert not (tmp_path / "out" / "metrics.json").exists()
