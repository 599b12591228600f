"""The World and the robots as Zenoh nodes: lockstep gives the in-process run; a node that
dies mid-run is failed by the world while the others run on; nothing is left behind."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

pytest.importorskip("zenoh", reason="the Zenoh nodes need eclipse-zenoh (extra zenoh)")

from formula_mpc.controllers import make_controller
from formula_mpc.metrics import compute_metrics
from formula_mpc.nodes import launcher
from formula_mpc.nodes.keys import PREFIX
from formula_mpc.nodes.launcher import EXIT_PARTIAL, deploy, free_port
from formula_mpc.nodes.robot_node import _wait, heard_robots, run_robot
from formula_mpc.nodes.transport import Liveliness, ZenohBus, open_session, zenoh_config
from formula_mpc.nodes.world_node import messages_lost, run_world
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


def test_messages_lost_counts_every_kind_of_shortfall() -> None:
    """Sensing, inputs and broadcasts each count; a node without counters is left out."""
    complete = {
        0: {"sensing_received": 5, "published": {"input": 5, "broadcast": 5}},
        1: {
            "sensing_received": 5,
            "published": {"input": 5, "broadcast": 5},
            "received_from": {"broadcast/0": 5},
        },
    }
    sent, received = {0: 5, 1: 5}, {0: 5, 1: 5}
    assert messages_lost(sent, received, complete) == 0
    assert messages_lost({0: 7, 1: 5}, received, complete) == 2  # sensing
    assert messages_lost(sent, {0: 5, 1: 4}, complete) == 1  # an input
    short = {**complete, 1: {**complete[1], "received_from": {"broadcast/0": 2}}}
    assert messages_lost(sent, received, short) == 3  # broadcasts
    assert messages_lost({0: 5, 1: 5, 2: 9}, received, complete) == 0  # 2 sent no counts


def test_a_robot_waits_for_a_silent_teammate_until_its_deadline_only() -> None:
    """Lockstep's wait has a deadline: a teammate alive but silent does not hold it."""

    up = SimpleNamespace(gone=set())
    bus = ZenohBus(2, 1, 0.05, np.zeros((2, 4)))
    tic = time.perf_counter()
    assert not _wait(bus, up, [("state", 0, 3)], ("F0", "F1"), tic + 0.1)  # type: ignore[arg-type]
    assert 0.1 <= time.perf_counter() - tic < 1.0
    assert _wait(bus, up, [], ("F0", "F1"), tic)  # type: ignore[arg-type]


def _start(target, *args, **kwargs) -> tuple[threading.Thread, dict, list]:
    """``target(*args, **kwargs)`` in a daemon thread (a hang cannot hold pytest at exit);
    its result or exception lands in the returned dict or list."""
    result: dict[str, object] = {}
    errors: list[BaseException] = []

    def guarded() -> None:
        try:
            result["value"] = target(*args, **kwargs)
        except BaseException as exc:  # reported by the test
            errors.append(exc)

    thread = threading.Thread(target=guarded, daemon=True)
    thread.start()
    return thread, result, errors


def _run_in_threads(
    scenario_name: str,
    scenario,
    method,
    out: Path,
    stop: threading.Event,
    **world_kwargs,
) -> tuple[list, str, str]:
    """The world and every robot node, each in a daemon thread with its own session."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    run_id = f"test-{endpoint.rsplit(':', 1)[1]}"
    world = _start(
        run_world,
        scenario_name,
        out,
        run_id=run_id,
        listen=(endpoint,),
        method=method,
        ready_timeout=60.0,
        stop=stop,
        **world_kwargs,
    )
    robots = [
        _start(
            run_robot,
            scenario_name,
            name,
            run_id=run_id,
            connect=(endpoint,),
            method=method,
            ready_timeout=60.0,
        )
        for name in scenario.names()
    ]
    return [world, *robots], endpoint, run_id


def _join(nodes: list, stop: threading.Event, timeout: float = 120.0) -> None:
    """Wait for every node thread; on the way out (a failure too) stop the world, which
    ends the robots."""
    try:
        end = time.monotonic() + timeout
        for thread, _, _ in nodes:
            thread.join(timeout=max(0.0, end - time.monotonic()))
    finally:
        stop.set()
        for thread, _, _ in nodes:
            thread.join(timeout=10.0)
    errors = [exc for _, _, errs in nodes for exc in errs]
    assert not errors, errors
    assert all(not thread.is_alive() for thread, _, _ in nodes)


def test_lockstep_paper_8_over_zenoh_is_the_in_process_run(tmp_path: Path) -> None:
    """Every robot a Zenoh node with its own session (threads of one process, so that the
    test pays for one controller build): the run equals ``formula run``'s."""
    duration = 1.5
    scenario = load_scenario("paper-8", seed=0).model_copy(update={"duration": duration})
    method = make_controller("formula", scenario.robot_params(), scenario.sim_config(), {})
    out = tmp_path / "run"
    stop = threading.Event()
    nodes, _, _ = _run_in_threads(
        "paper-8", scenario, method, out, stop, controller="formula", duration=duration
    )
    _join(nodes, stop)
    assert all(result["value"] == 0 for _, result, _ in nodes[1:])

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
    assert metrics["wait_timeouts"] == 0
    nodes_json = json.loads((out / "nodes.json").read_text())
    assert set(nodes_json) == set(scenario.names()) and all(nodes_json.values())
    assert all(s["sensing_received"] == len(got.times) - 1 for s in nodes_json.values())
    assert recorded.faults is None  # the record is formula run's


def test_a_stopped_world_writes_the_steps_so_far_as_interrupted(tmp_path: Path) -> None:
    """``stop`` (what SIGTERM sets) mid-run: the world ends between two steps and writes
    them, ``run_status: interrupted``; the robots leave cleanly."""
    scenario = load_scenario("paper-4", seed=0)
    method = make_controller("clf-cbf-qp", scenario.robot_params(), scenario.sim_config(), {})
    out = tmp_path / "run"
    stop = threading.Event()
    nodes, endpoint, run_id = _run_in_threads(
        "paper-4", scenario, method, out, stop, controller="clf-cbf-qp"
    )
    inputs = []
    session = open_session(zenoh_config(connect=(endpoint,)))
    try:

        def on_input(sample) -> None:
            inputs.append(1)
            if len(inputs) >= 10 * len(scenario.names()):  # of steps 0 to 9
                stop.set()

        sub = session.declare_subscriber(f"{PREFIX}/{run_id}/robot/*/input", on_input)
        _join(nodes, stop)
        sub.undeclare()
    finally:
        session.close()
    assert all(result["value"] == 0 for _, result, _ in nodes[1:])
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["run_status"] == "interrupted"
    trajectory, _ = read_run(out)
    steps = len(trajectory.times) - 1
    assert 9 <= steps < round(scenario.duration / scenario.sim_config().dt)
    assert trajectory.states.shape[0] == steps + 1 and trajectory.inputs.shape[0] == steps


def test_sigterm_while_the_world_waits_for_its_robots_exits_cleanly(tmp_path: Path) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    run_id = f"test-{endpoint.rsplit(':', 1)[1]}"
    cmd = [sys.executable, "-m", "formula_mpc.cli", "world", "--scenario", "paper-4"]
    cmd += ["--out", str(tmp_path / "run"), "--listen", endpoint, "--run", run_id]
    world = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    session = open_session(zenoh_config(connect=(endpoint,)))
    try:
        live = Liveliness(session, f"{PREFIX}/{run_id}")
        assert live.wait(lambda: "world" in live.alive, 60.0)
        world.send_signal(signal.SIGTERM)
        _, stderr = world.communicate(timeout=30)
        live.undeclare()
    finally:
        world.kill()
        world.wait()
        session.close()
    assert world.returncode == 1
    assert "stopped before every robot node was ready; no run written" in stderr
    assert not (tmp_path / "run" / "metrics.json").exists()


def _node_processes(run_id: str) -> list[str]:
    listing = subprocess.run(
        ["ps", "-ww", "-eo", "pid,args"], capture_output=True, text=True
    ).stdout  # -ww: whole command lines, however wide
    return [line for line in listing.splitlines() if run_id in line and "formula_mpc.cli" in line]


def test_a_killed_robot_node_fails_and_the_others_stay_safe(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """paper-4, one process per robot; F1's node dies (SIGKILL) at 1 s: the world fails it
    (mode stop), F3 re-attaches, nobody collides, the launcher says so and leaves no
    process behind. The first port it picks is taken: it starts again on another."""
    taken = socket.socket()
    taken.bind(("127.0.0.1", 0))
    taken.listen()
    taken_port = taken.getsockname()[1]
    ports = iter([taken_port])
    monkeypatch.setattr(launcher, "free_port", lambda: next(ports, None) or free_port())
    try:
        result = deploy(
            "paper-4",
            tmp_path / "run",
            controller="clf-cbf-qp",
            duration=2.5,
            kill=("F1", 1.0),
            timeout=120.0,
        )
    finally:
        taken.close()
        for line in _node_processes(f"deploy-{os.getpid()}-"):
            os.kill(int(line.split()[0]), signal.SIGKILL)
    assert result.world_rc == 0, result.messages
    assert not result.run_id.endswith(f"-{taken_port}")  # started again on a new port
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
    nodes_json = json.loads((tmp_path / "run" / "nodes.json").read_text())
    assert nodes_json["F1"] is None and all(v for k, v in nodes_json.items() if k != "F1")
    assert _node_processes(result.run_id) == []


def test_ctrl_c_stops_a_deploy_and_every_node_it_started(tmp_path: Path) -> None:
    """SIGINT to ``formula deploy`` mid-run: it says so, writes the steps so far (or, if
    the robots were not all ready yet, says no run was written) and leaves no node."""
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "formula_mpc.cli", "deploy", "--scenario", "paper-4"]
    cmd += ["--out", str(out), "--controller", "clf-cbf-qp", "--realtime"]
    deploy_proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    run_prefix = f"deploy-{deploy_proc.pid}-"
    try:
        deadline = time.monotonic() + 90.0
        while time.monotonic() < deadline and not _node_processes(run_prefix):
            time.sleep(0.2)  # the launcher has started its nodes
        time.sleep(8.0)  # a real-time run of paper-4 lasts about 30 s
        deploy_proc.send_signal(signal.SIGINT)
        output, _ = deploy_proc.communicate(timeout=60)
    finally:
        deploy_proc.kill()
        deploy_proc.wait()
        leftover = _node_processes(run_prefix)
        for line in leftover:
            os.kill(int(line.split()[0]), signal.SIGKILL)
    assert leftover == []
    assert "deploy: interrupted; stopped every node" in output
    if (out / "metrics.json").exists():
        assert deploy_proc.returncode == EXIT_PARTIAL
        assert json.loads((out / "metrics.json").read_text())["run_status"] == "interrupted"
    else:
        assert deploy_proc.returncode == 1


def test_the_documented_several_machine_configurations_load() -> None:
    from formula_mpc.nodes.transport import zenoh_config

    examples = Path(__file__).parent.parent / "examples" / "zenoh"
    for name in ("world.json5", "robot.json5"):
        config = zenoh_config(examples / name)
        assert json.loads(config.get_json("mode")) == "peer"
        assert json.loads(config.get_json("scouting/multicast/enabled")) is False
