"""The run folder: contract files, recomputable metrics, dynamics obeyed, atomic writes."""

from __future__ import annotations

import json
import os
import re
from pathlib import Path

import numpy as np
import pytest

from formula_mpc.cli import main
from formula_mpc.dynamics import Unicycle
from formula_mpc.metrics import compute_metrics
from formula_mpc.run import run
from formula_mpc.run_output import CSV_COLUMNS, read_trajectory_csv, write_atomic
from formula_mpc.scenarios import Scenario, read_scenario_file


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("run")
    assert (
        main(
            [
                "run",
                "--scenario",
                "paper-8",
                "--controller",
                "clf-cbf-qp",
                "--seed",
                "3",
                "--out",
                str(out),
                "--quiet",
            ]
        )
        == 0
    )
    return out


def _load(run_dir: Path) -> tuple[Scenario, dict]:
    scenario = read_scenario_file(run_dir / "scenario.yaml")  # checks the record's digest
    assert scenario.controller is not None
    return scenario, scenario.controller.model_dump()


def test_run_writes_the_three_contract_files_and_two_pictures(run_dir: Path) -> None:
    for name in (
        "scenario.yaml",
        "trajectory.csv",
        "metrics.json",
        "trajectory.png",
        "formation_error.png",
    ):
        assert (run_dir / name).stat().st_size > 0, name
    header = (run_dir / "trajectory.csv").read_text().splitlines()[0].split(",")
    assert tuple(header) == CSV_COLUMNS
    metrics = json.loads((run_dir / "metrics.json").read_text())
    for key in (
        "safety_rate",
        "avg_formation_error",
        "avg_min_distance",
        "min_distance",
        "collisions",
        "goal_reached",
        "steps",
        "filter_infeasible",
        "control_time_ms_median",
    ):
        assert key in metrics
    assert not list(run_dir.glob(".*.tmp"))


def test_scenario_yaml_records_controller_and_every_parameter(run_dir: Path) -> None:
    scenario, controller = _load(run_dir)
    assert controller["name"] == "clf-cbf-qp"
    assert {"clf", "leader", "safety"} <= set(controller["params"])
    assert controller["params"]["safety"]["alpha1"] > 0
    assert scenario.seed == 3
    assert len(scenario.obstacle_array()) > 0


def test_metrics_match_an_independent_recomputation_from_the_csv(run_dir: Path) -> None:
    scenario, controller = _load(run_dir)
    stored = json.loads((run_dir / "metrics.json").read_text())
    trajectory = read_trajectory_csv(run_dir / "trajectory.csv")
    assert compute_metrics(trajectory, scenario, controller["params"]) == stored
    assert stored["barrier_kind"] == "analytic" and stored["barrier_sha256"] is None

    # Independent, loop-based recomputation of the headline metrics.
    radius = scenario.robot_params().radius
    s = scenario.sim_config().safety_distance
    obstacles = scenario.obstacle_array()
    d_min, d_robot = [], []
    for x in trajectory.states:
        d = [
            np.hypot(*(x[i, :2] - x[j, :2])) - 2 * radius
            for i in range(len(x))
            for j in range(i + 1, len(x))
        ]
        d += [
            np.hypot(*(x[i, :2] - o[:2])) - radius - o[2] for i in range(len(x)) for o in obstacles
        ]
        d_min.append(min(d))
        for i in range(len(x)):
            own = [np.hypot(*(x[i, :2] - x[j, :2])) - 2 * radius for j in range(len(x)) if j != i]
            own += [np.hypot(*(x[i, :2] - o[:2])) - radius - o[2] for o in obstacles]
            d_robot.append(min(own))
    d_min = np.array(d_min)
    assert stored["safety_rate"] == pytest.approx(np.mean(d_min >= s - 1e-9), abs=1e-12)
    assert stored["min_distance"] == pytest.approx(d_min.min(), abs=1e-12)
    assert stored["avg_min_distance"] == pytest.approx(d_min.mean(), abs=1e-12)
    assert stored["collisions"] == int(np.sum(d_min < 0))
    assert stored["steps"] == len(trajectory.states) - 1
    assert stored["filter_infeasible"] == int(np.sum(trajectory.filter_status == 3))
    assert stored["avg_min_distance_robot"] == pytest.approx(np.mean(d_robot), abs=1e-12)
    assert stored["avg_min_distance_robot"] >= stored["avg_min_distance"]
    robot_steps = len(trajectory.filter_status) * len(trajectory.states[0])
    infeasible = sum(int(s == 3) for row in trajectory.filter_status for s in row)
    assert stored["filter_infeasible_fraction"] == pytest.approx(infeasible / robot_steps)
    arrivals = stored["time_to_goal_s"]
    last = None if None in arrivals else max(arrivals)
    assert stored["mission_time_s"] == last


def test_recorded_trajectory_obeys_the_dynamics_and_every_bound(run_dir: Path) -> None:
    scenario, _ = _load(run_dir)
    trajectory = read_trajectory_csv(run_dir / "trajectory.csv")
    model = Unicycle(scenario.robot_params())
    dt = scenario.sim_config().dt
    x, u = trajectory.states, trajectory.inputs
    lower, upper = model.input_bounds(x[:-1], dt)
    assert np.all(u >= lower - 1e-12) and np.all(u <= upper + 1e-12)
    p = scenario.robot_params()
    assert np.all(x[:, :, 3] >= p.v_min - 1e-12) and np.all(x[:, :, 3] <= p.v_max + 1e-12)
    np.testing.assert_allclose(model.step(x[:-1], u, dt), x[1:], atol=1e-12)
    np.testing.assert_allclose(np.diff(trajectory.times), dt, atol=1e-12)


def test_atomic_write_leaves_the_old_file_when_interrupted(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    target = tmp_path / "metrics.json"
    write_atomic(target, "old")

    def interrupted(fd: int) -> None:
        raise KeyboardInterrupt  # killed after the bytes were written, before the rename

    monkeypatch.setattr("formula_mpc.run_output.os.fsync", interrupted)
    with pytest.raises(KeyboardInterrupt):
        write_atomic(target, "new and half-written")
    assert target.read_text() == "old"
    assert not list(tmp_path.glob(".*.tmp"))


def test_same_seed_gives_the_same_trajectory() -> None:
    a = run("paper-4", "clf-cbf-qp", seed=5).trajectory
    b = run("paper-4", "clf-cbf-qp", seed=5).trajectory
    np.testing.assert_array_equal(a.states, b.states)
    c = run("paper-4", "clf-cbf-qp", seed=6).trajectory
    assert a.states.shape != c.states.shape or not np.array_equal(a.states, c.states)


def test_cli_reports_a_bad_scenario_in_one_line_with_exit_code_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text("name: x\nrobots: 3\nbogus: 1\n")
    assert main(["run", "--scenario", str(bad), "--out", str(tmp_path / "o"), "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("formula: error:") and "\n" not in err
    assert main(["run", "--scenario", "no-such", "--out", str(tmp_path / "o")]) == 2
    assert main(["run", "--controller", "no-such", "--out", str(tmp_path / "o")]) == 2


def test_cli_reports_bad_parameters_as_input_but_a_library_bug_with_its_traceback(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    out = str(tmp_path / "o")
    bad_value = '{"safety": {"alpha1": -1.0}}'
    args = ["run", "--scenario", "head-on", "--controller", "clf-cbf-qp", "--out", out]
    assert main([*args, "--params", bad_value, "--quiet"]) == 2
    assert "parameters of 'clf-cbf-qp':" in capsys.readouterr().err
    assert main([*args, "--params", "[1]", "--quiet"]) == 2
    for wrong_type in (
        '{"safety": 1}',
        '{"safety": {"alpha1": "2"}}',
        '{"leader": {"cruise_speed": true}}',
    ):
        assert main([*args, "--params", wrong_type, "--quiet"]) == 2

    def broken_simulate(*_: object, **__: object) -> None:
        raise ValueError("an internal inconsistency")

    monkeypatch.setattr("formula_mpc.run.simulate", broken_simulate)
    with pytest.raises(ValueError, match="internal inconsistency"):
        main([*args, "--quiet"])


def test_cli_lists_scenarios_and_controllers(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["scenarios"]) == 0
    listed = capsys.readouterr().out
    for name in ("paper-2", "paper-4", "paper-8", "intersection"):
        assert name in listed
    assert main(["controllers"]) == 0
    assert "clf-cbf-qp" in capsys.readouterr().out


def test_a_run_folder_scenario_replays_the_same_run(run_dir: Path, tmp_path: Path) -> None:
    replay = run(run_dir / "scenario.yaml", out=tmp_path / "replay", plots=False)
    assert replay.controller == "clf-cbf-qp"
    original = read_trajectory_csv(run_dir / "trajectory.csv")
    np.testing.assert_array_equal(replay.trajectory.states, original.states)
    assert (tmp_path / "replay" / "scenario.yaml").read_text() == (
        run_dir / "scenario.yaml"
    ).read_text()


def test_a_truncated_csv_row_is_a_clear_error(run_dir: Path, tmp_path: Path) -> None:
    lines = (run_dir / "trajectory.csv").read_text().splitlines()
    lines[5] = ",".join(lines[5].split(",")[:9])
    damaged = tmp_path / "trajectory.csv"
    damaged.write_text("\n".join(lines) + "\n")
    with pytest.raises(ValueError, match="row 6 has 9 of 14 columns"):
        read_trajectory_csv(damaged)


def test_output_files_get_the_users_umask(run_dir: Path) -> None:
    for name in ("metrics.json", "trajectory.csv", "scenario.yaml"):
        mode = (run_dir / name).stat().st_mode & 0o777
        assert mode == 0o666 & ~_current_umask(), (name, oct(mode))


def _current_umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


@pytest.mark.parametrize("where", ["file", "under-file", "empty"])
def test_a_bad_out_folder_is_refused_before_the_run(
    tmp_path: Path,
    where: str,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    import formula_mpc.run as run_module

    def never(*args: object, **kwargs: object) -> None:
        raise AssertionError("simulated although --out is unusable")

    monkeypatch.setattr(run_module, "simulate", never)
    monkeypatch.chdir(tmp_path)
    blocker = tmp_path / "taken"
    blocker.write_text("x")
    out = {"file": str(blocker), "under-file": str(blocker / "run"), "empty": ""}[where]
    assert main(["run", "--scenario", "paper-2", "--out", out, "--quiet"]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and "--out" in lines[0]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["taken"]


SHORT_RUN = Path(__file__).parent / "data" / "short-run.yaml"


@pytest.fixture(scope="module")
def record_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A run folder of a 0.5 s CLF+CBF-QP run."""
    source = tmp_path_factory.mktemp("record") / "short.yaml"
    source.write_text(SHORT_RUN.read_text().replace("duration: 5.0", "duration: 0.5"))
    out = source.parent / "run"
    args = ["run", "--scenario", str(source), "--controller", "clf-cbf-qp", "--out", str(out)]
    assert main([*args, "--no-plots", "--quiet"]) == 0
    return out


def _replay(path: Path, out: Path, *extra: str) -> int:
    return main(
        ["run", "--scenario", str(path), "--out", str(out), "--no-plots", "--quiet", *extra]
    )


def test_a_run_record_carries_a_digest_and_replays_the_same_trajectory(
    record_dir: Path, tmp_path: Path
) -> None:
    first = (record_dir / "scenario.yaml").read_text()
    assert first.startswith("record:\n  format: formula-run/1\n")
    assert re.search(r"^  sha256: [0-9a-f]{64}$", first, re.MULTILINE)
    assert _replay(record_dir / "scenario.yaml", tmp_path / "again") == 0
    again = read_trajectory_csv(tmp_path / "again" / "trajectory.csv")
    original = read_trajectory_csv(record_dir / "trajectory.csv")
    np.testing.assert_array_equal(again.states, original.states)
    assert (tmp_path / "again" / "scenario.yaml").read_text() == first


@pytest.mark.parametrize("damage", ["value changed", "line deleted", "truncated", "no header"])
def test_an_edited_or_damaged_record_is_refused_in_one_line(
    record_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], damage: str
) -> None:
    text = (record_dir / "scenario.yaml").read_text()
    lines = text.splitlines(keepends=True)
    if damage == "value changed":
        text = text.replace("alpha1: 2.0", "alpha1: 1.5")
    elif damage == "line deleted":
        text = "".join(line for line in lines if "alpha1:" not in line)
    elif damage == "truncated":
        text = text[: len(text) * 2 // 3]
    else:
        text = "".join(lines[4:])  # the record header's four lines gone
    folder = tmp_path / "damaged"
    folder.mkdir()
    (folder / "scenario.yaml").write_text(text)
    (folder / "metrics.json").write_text("{}\n")  # a run folder
    capsys.readouterr()
    assert _replay(folder / "scenario.yaml", tmp_path / "out") == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("formula: error: scenario.yaml: ")
    assert "--allow-edited" in err or "invalid YAML" in err


def test_an_edited_record_replays_with_allow_edited_and_is_marked(
    record_dir: Path, tmp_path: Path
) -> None:
    edited = tmp_path / "edited.yaml"
    text = (record_dir / "scenario.yaml").read_text()
    edited.write_text(text.replace("alpha1: 2.0", "alpha1: 1.5"))
    with pytest.warns(UserWarning, match="edited"):
        assert _replay(edited, tmp_path / "out", "--allow-edited") == 0
    metrics = json.loads((tmp_path / "out" / "metrics.json").read_text())
    assert metrics["edited_record"] is True
    claimed = re.search(r"sha256: ([0-9a-f]{64})", text)
    assert claimed is not None
    rerecorded = (tmp_path / "out" / "scenario.yaml").read_text()
    assert f"edited_from: {claimed.group(1)}" in rerecorded
    assert read_scenario_file(tmp_path / "out" / "scenario.yaml").safety_distance > 0


def test_a_hand_written_scenario_without_a_digest_runs(tmp_path: Path) -> None:
    mine = tmp_path / "mine.yaml"
    mine.write_text(SHORT_RUN.read_text().replace("duration: 5.0", "duration: 0.2"))
    assert _replay(mine, tmp_path / "out") == 0


def test_no_deadlock_on_a_replay_keeps_the_recorded_parameters(tmp_path: Path) -> None:
    source = tmp_path / "short.yaml"
    source.write_text(SHORT_RUN.read_text().replace("duration: 5.0", "duration: 0.2"))
    first = tmp_path / "first"
    params = json.dumps({"safety": {"alpha1": 1.5}})
    args = ["--controller", "formula", "--params", params]
    assert _replay(source, first, *args) == 0
    assert _replay(first / "scenario.yaml", tmp_path / "again", "--no-deadlock") == 0
    again = read_scenario_file(tmp_path / "again" / "scenario.yaml").controller
    assert again is not None
    assert again.params["safety"]["alpha1"] == 1.5
    assert again.params["deadlock"]["enabled"] is False
