"""Zenoh sessions, liveliness, and the robots' mailboxes over Zenoh.

:class:`ZenohBus` is the :class:`~formula_mpc.bus.MessageBus` of one receiver whose
messages travel over Zenoh: :meth:`ZenohBus.publish` puts a state or plan on the sender's
key, subscribers fill an inbox, and :meth:`ZenohBus.deliver` moves into the mailbox what
the bus's timing rule lets the receiver hear at a step (a state sent at ``k`` from ``k``
on, a plan from ``k + 1``; the newest kept). The ageing of what is handed to the controller
(:meth:`~formula_mpc.bus.MessageBus.state_estimate`,
:meth:`~formula_mpc.bus.MessageBus.plan_estimate`) is the in-process bus's, unchanged: in
lockstep every message is fresh and the robot's observation is the in-process one, bit for
bit; in real time a late message is aged as a delayed one is.

``zenoh`` is imported here, lazily, by :func:`open_session` (extra ``zenoh``).
"""

from __future__ import annotations

import contextlib
import json
import signal
import threading
import time
from collections import defaultdict
from collections.abc import Callable, Iterable, Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from formula_mpc.bus import NEVER, MessageBus
from formula_mpc.errors import InputError
from formula_mpc.nodes.encoding import (
    Kind,
    Message,
    MessageError,
    broadcast_message,
    decode,
    message_plan,
)
from formula_mpc.nodes.keys import token_name

Array = NDArray[np.float64]

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
"""Where the world listens and the robots connect without other settings."""

POLL_S = 0.02
"""Longest sleep of a wait between checks of its stop event [s]."""


@contextlib.contextmanager
def stop_on_signals(stop: threading.Event) -> Iterator[None]:
    """Within the block, SIGTERM and SIGINT set ``stop`` and do nothing else (no exception
    interrupts the code running when they come); the previous handlers are restored at the
    end. Off the main thread, where Python cannot install handlers, it changes nothing."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    signals = (signal.SIGTERM, signal.SIGINT)
    previous = {sig: signal.getsignal(sig) for sig in signals}

    def on_signal(signum: int, frame: Any) -> None:
        stop.set()

    for sig in signals:
        signal.signal(sig, on_signal)
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def wait_until(
    cond: threading.Condition,
    predicate: Callable[[], bool],
    timeout: float,
    stop: threading.Event | None = None,
) -> bool:
    """Wait on ``cond`` until ``predicate()`` (called under its lock) holds, at most
    ``timeout`` [s], ending early when ``stop`` is set (checked every :data:`POLL_S`).

    Returns:
        Whether ``predicate()`` held.
    """
    end = time.monotonic() + timeout
    with cond:
        while not predicate():
            left = end - time.monotonic()
            if left <= 0 or (stop is not None and stop.is_set()):
                return False
            cond.wait(min(left, POLL_S))
    return True


def require_zenoh() -> Any:
    """The ``zenoh`` module.

    Raises:
        InputError: (one line) when it is not installed.
    """
    try:
        import zenoh
    except ImportError:
        raise InputError(
            "the Zenoh nodes need eclipse-zenoh: pip install 'formula-mpc[zenoh]'"
        ) from None
    return zenoh


def zenoh_config(
    config_file: str | Path | None = None,
    listen: Sequence[str] = (),
    connect: Sequence[str] = (),
) -> Any:
    """A Zenoh configuration: a peer with multicast scouting off (nodes find each other
    through the endpoints and gossip), or ``config_file`` (a Zenoh JSON5 configuration,
    docs/zenoh.md); timestamping and the ``listen`` and ``connect`` endpoints are set on
    top.

    Raises:
        InputError: for a configuration file Zenoh refuses.
    """
    zenoh = require_zenoh()
    try:
        if config_file is not None:
            config = zenoh.Config.from_file(str(config_file))
        else:
            config = zenoh.Config()
            config.insert_json5("mode", '"peer"')
            config.insert_json5("scouting/multicast/enabled", "false")
        # Timestamps on: the broadcasters' caches (declare_broadcaster) need them.
        config.insert_json5(
            "timestamping/enabled", '{"router": true, "peer": true, "client": true}'
        )
        if listen:
            config.insert_json5("listen/endpoints", json.dumps(list(listen)))
        if connect:
            config.insert_json5("connect/endpoints", json.dumps(list(connect)))
    except Exception as exc:  # zenoh raises its own ZError
        raise InputError(f"zenoh configuration: {' '.join(str(exc).split())}") from None
    return config


def open_session(config: Any) -> Any:
    """An open Zenoh session (close it with ``session.close()``).

    Raises:
        InputError: when Zenoh cannot open it (an endpoint in use or unreachable).
    """
    zenoh = require_zenoh()
    zenoh.init_log_from_env_or("error")
    try:
        return zenoh.open(config)
    except Exception as exc:
        raise InputError(f"zenoh: cannot open a session: {' '.join(str(exc).split())}") from None


def declare_broadcaster(session: Any, key: str) -> Any:
    """A publisher of a robot's broadcasts that keeps its newest one, for a teammate that
    starts listening later (a robot re-attached to it when a source fails)."""
    from zenoh.ext import CacheConfig, declare_advanced_publisher

    return declare_advanced_publisher(session, key, cache=CacheConfig(max_samples=1))


def declare_listener(session: Any, key: str, callback: Callable[[Any], None]) -> Any:
    """A subscriber to a robot's broadcasts that first fetches the newest one sent (see
    :func:`declare_broadcaster`), then every later one."""
    from zenoh.ext import HistoryConfig, declare_advanced_subscriber

    return declare_advanced_subscriber(session, key, callback, history=HistoryConfig(max_samples=1))


class Liveliness:
    """Which nodes of a run are up: ``alive`` and ``ready`` tokens by name, with events.

    Args:
        session: An open Zenoh session.
        prefix: ``formula/<run>``.
    """

    def __init__(self, session: Any, prefix: str) -> None:
        self.alive: set[str] = set()
        self.ready: set[str] = set()
        self.gone: set[str] = set()
        self.changed = threading.Condition()
        self._subs = [
            session.liveliness().declare_subscriber(
                f"{prefix}/{kind}/*", self._callback(kind), history=True
            )
            for kind in ("alive", "ready")
        ]

    def _callback(self, kind: str) -> Callable[[Any], None]:
        def on_sample(sample: Any) -> None:
            name = token_name(str(sample.key_expr))
            put = str(sample.kind).endswith("PUT")
            with self.changed:
                group = self.alive if kind == "alive" else self.ready
                if put:
                    group.add(name)
                else:
                    group.discard(name)
                    if kind == "alive":
                        self.gone.add(name)
                self.changed.notify_all()

        return on_sample

    def wait(
        self, predicate: Callable[[], bool], timeout: float, stop: threading.Event | None = None
    ) -> bool:
        """Wait until ``predicate()`` (called under the lock) holds, at most ``timeout`` [s]
        or until ``stop`` is set (:func:`wait_until`)."""
        return wait_until(self.changed, predicate, timeout, stop)

    def undeclare(self) -> None:
        """Stop listening."""
        for sub in self._subs:
            sub.undeclare()


class ZenohBus(MessageBus):
    """Receiver ``receiver``'s mailbox over Zenoh (module docstring).

    A robot's broadcast of step ``k`` carries its state estimate at ``k`` and its newest
    plan (made at ``plan_step``, ``k - 1`` when it kept up): the state may be heard from
    ``k`` on, the plan from ``plan_step + 1``, as the in-process bus's separate messages.

    Args:
        n_robots: Team size ``N``.
        receiver: The robot whose mailbox this is.
        dt: Step [s].
        start_states: The team's start states, shape ``(N, 4)``: what the mailbox holds
            before anything is heard (sent at step 0, as in the in-process bus).
        put: ``put(payload_bytes)``: puts a message on this robot's broadcast key.
    """

    def __init__(
        self,
        n_robots: int,
        receiver: int,
        dt: float,
        start_states: Array,
        put: Callable[[bytes], None] | None = None,
    ) -> None:
        super().__init__(n_robots, None, dt, 0)
        self.receiver = receiver
        self.state_box[receiver] = start_states
        self.state_sent[receiver] = 0
        self._put = put
        self._inbox: dict[int, list[Message]] = defaultdict(list)
        self.arrived = threading.Condition()
        self.newest: dict[tuple[str, int], int] = {}
        self.latencies_ms: dict[str, list[float]] = defaultdict(list)
        self._heard: dict[int, int] = defaultdict(int)
        self.refused = 0
        self.published: dict[str, int] = {}

    def broadcast(self, step: int, state: Array, plan: Array | None, plan_step: int) -> None:
        """Put this robot's broadcast of ``step`` on Zenoh: its state ``(4,)`` and the plan
        ``(H + 1, 4)`` it made at ``plan_step`` (``None``: none yet)."""
        if self._put is None:
            raise RuntimeError("ZenohBus: no publisher")
        self._put(broadcast_message(step, self.receiver, state, plan, plan_step))
        with self.arrived:
            self.published["broadcast"] = self.published.get("broadcast", 0) + 1

    def on_sample(self, sample: Any) -> None:
        """Subscriber callback: a teammate's broadcast into the inbox."""
        received = time.time()
        try:
            message = decode(sample.payload.to_bytes())
        except MessageError:
            with self.arrived:
                self.refused += 1
            return
        j = message.sender
        if message.kind is not Kind.BROADCAST or not 0 <= j < self.n_robots:
            return
        with self.arrived:
            self._heard[j] += 1
            self.latencies_ms["broadcast"].append(1e3 * (received - message.sent_at))
            self._inbox[j].append(message)
            self.newest[("state", j)] = max(self.newest.get(("state", j), NEVER), message.step)
            self.newest[("plan", j)] = max(
                self.newest.get(("plan", j), NEVER), int(message["plan_step"])
            )
            self.arrived.notify_all()

    def has(self, needs: Iterable[tuple[str, int, int]]) -> bool:
        """Every ``(topic, sender, step)`` of ``needs`` (topic ``state`` or ``plan``) has
        arrived, or a later one (call under :attr:`arrived`)."""
        return all(self.newest.get((topic, j), NEVER) >= step for topic, j, step in needs)

    def deliver(self, step: int) -> None:
        """Move into the mailbox what may be heard at ``step`` (module docstring): each
        sender's newest broadcast of ``step`` or before; later ones stay in the inbox."""
        ready: list[Message] = []
        with self.arrived:
            for j, messages in self._inbox.items():
                due = [m for m in messages if m.step <= step]
                if due:
                    ready.append(max(due, key=lambda m: m.step))
                    self._inbox[j] = [m for m in messages if m.step > step]
        i = self.receiver
        for message in ready:
            j = message.sender
            if message.step > self.state_sent[i, j]:
                self.state_sent[i, j] = message.step
                self.state_box[i, j] = message["state"]
            plan_step = int(message["plan_step"])
            plan = message_plan(message)
            if plan is not None and plan_step < step and plan_step > self.plan_sent[i, j]:
                self.plan_sent[i, j] = plan_step
                self.plan_box[i, j] = plan

    def received_from(self) -> dict[str, int]:
        """Messages heard so far by ``"broadcast/<sender index>"``."""
        with self.arrived:
            return {f"broadcast/{j}": count for j, count in self._heard.items()}

    def received(self) -> int:
        """Messages heard so far."""
        with self.arrived:
            return sum(self._heard.values())


def percentiles(samples: Sequence[float]) -> dict[str, float | None]:
    """``median`` and ``p99`` of ``samples`` (``None`` where there are none)."""
    if not len(samples):
        return {"median": None, "p99": None, "n": 0}
    values = np.asarray(samples, dtype=float)
    return {
        "median": float(np.median(values)),
        "p99": float(np.percentile(values, 99)),
        "n": len(values),
    }


__all__ = [
    "DEFAULT_ENDPOINT",
    "POLL_S",
    "Liveliness",
    "ZenohBus",
    "declare_broadcaster",
    "declare_listener",
    "open_session",
    "percentiles",
    "require_zenoh",
    "stop_on_signals",
    "wait_until",
    "zenoh_config",
]
