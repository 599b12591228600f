"""The World and the robots as Zenoh nodes: lockstep gives the in-process run; a node that
dies mid-run is failed by the world while the others run on; nothing is left behind."""

from __future__ import annotations

import json
import subprocess
import threading
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("zenoh", reason="the Zenoh nodes need eclipse-zenoh (extra zenoh)")

from formula_mpc.controllers import make_controller
from formula_mpc.metrics import compute_metrics
from formula_mpc.nodes.launcher import EXIT_PARTIAL, deploy, free_port
from formula_mpc.nodes.robot_node import heard_robots, run_robot
from formula_mpc.nodes.world_node import run_world
from formula_mpc.run_output import read_run
from formula_mpc.scenarios import load_scenario
from formula_mpc.simulate import simulate

TRANSPORT_KEYS = {"control_time_ms_median", "control_time_ms_p95"}


def test_a_follower_listens_upstream_only() -> None:
    formation = load_scenario("paper-4", seed=0).formation()
    assert heard_robots(formation, formation.leader) == []
    for i in formation.followers:
        heard = heard_robots(formation, i)
        assert formation.leader in heard and i not in heard
        assert set(formation.sources(i)) <= set(heard)


def test_lockstep_paper_8_over_zenoh_is_the_in_process_run(tmp_path: Path) -> None:
    """Every robot a Zenoh node with its own session (threads of one process, so that the
    test pays for one controller build): the run equals ``formula run``'s."""
    duration = 1.5
    scenario = load_scenario("paper-8", seed=0).model_copy(update={"duration": duration})
    method = make_controller("formula", scenario.robot_params(), scenario.sim_config(), {})
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    run_id = f"test-{endpoint.rsplit(':', 1)[1]}"
    out = tmp_path / "run"
    result: dict[str, object] = {}
    errors: list[BaseException] = []

    def guarded(key: str, target, *args, **kwargs) -> None:
        try:
            result[key] = target(*args, **kwargs)
        except BaseException as exc:  # reported below
            errors.append(exc)

    world = threading.Thread(
        target=guarded,
        args=("world", run_world, "paper-8", out),
        kwargs={
            "controller": "formula",
            "run_id": run_id,
            "listen": (endpoint,),
            "duration": duration,
            "method": method,
            "ready_timeout": 60.0,
        },
    )
    robots = [
        threading.Thread(
            target=guarded,
            args=(name, run_robot, "paper-8", name),
            kwargs={
                "run_id": run_id,
                "connect": (endpoint,),
                "method": method,
                "ready_timeout": 60.0,
            },
        )
        for name in scenario.names()
    ]
    world.start()
    for robot in robots:
        robot.start()
    for thread in [world, *robots]:
        thread.join(timeout=120)
    assert not errors, errors
    assert all(not t.is_alive() for t in [world, *robots])
    assert all(result[name] == 0 for name in scenario.names())

    expected = simulate(scenario, method)
    got, recorded = read_run(out)
    assert got.states.shape == expected.states.shape
    np.testing.assert_allclose(got.states, expected.states, rtol=0, atol=1e-12)
    np.testing.assert_allclose(got.inputs, expected.inputs, rtol=0, atol=1e-12)
    np.testing.assert_allclose(got.nominal_inputs, expected.nominal_inputs, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(got.filter_status, expected.filter_status)
    metrics = json.loads((out / "metrics.json").read_text())
    reference = compute_metrics(expected, scenario, method.parameters())
    for key, value in reference.items():
        if key not in TRANSPORT_KEYS:
            assert metrics[key] == pytest.approx(value, abs=1e-12), key
    assert metrics["clock"] == "lockstep" and metrics["run_status"] == "complete"
    assert metrics["deadline_misses"] == 0 and metrics["messages_lost"] == 0
    assert recorded.faults is None  # the record is formula run's


def _node_processes(run_id: str) -> list[str]:
    listing = subprocess.run(["ps", "-eo", "pid,args"], capture_output=True, text=True).stdout
    return [line for line in listing.splitlines() if run_id in line and "formula_mpc.cli" in line]


def test_a_killed_robot_node_fails_and_the_others_stay_safe(tmp_path: Path) -> None:
    """paper-4, one process per robot; F1's node dies (SIGKILL) at 1 s: the world fails it
    (mode stop), F3 re-attaches, nobody collides, the launcher says so and leaves no
    process behind."""
    result = deploy(
        "paper-4",
        tmp_path / "run",
        controller="clf-cbf-qp",
        duration=2.5,
        kill=("F1", 1.0),
        timeout=120.0,
    )
    assert result.world_rc == 0, result.messages
    assert result.robot_rc["F1"] == -9
    assert all(rc == 0 for name, rc in result.robot_rc.items() if name != "F1")
    assert result.exit_code == EXIT_PARTIAL
    assert any(
        "F1" in line and "SIGKILL" in line and "failed it" in line for line in result.messages
    )
    metrics = result.metrics
    assert metrics is not None and metrics["run_status"] == "partial"
    (failure,) = metrics["node_failures"]
    assert failure["robot"] == "F1" and failure["t"] == pytest.approx(1.0, abs=0.051)
    assert metrics["collisions"] == 0 and metrics["collisions_between_states"] == 0
    trajectory, recorded = read_run(tmp_path / "run")
    assert recorded.faults is not None and recorded.faults.failures[0].robot == "F1"
    f1 = recorded.names().index("F1")
    assert trajectory.states[-1, f1, 3] == pytest.approx(0.0, abs=1e-9)  # braked to a stop
    assert _node_processes(result.run_id) == []


def test_the_documented_several_machine_configurations_load() -> None:
    from formula_mpc.nodes.transport import zenoh_config

    examples = Path(__file__).parent.parent / "examples" / "zenoh"
    for name in ("world.json5", "robot.json5"):
        config = zenoh_config(examples / name)
        assert json.loads(config.get_json("mode")) == "peer"
        assert json.loads(config.get_json("scouting/multicast/enabled")) is False
