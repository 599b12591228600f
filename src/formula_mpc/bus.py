"""The in-process message bus: broadcast states and plans, with drop and delay.

Every step ``k`` each robot that has not failed broadcasts two messages to every other
robot: its state estimate at ``k`` (topic ``state``, sent before the team acts) and the
plan it made at ``k`` (topic ``plan``, sent after). Each (message, receiver) pair is lost
with probability ``drop`` and otherwise arrives ``d`` whole steps later, ``d`` the delay
rounded to a multiple of ``dt`` (fixed, or drawn per message uniformly between the rounded
bounds). A state sent at ``k`` with no delay is heard at ``k``; a plan sent at ``k`` at
``k + 1`` at the earliest (the fault-free timing). A receiver keeps the newest message of
each sender and topic it has (an older one arriving late is discarded) with the step it
was sent at; the age is the difference to now.

What a receiver hands its controller (:meth:`MessageBus.state_estimate`,
:meth:`MessageBus.plan_estimate`) is the last message aged by its age: a state of age
``a > 0`` is read off the newest plan of the same sender at ``a`` steps (constant-velocity
extrapolation where no plan covers it), and a plan sent at ``s`` is advanced by
``k - 1 - s`` steps (:func:`formula_mpc.mpc.plans.shift_plan`), so that it reads as one
broadcast at the previous step. Without drop and delay the bus hands on exactly what was
sent. All draws come from one generator (:func:`formula_mpc.faults.fault_rng`, stream
``COMMS``).
"""

from __future__ import annotations

from collections import defaultdict

import numpy as np
from numpy.typing import NDArray

from formula_mpc.faults import COMMS, CommsFaults, fault_rng

Array = NDArray[np.float64]

NEVER = -(1 << 40)
"""Send step of a message never received."""


class MessageBus:
    """Drop, delay and the receivers' mailboxes (module docstring).

    Args:
        n_robots: Team size ``N``.
        comms: Drop and delay (``None``: neither).
        dt: Step [s].
        seed: The run's fault seed (:func:`formula_mpc.faults.fault_seed`).
    """

    def __init__(self, n_robots: int, comms: CommsFaults | None, dt: float, seed: int) -> None:
        self.n_robots = n_robots
        self.dt = dt
        self.drop = 0.0 if comms is None else comms.drop
        self.delay = (0, 0) if comms is None else comms.delay_steps(dt)
        self._rng = fault_rng(seed, COMMS)
        self._pending: dict[int, list[tuple[str, int, int, int, Array]]] = defaultdict(list)
        self.state_box = np.zeros((n_robots, n_robots, 4))
        self.state_sent = np.full((n_robots, n_robots), NEVER, dtype=np.int64)
        self.plan_box: dict[tuple[int, int], Array] = {}
        self.plan_sent = np.full((n_robots, n_robots), NEVER, dtype=np.int64)
        self.sent = 0
        self.dropped = 0

    def publish(self, topic: str, step: int, sender: int, payload: Array) -> None:
        """Broadcast ``payload`` from ``sender`` at ``step`` on ``topic`` (``state`` or
        ``plan``) to every other robot."""
        receivers = [i for i in range(self.n_robots) if i != sender]
        if not receivers:
            return
        first = step if topic == "state" else step + 1
        low, high = self.delay
        self.sent += len(receivers)
        if self.drop == 0.0 and high == low:  # nothing drawn: every message, one delay
            self._pending[first + low].extend(
                (topic, receiver, sender, step, payload) for receiver in receivers
            )
            return
        lost = self._rng.random(len(receivers)) < self.drop
        delays = self._rng.integers(low, high + 1, len(receivers)) if high > low else None
        self.dropped += int(lost.sum())
        for k, receiver in enumerate(receivers):
            if lost[k]:
                continue
            d = low if delays is None else int(delays[k])
            self._pending[first + d].append((topic, receiver, sender, step, payload))

    def deliver(self, step: int) -> None:
        """Hand the receivers every message that arrives at ``step``."""
        for topic, receiver, sender, sent, payload in self._pending.pop(step, ()):
            if topic == "state":
                if sent > self.state_sent[receiver, sender]:
                    self.state_sent[receiver, sender] = sent
                    self.state_box[receiver, sender] = payload
            elif sent > self.plan_sent[receiver, sender]:
                self.plan_sent[receiver, sender] = sent
                self.plan_box[receiver, sender] = payload

    def state_age(self, receiver: int, sender: int, step: int) -> int:
        """Steps since the newest state ``receiver`` has of ``sender`` was sent (huge when
        it has none)."""
        return int(step - self.state_sent[receiver, sender])

    def state_estimate(self, receiver: int, sender: int, step: int) -> Array | None:
        """The sender's state at ``step`` as the receiver knows it, shape ``(4,)``, or
        ``None`` when it has heard nothing (module docstring)."""
        sent = int(self.state_sent[receiver, sender])
        if sent == NEVER:
            return None
        state = self.state_box[receiver, sender]
        age = step - sent
        if age == 0:
            return state.copy()
        plan_sent = int(self.plan_sent[receiver, sender])
        if plan_sent >= sent:
            plan = self.plan_box[receiver, sender]
            ahead = step - plan_sent
            if ahead < len(plan):
                return plan[ahead].copy()
            state, age = plan[-1], ahead - len(plan) + 1
        out = np.array(state, dtype=float)
        travel = age * self.dt * out[3]
        out[0] += travel * np.cos(out[2])
        out[1] += travel * np.sin(out[2])
        return out

    def plan_estimate(self, receiver: int, sender: int, step: int) -> Array | None:
        """The sender's newest plan the receiver has, advanced to read as one broadcast at
        ``step - 1``, shape ``(H + 1, 4)``, or ``None``."""
        sent = int(self.plan_sent[receiver, sender])
        if sent == NEVER:
            return None
        plan = self.plan_box[receiver, sender]
        from formula_mpc.mpc.plans import shift_plan

        for _ in range(step - 1 - sent):
            plan = shift_plan(plan, self.dt)
        return plan


__all__ = ["NEVER", "MessageBus"]
