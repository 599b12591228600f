"""``formula world``: the World as a Zenoh node, in lockstep or in real time.

Each step ``k`` the node publishes every live robot's sensing (``robot/<name>/sensing``:
the sensing part of the World's observation, with the time and who has failed), collects
the robots' inputs (``robot/<name>/input``) and steps the
:class:`~formula_mpc.world.World`; ``world/step`` says when the run ends. Two clocks:

* **lockstep**: it waits for the input of every live robot, so the run is the in-process
  run (``formula run``) up to the transport, which carries floats exactly;
* **real time** at ``dt``: step ``k`` starts at ``t0 + k dt``; an input not in by
  ``t0 + (k + 1) dt`` is a deadline miss, and the robot's previous input is held (recorded
  with filter status ``NONE``).

A robot node that goes away (its liveliness token is dropped: the process died or lost
its link), or sends nothing for ``input_timeout`` seconds in lockstep, fails from that
step on with the failure model of docs/faults.md (mode ``stop``: it brakes and is
perceived as an obstacle, its followers re-attach); the run goes on, is recorded with the
failure in ``scenario.yaml``'s ``faults.failures``, and ``metrics.json`` says
``run_status: partial``. SIGTERM and SIGINT (or ``stop``) end the run between two steps:
the steps so far are written, ``run_status: interrupted``.

The run folder is ``formula run``'s, with ``nodes.json`` (every node's counters) and the
transport's keys added to ``metrics.json`` (docs/zenoh.md).
"""

from __future__ import annotations

import json
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from formula_mpc.controllers.base import StepInfo
from formula_mpc.errors import InputError
from formula_mpc.nodes.encoding import (
    Kind,
    MessageError,
    RunStatus,
    decode,
    message_input,
    sensing_message,
    step_message,
)
from formula_mpc.nodes.keys import PREFIX, WORLD_NAME, alive_key, robot_key, step_key
from formula_mpc.nodes.transport import (
    DEFAULT_ENDPOINT,
    POLL_S,
    Liveliness,
    open_session,
    percentiles,
    stop_on_signals,
    wait_until,
    zenoh_config,
)

STATS_WAIT_S = 3.0
"""Longest wait, after the run's end, for the robot nodes' counters [s]."""


@dataclass
class _Inputs:
    """Inputs by ``(robot, step)`` as they arrive, with their arrival times."""

    cond: threading.Condition = field(default_factory=threading.Condition)
    got: dict[tuple[int, int], tuple[Any, StepInfo, float, float]] = field(default_factory=dict)
    stats: dict[int, dict[str, Any]] = field(default_factory=dict)
    latency_ms: list[float] = field(default_factory=list)
    refused: int = 0
    received: dict[int, int] = field(default_factory=dict)
    sensing_sent: dict[int, int] = field(default_factory=dict)


@dataclass(frozen=True)
class WorldResult:
    """What a world node's run produced.

    Attributes:
        metrics: The contents of ``metrics.json``.
        paths: Written files by name.
        failures: Robots failed by the transport: ``{"robot", "step", "t", "reason"}``.
    """

    metrics: dict[str, Any]
    paths: dict[str, Path]
    failures: list[dict[str, Any]]


class RunStoppedError(Exception):
    """The world was stopped (``stop`` set, SIGTERM or SIGINT) before the run began:
    nothing was simulated and no run folder written."""


def run_world(
    scenario: str | Path,
    out: str | Path,
    *,
    controller: str | None = None,
    params: dict[str, Any] | None = None,
    seed: int = 0,
    run_id: str = "formula",
    config: str | Path | None = None,
    listen: tuple[str, ...] = (DEFAULT_ENDPOINT,),
    connect: tuple[str, ...] = (),
    realtime: bool = False,
    ready_timeout: float = 120.0,
    input_timeout: float = 10.0,
    duration: float | None = None,
    method: Any = None,
    stop: threading.Event | None = None,
) -> WorldResult:
    """Run the world of ``scenario`` for its robot nodes and write the run folder.

    Args:
        scenario: A registered name or a YAML path.
        out: The run folder.
        controller: The robots' method, for the record (``None``: as ``formula run``).
        params: Its parameter overrides by group (as the robots got them).
        seed: Layout seed.
        run_id: The run's key chunk.
        config: A Zenoh JSON5 configuration file.
        listen: Zenoh endpoints to listen on.
        connect: Zenoh endpoints to connect to.
        realtime: Real-time clock at ``dt`` (else lockstep).
        ready_timeout: Longest wait for every robot node to be ready [s].
        input_timeout: In lockstep, a robot silent this long fails [s].
        duration: Shorten the scenario to this many seconds (``None``: its own) [s].
        method: The controller already built (``controller`` and ``params`` are then
            only its name for the record); ``None``: built here.
        stop: Set to end the run after the step in progress: the steps so far are written
            with ``run_status: interrupted``. On the main thread SIGTERM and SIGINT set it
            (``None``: an event of its own, set by those signals only).

    Returns:
        The metrics, the written paths and the transport's failures.

    Raises:
        InputError: when the robot nodes do not come up within ``ready_timeout``.
        RunStoppedError: when ``stop`` is set before they do.
    """
    from formula_mpc.controllers import make_controller
    from formula_mpc.faults import Failure, Faults
    from formula_mpc.metrics import compute_metrics
    from formula_mpc.run import DEFAULT_CONTROLLER, warn_fallbacks
    from formula_mpc.run_output import output_dir, write_atomic, write_run
    from formula_mpc.scenarios import load_scenario
    from formula_mpc.world import World

    resolved = load_scenario(scenario, seed=seed)
    if duration is not None:
        resolved = resolved.model_copy(update={"duration": float(duration)})
    if controller is None:
        recorded = resolved.controller
        controller = recorded.name if recorded is not None else DEFAULT_CONTROLLER
    sim = resolved.sim_config()
    if method is None:
        method = make_controller(controller, resolved.robot_params(), sim, params or {})
    folder = output_dir(out)
    names = resolved.names()
    n = len(names)
    # The fault machinery is what fails a robot mid-run; an empty section changes nothing.
    world = World(
        resolved
        if resolved.faults is not None
        else resolved.model_copy(update={"faults": Faults()})
    )
    observations = world.reset()
    inputs = _Inputs()

    def on_input(sample: Any) -> None:
        received = time.time()
        try:
            message = decode(sample.payload.to_bytes())
            if message.kind is not Kind.INPUT:
                return
            entry = (*message_input(message), received)
        except MessageError:
            with inputs.cond:
                inputs.refused += 1
            return
        if not 0 <= message.sender < n:
            return
        with inputs.cond:
            inputs.got[(message.sender, message.step)] = entry
            inputs.received[message.sender] = inputs.received.get(message.sender, 0) + 1
            inputs.latency_ms.append(1e3 * (received - message.sent_at))
            inputs.cond.notify_all()

    def on_stats(query: Any) -> None:
        # A robot's counters come as a query: the reply tells it they are in.
        try:
            payload = query.payload
            message = decode(b"" if payload is None else payload.to_bytes())
            if message.kind is not Kind.STATS:
                raise MessageError(f"stats: a {message.kind.name} message")
            entry = json.loads(message["text"])
        except (MessageError, ValueError):
            with inputs.cond:
                inputs.refused += 1
        else:
            if 0 <= message.sender < n:
                with inputs.cond:
                    inputs.stats[message.sender] = entry
                    inputs.cond.notify_all()
        query.reply(query.key_expr, b"")

    stop = stop if stop is not None else threading.Event()
    started_wall, started_cpu = time.time(), time.process_time()
    failures: list[dict[str, Any]] = []
    status = "complete"
    misses = late = 0
    robot_steps = 0
    with stop_on_signals(stop):
        session = open_session(zenoh_config(config, listen, connect))
        declared: list[Any] = []
        try:
            sensing_pubs = [
                session.declare_publisher(robot_key(run_id, nm, "sensing")) for nm in names
            ]
            clock = session.declare_publisher(step_key(run_id))
            for nm in names:
                declared.append(
                    session.declare_subscriber(robot_key(run_id, nm, "input"), on_input)
                )
                declared.append(session.declare_queryable(robot_key(run_id, nm, "stats"), on_stats))
            live = Liveliness(session, f"{PREFIX}/{run_id}")
            declared.append(session.liveliness().declare_token(alive_key(run_id, WORLD_NAME)))
            if not live.wait(lambda: set(names) <= live.ready, ready_timeout, stop):
                clock.put(step_message(0, 0.0, [], RunStatus.ABORTED))
                if stop.is_set():
                    raise RunStoppedError(
                        "world: stopped before every robot node was ready; no run written"
                    )
                missing = sorted(set(names) - live.ready)
                raise InputError(
                    f"world: robot nodes not ready after {ready_timeout:g} s: {', '.join(missing)}"
                )

            def fail(i: int, k: int, reason: str) -> None:
                if i not in world.failed():
                    world.fail(i)
                    failures.append(
                        {"robot": names[i], "step": k, "t": k * sim.dt, "reason": reason}
                    )

            held = np.zeros((n, 2))
            t0 = time.monotonic() + 0.1
            t0_wall = time.time() + (t0 - time.monotonic())
            stepping_cpu = time.process_time()
            # A stop is acted on between steps only: the world is never left half-stepped.
            while not world.truncated:
                k = world.step_count
                if realtime:
                    time.sleep(max(0.0, t0 + k * sim.dt - time.monotonic()))
                if stop.is_set():
                    status = "interrupted"
                    break
                for i, nm in enumerate(names):
                    if nm in live.gone:
                        fail(i, k, "node exited")
                failed = world.failed()
                observations = world.observe()
                for i in range(n):
                    if i not in failed:
                        sensing_pubs[i].put(
                            sensing_message(
                                k, i, observations[i], world.neighbours(i), sorted(failed)
                            )
                        )
                        inputs.sensing_sent[i] = inputs.sensing_sent.get(i, 0) + 1
                deadline = t0 + (k + 1) * sim.dt if realtime else None
                got = _collect(inputs, live, names, failed, k, deadline, input_timeout, fail, stop)
                if got is None:
                    status = "interrupted"
                    break
                u = held.copy()
                infos: list[StepInfo | None] = [None] * n
                control_time = np.zeros(n)
                for i in range(n):
                    if i in failed:
                        continue
                    robot_steps += 1
                    if i in got:
                        u[i], infos[i], control_time[i] = got[i][:3]
                    elif names[i] not in live.gone:
                        misses += 1
                held = u.copy()
                _, info = world.step(u, infos, control_time)
                if info.settled:
                    break
            end = world.step_count
            stepping_cpu = time.process_time() - stepping_cpu
            clock.put(step_message(end, world.t, sorted(world.failed()), RunStatus.DONE))
            up = {i for i, nm in enumerate(names) if nm not in live.gone}
            # Bounded, and not cut short by a stop: the counters follow the run's end at once.
            wait_until(inputs.cond, lambda: up <= set(inputs.stats), STATS_WAIT_S)
            with inputs.cond:
                if realtime:
                    late = sum(
                        1
                        for i, step in inputs.got
                        if step < end and _late(inputs, i, step, t0_wall, sim.dt)
                    )
        finally:
            for entity in declared:
                entity.undeclare()
            session.close()

        record_scenario = resolved
        if failures:
            base = resolved.faults or Faults()
            extra = tuple(Failure(robot=f["robot"], at_s=f["t"], mode="stop") for f in failures)
            record_scenario = resolved.model_copy(
                update={"faults": base.model_copy(update={"failures": base.failures + extra})}
            )
            status = "partial" if status == "complete" else status
        trajectory = world.trajectory()
        parameters = method.parameters()
        metrics = compute_metrics(trajectory, record_scenario, parameters)
        warn_fallbacks(metrics)
        metrics.update(
            _transport_metrics(inputs, names, realtime, status, failures, misses, late, robot_steps)
        )
        wall = time.time() - started_wall
        metrics["node_cpu_percent"][WORLD_NAME] = 100.0 * (time.process_time() - started_cpu) / wall
        metrics["world_cpu_ms_per_step"] = 1e3 * stepping_cpu / max(world.step_count, 1)
        write_atomic(folder / "nodes.json", json.dumps(node_table(inputs, names), indent=2) + "\n")
        paths = {"nodes.json": folder / "nodes.json"}
        paths.update(
            write_run(folder, record_scenario, controller, parameters, trajectory, metrics)
        )
    return WorldResult(metrics=metrics, paths=paths, failures=failures)


def node_table(inputs: _Inputs, names: tuple[str, ...]) -> dict[str, dict[str, Any] | None]:
    """``nodes.json``: every robot node's counters by name, ``None`` for a node whose
    counters did not come (it died, or they were not in within :data:`STATS_WAIT_S` of the
    run's end)."""
    return {
        nm: (
            {k: v for k, v in inputs.stats[i].items() if k != "latency_ms"}
            if i in inputs.stats
            else None
        )
        for i, nm in enumerate(names)
    }


def _late(inputs: _Inputs, i: int, step: int, t0_wall: float, dt: float) -> bool:
    """Whether robot ``i``'s input of ``step`` arrived after its deadline, the wall-clock
    time ``t0_wall + (step + 1) dt`` [s]."""
    return inputs.got[(i, step)][3] > t0_wall + (step + 1) * dt


def _collect(
    inputs: _Inputs,
    live: Liveliness,
    names: tuple[str, ...],
    failed: set[int],
    k: int,
    deadline: float | None,
    input_timeout: float,
    fail: Any,
    stop: threading.Event,
) -> dict[int, tuple[Any, StepInfo, float, float]] | None:
    """The inputs of step ``k`` of the live robots: all of them (lockstep; a robot whose
    node goes away or stays silent for ``input_timeout`` fails), or those in by
    ``deadline`` (a :func:`time.monotonic` time); ``None`` when ``stop`` is set first."""
    waiting = {i for i in range(len(names)) if i not in failed}
    started = time.monotonic()
    while True:
        if stop.is_set():
            return None
        for i in sorted(waiting):
            if names[i] in live.gone:
                fail(i, k, "node exited")
                waiting.discard(i)
        if deadline is None and time.monotonic() - started > input_timeout:
            for i in sorted(waiting):
                if (i, k) not in inputs.got:
                    fail(i, k, f"no input for {input_timeout:g} s")
                    waiting.discard(i)
        with inputs.cond:

            def complete() -> bool:
                return all((i, k) in inputs.got for i in waiting)

            limit = POLL_S if deadline is None else min(POLL_S, deadline - time.monotonic())
            done = complete() or (limit > 0 and inputs.cond.wait_for(complete, limit))
            got = {i: inputs.got[(i, k)] for i in range(len(names)) if (i, k) in inputs.got}
        if done or (deadline is not None and time.monotonic() >= deadline):
            return got


def messages_lost(
    sensing_sent: dict[int, int],
    inputs_received: dict[int, int],
    stats: dict[int, dict[str, Any]],
) -> int:
    """Messages published and never received, over the robot nodes that reported (a node
    that died sends no counts).

    Args:
        sensing_sent: Sensing messages the world published, by robot index.
        inputs_received: Inputs the world received, by robot index.
        stats: Each reporting robot node's counters by index: ``sensing_received``,
            ``published`` (by topic: ``input``, ``broadcast``) and ``received_from``
            (``"broadcast/<sender index>"``: broadcasts heard of that sender).

    Returns:
        The sum, over sensing (world to robot), inputs (robot to world) and broadcasts
        (robot to each robot that heard its sender), of what one end sent minus what the
        other received (never negative per pair).
    """
    lost = 0
    for i, s in stats.items():
        lost += max(0, sensing_sent.get(i, 0) - int(s.get("sensing_received", 0)))
        lost += max(0, int(s.get("published", {}).get("input", 0)) - inputs_received.get(i, 0))
        for key, count in s.get("received_from", {}).items():
            topic, sender = key.split("/")
            if int(sender) in stats:
                sent = int(stats[int(sender)].get("published", {}).get(topic, 0))
                lost += max(0, sent - int(count))
    return lost


def _transport_metrics(
    inputs: _Inputs,
    names: tuple[str, ...],
    realtime: bool,
    status: str,
    failures: list[dict[str, Any]],
    misses: int,
    late: int,
    robot_steps: int,
) -> dict[str, Any]:
    """The keys the Zenoh transport adds to ``metrics.json`` (docs/zenoh.md)."""
    samples = list(inputs.latency_ms)
    cpu: dict[str, float] = {}
    cpu_per_step: dict[str, float] = {}
    for i, stats in inputs.stats.items():
        phases = stats.get("cpu_ms_per_step", {}).get("process")
        if phases:
            cpu_per_step[names[i]] = sum(phases.values())
        for values in stats.get("latency_ms", {}).values():
            samples.extend(values)
        if stats.get("wall_s"):
            cpu[names[i]] = 100.0 * float(stats["cpu_s"]) / float(stats["wall_s"])
    lost = messages_lost(inputs.sensing_sent, inputs.received, inputs.stats)
    latency = percentiles(samples)
    return {
        "transport": "zenoh",
        "clock": "realtime" if realtime else "lockstep",
        "run_status": status,
        "node_failures": failures,
        "deadline_misses": misses,
        "deadline_miss_fraction": misses / robot_steps if robot_steps else 0.0,
        "late_inputs": late,
        "wait_timeouts": sum(int(s.get("wait_timeouts", 0)) for s in inputs.stats.values()),
        "messages_lost": lost,
        "messages_refused": inputs.refused
        + sum(int(s.get("refused", 0)) for s in inputs.stats.values()),
        "latency_ms_median": latency["median"],
        "latency_ms_p99": latency["p99"],
        "latency_samples": latency["n"],
        "node_cpu_percent": cpu,
        "node_cpu_ms_per_step": cpu_per_step,
    }


__all__ = ["RunStoppedError", "WorldResult", "messages_lost", "node_table", "run_world"]
