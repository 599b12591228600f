"""The node messages: exact round trips, one-line refusals of damaged messages, and what a
robot's mailbox over Zenoh hears when."""

from __future__ import annotations

import struct

import numpy as np
import pytest

from formula_mpc.controllers.base import Observation, StepInfo
from formula_mpc.nodes import encoding as enc
from formula_mpc.nodes.encoding import Kind, MessageError
from formula_mpc.nodes.keys import robot_key, step_key
from formula_mpc.nodes.transport import ZenohBus
from formula_mpc.safety_filter import FilterStatus


def observation(rng: np.random.Generator) -> Observation:
    return Observation(
        t=1.25,
        state=rng.normal(size=4),
        source_states=np.zeros((0, 4)),
        source_plans=None,
        obstacles=rng.normal(size=(3, 3)),
        others=rng.normal(size=(2, 4)),
        others_radius=np.full(2, 0.1),
        walls=rng.normal(size=(1, 3)),
        others_share=np.array([0.5, 1.0]),
        others_acceleration=rng.normal(size=(2, 2)),
    )


def test_a_broadcast_round_trips_bit_for_bit() -> None:
    rng = np.random.default_rng(0)
    state = rng.normal(size=4)
    state[0] = np.nextafter(1.0, 2.0)
    plan = rng.normal(size=(21, 4))
    message = enc.decode(enc.broadcast_message(7, 3, state, plan, 6))
    assert (message.kind, message.step, message.sender) == (Kind.BROADCAST, 7, 3)
    assert message["state"].tobytes() == state.tobytes() and message["plan_step"] == 6
    back = enc.message_plan(message)
    assert back is not None and back.tobytes() == plan.tobytes()
    none = enc.decode(enc.broadcast_message(0, 2, state, None, -1))
    assert enc.message_plan(none) is None and none["plan_step"] == -1


def test_sensing_round_trip() -> None:
    obs = observation(np.random.default_rng(1))
    message = enc.decode(enc.sensing_message(5, 1, obs, [4, 6], [2]))
    assert message.kind is Kind.SENSING and message["t"] == 1.25
    for name in ("state", "obstacles", "others", "others_radius", "walls", "others_share"):
        np.testing.assert_array_equal(message[name], getattr(obs, name))
    np.testing.assert_array_equal(message["others_index"], [4, 6])
    np.testing.assert_array_equal(message["failed"], [2])
    assert message.get("obstacle_velocities") is None


def test_input_round_trip() -> None:
    info = StepInfo(
        u_nominal=np.array([0.1, -0.2]),
        filter_status=FilterStatus.ACTIVE,
        extra={"clf_slack": 0.5, "solve_time_ms": 1.5},
        barrier_fallbacks=2,
    )
    u, back, control_time = enc.message_input(
        enc.decode(enc.input_message(3, 0, np.array([0.3, 0.4]), info, 0.002))
    )
    np.testing.assert_array_equal(u, [0.3, 0.4])
    assert back.filter_status is FilterStatus.ACTIVE and back.barrier_fallbacks == 2
    assert back.extra == info.extra and control_time == 0.002
    empty = StepInfo(u_nominal=np.zeros(2))
    assert (
        enc.message_input(enc.decode(enc.input_message(0, 0, np.zeros(2), empty, 0.0)))[1].extra
        == {}
    )


def test_step_and_stats_round_trip() -> None:
    message = enc.decode(enc.step_message(9, 0.45, [3, 1], enc.RunStatus.DONE))
    assert message.sender == enc.WORLD and message["status"] == enc.RunStatus.DONE
    np.testing.assert_array_equal(message["failed"], [1, 3])
    assert enc.decode(enc.stats_message(2, '{"a": 1}'))["text"] == '{"a": 1}'


@pytest.mark.parametrize(
    ("damage", "match"),
    [
        (lambda b: b[:10], "shorter than"),
        (lambda b: b"XX" + b[2:], "not a formula message"),
        (lambda b: b[:2] + bytes([9]) + b[3:], "version 9"),
        (lambda b: b[:3] + bytes([77]) + b[4:], "unknown message kind 77"),
        (lambda b: b[:-3], "truncated"),
        (lambda b: b + b"\x00", "trailing bytes"),
    ],
)
def test_damaged_messages_are_refused(damage, match: str) -> None:
    good = enc.broadcast_message(1, 0, np.arange(4.0), None, -1)
    with pytest.raises(MessageError, match=match):
        enc.decode(damage(good))


def test_a_field_of_the_wrong_shape_or_kind_is_refused() -> None:
    fields = {"state": np.zeros(4), "plan": np.zeros((0, 4)), "plan_step": -1}
    with pytest.raises(MessageError, match=r"'state' must have shape \(4,\)"):
        enc.encode(Kind.BROADCAST, 0, 0, {**fields, "state": np.zeros(3)})
    with pytest.raises(MessageError, match="is required"):
        enc.encode(Kind.BROADCAST, 0, 0, {"state": np.zeros(4)})
    with pytest.raises(MessageError, match="no field"):
        enc.encode(Kind.BROADCAST, 0, 0, {**fields, "t": 0.0})
    # a broadcast's field in a step message, on the wire
    broadcast = enc.broadcast_message(0, 0, np.zeros(4), None, -1)
    wire = broadcast[:3] + bytes([Kind.STEP]) + broadcast[4:]
    with pytest.raises(MessageError, match="step message: has no field 'state'"):
        enc.decode(wire)
    # a shape on the wire that does not match the schema
    good = enc.broadcast_message(0, 0, np.zeros(4), None, -1)
    header = struct.calcsize("<2sBBqidB") + 3
    bad = good[:header] + struct.pack("<I", 5) + good[header + 4 :]
    with pytest.raises(MessageError, match="must have shape"):
        enc.decode(bad)


def test_keys_per_robot_and_topic() -> None:
    assert robot_key("r1", "F3", "broadcast") == "formula/r1/robot/F3/broadcast"
    assert step_key("r1") == "formula/r1/world/step"
    with pytest.raises(ValueError, match="unknown topic"):
        robot_key("r1", "F3", "odometry")
    with pytest.raises(ValueError, match="not usable in a key"):
        robot_key("r/1", "F3", "broadcast")


class _Sample:
    def __init__(self, data: bytes) -> None:
        self.payload = self
        self._data = data

    def to_bytes(self) -> bytes:
        return self._data


def test_a_mailbox_hears_a_broadcast_at_its_step_and_keeps_later_ones() -> None:
    """A broadcast of step k holds the state of k (heard from k) and the plan of k - 1 (heard
    from k); one of k + 1 that came early waits for its step, and a late receiver that
    skips to the newest step takes the newest broadcast."""
    starts = np.zeros((2, 4))
    bus = ZenohBus(2, 0, 0.05, starts)
    plans = [np.full((3, 4), float(k)) for k in range(4)]
    for k in (1, 2):
        state = np.full(4, 10.0 + k)
        bus.on_sample(_Sample(enc.broadcast_message(k, 1, state, plans[k - 1], k - 1)))
    with bus.arrived:
        assert bus.has([("state", 1, 2), ("plan", 1, 1)])
        assert not bus.has([("state", 1, 3)])
    bus.deliver(1)
    np.testing.assert_array_equal(bus.state_estimate(0, 1, 1), np.full(4, 11.0))
    np.testing.assert_array_equal(bus.plan_estimate(0, 1, 1), plans[0])
    bus.on_sample(_Sample(enc.broadcast_message(3, 1, np.full(4, 13.0), plans[2], 2)))
    bus.deliver(3)
    np.testing.assert_array_equal(bus.state_estimate(0, 1, 3), np.full(4, 13.0))
    np.testing.assert_array_equal(bus.plan_estimate(0, 1, 3), plans[2])
    assert bus.received() == 3 and bus.received_from() == {"broadcast/1": 3}
