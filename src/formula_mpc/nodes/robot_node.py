"""``formula robot``: one robot's controller in its own process.

The same controller code as in-process (``act``: a batch of one). The node subscribes to
what its robot may know: its sensing (own state estimate, perceived obstacles, robots and
walls, who has failed: ``robot/<name>/sensing``, from the world), the end of the run
(``world/step``), and the broadcasts (state and plan) of the robots its observation reads
at the step: the leader and its sources, and, once a source has failed, the robots it is
re-attached to (a subscription is added when a robot is first needed, never beyond
:func:`heard_robots`). It publishes its broadcast and its input, and at the end its
counters, as a query the world answers once it has them.

Each step ``k``: on its sensing, it broadcasts its state of ``k`` with its newest plan
(that of ``k - 1`` when it kept up), waits for the states of step ``k`` and the plans of
step ``k - 1`` of the live robots it listens to (lockstep: until they are all in, at most
``lockstep_wait_s`` after the sensing came, shorter than the world's silence rule, so
that only a silent robot is failed and not the robots waiting on it; real time: at most
``wait_fraction * dt``), builds its
:class:`~formula_mpc.controllers.base.Observation` from its mailbox exactly as the world's
fault machinery does (:func:`formula_mpc.fault_injection.source_messages`), acts, and
publishes its input. A robot late for a step acts on the newest sensing when it is done,
skipping the steps it missed (the world holds its previous input for those). A robot the
world lists as failed stops publishing.
"""

from __future__ import annotations

import json
import os
import signal
import sys
import time
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from formula_mpc.controllers.base import Observation
from formula_mpc.errors import InputError
from formula_mpc.fault_injection import failed_flags, source_messages
from formula_mpc.faults import relay_sources
from formula_mpc.formation import Formation
from formula_mpc.nodes.encoding import (
    Kind,
    Message,
    MessageError,
    RunStatus,
    decode,
    input_message,
    stats_message,
)
from formula_mpc.nodes.keys import (
    PREFIX,
    WORLD_NAME,
    alive_key,
    ready_key,
    robot_key,
    step_key,
)
from formula_mpc.nodes.transport import (
    DEFAULT_ENDPOINT,
    Liveliness,
    ZenohBus,
    declare_broadcaster,
    declare_listener,
    open_session,
    percentiles,
    zenoh_config,
)

POLL_S = 0.02
"""Longest sleep between checks of the nodes' liveliness while waiting [s]."""

STATS_ACK_S = 3.0
"""Longest wait for the world's acknowledgement of the node's counters [s]."""


def heard_robots(formation: Formation | None, index: int) -> list[int]:
    """The robots robot ``index`` listens to: its sources, the leader (its formation
    frame), and every robot upstream of them in the graph (whom
    :func:`formula_mpc.faults.relay_sources` may hand it when a source fails); sorted,
    without itself. Empty for a leader or a robot outside any formation."""
    if formation is None or index == formation.leader or not formation.followers:
        return []
    found: set[int] = {formation.leader}
    queue = list(formation.sources(index))
    while queue:
        j = queue.pop()
        if j in found:
            continue
        found.add(j)
        if j != formation.leader:
            queue.extend(formation.sources(j))
    found.discard(index)
    return sorted(found)


class _Phases:
    """CPU time of this process by phase of the robot's step [s]: ``process`` the whole
    process's (Zenoh's threads and the callbacks included), ``thread`` the calling
    thread's."""

    def __init__(self) -> None:
        self.process: dict[str, float] = defaultdict(float)
        self.thread: dict[str, float] = defaultdict(float)
        self._mark = (time.process_time(), time.thread_time())

    def lap(self, phase: str) -> None:
        """Charge the CPU since the previous lap to ``phase``."""
        now = (time.process_time(), time.thread_time())
        self.process[phase] += now[0] - self._mark[0]
        self.thread[phase] += now[1] - self._mark[1]
        self._mark = now

    def per_step_ms(self, steps: int) -> dict[str, dict[str, float]]:
        """Milliseconds per step by phase, of the process and of the main thread."""
        scale = 1e3 / max(steps, 1)
        return {
            "process": {k: round(v * scale, 4) for k, v in self.process.items()},
            "thread": {k: round(v * scale, 4) for k, v in self.thread.items()},
        }


@dataclass
class _Inbox:
    """The world's messages to this robot (the newest sensing, the run's status) and the
    robot's newest plan."""

    sensing: Message | None = None
    sensed_at: float = 0.0
    """When the newest sensing arrived (:func:`time.perf_counter`) [s]."""
    plan: Any = None
    """The robot's newest plan, ``(H + 1, 4)`` (``None``: none yet)."""
    plan_step: int = -1
    """The step it was made at (``-1``: none)."""
    status: RunStatus = RunStatus.RUNNING
    refused: int = 0
    count: int = 0


def run_robot(
    scenario: str | Path,
    name: str,
    *,
    controller: str | None = None,
    params: dict[str, Any] | None = None,
    seed: int = 0,
    run_id: str = "formula",
    config: str | Path | None = None,
    listen: tuple[str, ...] = (),
    connect: tuple[str, ...] = (DEFAULT_ENDPOINT,),
    realtime: bool = False,
    wait_fraction: float = 0.25,
    lockstep_wait_s: float = 5.0,
    ready_timeout: float = 120.0,
    die_at: float | None = None,
    method: Any = None,
) -> int:
    """Run robot ``name`` of ``scenario`` until the world ends the run.

    Args:
        scenario: A registered name or a YAML path (resolved with ``seed``, as the world
            resolves it).
        name: The robot's name in the scenario.
        controller: A registered method (``None``: the scenario's recorded one, else
            ``clf-cbf-qp``, as ``formula run``).
        params: The method's parameter overrides by group.
        seed: Layout seed.
        run_id: The run's key chunk (``formula/<run>/...``).
        config: A Zenoh JSON5 configuration file.
        listen: Zenoh endpoints to listen on.
        connect: Zenoh endpoints to connect to (the world's).
        realtime: Wait at most ``wait_fraction * dt`` for teammates' messages (else until
            they are all in).
        wait_fraction: See ``realtime`` [1].
        lockstep_wait_s: In lockstep, the longest wait for teammates' messages after the
            sensing came; the robot then acts on what it has (counted in
            ``wait_timeouts``). Keep it below the world's ``input_timeout`` [s].
        ready_timeout: Longest wait for the world and the robots it listens to [s].
        die_at: Kill this process (SIGKILL) at the first step at or after this time: a
            crashed node, for tests and demonstrations [s].
        method: The controller already built (several robot nodes in one process may
            share it: a controller holds configuration only); ``None``: built here.

    Returns:
        The exit status: 0 when the world finished the run, 1 when it aborted or vanished.

    Raises:
        InputError: for an unknown robot name, or when the nodes do not come up in time.
    """
    from formula_mpc.controllers import make_controller
    from formula_mpc.run import DEFAULT_CONTROLLER
    from formula_mpc.scenarios import load_scenario
    from formula_mpc.world import robot_specs

    resolved = load_scenario(scenario, seed=seed)
    names = resolved.names()
    if name not in names:
        raise InputError(
            f"--name: no robot {name!r} in {resolved.name}; robots: {', '.join(names)}"
        )
    me = names.index(name)
    if controller is None:
        recorded = resolved.controller
        controller = recorded.name if recorded is not None else DEFAULT_CONTROLLER
    sim = resolved.sim_config()
    if method is None:
        method = make_controller(controller, resolved.robot_params(), sim, params or {})
    spec = robot_specs(resolved)[me]
    formation = resolved.formation()
    leader = formation.leader if formation is not None and formation.followers else None
    hear = heard_robots(formation, me)
    starts = resolved.start_states()
    started_wall, started_cpu = time.time(), time.process_time()

    session = open_session(zenoh_config(config, listen, connect))
    declared: list[Any] = []
    listening: dict[int, Any] = {}
    try:
        pubs = {"input": session.declare_publisher(robot_key(run_id, name, "input"))}
        pubs["broadcast"] = declare_broadcaster(session, robot_key(run_id, name, "broadcast"))
        bus = ZenohBus(len(names), me, sim.dt, starts, pubs["broadcast"].put)
        inbox = _Inbox()
        world_latency: list[float] = []

        def on_world(sample: Any) -> None:
            received = time.time()
            try:
                message = decode(sample.payload.to_bytes())
            except MessageError:
                with bus.arrived:
                    inbox.refused += 1
                return
            with bus.arrived:
                if message.kind is Kind.SENSING and message.sender == me:
                    world_latency.append(1e3 * (received - message.sent_at))
                    inbox.count += 1
                    if inbox.sensing is None or message.step > inbox.sensing.step:
                        inbox.sensing, inbox.sensed_at = message, time.perf_counter()
                        if me not in message["failed"]:
                            # Broadcast at once: the estimate is the sensor's, and the plan
                            # the newest made (of the previous step when the robot kept up).
                            bus.broadcast(
                                message.step, message["state"], inbox.plan, inbox.plan_step
                            )
                elif message.kind is Kind.STEP and message["status"] != RunStatus.RUNNING:
                    inbox.status = RunStatus(int(message["status"]))
                bus.arrived.notify_all()

        # Only the robots its observation reads now (the leader and its sources); one it
        # is re-attached to when a source fails is added then.
        def listen_to(senders: set[int]) -> None:
            for j in sorted(senders - set(listening)):
                key = robot_key(run_id, names[j], "broadcast")
                listening[j] = declare_listener(session, key, bus.on_sample)

        listen_to({j for _, j, _ in _needs(formation, me, list(spec.sources), hear, set(), 0)})
        declared.append(session.declare_subscriber(robot_key(run_id, name, "sensing"), on_world))
        declared.append(session.declare_subscriber(step_key(run_id), on_world))
        live = Liveliness(session, f"{PREFIX}/{run_id}")
        declared.append(session.liveliness().declare_token(alive_key(run_id, name)))
        wanted = {WORLD_NAME} | {names[j] for j in hear}
        if not live.wait(lambda: wanted <= live.alive, ready_timeout):
            missing = sorted(wanted - live.alive)
            raise InputError(
                f"robot {name}: nodes not up after {ready_timeout:g} s: {', '.join(missing)}"
            )
        declared.append(session.liveliness().declare_token(ready_key(run_id, name)))

        state = method.init(spec)
        act_ms: list[float] = []
        waited_ms: list[float] = []
        wait_timeouts = 0
        steps = 0
        last = -1
        phases: _Phases | None = None
        while True:
            if phases is not None:
                phases.lap("between")
            with bus.arrived:
                bus.arrived.wait_for(
                    lambda last=last: (
                        (inbox.sensing is not None and inbox.sensing.step > last)
                        or inbox.status != RunStatus.RUNNING
                        or WORLD_NAME in live.gone
                    ),
                    POLL_S * 5,
                )
                sensing, sensed_at = inbox.sensing, inbox.sensed_at
                status = inbox.status
            if status != RunStatus.RUNNING or WORLD_NAME in live.gone:
                break
            if sensing is None or sensing.step <= last:
                continue
            if phases is None:
                phases = _Phases()  # from the first step on: the steady state
            else:
                phases.lap("idle")
            k, last = sensing.step, sensing.step
            t = float(sensing["t"])
            if die_at is not None and t >= die_at:
                os.kill(os.getpid(), signal.SIGKILL)
            failed = {int(j) for j in sensing["failed"]}
            if me in failed:
                continue
            arrived = time.perf_counter()
            needs = _needs(formation, me, list(spec.sources), hear, failed, k)
            listen_to({j for _, j, _ in needs})
            # From the sensing's arrival: a robot that comes late to the newest step
            # waits no longer than one on time.
            deadline = sensed_at + (wait_fraction * sim.dt if realtime else lockstep_wait_s)
            if not _wait(bus, live, needs, names, deadline):
                wait_timeouts += 1
            waited_ms.append(1e3 * (time.perf_counter() - arrived))
            phases.lap("wait")
            bus.deliver(k)
            obs = _observation(
                bus, formation, leader, me, list(spec.sources), failed, k, starts, sensing
            )
            phases.lap("observe")
            tic = time.perf_counter()
            u, state, info = method.act(obs, state)
            control_time = time.perf_counter() - tic
            act_ms.append(1e3 * control_time)
            phases.lap("act")
            with bus.arrived:  # before the input: the world's next sensing follows it
                inbox.plan = None if info.plan is None else np.array(info.plan)
                inbox.plan_step = k
                bus.published["input"] = bus.published.get("input", 0) + 1
            pubs["input"].put(input_message(k, me, u, info, control_time))
            steps += 1
            phases.lap("publish")
        stats = {
            "node": name,
            "steps": steps,
            "cpu_s": time.process_time() - started_cpu,
            "wall_s": time.time() - started_wall,
            "act_ms": percentiles(act_ms),
            "waited_ms": percentiles(waited_ms),
            "wait_timeouts": wait_timeouts,
            "received": bus.received(),
            "received_from": bus.received_from(),
            "sensing_received": inbox.count,
            "published": dict(bus.published),
            "refused": bus.refused + inbox.refused,
            "cpu_ms_per_step": phases.per_step_ms(steps) if phases is not None else {},
            "latency_ms": {
                "sensing": [round(v, 4) for v in world_latency],
                **{
                    topic: [round(v, 4) for v in values]
                    for topic, values in bus.latencies_ms.items()
                },
            },
        }
        # A query, so that the node closes its session only once the world has the
        # counters (or has gone: no queryable left answers at once).
        replies = session.get(
            robot_key(run_id, name, "stats"),
            payload=stats_message(me, json.dumps(stats)),
            timeout=STATS_ACK_S,
        )
        if not any(reply.ok is not None for reply in replies):
            print(f"robot {name}: the world did not acknowledge the counters", file=sys.stderr)
        live.undeclare()
        return 0 if status == RunStatus.DONE else 1
    finally:
        for entity in [*declared, *listening.values()]:
            entity.undeclare()
        session.close()


def _needs(
    formation: Formation | None,
    me: int,
    sources: list[int],
    hear: list[int],
    failed: set[int],
    k: int,
) -> list[tuple[str, int, int]]:
    """``(topic, sender, step)`` the observation of step ``k`` reads: the states of ``k``
    and plans of ``k - 1`` of the live sources, the leader, and the robots a failed source
    is relayed to."""
    senders: set[int] = set()
    if hear:
        senders.add(formation.leader)  # type: ignore[union-attr]
        for j in sources:
            if j in failed:
                senders.update(relay_sources(formation, me, j, failed))  # type: ignore[arg-type]
            else:
                senders.add(j)
    senders -= failed | {me}
    needs = [("state", j, k) for j in sorted(senders)]
    if k >= 1:
        needs += [("plan", j, k - 1) for j in sorted(senders)]
    return needs


def _wait(
    bus: ZenohBus,
    live: Liveliness,
    needs: list[tuple[str, int, int]],
    names: tuple[str, ...],
    deadline: float,
) -> bool:
    """Wait until every message of ``needs`` whose sender is still up has arrived, at
    most until ``deadline`` (a :func:`time.perf_counter` time).

    Returns:
        Whether they all arrived (``False``: the deadline came first).
    """
    while True:
        pending = [n for n in needs if names[n[1]] not in live.gone]
        with bus.arrived:
            if bus.has(pending):
                return True
            timeout = min(POLL_S, deadline - time.perf_counter())
            if timeout <= 0:
                return False
            if bus.arrived.wait_for(lambda p=pending: bus.has(p), timeout):
                return True


def _observation(
    bus: ZenohBus,
    formation: Formation | None,
    leader: int | None,
    me: int,
    sources: list[int],
    failed: set[int],
    k: int,
    starts: np.ndarray,
    sensing: Message,
) -> Observation:
    """The robot's observation at step ``k``: its sensing, and its mailbox read as the
    world's fault machinery reads it (:class:`~formula_mpc.fault_injection.FaultInjector`)."""
    heading = float(starts[leader, 2]) if leader is not None else 0.0
    states, plans, ages = source_messages(bus, formation, me, sources, failed, k, starts, heading)
    frame_heading, frame_plan = None, None
    if leader is not None and me != leader:
        estimate = bus.state_estimate(me, leader, k)
        frame_heading = heading if estimate is None else float(estimate[2])
        plan = bus.plan_estimate(me, leader, k)
        frame_plan = None if plan is None else plan[:, 2].copy()
    return Observation(
        t=float(sensing["t"]),
        state=sensing["state"],
        source_states=states,
        source_plans=plans,
        obstacles=sensing["obstacles"],
        others=sensing["others"],
        others_radius=sensing["others_radius"],
        frame_heading=frame_heading,
        frame_plan=frame_plan,
        walls=sensing["walls"],
        others_share=sensing.get("others_share"),
        others_acceleration=sensing.get("others_acceleration"),
        source_ages=ages if np.any(ages) else None,
        obstacle_velocities=sensing.get("obstacle_velocities"),
        others_failed=failed_flags(sensing["others_index"], failed),
        sources_failed=failed_flags(sources, failed),
    )


__all__ = ["heard_robots", "run_robot"]
