"""Worlds the shipped scenarios do not contain, built for the tests: moved, turned,
re-ordered, and hard (large pillars, dense clutter, channels, starts at speed)."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from formula_mpc.scenarios import Scenario, load_scenario
from formula_mpc.scenarios.schema import scenario_from_dict


def document(name: str, seed: int = 0) -> dict[str, Any]:
    """A registered scenario, resolved at ``seed``, as ``scenario.yaml`` data."""
    return load_scenario(name, seed=seed).to_yaml_dict()


def moved(data: dict[str, Any], shift: tuple[float, float], quarter_turns: int = 0) -> Scenario:
    """The world turned by ``quarter_turns * 90`` degrees about the origin, then shifted.

    Quarter turns keep the workspace an axis-aligned rectangle; slots are in the leader's
    body frame and do not change.
    """
    turns = quarter_turns % 4
    dx, dy = shift

    def point(x: float, y: float) -> tuple[float, float]:
        for _ in range(turns):
            x, y = -y, x
        return x + dx, y + dy

    out = dict(data)
    ws = data["workspace"]
    corners = [point(ws[a], ws[b]) for a in ("x_min", "x_max") for b in ("y_min", "y_max")]
    xs, ys = [c[0] for c in corners], [c[1] for c in corners]
    out["workspace"] = {
        **ws,
        "x_min": min(xs),
        "x_max": max(xs),
        "y_min": min(ys),
        "y_max": max(ys),
    }
    out["obstacles"] = [
        {**o, **dict(zip("xy", point(o["x"], o["y"]), strict=True))} for o in data["obstacles"]
    ]
    robots = []
    for entry in data["robots"]:
        entry = dict(entry)
        px, py, theta, *v = entry["start"]
        entry["start"] = [*point(px, py), theta + turns * math.pi / 2, *v]
        if entry.get("goal") is not None:
            entry["goal"] = list(point(*entry["goal"]))
        robots.append(entry)
    out["robots"] = robots
    return scenario_from_dict(out)


def pillars_on_path(radius: float, n: int = 2) -> Scenario:
    """``paper-2``'s team with ``n`` pillars of ``radius`` on the leader's path (just off its
    line, alternating sides, so the team must go round), in a workspace grown to leave
    2 m beside every pillar."""
    data = document("paper-2")
    x0 = data["robots"][0]["start"][0]
    pitch = 2 * radius + 2.0
    data["obstacles"] = [
        {"x": x0 + 1.5 + radius + k * pitch, "y": 2.25 + (0.2 if k % 2 else -0.2), "r": radius}
        for k in range(n)
    ]
    goal_x = x0 + 1.5 + n * pitch + 1.0
    data["robots"][0]["goal"] = [goal_x, 2.25]
    data["workspace"] = {
        **data["workspace"],
        "x_max": goal_x + 1.0,
        "y_min": min(0.0, 2.05 - radius - 2.0),
        "y_max": max(4.5, 2.45 + radius + 2.0),
    }
    data["duration"] = 20.0 + 8.0 * n * pitch
    return scenario_from_dict(data)


def dense_clutter(seed: int, count: int = 30) -> Scenario:
    """``paper-4``'s team among ``count`` random obstacles, on the leader's path too
    (starts and goal kept clear)."""
    data = document("paper-4")
    rng = np.random.default_rng(seed)
    starts = np.array([r["start"][:2] for r in data["robots"]])
    goal = np.array(data["robots"][0]["goal"])
    keep = np.vstack([starts, goal])
    obstacles: list[dict[str, float]] = []
    while len(obstacles) < count:
        x, y = rng.uniform((2.5, 0.3), (9.7, 4.2))
        r = float(rng.uniform(0.1, 0.3))
        if np.min(np.linalg.norm(keep - (x, y), axis=1)) < r + 0.6:
            continue
        if any(math.hypot(x - o["x"], y - o["y"]) < r + o["r"] + 0.45 for o in obstacles):
            continue
        obstacles.append({"x": float(x), "y": float(y), "r": r})
    data["obstacles"] = obstacles
    data["duration"] = 60.0
    return scenario_from_dict(data)


def channel() -> Scenario:
    """A team driven along a channel 1.6 m wide whose sides are the workspace walls, with
    a pillar in the middle: going round the pillar outside the map is impossible."""
    data = document("paper-2")
    data["workspace"] = {"x_min": 0.0, "x_max": 10.0, "y_min": 1.45, "y_max": 3.05}
    data["obstacles"] = [{"x": 5.0, "y": 2.25, "r": 0.2}]
    data["duration"] = 60.0
    return scenario_from_dict(data)


def start_at_speed(speed: float, gap: float) -> Scenario:
    """One leader that starts at ``speed`` [m/s] heading at an obstacle ``gap`` [m] of
    surface distance ahead."""
    r = 0.3
    return scenario_from_dict(
        {
            "name": "start-at-speed",
            "workspace": {"x_min": 0.0, "x_max": 8.0, "y_min": 0.0, "y_max": 4.5},
            "duration": 8.0,
            "robots": [
                {
                    "name": "L",
                    "role": "leader",
                    "start": [1.0, 2.25, 0.0, speed],
                    "goal": [7.0, 2.25],
                }
            ],
            "obstacles": [{"x": 1.0 + 0.1 + r + gap, "y": 2.25, "r": r}],
        }
    )


def crossing(offset: float = 0.15) -> Scenario:
    """Two single leaders crossing at right angles, one slightly late: the asymmetric
    encounter in which each robot's half of the pair condition matters."""
    return scenario_from_dict(
        {
            "name": "crossing",
            "workspace": {"x_min": 0.0, "x_max": 8.0, "y_min": 0.0, "y_max": 8.0},
            "duration": 20.0,
            "robots": [
                {"name": "A", "role": "leader", "start": [1.0, 4.0, 0.0], "goal": [7.0, 4.0]},
                {
                    "name": "B",
                    "role": "leader",
                    "start": [4.0, 1.0 - offset, math.pi / 2],
                    "goal": [4.0, 7.0],
                },
            ],
        }
    )
