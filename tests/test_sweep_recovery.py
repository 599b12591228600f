"""Sweeps that lose nothing: the folder lock, damaged runs healed, kills at random moments,
no stray files, the user's umask, and per-task time limits."""

from __future__ import annotations

import json
import os
import random
import signal
import stat
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import pytest

from formula_mpc.experiments import Preset, plan, reproduce
from formula_mpc.experiments.outdir import LOCK_FILE, FolderInUseError, locked
from formula_mpc.experiments.presets import APF, CLF_CBF_QP
from formula_mpc.experiments.reproduce import ReproduceResult
from formula_mpc.experiments.sweep import RESULT_FILE
from test_experiments import csv_without_timing

CHILD = """\
import json, os, sys
os.umask(0o022)
from formula_mpc.experiments import Preset, reproduce
reproduce(Preset.from_dict(json.loads(sys.argv[1])), sys.argv[2], workers=1,
          progress=False, figures=False)
"""


def small_preset(seeds: int = 2, duration: float = 1.0) -> Preset:
    return Preset(
        name="small",
        seeds=seeds,
        scenarios=("paper-2",),
        methods=(APF, CLF_CBF_QP),
        deadlock_scenarios=("intersection",),
        deadlock_methods=(CLF_CBF_QP,),
        duration=duration,
        plot_seed=None,
    )


def leftovers(folder: Path) -> list[str]:
    """Temporary files and the lock file anywhere under ``folder``."""
    return sorted(
        str(p.relative_to(folder))
        for p in folder.rglob("*")
        if p.name == LOCK_FILE or p.name.endswith(".tmp")
    )


def test_damaged_runs_are_rerun_reported_and_the_table_is_whole_again(tmp_path: Path) -> None:
    preset = small_preset()
    first = reproduce(preset, tmp_path, workers=1, progress=False, figures=False)
    assert first.ran == 5 and first.damaged == ()
    reference = csv_without_timing(tmp_path / "results.csv")
    runs = tmp_path / "runs" / "paper-2"
    (runs / "apf/seed-0/trajectory.csv").unlink()
    truncated = runs / "apf/seed-1/trajectory.csv"
    truncated.write_bytes(truncated.read_bytes()[: truncated.stat().st_size // 2])
    gutted = runs / "clf-cbf-qp/seed-0" / RESULT_FILE
    record = json.loads(gutted.read_text())
    record["row"] = {k: record["row"][k] for k in ("scenario", "method", "controller", "seed")}
    record["row"]["status"] = "ok"
    gutted.write_text(json.dumps(record))
    edited = runs / "clf-cbf-qp/seed-1/metrics.json"
    metrics = json.loads(edited.read_text())
    edited.write_text(json.dumps({**metrics, "collisions": metrics["collisions"] + 1}))
    # what a sweep killed while writing its table leaves behind
    (tmp_path / ".results.csv.k1b2c3d4.tmp").write_text("scenario,gro")
    (tmp_path / ".table1.md.a9z8y7x6.tmp").write_text("")

    again = reproduce(preset, tmp_path, workers=1, progress=False, figures=False)
    assert (again.ran, again.reused) == (4, 1)
    assert sorted(again.damaged) == [
        "runs/paper-2/apf/seed-0: trajectory.csv is missing",
        "runs/paper-2/apf/seed-1: trajectory.csv does not match its digest",
        "runs/paper-2/clf-cbf-qp/seed-0: result.json's safety_rate does not match metrics.json",
        "runs/paper-2/clf-cbf-qp/seed-1: result.json's collisions does not match metrics.json",
    ]
    assert csv_without_timing(tmp_path / "results.csv") == reference
    assert leftovers(tmp_path) == []
    assert json.loads((tmp_path / "sweep.json").read_text())["damaged"] == list(again.damaged)
    healed = reproduce(preset, tmp_path, workers=1, progress=False, figures=False)
    assert (healed.ran, healed.damaged) == (0, ())


def test_an_older_record_without_digests_is_checked_by_reading_its_trajectory(
    tmp_path: Path,
) -> None:
    preset = small_preset(seeds=1)
    reproduce(preset, tmp_path, workers=1, progress=False, figures=False)
    folder = tmp_path / "runs" / "paper-2" / "apf" / "seed-0"
    record = json.loads((folder / RESULT_FILE).read_text())
    del record["files"], record["max_wall_time"]
    (folder / RESULT_FILE).write_text(json.dumps({**record, "schema": 1}))
    assert reproduce(preset, tmp_path, workers=1, progress=False, figures=False).ran == 0
    (folder / RESULT_FILE).write_text(json.dumps({**record, "schema": 1}))
    lines = (folder / "trajectory.csv").read_text().splitlines(keepends=True)
    (folder / "trajectory.csv").write_text("".join(lines[:-3]))  # the last state cut off
    again = reproduce(preset, tmp_path, workers=1, progress=False, figures=False)
    assert again.damaged == (
        "runs/paper-2/apf/seed-0: trajectory.csv does not have the recorded steps",
    )


def moving_preset() -> Preset:
    """Two short APF runs among moving obstacles (their folders hold obstacles.csv)."""
    return Preset(
        name="moving",
        seeds=2,
        scenarios=("moving-crossing",),
        methods=(APF,),
        deadlock_scenarios=(),
        deadlock_methods=(),
        duration=0.5,
        plot_seed=None,
        ablation=None,
    )


def test_a_moving_run_whose_obstacles_csv_is_missing_or_damaged_is_rerun(tmp_path: Path) -> None:
    preset = moving_preset()
    first = reproduce(preset, tmp_path, workers=1, progress=False, figures=False)
    assert first.ran == 2
    runs = tmp_path / "runs" / "moving-crossing" / "apf"
    (runs / "seed-0/obstacles.csv").unlink()
    damaged = runs / "seed-1/obstacles.csv"
    damaged.write_text(damaged.read_text().replace(",0.2", ",0.3", 1))  # one radius edited
    again = reproduce(preset, tmp_path, workers=1, progress=False, figures=False)
    assert (again.ran, again.reused) == (2, 0)
    assert sorted(again.damaged) == [
        "runs/moving-crossing/apf/seed-0: obstacles.csv is missing",
        "runs/moving-crossing/apf/seed-1: obstacles.csv does not match its digest",
    ]
    assert (runs / "seed-0/obstacles.csv").is_file()
    healed = reproduce(preset, tmp_path, workers=1, progress=False, figures=False)
    assert (healed.ran, healed.damaged) == (0, ())


def test_an_older_record_of_a_moving_run_is_checked_by_reading_its_obstacles_back(
    tmp_path: Path,
) -> None:
    preset = replace(moving_preset(), seeds=1)
    reproduce(preset, tmp_path, workers=1, progress=False, figures=False)
    folder = tmp_path / "runs" / "moving-crossing" / "apf" / "seed-0"
    record = json.loads((folder / RESULT_FILE).read_text())
    del record["files"]["obstacles.csv"]  # schema 2 did not digest it
    (folder / RESULT_FILE).write_text(json.dumps({**record, "schema": 2}))
    assert reproduce(preset, tmp_path, workers=1, progress=False, figures=False).ran == 0
    (folder / RESULT_FILE).write_text(json.dumps({**record, "schema": 2}))
    lines = (folder / "obstacles.csv").read_text().splitlines(keepends=True)
    (folder / "obstacles.csv").write_text("".join(lines[:-4]))  # the last state cut off
    again = reproduce(preset, tmp_path, workers=1, progress=False, figures=False)
    assert again.damaged == (
        "runs/moving-crossing/apf/seed-0: obstacles.csv is damaged (ValueError)",
    )


def test_cli_reports_the_damaged_runs_it_reran(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    import formula_mpc.experiments as experiments
    from formula_mpc.cli import main

    damaged = ("runs/a/b/seed-0: trajectory.csv is missing", "runs/a/b/seed-1: x")

    def fake(*args: object, **kwargs: object) -> ReproduceResult:
        return ReproduceResult(
            out=tmp_path,
            plan=plan(small_preset()),
            rows=(),
            paths={},
            reused=3,
            ran=2,
            errors=0,
            elapsed_s=0.1,
            workers=1,
            damaged=damaged,
        )

    monkeypatch.setattr(experiments, "reproduce", fake)
    assert main(["reproduce", "--out", str(tmp_path), "--workers", "1", "--quiet"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert f"reran 2 damaged runs: {damaged[0]}; {damaged[1]}" in lines


def test_a_second_reproduce_is_refused_and_a_dead_holders_lock_is_not(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from formula_mpc.cli import main

    holder = subprocess.Popen(
        [
            sys.executable,
            "-c",
            "import sys, time\n"
            "from formula_mpc.experiments.outdir import locked\n"
            "with locked(sys.argv[1]):\n"
            "    print('held', flush=True)\n"
            "    time.sleep(60)\n",
            str(tmp_path),
        ],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert holder.stdout is not None and holder.stdout.readline() == "held\n"
        argv = ["reproduce", "--preset", "quick", "--out", str(tmp_path), "--workers", "1"]
        assert main([*argv, "--quiet"]) == 2
        err = capsys.readouterr().err
        assert (
            err.count("\n") == 1
            and f"in use by another `formula reproduce` (pid {holder.pid})" in err
        )
        with pytest.raises(FolderInUseError):
            reproduce(small_preset(), tmp_path, workers=1, progress=False, figures=False)
        assert not (tmp_path / "runs").exists()  # refused before any work
    finally:
        holder.send_signal(signal.SIGKILL)
        holder.wait(timeout=30)
    assert (tmp_path / LOCK_FILE).is_file()  # left by the killed holder: stale, not binding
    result = reproduce(small_preset(), tmp_path, workers=1, progress=False, figures=False)
    assert result.ran == 5 and leftovers(tmp_path) == []


def test_the_lock_is_one_holder_at_a_time_within_a_process(tmp_path: Path) -> None:
    with locked(tmp_path), pytest.raises(FolderInUseError, match="in use"), locked(tmp_path):
        pass
    with locked(tmp_path):  # released: taken again
        pass
    assert leftovers(tmp_path) == []


def test_kills_at_random_moments_then_resume_give_the_uninterrupted_table(
    tmp_path: Path,
) -> None:
    preset = small_preset(seeds=3, duration=2.0)
    reference = tmp_path / "reference"
    tic = time.monotonic()
    reproduce(preset, reference, workers=1, progress=False, figures=False)
    work = time.monotonic() - tic  # the sweep's own time, imports excluded
    out = tmp_path / "killed"
    argv = [sys.executable, "-c", CHILD, json.dumps(preset.to_dict()), str(out)]
    env = {**os.environ, "PYTHONHASHSEED": "0"}
    rng = random.Random(18)
    kills = 0
    for _ in range(3):
        child = subprocess.Popen(argv, env=env)
        try:
            deadline = time.monotonic() + 60.0
            while not (out / LOCK_FILE).exists() and child.poll() is None:  # work begins
                assert time.monotonic() < deadline, "the sweep did not start"
                time.sleep(0.002)
            time.sleep(rng.uniform(0.0, work))
            if child.poll() is None:
                child.send_signal(signal.SIGKILL)
                kills += 1
        finally:
            child.wait(timeout=30)
    assert kills >= 1
    final = subprocess.run(argv, env=env, timeout=120)
    assert final.returncode == 0
    assert csv_without_timing(out / "results.csv") == csv_without_timing(reference / "results.csv")
    assert leftovers(out) == []
    n_tasks = len(plan(preset).tasks)
    assert len(list(out.glob(f"runs/**/{RESULT_FILE}"))) == n_tasks
    # every file and folder with the mode an ordinary write gives under umask 022
    for path in out.rglob("*"):
        mode = stat.S_IMODE(path.stat().st_mode)
        assert mode == (0o755 if path.is_dir() else 0o644), (path, oct(mode))


def test_a_timed_out_task_is_recorded_and_reused_only_under_the_same_limit(
    tmp_path: Path,
) -> None:
    preset = Preset(
        name="limited",
        seeds=1,
        scenarios=("paper-2",),
        methods=(APF,),
        deadlock_scenarios=(),
        deadlock_methods=(),
        duration=1.0,
        plot_seed=None,
    )
    limited = reproduce(
        preset, tmp_path, workers=1, progress=False, figures=False, max_wall_time=1e-9
    )
    (row,) = limited.rows
    assert row["status"] == "timeout" and row["timed_out"] is True and row["steps"] == 0
    assert row["error"].startswith("timed out after 1e-09 s")
    assert (limited.timed_out, limited.errors) == (1, 1)
    assert "timed out after" in (tmp_path / "table1.md").read_text()  # under "failed"
    same = reproduce(preset, tmp_path, workers=1, progress=False, figures=False, max_wall_time=1e-9)
    assert same.ran == 0 and same.rows[0]["status"] == "timeout"
    free = reproduce(preset, tmp_path, workers=1, progress=False, figures=False)
    assert free.ran == 1 and free.rows[0]["status"] == "ok" and free.rows[0]["steps"] == 20
    # a finished run is the same whatever the limit: reused under any
    again = reproduce(
        preset, tmp_path, workers=1, progress=False, figures=False, max_wall_time=1e-9
    )
    assert again.ran == 0 and again.rows[0]["status"] == "ok"


def test_reproduce_refuses_a_time_limit_that_is_not_a_positive_time(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from formula_mpc.cli import main

    argv = ["reproduce", "--out", str(tmp_path), "--workers", "1", "--max-wall-time", "-5"]
    assert main(argv) == 2
    assert "--max-wall-time" in capsys.readouterr().err
