"""``formula deploy``: the world and one process per robot on this machine, then the metrics.

The launcher picks a free local port, starts ``formula world`` listening on it and one
``formula robot`` per robot connecting to it (Zenoh peers on localhost; no router), all in
one process group of their own, and waits for the world to finish. It stops every node
cleanly in every case: at the end (a node still up after ``grace_s`` gets SIGTERM, then
SIGKILL), on Ctrl-C or SIGTERM, and past the wall-clock ``timeout`` (the world gets SIGTERM
first and writes the steps so far, marked ``run_status: interrupted``). A robot node that
dies mid-run is failed by the world (docs/faults.md's failure model) while the others run
on; the launcher reports it. Each node's output goes to ``OUT/logs/<node>.log``.

Until every node is gone, SIGTERM and SIGINT only set a flag the launcher acts on, so a
second Ctrl-C does not cut the cleanup short. The port is free when picked but another
process may bind it before the world does; the world then exits with "Address already in
use" and the launcher starts every node again, once, on a new port.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from formula_mpc.nodes.transport import stop_on_signals

_THREAD_VARIABLES = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")

EXIT_PARTIAL = 3
"""Exit status of ``formula deploy`` when a node failed or the run was cut short."""


@dataclass
class DeployResult:
    """What a deployment did.

    Attributes:
        world_rc: The world node's exit status (negative: killed by that signal).
        robot_rc: Each robot node's exit status by name.
        metrics: ``metrics.json``, or ``None`` when the world wrote none.
        messages: What went wrong, one line each (empty when nothing did).
        run_id: The run's key chunk (also on every node's command line).
    """

    world_rc: int | None
    robot_rc: dict[str, int | None]
    metrics: dict[str, Any] | None
    messages: list[str] = field(default_factory=list)
    run_id: str = ""

    @property
    def exit_code(self) -> int:
        """0: a complete run; :data:`EXIT_PARTIAL`: written, but a node failed or the run
        was cut short; 1: no run written."""
        if self.metrics is None or self.world_rc != 0:
            return 1
        return (
            0
            if self.metrics.get("run_status") == "complete" and not self.messages
            else EXIT_PARTIAL
        )


def free_port() -> int:
    """A TCP port free on 127.0.0.1 now (closed again: free until another process binds it)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def _describe(rc: int | None) -> str:
    if rc is None:
        return "still running"
    if rc < 0:
        return f"killed by {signal.Signals(-rc).name}"
    return f"exit status {rc}"


def deploy(
    scenario: str | Path,
    out: str | Path,
    *,
    realtime: bool = False,
    controller: str | None = None,
    seed: int = 0,
    params: dict[str, Any] | None = None,
    duration: float | None = None,
    kill: tuple[str, float] | None = None,
    timeout: float | None = None,
    grace_s: float = 10.0,
) -> DeployResult:
    """Run ``scenario`` with one process per robot and a world process (module docstring).

    Args:
        scenario: A registered name or a YAML path.
        out: The run folder (the world's).
        realtime: The world's real-time clock (else lockstep).
        controller: The robots' method (``None``: as ``formula run``).
        seed: Layout seed.
        params: The method's parameter overrides by group.
        duration: Shorten the scenario to this many seconds [s].
        kill: ``(robot, t)``: that robot's node kills itself (SIGKILL) at time ``t`` [s]
            of the run, a crashed node.
        timeout: Wall-clock limit of the whole deployment (``None``: ``3 x duration +
            120``) [s].
        grace_s: How long nodes get to exit on their own before SIGTERM, then SIGKILL [s].

    Returns:
        The nodes' exit statuses, the metrics and what went wrong.
    """
    from formula_mpc.run_output import output_dir
    from formula_mpc.scenarios import load_scenario

    resolved = load_scenario(scenario, seed=seed)
    folder = output_dir(out)
    logs = folder / "logs"
    logs.mkdir(exist_ok=True)
    names = resolved.names()
    if kill is not None and kill[0] not in names:
        raise ValueError(f"--kill: no robot {kill[0]!r}; robots: {', '.join(names)}")
    common = ["--scenario", str(scenario), "--seed", str(seed)]
    if controller is not None:
        common += ["--controller", controller]
    if params:
        common += ["--params", json.dumps(params)]
    if realtime:
        common.append("--realtime")
    world_only = ["--out", str(folder)]
    if duration is not None:
        world_only += ["--duration", str(duration)]
    length = duration if duration is not None else resolved.duration
    limit = timeout if timeout is not None else 3.0 * length + 120.0
    procs: dict[str, subprocess.Popen[bytes]] = {}
    messages: list[str] = []
    died: dict[str, float] = {}  # robot nodes that failed while the world ran: when [s]
    stopped: set[str] = set()  # nodes still running at the end, stopped here
    stop = threading.Event()
    started = time.monotonic()
    run_id = ""
    # Every signal only sets ``stop`` until the nodes are gone: nothing interrupts the
    # cleanup, so no node outlives the launcher.
    with stop_on_signals(stop):
        try:
            for attempt in range(2):
                port = free_port()
                run_id = f"deploy-{os.getpid()}-{port}"
                _launch(procs, names, common, world_only, logs, run_id, port, kill)
                _watch(procs, names, started, limit, grace_s, stop, messages, died)
                if attempt == 0 and _lost_port_race(procs["world"], logs):
                    _stop_all(procs, set())
                    died.clear()
                    continue
                break
            deadline = time.monotonic() + grace_s
            for name in names:
                _wait(procs[name], max(0.0, deadline - time.monotonic()))
        finally:
            _stop_all(procs, stopped)
    world_rc = procs["world"].returncode if "world" in procs else None
    robot_rc = {name: procs[name].returncode for name in names if name in procs}
    metrics_path = folder / "metrics.json"
    metrics = json.loads(metrics_path.read_text()) if metrics_path.is_file() else None
    if world_rc != 0:
        messages.append(f"world node: {_describe(world_rc)} (see {logs / 'world.log'})")
    failed_at = {f["robot"]: f for f in (metrics or {}).get("node_failures", [])}
    for name, rc in robot_rc.items():
        if rc == 0:
            continue
        line = f"robot node {name}: {_describe(rc)}"
        if name in died:
            line += f" {died[name]:.1f} s after the launch"
        elif name in stopped:
            line += " (still running at the end: stopped by deploy)"
        if name in failed_at:
            f = failed_at[name]
            line += (
                f"; the world failed it at t = {f['t']:.2f} s ({f['reason']}) and the others ran on"
            )
        messages.append(line + f" (see {logs / (name + '.log')})")
    return DeployResult(world_rc, robot_rc, metrics, messages, run_id)


def _launch(
    procs: dict[str, subprocess.Popen[bytes]],
    names: tuple[str, ...],
    common: list[str],
    world_only: list[str],
    logs: Path,
    run_id: str,
    port: int,
    kill: tuple[str, float] | None,
) -> None:
    """Start the world listening on ``port`` (with its options ``world_only``), then one
    node per robot connecting to it, all in the world's process group; into ``procs`` by
    node name."""
    endpoint = f"tcp/127.0.0.1:{port}"
    base = [sys.executable, "-m", "formula_mpc.cli"]
    # One thread of linear algebra per node: the nodes are the parallelism.
    env = {**os.environ, **{k: os.environ.get(k, "1") for k in _THREAD_VARIABLES}}

    def start(name: str, cmd: list[str], group: int) -> None:
        with (logs / f"{name}.log").open("wb") as log:
            procs[name] = subprocess.Popen(
                cmd,
                env=env,
                stdout=log,
                stderr=subprocess.STDOUT,
                stdin=subprocess.DEVNULL,
                process_group=group,
            )

    common = [*common, "--run", run_id]
    start("world", [*base, "world", *common, *world_only, "--listen", endpoint], 0)
    group = procs["world"].pid
    for name in names:
        cmd = [*base, "robot", *common, "--name", name]
        cmd += ["--connect", endpoint, "--listen", "tcp/127.0.0.1:0"]
        if kill is not None and kill[0] == name:
            cmd += ["--die-at", str(kill[1])]
        start(name, cmd, group)


def _watch(
    procs: dict[str, subprocess.Popen[bytes]],
    names: tuple[str, ...],
    started: float,
    limit: float,
    grace_s: float,
    stop: threading.Event,
    messages: list[str],
    died: dict[str, float],
) -> None:
    """Wait for the world to exit; past ``limit`` seconds after ``started`` or once
    ``stop`` is set, send it SIGTERM (it writes the steps so far) and give it ``grace_s``.
    Robot nodes that exit with an error meanwhile go into ``died``."""
    world = procs["world"]
    while world.poll() is None:
        cut = None
        if stop.is_set():
            cut = "deploy: interrupted; stopped every node"
        elif time.monotonic() - started > limit:
            cut = f"deploy: timed out after {limit:g} s; stopped the run"
        if cut is not None:
            messages.append(cut)
            world.send_signal(signal.SIGTERM)
            _wait(world, grace_s)
            return
        for name in names:
            rc = procs[name].poll()
            if rc is not None and rc != 0 and name not in died:
                died[name] = time.monotonic() - started
        time.sleep(0.1)


def _lost_port_race(world: subprocess.Popen[bytes], logs: Path) -> bool:
    """Whether the world exited because another process bound its port first (between
    :func:`free_port` and the world's own bind)."""
    if world.returncode in (None, 0):
        return False
    text = (logs / "world.log").read_text(errors="replace")
    return "Address already in use" in text


def _stop_all(procs: dict[str, subprocess.Popen[bytes]], stopped: set[str]) -> None:
    """SIGTERM, then SIGKILL, to the nodes' process group until none is left; the nodes
    still running go into ``stopped``."""
    stopped.update(name for name, p in procs.items() if p.poll() is None)
    group = procs["world"].pid if "world" in procs else None
    for sig in (signal.SIGTERM, signal.SIGKILL):
        if group is None or all(p.poll() is not None for p in procs.values()):
            break
        with contextlib.suppress(ProcessLookupError):
            os.killpg(group, sig)
        for p in procs.values():
            _wait(p, 3.0)


def _wait(proc: subprocess.Popen[bytes], seconds: float) -> None:
    with contextlib.suppress(subprocess.TimeoutExpired):
        proc.wait(timeout=max(seconds, 0.01))


__all__ = ["EXIT_PARTIAL", "DeployResult", "deploy", "free_port"]
