"""Per-run figures, written as PNG next to the run's contract files."""

from __future__ import annotations

import io
from pathlib import Path
from typing import TYPE_CHECKING

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.axes import Axes
from matplotlib.figure import Figure
from matplotlib.patches import Circle, Rectangle

from formula_mpc.metrics import deadlock_flags, formation_errors
from formula_mpc.obstacle_motion import moving_mask
from formula_mpc.run_output import write_atomic

if TYPE_CHECKING:
    from formula_mpc.scenarios import Scenario
    from formula_mpc.simulate import Trajectory

LEADER_COLOUR = "tab:red"
FOLLOWER_COLOURS = (
    "m",
    "tab:blue",
    "tab:green",
    "c",
    "tab:orange",
    "tab:purple",
    "tab:brown",
    "tab:olive",
    "tab:pink",
    "tab:gray",
)
FOOTPRINT_EVERY_S = 2.0  # [s] between drawn footprints


def _colour(index: int, role: str, follower_rank: int) -> str:
    if role == "leader":
        return LEADER_COLOUR if index == 0 else FOLLOWER_COLOURS[-1 - index % 4]
    return FOLLOWER_COLOURS[follower_rank % len(FOLLOWER_COLOURS)]


def robot_colours(roles: tuple[str, ...]) -> list[str]:
    """The colour of every robot, in index order, as every figure of a run draws it."""
    colours = []
    follower_rank = 0
    for i, role in enumerate(roles):
        colours.append(_colour(i, role, follower_rank))
        follower_rank += role == "follower"
    return colours


def plot_trajectory(trajectory: Trajectory, scenario: Scenario, ax: Axes | None = None) -> Figure:
    """Paths of every robot among the obstacles, with footprints at intervals (Fig. 7a); a
    moving obstacle is drawn as its dashed path with outlines at the same intervals and
    filled where it ends."""
    ws = scenario.workspace
    if ax is None:
        width = ws.x_max - ws.x_min
        height = ws.y_max - ws.y_min
        fig, ax = plt.subplots(figsize=(10, max(3.0, 10 * height / width)))
    fig = ax.figure
    ax.add_patch(
        Rectangle(
            (ws.x_min, ws.y_min),
            ws.x_max - ws.x_min,
            ws.y_max - ws.y_min,
            fill=False,
            edgecolor="k",
            linewidth=1.0,
        )
    )
    circles = scenario.obstacle_array().reshape(-1, 3)
    moving = moving_mask(trajectory.obstacles, len(circles))
    for x, y, r in circles[~moving]:
        ax.add_patch(Circle((x, y), r, facecolor="0.6", edgecolor="0.3"))
    radius = scenario.robot_params().radius
    dt = scenario.sim_config().dt
    every = max(1, round(FOOTPRINT_EVERY_S / dt))
    for m in np.flatnonzero(moving):  # its path, outlines at intervals, its end filled
        track = trajectory.obstacles[:, m]  # type: ignore[index]
        ax.plot(track[:, 0], track[:, 1], color="0.5", linewidth=0.8, linestyle="--")
        for x, y, r in track[::every]:
            ax.add_patch(Circle((x, y), r, fill=False, edgecolor="0.6", linewidth=0.5))
        x, y, r = track[-1]
        ax.add_patch(Circle((x, y), r, facecolor="0.6", edgecolor="0.3"))
    names = scenario.names()
    follower_rank = 0
    for i, role in enumerate(scenario.roles()):
        colour = _colour(i, role, follower_rank)
        follower_rank += role == "follower"
        path = trajectory.states[:, i, :2]
        ax.plot(
            path[:, 0],
            path[:, 1],
            color=colour,
            linewidth=1.6 if role == "leader" else 1.1,
            label=f"{names[i]} ({role})",
        )
        for k in range(0, len(path), every):
            ax.add_patch(Circle(path[k], radius, fill=False, edgecolor=colour, linewidth=0.6))
        ax.add_patch(Circle(path[-1], radius, facecolor=colour, edgecolor="k", linewidth=0.6))
    for goal in scenario.goals():
        if goal is not None:
            ax.plot(goal[0], goal[1], marker="*", color="k", markersize=12, linestyle="none")
    ax.set_xlim(ws.x_min - 0.1, ws.x_max + 0.1)
    ax.set_ylim(ws.y_min - 0.1, ws.y_max + 0.1)
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.legend(loc="upper left", fontsize=7, ncol=5, framealpha=0.8)
    return fig


def plot_formation_error(
    trajectory: Trajectory, scenario: Scenario, ax: Axes | None = None
) -> Figure:
    """Position formation error ``||p_i - p_hat_i||`` of every follower over time (Fig. 7b)."""
    if ax is None:
        fig, ax = plt.subplots(figsize=(8, 3.2))
    fig = ax.figure
    formation = scenario.formation()
    errors = formation_errors(trajectory.states, formation)
    names = scenario.names()
    followers = formation.followers if formation is not None else ()
    for rank, i in enumerate(followers):
        ax.plot(
            trajectory.times,
            np.linalg.norm(errors[:, rank, :2], axis=-1),
            color=FOLLOWER_COLOURS[rank % len(FOLLOWER_COLOURS)],
            label=names[i],
        )
    if not followers:
        ax.text(
            0.5,
            0.5,
            "no formation in this scenario",
            ha="center",
            va="center",
            transform=ax.transAxes,
        )
    ax.set_xlabel("t [s]")
    ax.set_ylabel("formation error [m]")
    ax.grid(alpha=0.3)
    if followers:
        ax.legend(fontsize=7, ncol=4)
    return fig


def plot_speeds(trajectory: Trajectory, scenario: Scenario, ax: Axes | None = None) -> Figure:
    """Every robot's speed over time, with the intervals in which the deadlock detector
    (replayed from the recorded data) holds a robot shaded in its colour (Fig. 8, right)."""
    if ax is None:
        fig, ax = plt.subplots(figsize=(8, 3.2))
    fig = ax.figure
    flags = deadlock_flags(trajectory, scenario)
    names = scenario.names()
    dt = scenario.sim_config().dt
    follower_rank = 0
    for i, role in enumerate(scenario.roles()):
        colour = _colour(i, role, follower_rank)
        follower_rank += role == "follower"
        ax.plot(trajectory.times, trajectory.states[:, i, 3], color=colour, label=names[i])
        active = flags[:, i]
        starts = np.flatnonzero(active & ~np.concatenate([[False], active[:-1]]))
        ends = np.flatnonzero(active & ~np.concatenate([active[1:], [False]]))
        for k0, k1 in zip(starts, ends, strict=True):
            ax.axvspan(k0 * dt, (k1 + 1) * dt, color=colour, alpha=0.15, linewidth=0)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("speed [m/s]")
    ax.set_title(
        "shaded: deadlock detector active (resolver perturbing the nominal state)", fontsize=8
    )
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, ncol=5)
    return fig


def _save(fig: Figure, path: Path) -> None:
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=120, bbox_inches="tight")
    plt.close(fig)
    write_atomic(path, buffer.getvalue())


def save_run_plots(
    trajectory: Trajectory, scenario: Scenario, out_dir: Path, title: str = ""
) -> dict[str, Path]:
    """Write ``trajectory.png``, ``formation_error.png`` and ``speed.png`` into ``out_dir``."""
    out_dir = Path(out_dir)
    fig = plot_trajectory(trajectory, scenario)
    fig.axes[0].set_title(title)
    paths = {
        "trajectory.png": out_dir / "trajectory.png",
        "formation_error.png": out_dir / "formation_error.png",
        "speed.png": out_dir / "speed.png",
    }
    _save(fig, paths["trajectory.png"])
    fig = plot_formation_error(trajectory, scenario)
    fig.axes[0].set_title(title)
    _save(fig, paths["formation_error.png"])
    _save(plot_speeds(trajectory, scenario), paths["speed.png"])
    return paths
