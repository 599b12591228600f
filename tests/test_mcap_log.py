"""The MCAP log of a run: read back with ``mcap``, one pose per robot per state, the
recorded numbers, Foxglove's schema names, and the missing extra."""

from __future__ import annotations

import json
import sys
from collections import Counter, defaultdict
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from formula_mpc.cli import main
from formula_mpc.mcap_log import SCHEMAS, export_mcap, nanoseconds
from formula_mpc.metrics import recorded_deadlock_flags
from formula_mpc.run_output import read_run
from short_runs import short_run, short_scenario_file

mcap_reader = pytest.importorskip("mcap.reader")


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder = short_run(tmp_path_factory.mktemp("run"))
    export_mcap(folder)
    return folder


def _messages(path: Path) -> list[tuple[Any, Any, Any, dict[str, Any]]]:
    with open(path, "rb") as stream:
        reader = mcap_reader.make_reader(stream)
        return [
            (schema, channel, message, json.loads(message.data))
            for schema, channel, message in reader.iter_messages()
        ]


def test_log_holds_exactly_one_pose_per_robot_per_recorded_state(run_dir: Path) -> None:
    trajectory, scenario = read_run(run_dir)
    counts = Counter(channel.topic for _, channel, _, _ in _messages(run_dir / "run.mcap"))
    n_states, n_steps = len(trajectory.times), trajectory.n_steps
    expected = {"/scene": n_states}
    for name in scenario.names():
        expected[f"/robots/{name}/pose"] = n_states
        expected[f"/robots/{name}/control"] = n_steps
    assert dict(counts) == expected


def test_pose_positions_and_headings_equal_the_trajectory_states(run_dir: Path) -> None:
    trajectory, scenario = read_run(run_dir)
    poses: dict[str, list[dict[str, Any]]] = defaultdict(list)
    for _, channel, message, data in _messages(run_dir / "run.mcap"):
        if channel.topic.endswith("/pose"):
            poses[channel.topic].append(data)
            assert message.log_time == message.publish_time
    for i, name in enumerate(scenario.names()):
        got = poses[f"/robots/{name}/pose"]
        position = np.array([[p["pose"]["position"][a] for a in "xyz"] for p in got])
        q = np.array([[p["pose"]["orientation"][a] for a in "xyzw"] for p in got])
        np.testing.assert_array_equal(position[:, :2], trajectory.states[:, i, :2])
        assert (position[:, 2] == 0.0).all()
        np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-15)
        yaw = 2.0 * np.arctan2(q[:, 2], q[:, 3])
        np.testing.assert_allclose(
            np.angle(np.exp(1j * (yaw - trajectory.states[:, i, 2]))), 0.0, atol=1e-12
        )
        stamps = [p["timestamp"]["sec"] * 10**9 + p["timestamp"]["nsec"] for p in got]
        assert stamps == [nanoseconds(t) for t in trajectory.times]
        assert all(p["frame_id"] == "world" for p in got)


def test_log_times_are_the_run_time_stamps_in_nanoseconds(run_dir: Path) -> None:
    trajectory, _ = read_run(run_dir)
    times = {m.log_time for _, c, m, _ in _messages(run_dir / "run.mcap") if c.topic == "/scene"}
    assert sorted(times) == [round(t * 1e9) for t in trajectory.times]
    assert sorted(times)[1] == 50_000_000  # dt = 0.05 s


def test_control_messages_carry_the_recorded_inputs_filter_status_and_deadlock_flag(
    run_dir: Path,
) -> None:
    trajectory, scenario = read_run(run_dir)
    flags = recorded_deadlock_flags(trajectory, scenario)
    assert flags is not None  # FORMULA has a resolver
    steps = [d for _, c, _, d in _messages(run_dir / "run.mcap") if c.topic.endswith("/control")]
    for step in steps:
        k, i = step["step"], step["robot"]
        assert step["t"] == trajectory.times[k]
        assert [step["applied_input"]["a"], step["applied_input"]["omega"]] == trajectory.inputs[
            k, i
        ].tolist()
        assert [
            step["nominal_input"]["a"],
            step["nominal_input"]["omega"],
        ] == trajectory.nominal_inputs[k, i].tolist()
        assert step["filter_status"] == trajectory.filter_status[k, i]
        assert step["barrier_fallbacks"] == trajectory.fallbacks()[k, i]
        assert step["deadlock"] is bool(flags[k, i])
        assert step["state"]["v"] == trajectory.states[k, i, 3]
    assert len(steps) == trajectory.n_steps * scenario.n_robots


def test_a_method_without_a_resolver_logs_deadlock_as_null(tmp_path: Path) -> None:
    folder = short_run(tmp_path / "apf", controller="apf", duration=0.5)
    steps = [d for _, c, _, d in _messages(export_mcap(folder)) if c.topic.endswith("/control")]
    assert steps and all(step["deadlock"] is None for step in steps)
    assert {step["filter_status"] for step in steps} == {0}


def test_schemas_are_json_schemas_under_foxglove_and_project_names(run_dir: Path) -> None:
    by_topic = {}
    for schema, channel, _, _ in _messages(run_dir / "run.mcap"):
        assert channel.message_encoding == "json"
        assert schema.encoding == "jsonschema"
        assert json.loads(schema.data) == SCHEMAS[schema.name]
        by_topic[channel.topic] = schema.name
    assert by_topic["/scene"] == "foxglove.SceneUpdate"
    assert by_topic["/robots/L/pose"] == "foxglove.PoseInFrame"
    assert by_topic["/robots/L/control"] == "formula_mpc.RobotStep"
    for name, schema in SCHEMAS.items():
        assert schema["title"] == name and schema["type"] == "object"


def test_first_scene_holds_every_obstacle_and_each_scene_every_robot(run_dir: Path) -> None:
    trajectory, scenario = read_run(run_dir)
    scenes = [d for _, c, _, d in _messages(run_dir / "run.mcap") if c.topic == "/scene"]
    first = {e["id"]: e for e in scenes[0]["entities"]}
    obstacles = [
        (c["pose"]["position"]["x"], c["pose"]["position"]["y"], c["size"]["x"] / 2)
        for c in first["obstacles"]["cylinders"]
    ]
    np.testing.assert_allclose(obstacles, scenario.obstacle_array())
    for k, scene in enumerate(scenes):
        robots = {e["id"]: e for e in scene["entities"] if e["id"].startswith("robot/")}
        assert sorted(robots) == sorted(f"robot/{n}" for n in scenario.names())
        robot = robots[f"robot/{scenario.names()[1]}"]["cylinders"][0]["pose"]["position"]
        assert (robot["x"], robot["y"]) == tuple(trajectory.states[k, 1, :2])
    assert all("obstacles" not in {e["id"] for e in s["entities"]} for s in scenes[1:])


def test_log_records_the_run_as_metadata_and_attachments(run_dir: Path) -> None:
    with open(run_dir / "run.mcap", "rb") as stream:
        reader = mcap_reader.make_reader(stream)
        metadata = {m.name: m.metadata for m in reader.iter_metadata()}
        attachments = {a.name: a.data for a in reader.iter_attachments()}
    assert metadata["formula_mpc.run"]["controller"] == "formula"
    assert attachments["scenario.yaml"] == (run_dir / "scenario.yaml").read_bytes()
    assert attachments["metrics.json"] == (run_dir / "metrics.json").read_bytes()


def test_export_mcap_writes_where_out_says(run_dir: Path, tmp_path: Path) -> None:
    assert main(["export-mcap", str(run_dir), "--out", str(tmp_path / "sub" / "x.mcap")]) == 0
    assert (tmp_path / "sub" / "x.mcap").read_bytes()[:8] == b"\x89MCAP0\r\n"


def test_run_mcap_without_the_log_extra_is_one_line_exit_2_before_simulating(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    for module in [m for m in sys.modules if m == "mcap" or m.startswith("mcap.")]:
        monkeypatch.delitem(sys.modules, module)
    monkeypatch.setitem(sys.modules, "mcap", None)  # import mcap raises ImportError
    scenario = short_scenario_file(tmp_path, duration=0.5)
    out = tmp_path / "run"
    argv = ["run", "--scenario", str(scenario), "--out", str(out), "--quiet", "--mcap"]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "install formula-mpc[log]" in err
    assert not (out / "trajectory.csv").exists()
    assert main(["export-mcap", str(tmp_path)]) == 2
    assert "install formula-mpc[log]" in capsys.readouterr().err
