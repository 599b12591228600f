"""A run folder as an MCAP log for Foxglove and other MCAP tools (docs/mcap.md).

Every message is JSON (``message_encoding = "json"``) with a JSON schema
(``encoding = "jsonschema"``). Topics, all in the frame ``world`` (the workspace's x-y
plane, z up):

``/robots/<name>/pose``
    ``foxglove.PoseInFrame``, one per recorded state: position ``(px, py, 0)`` [m] and the
    heading as a rotation about z.
``/robots/<name>/control``
    ``formula_mpc.RobotStep``, one per control step: the state at its start, the nominal
    and applied inputs, the filter status, the barrier fallbacks and the deadlock flag.
``/scene``
    ``foxglove.SceneUpdate``, one per recorded state: every robot (a cylinder of its
    radius with a heading arrow), the formation links and, in a run with moving obstacles,
    those where they are (entity ``moving_obstacles``); the first also holds the walls and
    the static obstacles, which stay (lifetime 0).

Log and publish times are the run's time stamps ``t`` in nanoseconds. The file also holds
a metadata record ``formula_mpc.run`` (scenario, method, seed, version) and the run's
``scenario.yaml`` (and ``metrics.json`` where present) as attachments.

The ``mcap`` package is imported only when a log is written (the ``log`` extra).
"""

from __future__ import annotations

import io
import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.colors import to_rgba

from formula_mpc._version import __version__
from formula_mpc.errors import InputError
from formula_mpc.metrics import recorded_deadlock_flags
from formula_mpc.obstacle_motion import moving_mask
from formula_mpc.run_output import output_dir, read_run, write_atomic
from formula_mpc.safety_filter import FilterStatus
from formula_mpc.scenarios import Scenario
from formula_mpc.simulate import Trajectory

FRAME = "world"
"""The frame every pose and entity is given in."""
ROBOT_HEIGHT = 0.1
"""Height of a robot's cylinder in the scene [m]."""
OBSTACLE_HEIGHT = 0.3
"""Height of an obstacle's cylinder in the scene [m]."""
WALL_THICKNESS = 0.02
"""Width of the workspace's wall lines in the scene [m]."""


# -- JSON schemas ------------------------------------------------------------------------
# Foxglove recognises a message by its schema name; these schemas describe the fields this
# exporter writes, with Foxglove's names and layout (https://docs.foxglove.dev).


def _object(title: str, properties: dict[str, Any], description: str = "") -> dict[str, Any]:
    schema: dict[str, Any] = {"title": title, "type": "object", "properties": properties}
    if description:
        schema["description"] = description
    schema["required"] = list(properties)
    return schema


def _numbers(title: str, names: str, unit: str = "") -> dict[str, Any]:
    suffix = f" [{unit}]" if unit else ""
    return _object(
        title, {n: {"type": "number", "description": f"{n}{suffix}"} for n in names.split()}
    )


_TIME = {
    "title": "time",
    "type": "object",
    "properties": {
        "sec": {"type": "integer", "minimum": 0},
        "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999},
    },
    "required": ["sec", "nsec"],
}
_DURATION = {**_TIME, "title": "duration"}
_VECTOR3 = _numbers("foxglove.Vector3", "x y z")
_QUATERNION = _numbers("foxglove.Quaternion", "x y z w")
_COLOR = _numbers("foxglove.Color", "r g b a")
_POSE = _object("foxglove.Pose", {"position": _VECTOR3, "orientation": _QUATERNION})
_ARRAY = {"type": "array", "items": {"type": "object"}}

POSE_IN_FRAME_SCHEMA = _object(
    "foxglove.PoseInFrame",
    {"timestamp": _TIME, "frame_id": {"type": "string"}, "pose": _POSE},
    "A robot's pose at one recorded state",
)
_CYLINDER = _object(
    "foxglove.CylinderPrimitive",
    {
        "pose": _POSE,
        "size": _VECTOR3,
        "bottom_scale": {"type": "number"},
        "top_scale": {"type": "number"},
        "color": _COLOR,
    },
)
_ARROW = _object(
    "foxglove.ArrowPrimitive",
    {
        "pose": _POSE,
        "shaft_length": {"type": "number"},
        "shaft_diameter": {"type": "number"},
        "head_length": {"type": "number"},
        "head_diameter": {"type": "number"},
        "color": _COLOR,
    },
)
_LINE = _object(
    "foxglove.LinePrimitive",
    {
        "type": {"type": "integer", "description": "0 line strip, 1 line loop, 2 line list"},
        "pose": _POSE,
        "thickness": {"type": "number"},
        "scale_invariant": {"type": "boolean"},
        "points": {"type": "array", "items": _VECTOR3},
        "color": _COLOR,
        "colors": {"type": "array", "items": _COLOR},
        "indices": {"type": "array", "items": {"type": "integer"}},
    },
)
_KEY_VALUE = _object(
    "foxglove.KeyValuePair", {"key": {"type": "string"}, "value": {"type": "string"}}
)
_ENTITY = _object(
    "foxglove.SceneEntity",
    {
        "timestamp": _TIME,
        "frame_id": {"type": "string"},
        "id": {"type": "string"},
        "lifetime": _DURATION,
        "frame_locked": {"type": "boolean"},
        "metadata": {"type": "array", "items": _KEY_VALUE},
        "arrows": {"type": "array", "items": _ARROW},
        "cubes": _ARRAY,
        "spheres": _ARRAY,
        "cylinders": {"type": "array", "items": _CYLINDER},
        "lines": {"type": "array", "items": _LINE},
        "triangles": _ARRAY,
        "texts": _ARRAY,
        "models": _ARRAY,
    },
)
SCENE_UPDATE_SCHEMA = _object(
    "foxglove.SceneUpdate",
    {"deletions": _ARRAY, "entities": {"type": "array", "items": _ENTITY}},
    "The robots (and, in the first message, the walls and obstacles) at one recorded state",
)
ROBOT_STEP_SCHEMA = _object(
    "formula_mpc.RobotStep",
    {
        "timestamp": _TIME,
        "step": {"type": "integer", "description": "control step k (from t to t + dt)"},
        "t": {"type": "number", "description": "time of the step's start [s]"},
        "robot": {"type": "integer", "description": "robot index"},
        "name": {"type": "string"},
        "role": {"type": "string", "enum": ["leader", "follower"]},
        "state": _numbers("formula_mpc.State", "px py theta v", "m, m, rad, m/s"),
        "nominal_input": _numbers("formula_mpc.Input", "a omega", "m/s^2, rad/s"),
        "applied_input": _numbers("formula_mpc.Input", "a omega", "m/s^2, rad/s"),
        "filter_status": {
            "type": "integer",
            "minimum": 0,
            "maximum": 3,
            "description": "0 none, 1 inactive, 2 active, 3 infeasible",
        },
        "filter_status_name": {"type": "string", "enum": [s.name.lower() for s in FilterStatus]},
        "barrier_fallbacks": {
            "type": "integer",
            "minimum": 0,
            "description": "circles left by the learned barrier to the analytic one",
        },
        "deadlock": {
            "type": ["boolean", "null"],
            "description": "deadlock detector active during the step (replayed with the "
            "method's settings); null for a method without a resolver",
        },
        "control_time_ms": {"type": "number", "description": "control call time [ms]"},
    },
    "One robot's control step: nominal and applied input and the safety filter's outcome",
)


# -- messages ----------------------------------------------------------------------------


def nanoseconds(t: float) -> int:
    """A run's time stamp as an MCAP log time [ns]."""
    return round(float(t) * 1e9)


def _stamp(ns: int) -> dict[str, int]:
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


def _vector(x: float, y: float, z: float = 0.0) -> dict[str, float]:
    return {"x": float(x), "y": float(y), "z": float(z)}


def _yaw(theta: float) -> dict[str, float]:
    return {"x": 0.0, "y": 0.0, "z": float(np.sin(theta / 2)), "w": float(np.cos(theta / 2))}


def _pose(x: float, y: float, z: float = 0.0, theta: float = 0.0) -> dict[str, Any]:
    return {"position": _vector(x, y, z), "orientation": _yaw(theta)}


def _color(name: str, alpha: float = 1.0) -> dict[str, float]:
    r, g, b, _ = to_rgba(name)
    return {"r": r, "g": g, "b": b, "a": alpha}


def _entity(ns: int, entity_id: str, **primitives: list[dict[str, Any]]) -> dict[str, Any]:
    entity: dict[str, Any] = {
        "timestamp": _stamp(ns),
        "frame_id": FRAME,
        "id": entity_id,
        "lifetime": {"sec": 0, "nsec": 0},
        "frame_locked": False,
        "metadata": [],
    }
    for kind in (
        "arrows",
        "cubes",
        "spheres",
        "cylinders",
        "lines",
        "triangles",
        "texts",
        "models",
    ):
        entity[kind] = primitives.get(kind, [])
    return entity


def _cylinder(x: float, y: float, r: float, height: float, colour: dict) -> dict[str, Any]:
    return {
        "pose": _pose(x, y, height / 2),
        "size": _vector(2 * r, 2 * r, height),
        "bottom_scale": 1.0,
        "top_scale": 1.0,
        "color": colour,
    }


def _lines(points: list[dict[str, float]], kind: int, width: float, colour: dict) -> dict:
    return {
        "type": kind,
        "pose": _pose(0.0, 0.0),
        "thickness": width,
        "scale_invariant": False,
        "points": points,
        "color": colour,
        "colors": [],
        "indices": [],
    }


def _static_entities(
    scenario: Scenario, ns: int, moving: np.ndarray | None = None
) -> list[dict[str, Any]]:
    ws = scenario.workspace
    corners = [
        (ws.x_min, ws.y_min),
        (ws.x_max, ws.y_min),
        (ws.x_max, ws.y_max),
        (ws.x_min, ws.y_max),
    ]
    walls = _lines([_vector(x, y) for x, y in corners], 1, WALL_THICKNESS, _color("k"))
    circles = scenario.obstacle_array().reshape(-1, 3)
    if moving is not None:
        circles = circles[~moving]
    obstacles = [_cylinder(x, y, r, OBSTACLE_HEIGHT, _color("0.6")) for x, y, r in circles]
    return [_entity(ns, "workspace", lines=[walls]), _entity(ns, "obstacles", cylinders=obstacles)]


def run_messages(
    trajectory: Trajectory, scenario: Scenario, deadlock: np.ndarray | None = None
) -> Iterator[tuple[str, str, int, dict[str, Any]]]:
    """The log's messages in time order: ``(topic, schema name, log time [ns], message)``.

    Args:
        trajectory: The run, ``T + 1`` states of ``N`` robots.
        scenario: Its scenario (names, roles, radius, walls, obstacles, graph).
        deadlock: The deadlock detector's flags, shape ``(T, N)``; ``None`` for a method
            without a resolver (``deadlock: null`` in every ``RobotStep``).
    """
    from formula_mpc.viz.run_plots import robot_colours  # the figures' colours

    names, roles = scenario.names(), scenario.roles()
    colours = [_color(c) for c in robot_colours(roles)]
    radius = scenario.robot_params().radius
    formation = scenario.formation()
    links = formation.links() if formation is not None else ()
    fallbacks = trajectory.fallbacks()
    n_steps = trajectory.n_steps
    moving = moving_mask(trajectory.obstacles, len(scenario.obstacle_array().reshape(-1, 3)))
    for k, t in enumerate(trajectory.times):
        ns = nanoseconds(t)
        states = trajectory.states[k]
        entities = _static_entities(scenario, ns, moving) if k == 0 else []
        if moving.any():
            now = trajectory.obstacles[k, moving]  # type: ignore[index]
            cylinders = [_cylinder(x, y, r, OBSTACLE_HEIGHT, _color("0.6")) for x, y, r in now]
            entities.append(_entity(ns, "moving_obstacles", cylinders=cylinders))
        for i, name in enumerate(names):
            px, py, theta, _ = (float(v) for v in states[i])
            arrow = {
                "pose": _pose(px, py, ROBOT_HEIGHT, theta),
                "shaft_length": 1.2 * radius,
                "shaft_diameter": 0.3 * radius,
                "head_length": 0.6 * radius,
                "head_diameter": 0.7 * radius,
                "color": _color("k"),
            }
            robot = _cylinder(px, py, radius, ROBOT_HEIGHT, colours[i])
            entities.append(_entity(ns, f"robot/{name}", cylinders=[robot], arrows=[arrow]))
        if links:
            points = [_vector(*states[j, :2], ROBOT_HEIGHT) for link in links for j in link]
            entities.append(
                _entity(ns, "formation", lines=[_lines(points, 2, 0.01, _color("0.35"))])
            )
        yield "/scene", "foxglove.SceneUpdate", ns, {"deletions": [], "entities": entities}
        for i, name in enumerate(names):
            px, py, theta, v = (float(x) for x in states[i])
            pose = {"timestamp": _stamp(ns), "frame_id": FRAME, "pose": _pose(px, py, 0.0, theta)}
            yield f"/robots/{name}/pose", "foxglove.PoseInFrame", ns, pose
            if k >= n_steps:
                continue
            status = int(trajectory.filter_status[k, i])
            step = {
                "timestamp": _stamp(ns),
                "step": k,
                "t": float(t),
                "robot": i,
                "name": name,
                "role": roles[i],
                "state": {"px": px, "py": py, "theta": theta, "v": v},
                "nominal_input": _input(trajectory.nominal_inputs[k, i]),
                "applied_input": _input(trajectory.inputs[k, i]),
                "filter_status": status,
                "filter_status_name": FilterStatus(status).name.lower(),
                "barrier_fallbacks": int(fallbacks[k, i]),
                "deadlock": None if deadlock is None else bool(deadlock[k, i]),
                "control_time_ms": float(trajectory.control_time[k, i] * 1e3),
            }
            yield f"/robots/{name}/control", "formula_mpc.RobotStep", ns, step


def _input(u: np.ndarray) -> dict[str, float]:
    return {"a": float(u[0]), "omega": float(u[1])}


SCHEMAS = {
    "foxglove.PoseInFrame": POSE_IN_FRAME_SCHEMA,
    "foxglove.SceneUpdate": SCENE_UPDATE_SCHEMA,
    "formula_mpc.RobotStep": ROBOT_STEP_SCHEMA,
}
"""Every schema of the log by name."""


# -- the file ----------------------------------------------------------------------------


def require_mcap() -> None:
    """Check that the ``mcap`` package is installed, before any work is done.

    Raises:
        InputError: (one line) naming the extra to install.
    """
    try:
        import mcap.writer  # noqa: F401
    except ImportError:
        raise InputError(
            "MCAP logs need the mcap package: install formula-mpc[log] "
            "(pip install 'formula-mpc[log]')"
        ) from None


def export_mcap(run_dir: str | Path, out: str | Path | None = None) -> Path:
    """Write the run folder ``run_dir`` as an MCAP log (see the module docstring).

    Args:
        run_dir: A run folder (``scenario.yaml`` and ``trajectory.csv``).
        out: The log file; default ``run_dir/run.mcap``.

    Returns:
        The path written (atomically).

    Raises:
        InputError: (one line) without the ``mcap`` package, for a missing or damaged run
            folder, or an ``out`` that is a folder.
    """
    require_mcap()
    from mcap.writer import Writer

    run_dir = Path(run_dir)
    trajectory, scenario = read_run(run_dir)
    path = run_dir / "run.mcap" if out is None else Path(out)
    if path.is_dir():
        raise InputError(f"--out: {path} is a folder")
    output_dir(path.parent, "--out")
    deadlock = recorded_deadlock_flags(trajectory, scenario) if trajectory.n_steps else None
    buffer = io.BytesIO()
    writer = Writer(buffer)
    writer.start(profile="", library=f"formula-mpc/{__version__}")
    schema_ids = {
        name: writer.register_schema(name, "jsonschema", json.dumps(schema).encode())
        for name, schema in SCHEMAS.items()
    }
    channels: dict[str, int] = {}
    sequence: dict[str, int] = {}
    for topic, schema, ns, message in run_messages(trajectory, scenario, deadlock):
        if topic not in channels:
            channels[topic] = writer.register_channel(topic, "json", schema_ids[schema])
            sequence[topic] = 0
        data = json.dumps(message, separators=(",", ":")).encode()
        writer.add_message(channels[topic], ns, data, ns, sequence[topic])
        sequence[topic] += 1
    method = scenario.controller.name if scenario.controller is not None else ""
    writer.add_metadata(
        "formula_mpc.run",
        {
            "scenario": scenario.name,
            "controller": method,
            "seed": "" if scenario.seed is None else str(scenario.seed),
            "dt": repr(scenario.dt),
            "robots": ",".join(scenario.names()),
            "formula_mpc_version": __version__,
        },
    )
    end = nanoseconds(trajectory.times[-1])
    for name, media in (
        ("scenario.yaml", "application/yaml"),
        ("metrics.json", "application/json"),
    ):
        if (run_dir / name).is_file():
            writer.add_attachment(0, end, name, media, (run_dir / name).read_bytes())
    writer.finish()
    write_atomic(path, buffer.getvalue())
    return path
