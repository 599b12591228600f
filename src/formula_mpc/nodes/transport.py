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

import json
import threading
import time
from collections import defaultdict
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from formula_mpc.bus import NEVER, MessageBus
from formula_mpc.errors import InputError
from formula_mpc.nodes.encoding import Kind, Message, MessageError, decode, message_plan
from formula_mpc.nodes.keys import token_name

Array = NDArray[np.float64]

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
"""Where the world listens and the robots connect without other settings."""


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
    docs/zenoh.md); ``listen`` and ``connect`` endpoints are set on top.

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

    def wait(self, predicate: Callable[[], bool], timeout: float) -> bool:
        """Wait until ``predicate()`` (called under the lock) holds, at most ``timeout`` [s]."""
        with self.changed:
            return self.changed.wait_for(predicate, timeout)

    def undeclare(self) -> None:
        """Stop listening."""
        for sub in self._subs:
            sub.undeclare()


class ZenohBus(MessageBus):
    """Receiver ``receiver``'s mailbox over Zenoh (module docstring).

    Args:
        n_robots: Team size ``N``.
        receiver: The robot whose mailbox this is.
        dt: Step [s].
        start_states: The team's start states, shape ``(N, 4)``: what the mailbox holds
            before anything is heard (sent at step 0, as in the in-process bus).
        publish: ``publish(topic, sender, payload_bytes)``: puts a message on the sender's
            key of ``topic`` (``state`` or ``plan``).
    """

    def __init__(
        self,
        n_robots: int,
        receiver: int,
        dt: float,
        start_states: Array,
        publish: Callable[[str, bytes], None] | None = None,
    ) -> None:
        super().__init__(n_robots, None, dt, 0)
        self.receiver = receiver
        self.state_box[receiver] = start_states
        self.state_sent[receiver] = 0
        self._put = publish
        self._inbox: list[Message] = []
        self.arrived = threading.Condition()
        self.newest: dict[tuple[str, int], int] = {}
        self.latencies_ms: dict[str, list[float]] = defaultdict(list)
        self._steps: dict[tuple[str, int], list[int]] = defaultdict(list)
        self.refused = 0
        self.published: dict[str, int] = {}

    def publish(self, topic: str, step: int, sender: int, payload: Array | None) -> None:
        """Put ``sender``'s ``topic`` message of ``step`` on Zenoh (``payload``: the state
        ``(4,)`` or the plan ``(H + 1, 4)``, ``None``: no plan)."""
        from formula_mpc.nodes.encoding import plan_message, state_message

        if self._put is None:
            raise RuntimeError("ZenohBus: no publisher")
        data = (
            state_message(step, sender, payload)  # type: ignore[arg-type]
            if topic == "state"
            else plan_message(step, sender, payload)
        )
        self._put(topic, data)
        self.published[topic] = self.published.get(topic, 0) + 1

    def on_sample(self, sample: Any) -> None:
        """Subscriber callback: a state or plan message into the inbox."""
        received = time.time()
        try:
            message = decode(sample.payload.to_bytes())
        except MessageError:
            with self.arrived:
                self.refused += 1
            return
        if message.kind not in (Kind.STATE, Kind.PLAN) or not 0 <= message.sender < self.n_robots:
            return
        topic = "state" if message.kind is Kind.STATE else "plan"
        with self.arrived:
            self._inbox.append(message)
            key = (topic, message.sender)
            self.newest[key] = max(self.newest.get(key, NEVER), message.step)
            self._steps[key].append(message.step)
            self.latencies_ms[topic].append(1e3 * (received - message.sent_at))
            self.arrived.notify_all()

    def has(self, needs: Iterable[tuple[str, int, int]]) -> bool:
        """Every ``(topic, sender, step)`` of ``needs`` has arrived, or a later one (call
        under :attr:`arrived`)."""
        return all(self.newest.get((topic, j), NEVER) >= step for topic, j, step in needs)

    def deliver(self, step: int) -> None:
        """Move into the mailbox what may be heard at ``step`` (module docstring); later
        messages stay in the inbox."""
        with self.arrived:
            keep: list[Message] = []
            ready: list[Message] = []
            for message in self._inbox:
                first = message.step if message.kind is Kind.STATE else message.step + 1
                (ready if first <= step else keep).append(message)
            self._inbox = keep
        i = self.receiver
        for message in ready:
            j = message.sender
            if message.kind is Kind.STATE:
                if message.step > self.state_sent[i, j]:
                    self.state_sent[i, j] = message.step
                    self.state_box[i, j] = message["state"]
            elif message.step > self.plan_sent[i, j]:
                plan = message_plan(message)
                if plan is not None:
                    self.plan_sent[i, j] = message.step
                    self.plan_box[i, j] = plan

    def received_from(self) -> dict[str, int]:
        """Messages heard so far by ``"<topic>/<sender index>"``."""
        with self.arrived:
            return {f"{topic}/{j}": len(steps) for (topic, j), steps in self._steps.items()}

    def received(self) -> int:
        """Messages heard so far."""
        with self.arrived:
            return sum(len(steps) for steps in self._steps.values())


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
    "Liveliness",
    "ZenohBus",
    "open_session",
    "percentiles",
    "require_zenoh",
    "zenoh_config",
]
