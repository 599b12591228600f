"""The messages robots and the world exchange: a compact, versioned binary encoding.

No pickle: every message is a fixed header and a list of named numeric fields, each
little-endian with its shape, checked on both sides against the schema of its kind.

Layout (all little-endian)::

    header   magic "FM" (2 bytes), version (u8), kind (u8), step (i64), sender (i32),
             sent_at (f64, wall-clock seconds of the sender), field count (u8)
    field    id (u8), dtype (u8: 0 float64, 1 int64, 2 UTF-8 text), ndim (u8),
             shape (u32 x ndim), then the data (C order; text: its bytes)

``sender`` is the robot's index in the scenario (``-1``: the world). Floats travel as
their IEEE-754 bits, so a state or plan arrives exactly as sent (the lockstep clock relies
on it). A reader refuses, with a :class:`MessageError` naming the kind and the field, a
message with another magic or version, an unknown kind or field, a field the kind does
not have or lacks, a wrong dtype or shape, a truncated message and trailing bytes.
Versions are not mixed: a change of layout or schema increments :data:`VERSION`.
"""

from __future__ import annotations

import math
import struct
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from enum import IntEnum
from typing import Any

import numpy as np
from numpy.typing import NDArray

from formula_mpc.controllers.base import Observation, StepInfo
from formula_mpc.safety_filter import FilterStatus

Array = NDArray[np.float64]

MAGIC = b"FM"
"""First two bytes of every message."""
VERSION = 2
"""Version of the layout and the schemas; a reader takes its own version only."""
WORLD = -1
"""``sender`` of the world's messages."""
MAX_MESSAGE_BYTES = 16 << 20
"""Largest message accepted [bytes]."""
MAX_NDIM = 3
"""Most dimensions of one field."""

_HEADER = struct.Struct("<2sBBqidB")
_FIELD = struct.Struct("<BBB")
_DTYPES = {0: np.dtype("<f8"), 1: np.dtype("<i8")}
_TEXT = 2


class MessageError(ValueError):
    """A message that cannot be read: damaged, of another version, or not ours."""


class Kind(IntEnum):
    """What a message carries (the topic of its key, :mod:`formula_mpc.nodes.keys`)."""

    BROADCAST = 1
    """What a robot tells its teammates at ``step``: its state estimate ``state (4,)`` at
    ``step`` and its newest plan ``plan (H + 1, 4)`` (``(0, 4)``: none), made at step
    ``plan_step ()``. (Kind 2 is unused: version 1's separate plan message.)"""
    SENSING = 3
    """What the world lets robot ``sender`` perceive at ``step`` (its own state, the
    obstacles, robots and walls within range, who has failed)."""
    INPUT = 4
    """A robot's input for ``step`` and its controller's diagnostics."""
    STEP = 5
    """The end of the run: ``t``, who has failed, ``status`` (:class:`RunStatus`)."""
    STATS = 6
    """A node's counters at the end of a run, as JSON ``text``."""


class RunStatus(IntEnum):
    """``status`` of a :attr:`Kind.STEP` message."""

    RUNNING = 0
    DONE = 1
    ABORTED = 2


# name -> (dtype code, shape; None: any length, required)
_Spec = tuple[int, tuple[int | None, ...], bool]
_F, _I = 0, 1
SCHEMAS: dict[Kind, dict[str, _Spec]] = {
    Kind.BROADCAST: {
        "state": (_F, (4,), True),
        "plan": (_F, (None, 4), True),
        "plan_step": (_I, (), True),
    },
    Kind.SENSING: {
        "t": (_F, (), True),
        "state": (_F, (4,), True),
        "obstacles": (_F, (None, 3), True),
        "obstacle_velocities": (_F, (None, 2), False),
        "others": (_F, (None, 4), True),
        "others_index": (_I, (None,), True),
        "others_radius": (_F, (None,), True),
        "others_share": (_F, (None,), False),
        "others_acceleration": (_F, (None, 2), False),
        "walls": (_F, (None, 3), True),
        "failed": (_I, (None,), True),
    },
    Kind.INPUT: {
        "u": (_F, (2,), True),
        "u_nominal": (_F, (2,), True),
        "filter_status": (_I, (), True),
        "barrier_fallbacks": (_I, (), True),
        "control_time": (_F, (), True),
        "extra_names": (_TEXT, (), True),
        "extra_values": (_F, (None,), True),
    },
    Kind.STEP: {
        "t": (_F, (), True),
        "failed": (_I, (None,), True),
        "status": (_I, (), True),
    },
    Kind.STATS: {"text": (_TEXT, (), True)},
}
FIELDS: tuple[str, ...] = tuple(sorted({name for schema in SCHEMAS.values() for name in schema}))
"""Every field name; a field's id on the wire is its index here plus one."""
_FIELD_ID = {name: k + 1 for k, name in enumerate(FIELDS)}


@dataclass(frozen=True)
class Message:
    """One decoded message.

    Attributes:
        kind: What it carries.
        step: The world step it belongs to.
        sender: The sending robot's index, or :data:`WORLD`.
        sent_at: The sender's wall clock when it was encoded [s] (``time.time()``).
        fields: Its fields by name: float64 or int64 arrays, or ``str`` for text.
    """

    kind: Kind
    step: int
    sender: int
    sent_at: float
    fields: Mapping[str, Any]

    def __getitem__(self, name: str) -> Any:
        return self.fields[name]

    def get(self, name: str) -> Any:
        """A field, or ``None`` where an optional one is absent."""
        return self.fields.get(name)


def _check_shape(kind: Kind, name: str, want: tuple[int | None, ...], got: tuple[int, ...]) -> None:
    if len(want) != len(got) or any(
        w is not None and w != g for w, g in zip(want, got, strict=True)
    ):
        shown = str(tuple("n" if w is None else w for w in want)).replace("'", "")
        raise MessageError(
            f"{kind.name.lower()} message: field {name!r} must have shape {shown}, got {got}"
        )


def encode(
    kind: Kind,
    step: int,
    sender: int,
    fields: Mapping[str, Any],
    sent_at: float | None = None,
) -> bytes:
    """A message as bytes (module docstring).

    Args:
        kind: What it carries.
        step: The world step.
        sender: The robot's index, or :data:`WORLD`.
        fields: Every required field of the kind (and any optional one), arrays or
            numbers (text fields: ``str``); ``None`` leaves an optional field out.
        sent_at: Wall-clock time to stamp [s]; ``None``: now.

    Raises:
        MessageError: for a field the kind lacks or needs, or of the wrong shape.
    """
    kind = Kind(kind)
    schema = SCHEMAS[kind]
    unknown = sorted(set(fields) - set(schema))
    if unknown:
        raise MessageError(f"{kind.name.lower()} message: no field(s) {unknown}")
    parts: list[bytes] = []
    count = 0
    for name, (code, shape, required) in schema.items():
        value = fields.get(name)
        if value is None:
            if required:
                raise MessageError(f"{kind.name.lower()} message: field {name!r} is required")
            continue
        count += 1
        if code == _TEXT:
            data = str(value).encode("utf-8")
            parts.append(_FIELD.pack(_FIELD_ID[name], code, 1) + struct.pack("<I", len(data)))
            parts.append(data)
            continue
        array = np.asarray(value, dtype=_DTYPES[code])
        _check_shape(kind, name, shape, array.shape)
        parts.append(_FIELD.pack(_FIELD_ID[name], code, array.ndim))
        parts.append(struct.pack(f"<{array.ndim}I", *array.shape))
        parts.append(array.tobytes())
    stamp = time.time() if sent_at is None else float(sent_at)
    header = _HEADER.pack(MAGIC, VERSION, int(kind), int(step), int(sender), stamp, count)
    return header + b"".join(parts)


def decode(data: bytes | bytearray | memoryview) -> Message:
    """Read a message (module docstring).

    Raises:
        MessageError: for anything but a complete, valid message of this version.
    """
    buf = memoryview(bytes(data))
    if len(buf) > MAX_MESSAGE_BYTES:
        raise MessageError(f"message of {len(buf)} bytes exceeds {MAX_MESSAGE_BYTES}")
    if len(buf) < _HEADER.size:
        raise MessageError(
            f"message of {len(buf)} bytes is shorter than its {_HEADER.size}-byte header"
        )
    magic, version, kind_code, step, sender, sent_at, count = _HEADER.unpack_from(buf)
    if magic != MAGIC:
        raise MessageError(f"not a formula message (magic {bytes(magic)!r}, expected {MAGIC!r})")
    if version != VERSION:
        raise MessageError(f"message version {version}; this build reads version {VERSION} only")
    try:
        kind = Kind(kind_code)
    except ValueError:
        raise MessageError(f"unknown message kind {kind_code}") from None
    label = f"{kind.name.lower()} message"
    if not math.isfinite(sent_at):
        raise MessageError(f"{label}: sent_at is not finite")
    schema = SCHEMAS[kind]
    offset = _HEADER.size
    fields: dict[str, Any] = {}

    def take(size: int, what: str) -> memoryview:
        nonlocal offset
        if offset + size > len(buf):
            raise MessageError(
                f"{label}: truncated in {what} (needs {size} bytes at byte {offset}, "
                f"{len(buf) - offset} left)"
            )
        out = buf[offset : offset + size]
        offset += size
        return out

    for _ in range(count):
        field_id, code, ndim = _FIELD.unpack(take(_FIELD.size, "a field header"))
        if not 1 <= field_id <= len(FIELDS):
            raise MessageError(f"{label}: unknown field id {field_id}")
        name = FIELDS[field_id - 1]
        if name not in schema:
            raise MessageError(f"{label}: has no field {name!r}")
        if name in fields:
            raise MessageError(f"{label}: field {name!r} appears twice")
        want_code, shape, _ = schema[name]
        if code != want_code:
            raise MessageError(
                f"{label}: field {name!r} has dtype code {code}, expected {want_code}"
            )
        if code == _TEXT:
            if ndim != 1:
                raise MessageError(f"{label}: text field {name!r} with ndim {ndim}")
            (size,) = struct.unpack("<I", take(4, name))
            try:
                fields[name] = bytes(take(size, name)).decode("utf-8")
            except UnicodeDecodeError:
                raise MessageError(f"{label}: field {name!r} is not UTF-8") from None
            continue
        if ndim > MAX_NDIM:
            raise MessageError(f"{label}: field {name!r} has {ndim} dimensions")
        dims = struct.unpack(f"<{ndim}I", take(4 * ndim, name))
        _check_shape(kind, name, shape, dims)
        dtype = _DTYPES[code]
        raw = take(int(np.prod(dims, dtype=np.int64)) * dtype.itemsize, name)
        fields[name] = np.frombuffer(raw, dtype=dtype).reshape(dims).astype(dtype.newbyteorder("="))
    if offset != len(buf):
        raise MessageError(f"{label}: {len(buf) - offset} trailing bytes")
    missing = [name for name, (_, _, required) in schema.items() if required and name not in fields]
    if missing:
        raise MessageError(f"{label}: missing field(s) {missing}")
    return Message(kind, int(step), int(sender), float(sent_at), fields)


# -- the messages of the world loop ---------------------------------------------------


def broadcast_message(
    step: int, sender: int, state: Array, plan: Array | None, plan_step: int
) -> bytes:
    """Robot ``sender``'s broadcast at ``step``: its state estimate, shape ``(4,)``, and the
    plan it made at ``plan_step``, shape ``(H + 1, 4)`` (``None``: none yet)."""
    return encode(
        Kind.BROADCAST,
        step,
        sender,
        {
            "state": state,
            "plan": np.zeros((0, 4)) if plan is None else plan,
            "plan_step": int(plan_step),
        },
    )


def message_plan(message: Message) -> Array | None:
    """The plan of a :attr:`Kind.BROADCAST` message, or ``None`` for "no plan"."""
    plan = message["plan"]
    return None if len(plan) == 0 else plan


def sensing_message(
    step: int, receiver: int, obs: Observation, others_index: Sequence[int], failed: Sequence[int]
) -> bytes:
    """What robot ``receiver`` perceives at ``step``: the sensing part of the world's
    observation (the messages it hears come from its teammates, not from the world).

    Args:
        step: The world step.
        receiver: The robot's index.
        obs: The world's observation of it.
        others_index: Indices of the perceived robots, in ``obs.others``' order, ``(q,)``.
        failed: Indices of the robots failed at ``step``.
    """
    return encode(
        Kind.SENSING,
        step,
        receiver,
        {
            "t": obs.t,
            "state": obs.state,
            "obstacles": np.asarray(obs.obstacles, dtype=float).reshape(-1, 3),
            "obstacle_velocities": obs.obstacle_velocities,
            "others": np.asarray(obs.others, dtype=float).reshape(-1, 4),
            "others_index": np.asarray(others_index, dtype=np.int64).reshape(-1),
            "others_radius": np.asarray(obs.others_radius, dtype=float).reshape(-1),
            "others_share": obs.others_share,
            "others_acceleration": obs.others_acceleration,
            "walls": np.asarray(obs.walls, dtype=float).reshape(-1, 3),
            "failed": np.asarray(sorted(failed), dtype=np.int64),
        },
    )


def input_message(step: int, sender: int, u: Array, info: StepInfo, control_time: float) -> bytes:
    """Robot ``sender``'s input ``[a, omega]`` for ``step`` and its controller's
    :class:`StepInfo` (the plan travels on its own topic)."""
    names = sorted(info.extra)
    if any("\n" in name for name in names):
        raise MessageError("input message: a diagnostic's name contains a newline")
    return encode(
        Kind.INPUT,
        step,
        sender,
        {
            "u": np.asarray(u, dtype=float).reshape(2),
            "u_nominal": np.asarray(info.u_nominal, dtype=float).reshape(2),
            "filter_status": int(info.filter_status),
            "barrier_fallbacks": int(info.barrier_fallbacks),
            "control_time": float(control_time),
            "extra_names": "\n".join(names),
            "extra_values": np.array([float(info.extra[k]) for k in names], dtype=float),
        },
    )


def message_input(message: Message) -> tuple[Array, StepInfo, float]:
    """``(u (2,), info, control_time [s])`` of a :attr:`Kind.INPUT` message.

    Raises:
        MessageError: for an unknown filter status or diagnostics that do not pair up.
    """
    text = message["extra_names"]
    names = text.split("\n") if text else []
    values = message["extra_values"]
    if len(names) != len(values):
        raise MessageError(f"input message: {len(names)} diagnostic names for {len(values)} values")
    try:
        status = FilterStatus(int(message["filter_status"]))
    except ValueError:
        raise MessageError(
            f"input message: unknown filter status {int(message['filter_status'])}"
        ) from None
    info = StepInfo(
        u_nominal=message["u_nominal"].copy(),
        filter_status=status,
        extra={name: float(v) for name, v in zip(names, values, strict=True)},
        barrier_fallbacks=int(message["barrier_fallbacks"]),
    )
    return message["u"].copy(), info, float(message["control_time"])


def step_message(step: int, t: float, failed: Sequence[int], status: RunStatus) -> bytes:
    """The world's clock at ``step`` (time ``t`` [s]), the failed robots and the run's status."""
    return encode(
        Kind.STEP,
        step,
        WORLD,
        {"t": t, "failed": np.asarray(sorted(failed), dtype=np.int64), "status": int(status)},
    )


def stats_message(sender: int, text: str) -> bytes:
    """A node's end-of-run counters, JSON ``text``."""
    return encode(Kind.STATS, 0, sender, {"text": text})


__all__ = [
    "FIELDS",
    "MAGIC",
    "MAX_MESSAGE_BYTES",
    "SCHEMAS",
    "VERSION",
    "WORLD",
    "Kind",
    "Message",
    "MessageError",
    "RunStatus",
    "broadcast_message",
    "decode",
    "encode",
    "input_message",
    "message_input",
    "message_plan",
    "sensing_message",
    "stats_message",
    "step_message",
]
