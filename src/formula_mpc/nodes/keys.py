"""Zenoh key expressions of a run: one per robot and topic, and the world's clock.

========================================  ==========  ==========================================
key                                       publisher   subscribers
========================================  ==========  ==========================================
``formula/<run>/robot/<name>/sensing``    world       robot ``<name>``
``formula/<run>/robot/<name>/broadcast``  robot       its followers (and theirs, for re-attaching)
``formula/<run>/robot/<name>/input``      robot       world
``formula/<run>/robot/<name>/stats``      robot       world (once, at the end)
``formula/<run>/world/step``              world       every robot (the end of the run)
``formula/<run>/alive/<name>``            robot       liveliness token: its subscribers are up
``formula/<run>/ready/<name>``            robot       liveliness token: it hears all it needs
``formula/<run>/alive/world``             world       liveliness token
========================================  ==========  ==========================================

``<run>`` names one run (several may share a network); it and the robot names are single
key chunks: letters, digits, ``-``, ``_`` and ``.``.
"""

from __future__ import annotations

import re

PREFIX = "formula"
"""First chunk of every key."""
TOPICS = ("sensing", "broadcast", "input", "stats")
"""The per-robot topics."""
WORLD_NAME = "world"
"""The world's name among the liveliness tokens."""

_CHUNK = re.compile(r"^[A-Za-z0-9_.-]+$")


def check_chunk(value: str, what: str) -> str:
    """``value`` if it is a single key chunk (module docstring).

    Raises:
        ValueError: naming ``what`` otherwise.
    """
    if not _CHUNK.match(value):
        raise ValueError(
            f"{what} {value!r} is not usable in a key expression: use letters, digits, "
            "'-', '_' and '.'"
        )
    return value


def robot_key(run: str, name: str, topic: str) -> str:
    """The key of robot ``name``'s ``topic`` (one of :data:`TOPICS`) in ``run``."""
    if topic not in TOPICS:
        raise ValueError(f"unknown topic {topic!r}; topics: {', '.join(TOPICS)}")
    return f"{PREFIX}/{check_chunk(run, 'run')}/robot/{check_chunk(name, 'robot name')}/{topic}"


def step_key(run: str) -> str:
    """The key on which the world ends ``run``."""
    return f"{PREFIX}/{check_chunk(run, 'run')}/world/step"


def alive_key(run: str, name: str) -> str:
    """Liveliness token of node ``name`` (a robot, or :data:`WORLD_NAME`)."""
    return f"{PREFIX}/{check_chunk(run, 'run')}/alive/{check_chunk(name, 'node name')}"


def ready_key(run: str, name: str) -> str:
    """Liveliness token of a robot that hears every node it needs."""
    return f"{PREFIX}/{check_chunk(run, 'run')}/ready/{check_chunk(name, 'robot name')}"


def token_name(key: str) -> str:
    """The node name (last chunk) of a liveliness key."""
    return str(key).rsplit("/", 1)[-1]


__all__ = [
    "PREFIX",
    "TOPICS",
    "WORLD_NAME",
    "alive_key",
    "check_chunk",
    "ready_key",
    "robot_key",
    "step_key",
    "token_name",
]
