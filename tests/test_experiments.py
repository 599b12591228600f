"""The experiment engine: presets, CI math, serial == parallel, kill-and-resume, errors kept."""

from __future__ import annotations

import csv
import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

import formula_mpc.run as run_module
from formula_mpc.controllers import make_controller
from formula_mpc.experiments import (
    PAPER_TABLE_I,
    TIMING_COLUMNS,
    MethodSpec,
    Preset,
    mean_ci,
    plan,
    read_results_csv,
    reproduce,
)
from formula_mpc.experiments.presets import (
    APF,
    CLF_CBF_QP,
    CLF_CBF_QP_PAPER_OBJECTIVE,
    CORRIDOR_SCENARIOS,
    FORMULA,
    FORMULA_PAPER_OBJECTIVE,
    RANDOM_SCENARIOS,
)
from formula_mpc.experiments.sweep import RESULT_FILE, execute_task, load_result
from formula_mpc.experiments.table1 import render_table1
from formula_mpc.scenarios import load_scenario

UNREGISTERED = MethodSpec("future", "no-such-method-yet")


def tiny_preset(seeds: int = 2, duration: float = 2.0) -> Preset:
    """A sweep of a few short runs: paper-2 and the intersection, two quick methods."""
    return Preset(
        name="tiny",
        seeds=seeds,
        scenarios=("paper-2",),
        methods=(APF, CLF_CBF_QP, UNREGISTERED),
        deadlock_scenarios=("intersection", "no-such-scenario-yet"),
        deadlock_methods=(CLF_CBF_QP,),
        duration=duration,
        plot_seed=0,
        representative=("paper-2", 0),
        representative_methods=("clf-cbf-qp",),
    )


def csv_without_timing(path: Path) -> list[list[str]]:
    """``results.csv`` as rows of cells, without the wall-clock columns."""
    with open(path, newline="") as handle:
        rows = list(csv.reader(handle))
    keep = [i for i, name in enumerate(rows[0]) if name not in TIMING_COLUMNS]
    return [[row[i] for i in keep] for row in rows]


@pytest.fixture(scope="module")
def serial_out(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """An uninterrupted serial sweep of the tiny preset."""
    out = tmp_path_factory.mktemp("serial")
    result = reproduce(tiny_preset(), out, workers=1, progress=False)
    assert result.errors == 0
    return out


# -- presets and planning -----------------------------------------------------------


def test_presets_validate_and_name_their_seed_counts() -> None:
    quick, full = Preset.quick(), Preset.named("full")
    assert 1 <= quick.seeds <= 10
    assert full.seeds >= 100
    assert Preset.from_dict(json.loads(json.dumps(full.to_dict()))) == full
    with pytest.raises(ValueError, match="unknown preset"):
        Preset.named("huge")
    with pytest.raises(ValueError, match="seeds"):
        Preset(name="x", seeds=0)
    with pytest.raises(ValueError, match="repeat a label"):
        Preset(name="x", seeds=1, methods=(APF, APF))
    with pytest.raises(ValueError, match="two different methods"):
        Preset(name="x", seeds=1, methods=(APF,), deadlock_methods=(MethodSpec("apf", "clf"),))
    with pytest.raises(ValueError, match="label"):
        MethodSpec("a/b", "apf")
    with pytest.raises(ValueError, match="unknown field"):
        Preset.from_dict({"name": "x", "seeds": 1, "speed": 2})


def test_plan_gives_every_method_the_same_seeds_and_skips_what_is_not_registered() -> None:
    the_plan = plan(tiny_preset(seeds=3))
    team = [t for t in the_plan.tasks if t.group == "team"]
    seeds = {m: sorted(t.seed for t in team if t.method.label == m) for m in ("apf", "clf-cbf-qp")}
    assert seeds["apf"] == seeds["clf-cbf-qp"] == [0, 1, 2]
    assert "future" in the_plan.missing_methods
    assert "no-such-scenario-yet" in the_plan.missing_scenarios
    assert any("no-such-method-yet" in m and "not registered" in m for m in the_plan.skipped)
    # the intersection has no seeded layout: one run, not three identical ones
    assert [t.seed for t in the_plan.tasks if t.scenario == "intersection"] == [0]
    assert len({t.relpath for t in the_plan.tasks}) == len(the_plan.tasks)
    assert len({t.task_id for t in the_plan.tasks}) == len(the_plan.tasks)
    assert all(t.followers == 2 and t.n_robots == 3 for t in team)


def test_quick_preset_plans_the_paper_sweep() -> None:
    preset = Preset.quick()
    labels = [m.label for m in preset.methods]
    assert labels == [
        "apf",
        "mpc-cbf",
        "clf-cbf-qp",
        "formula",
        "formula-analytic",
        "clf-cbf-qp-paper-objective",
        "formula-paper-objective",
    ]
    by_label = {m.label: m for m in preset.methods}
    assert by_label["formula-analytic"].params == {"barrier": {"kind": "analytic"}}
    assert preset.ablation == ("formula", "formula-analytic")
    assert preset.reference == "formula"
    assert preset.scenarios == ("random-2", "random-4", "random-8", "paper-2", "paper-4", "paper-8")
    assert preset.representative == ("random-4", 0)
    assert [m.label for m in preset.deadlock_methods] == ["formula", "formula-no-deadlock"]
    assert preset.deadlock_methods[1].params == {"deadlock": {"enabled": False}}
    the_plan = plan(preset)
    for task in the_plan.tasks:
        assert task.method.label not in the_plan.missing_methods


# -- statistics and the table ---------------------------------------------------------


def test_mean_ci_matches_the_t_table() -> None:
    # t_{0.975, 4} = 2.776445 and t_{0.975, 1} = 12.706205 (NIST/SEMATECH e-Handbook,
    # table 1.3.6.7.2); s of 1..5 is sqrt(2.5).
    summary = mean_ci([1, 2, 3, 4, 5])
    assert summary.n == 5 and summary.mean == pytest.approx(3.0)
    assert summary.std == pytest.approx(math.sqrt(2.5))
    assert summary.half_width == pytest.approx(2.776445 * math.sqrt(2.5) / math.sqrt(5), rel=1e-6)
    assert mean_ci([0.0, 1.0]).half_width == pytest.approx(12.706205 * math.sqrt(0.5) / 2**0.5)
    assert mean_ci([2.0, None, float("nan"), 4.0]).n == 2
    single = mean_ci([0.5])
    assert single.half_width is None and single.format() == "0.500 (n=1)"
    assert mean_ci([]).format() == "n/a"
    assert mean_ci([1.0, 1.0, 1.0]).format() == "1.000 ± 0.000"
    assert mean_ci([True, False, True, True]).mean == pytest.approx(0.75)


def test_table1_puts_the_paper_beside_ours() -> None:
    rows = [
        {"scenario": "paper-2", "group": "team", "followers": 2, "method": "apf", "seed": k,
         "status": "ok", "safety_rate": v, "avg_formation_error": 0.5, "avg_min_distance": 0.1,
         "collisions": 3, "goal_reached": True, "control_time_ms_median": 0.2}
        for k, v in enumerate([0.6, 0.8, 1.0])
    ]  # fmt: skip
    rows.append({**rows[0], "seed": 3, "status": "error", "error": "RuntimeError: boom"})
    preset = Preset(name="t", seeds=4, scenarios=("paper-2",), methods=(APF, UNREGISTERED))
    text = render_table1(rows, preset, plan(preset).skipped)
    apf_line = next(
        line for line in text.splitlines() if line.startswith("| paper-2 | 2 | apf (APF)")
    )
    half = 4.302653 * 0.2 / math.sqrt(3)  # t_{0.975, 2} = 4.302653
    assert f"0.800 ± {half:.3f}" in apf_line
    assert "| 0.297 |" in apf_line and "| 1.090 |" in apf_line and "| 0.059 |" in apf_line
    assert "| 3 |" in apf_line  # n counts the successful runs
    assert "not registered yet" in text
    assert "seed 3: RuntimeError: boom" in text
    assert PAPER_TABLE_I[8]["Proposed"].safety_rate == 0.716


def test_table1_reports_success_with_its_wilson_interval_and_the_added_metrics() -> None:
    rows = [
        {"scenario": "random-2", "group": "team", "followers": 2, "method": "formula",
         "seed": k, "status": "ok", "success": k < 8, "mission_time_s": 20.0 + k,
         "filter_infeasible_fraction": 0.01, "avg_formation_error_state": 0.3,
         "avg_min_distance_robot": 0.4}
        for k in range(10)
    ]  # fmt: skip
    preset = Preset(name="t", seeds=10, scenarios=("random-2",), methods=(FORMULA,))
    text = render_table1(rows, preset)
    line = next(
        line for line in text.splitlines() if line.startswith("| random-2 | formula | 8 of 10")
    )
    assert "8 of 10 [0.49, 0.94]" in line  # Wilson, z = 1.96: [0.4902, 0.9433]
    half = 2.364624 * math.sqrt(6.0) / math.sqrt(8)  # t_{0.975, 7}; s of 20..27
    assert f"23.5 ± {half:.1f}" in line  # time to goal over the 8 that succeeded
    assert "| 0.0100 ± 0.0000 |" in line and "| 0.300 ± 0.000 |" in line


def test_mission_time_is_the_last_robots_arrival_and_undefined_if_one_never_arrived() -> None:
    from formula_mpc.experiments.table1 import mission_time

    assert mission_time({"time_to_goal_s": [11.0, 12.5, 9.0]}) == 12.5
    assert mission_time({"time_to_goal_s": [11.0, None, 9.0]}) is None
    assert mission_time({"time_to_goal_s": []}) is None
    assert mission_time({}) is None


def test_deadlock_table_shows_the_resolver_metrics_that_exist() -> None:
    from formula_mpc.experiments import FORMULA, FORMULA_NO_DEADLOCK
    from formula_mpc.experiments.table1 import render_deadlock_table

    base = {"scenario": "intersection", "group": "deadlock", "seed": 0, "status": "ok",
            "goal_reached": True, "min_distance": 0.1, "collisions": 0}  # fmt: skip
    rows = [
        {**base, "method": "formula", "success": True, "time_to_goal_s": [11.0, 12.5, 9.0, 8.0]},
        {
            **base,
            "method": "formula-no-deadlock",
            "success": False,
            "time_to_goal_s": [12.0, None, 9.0, 8.0],
        },
    ]
    preset = Preset(
        name="d",
        seeds=1,
        methods=(),
        deadlock_scenarios=("intersection",),
        deadlock_methods=(FORMULA, FORMULA_NO_DEADLOCK),
    )
    text = render_deadlock_table(rows, preset)
    assert text is not None
    assert "| Success |" in text and "| Time to goal [s] |" in text
    assert "Deadlock events" not in text  # no run reports it
    # Time to goal: when the last robot arrived; unobstructed: 4 m at 0.3 m/s.
    assert "| intersection | formula | 1 | 1 of 1 | 1 of 1 | 12.50 (n=1) | 13.3 |" in text
    assert "| intersection | formula-no-deadlock | 1 | 0 of 1 | 1 of 1 | n/a | 13.3 |" in text
    assert render_deadlock_table(rows[:0], preset) is None


# -- the sweep ------------------------------------------------------------------------


def test_serial_sweep_writes_runs_table_and_figures(serial_out: Path) -> None:
    rows = read_results_csv(serial_out / "results.csv")
    assert [(r["scenario"], r["method"], r["seed"]) for r in rows] == [
        ("paper-2", "apf", 0),
        ("paper-2", "apf", 1),
        ("paper-2", "clf-cbf-qp", 0),
        ("paper-2", "clf-cbf-qp", 1),
        ("intersection", "clf-cbf-qp", 0),
    ]
    assert all(r["status"] == "ok" and r["steps"] == 40 for r in rows)
    for r in rows:
        folder = serial_out / "runs" / r["scenario"] / r["method"] / f"seed-{r['seed']}"
        assert (folder / "metrics.json").is_file() and (folder / RESULT_FILE).is_file()
        assert (folder / "trajectory.png").is_file() == (r["seed"] == 0)
    for name in (
        "table1.md",
        "deadlock.md",
        "sweep.json",
        "figures/fig7a.png",
        "figures/fig7b.png",
        "figures/fig8.png",
        "figures/box_safety_rate.png",
    ):
        assert (serial_out / name).is_file(), name  # fmt: skip
    assert "| 2 | clf-cbf-qp (CLF+CBF-QP) | 2 |" in (serial_out / "table1.md").read_text()


def test_parallel_sweep_equals_serial(serial_out: Path, tmp_path: Path) -> None:
    pytest.importorskip("distributed")
    result = reproduce(tiny_preset(), tmp_path, workers=2, progress=False)
    assert result.workers == 2 and result.ran == 5
    assert csv_without_timing(tmp_path / "results.csv") == csv_without_timing(
        serial_out / "results.csv"
    )


def test_rerun_skips_complete_tasks_and_redoes_incomplete_ones(
    serial_out: Path, tmp_path: Path
) -> None:
    first = reproduce(tiny_preset(), tmp_path, workers=1, progress=False, figures=False)
    csv_text = (tmp_path / "results.csv").read_text()
    again = reproduce(tiny_preset(), tmp_path, workers=1, progress=False, figures=False)
    assert (first.ran, again.ran, again.reused) == (5, 0, 5)
    assert (tmp_path / "results.csv").read_text() == csv_text  # reused rows, same timings
    # a run killed mid-write: no result.json, a stray temporary file, no metrics.json
    killed = tmp_path / "runs" / "paper-2" / "apf" / "seed-1"
    (killed / RESULT_FILE).unlink()
    (killed / "metrics.json").unlink()
    (killed / ".trajectory.csv.123.tmp").write_text("partial")
    # a result from another configuration (different duration) must not be reused
    other = tmp_path / "runs" / "paper-2" / "clf-cbf-qp" / "seed-0" / RESULT_FILE
    record = json.loads(other.read_text())
    record["task_id"] = "0" * 16
    other.write_text(json.dumps(record))
    resumed = reproduce(tiny_preset(), tmp_path, workers=1, progress=False, figures=False)
    assert (resumed.ran, resumed.reused) == (2, 3)
    assert not (killed / ".trajectory.csv.123.tmp").exists()
    assert csv_without_timing(tmp_path / "results.csv") == csv_without_timing(
        serial_out / "results.csv"
    )


def test_kill_and_resume_gives_the_uninterrupted_results(tmp_path: Path) -> None:
    preset = tiny_preset(seeds=6, duration=6.0)
    reference = tmp_path / "reference"
    reproduce(preset, reference, workers=1, progress=False, figures=False)
    out = tmp_path / "killed"
    script = (
        "import json, sys\n"
        "from formula_mpc.experiments import Preset, reproduce\n"
        "reproduce(Preset.from_dict(json.loads(sys.argv[1])), sys.argv[2], workers=1,\n"
        "          progress=False, figures=False)\n"
    )
    env = {**os.environ, "PYTHONHASHSEED": "0"}
    child = subprocess.Popen(
        [sys.executable, "-c", script, json.dumps(preset.to_dict()), str(out)], env=env
    )
    deadline = time.monotonic() + 60.0
    try:
        while len(list(out.glob(f"runs/**/{RESULT_FILE}"))) < 3:
            assert child.poll() is None, "the sweep ended before it could be killed"
            assert time.monotonic() < deadline, "the sweep made no progress"
            time.sleep(0.005)
        child.send_signal(signal.SIGKILL)
    finally:
        child.wait(timeout=30)
    assert child.returncode == -signal.SIGKILL
    n_tasks = len(plan(preset).tasks)
    assert len(list(out.glob(f"runs/**/{RESULT_FILE}"))) < n_tasks
    assert not (out / "results.csv").exists()
    resumed = reproduce(preset, out, workers=1, progress=False, figures=False)
    assert resumed.reused >= 3 and resumed.ran + resumed.reused == n_tasks
    assert csv_without_timing(out / "results.csv") == csv_without_timing(reference / "results.csv")


def test_a_failing_run_is_recorded_with_its_seed_and_the_sweep_goes_on(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    real_run = run_module.run

    def flaky_run(scenario, controller=None, **kwargs):  # type: ignore[no-untyped-def]
        if controller == "apf" and scenario.seed == 1:
            raise RuntimeError("injected failure")
        return real_run(scenario, controller, **kwargs)

    monkeypatch.setattr(run_module, "run", flaky_run)
    bad_params = MethodSpec("apf-bad", "apf", {"no_such_group": {"x": 1}})
    preset = Preset(
        name="errors",
        seeds=2,
        scenarios=("paper-2",),
        methods=(APF, bad_params, CLF_CBF_QP),
        deadlock_scenarios=(),
        deadlock_methods=(),
        duration=1.0,
        plot_seed=None,
    )
    result = reproduce(preset, tmp_path, workers=1, progress=False)
    status = {(r["method"], r["seed"]): (r["status"], r["error"]) for r in result.rows}
    assert status[("apf", 1)] == ("error", "RuntimeError: injected failure")
    assert status[("apf", 0)][0] == status[("clf-cbf-qp", 1)][0] == "ok"
    assert status[("apf-bad", 0)][0] == "error" and "no_such_group" in status[("apf-bad", 0)][1]
    assert result.errors == 3 and len(result.rows) == 6
    record = json.loads((tmp_path / "runs/paper-2/apf/seed-1" / RESULT_FILE).read_text())
    assert "injected failure" in record["traceback"]
    text = (tmp_path / "results.csv").read_text()
    assert "paper-2,team,2,3,apf,apf,1,error,RuntimeError: injected failure" in text
    assert (
        "`paper-2` / `apf` / seed 1: RuntimeError: injected failure"
        in (tmp_path / "table1.md").read_text()
    )
    # an error is a result: a plain rerun keeps it, --retry-errors runs it again
    assert reproduce(preset, tmp_path, workers=1, progress=False).ran == 0
    monkeypatch.setattr(run_module, "run", real_run)
    retried = reproduce(preset, tmp_path, workers=1, progress=False, retry_errors=True)
    assert retried.ran == 3 and retried.errors == 2  # apf seed 1 now runs; bad params stay bad


def test_execute_task_never_raises_and_load_result_checks_identity(tmp_path: Path) -> None:
    task = next(t for t in plan(tiny_preset(duration=0.5)).tasks if t.method.label == "apf")
    assert load_result(task, tmp_path) is None
    row = execute_task(task, tmp_path)
    assert row["status"] == "ok" and load_result(task, tmp_path) == row
    (tmp_path / task.relpath / RESULT_FILE).write_text("{truncated")
    assert load_result(task, tmp_path) is None


def test_cli_reproduce_rejects_an_unknown_preset(capsys: pytest.CaptureFixture[str]) -> None:
    from formula_mpc.cli import main

    assert main(["reproduce", "--preset", "huge", "--out", "unused", "--workers", "1"]) == 2
    assert "unknown preset" in capsys.readouterr().err


def test_results_csv_round_trips(serial_out: Path) -> None:
    from formula_mpc.experiments import results_csv

    rows = read_results_csv(serial_out / "results.csv")
    assert results_csv(rows) == (serial_out / "results.csv").read_text()
    assert isinstance(rows[0]["goal_reached"], bool) and isinstance(rows[0]["steps"], int)


def test_evaluation_seeds_are_apart_from_the_barriers_training_seeds() -> None:
    from formula_mpc.config import TrainConfig
    from formula_mpc.experiments.presets import PRESETS, Preset

    config = TrainConfig()
    trained = set(config.stage2_seeds) | set(config.heldout_seeds)
    for name in PRESETS:
        preset = Preset.named(name)
        evaluated = set(range(preset.first_seed, preset.first_seed + preset.seeds))
        evaluated |= set(range(preset.first_seed, preset.first_seed + preset.deadlock_seeds))
        assert not evaluated & trained, name
    # The corridor family shares its worlds with training (other seeds); the random family
    # is no training scenario at all.
    assert set(Preset.named("full").scenarios) & set(config.stage2_scenarios)
    assert not set(Preset.named("random").scenarios) & set(config.stage2_scenarios)


def test_ablation_table_pairs_the_two_barriers_by_layout() -> None:
    from formula_mpc.experiments.ablation import paired, render_ablation
    from formula_mpc.experiments.presets import Preset

    rows = [
        {"scenario": "paper-2", "method": m, "seed": k, "status": "ok", "avg_formation_error": v}
        for m, base in (("formula", 0.10), ("formula-analytic", 0.12))
        for k, v in enumerate(base + 0.01 * k for k in range(5))
    ]
    rows.append({"scenario": "paper-2", "method": "formula", "seed": 9, "status": "ok"})
    pairs = paired(rows, "paper-2", "formula", "formula-analytic", "avg_formation_error")
    assert len(pairs) == 5
    assert all(b - a == pytest.approx(0.02) for a, b in pairs)
    text = render_ablation(rows, Preset.quick())
    assert text is not None and "0.0200 ± 0.0000" in text


def test_a_formula_task_id_names_the_weights_it_loads(tmp_path: Path) -> None:
    import shutil

    from formula_mpc.barriers.neural import DEFAULT_WEIGHTS
    from formula_mpc.experiments.presets import FORMULA_ANALYTIC, MethodSpec
    from formula_mpc.experiments.tasks import Task

    copy = tmp_path / "w.safetensors"
    shutil.copy(DEFAULT_WEIGHTS, copy)
    method = MethodSpec("formula", "formula", {"barrier": {"weights": str(copy)}})
    before = Task("paper-2", method, 0, "team", 2, 3).task_id
    copy.write_bytes(copy.read_bytes()[:-8] + bytes(8))  # retrained: same path, other bytes
    after = Task("paper-2", method, 0, "team", 2, 3).task_id
    assert after != before
    analytic = Task("paper-2", FORMULA_ANALYTIC, 0, "team", 2, 3).task_id
    copy.unlink()
    assert Task("paper-2", FORMULA_ANALYTIC, 0, "team", 2, 3).task_id == analytic


def test_every_preset_runs_both_layout_families_and_both_filter_objectives() -> None:
    for name in ("quick", "full"):
        preset = Preset.named(name)
        assert set(RANDOM_SCENARIOS) | set(CORRIDOR_SCENARIOS) <= set(preset.scenarios)
        labels = {m.label for m in preset.methods}
        assert {
            "formula",
            "formula-paper-objective",
            "clf-cbf-qp",
            "clf-cbf-qp-paper-objective",
        } <= labels
    random = Preset.named("random")
    assert random.scenarios == RANDOM_SCENARIOS and not random.deadlock_scenarios


def test_the_paper_objective_weighs_turning_like_braking_and_the_default_does_not() -> None:
    """The variants differ from their methods only in the filter objective's weight."""
    scenario = load_scenario("random-2", 0)
    for method in (FORMULA_PAPER_OBJECTIVE, CLF_CBF_QP_PAPER_OBJECTIVE):
        base = make_controller(method.controller, scenario.robot_params(), scenario.sim_config())
        plain = make_controller(
            method.controller, scenario.robot_params(), scenario.sim_config(), method.params
        )
        tuned, paper = base.parameters()["safety"], plain.parameters()["safety"]
        assert paper["input_weight_omega"] == 1.0
        assert tuned["input_weight_omega"] < 0.01
        assert {k: v for k, v in paper.items() if k != "input_weight_omega"} == {
            k: v for k, v in tuned.items() if k != "input_weight_omega"
        }
