"""A cheap picture of a world: a matplotlib Agg canvas to an RGB array."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from formula_mpc.world import World


class SceneRenderer:
    """Draws a world's obstacles, robots (with their headings) and goals.

    The figure and its static artists are made once per scenario; a frame moves the
    robots and redraws the canvas.

    Args:
        width_px: Image width [px]; the height follows the workspace's aspect ratio.
    """

    def __init__(self, width_px: int = 400) -> None:
        self.width_px = width_px
        self._scenario_id: int | None = None

    def _setup(self, world: World) -> None:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.collections import PatchCollection
        from matplotlib.figure import Figure
        from matplotlib.patches import Circle

        ws = world.scenario.workspace
        aspect = (ws.y_max - ws.y_min) / (ws.x_max - ws.x_min)
        dpi = 100
        fig = Figure(figsize=(self.width_px / dpi, self.width_px * aspect / dpi), dpi=dpi)
        self._canvas = FigureCanvasAgg(fig)
        ax = fig.add_axes((0.0, 0.0, 1.0, 1.0))
        ax.set_xlim(ws.x_min, ws.x_max)
        ax.set_ylim(ws.y_min, ws.y_max)
        ax.set_aspect("equal")
        ax.set_axis_off()
        obstacles = [Circle((x, y), r) for x, y, r in world.obstacles]
        self._obstacles = PatchCollection(obstacles, facecolor="0.55", edgecolor="none")
        ax.add_collection(self._obstacles)
        goals = [spec.goal for spec in world.specs if spec.goal is not None]
        if goals:
            g = np.array(goals)
            ax.plot(g[:, 0], g[:, 1], marker="*", color="tab:green", ls="none", ms=10)
        colours = ["tab:red" if spec.role == "leader" else "tab:blue" for spec in world.specs]
        robots = [Circle((0.0, 0.0), world.radius) for _ in world.specs]
        self._robots = PatchCollection(robots, facecolor=colours, edgecolor="k", lw=0.5)
        ax.add_collection(self._robots)
        (self._headings,) = ax.plot([], [], color="k", lw=1.0)
        self._ax = ax

    def render(self, world: World) -> NDArray[np.uint8]:
        """The world now as an image, shape ``(height, width, 3)``, uint8."""
        if self._scenario_id != id(world.scenario):
            self._setup(world)
            self._scenario_id = id(world.scenario)
        from matplotlib.patches import Circle

        states = world.states
        if world.moving:
            self._obstacles.set_paths([Circle((x, y), r) for x, y, r in world.obstacles])
        self._robots.set_paths([Circle((x, y), world.radius) for x, y in states[:, :2]])
        tip = states[:, :2] + 2.0 * world.radius * np.stack(
            [np.cos(states[:, 2]), np.sin(states[:, 2])], axis=1
        )
        segments = np.full((len(states) * 3, 2), np.nan)
        segments[0::3] = states[:, :2]
        segments[1::3] = tip
        self._headings.set_data(segments[:, 0], segments[:, 1])
        self._canvas.draw()
        return np.asarray(self._canvas.buffer_rgba())[..., :3].copy()


class RgbRendering:
    """``render`` and ``close`` of the environments: an RGB array of the scene with
    ``render_mode="rgb_array"``, else ``None``. The host class sets ``world``,
    ``render_mode`` and ``_renderer`` (``None`` until the first frame)."""

    world: World
    render_mode: str | None
    _renderer: SceneRenderer | None

    def render(self) -> NDArray[np.uint8] | None:
        """The scene as an RGB array (``render_mode="rgb_array"``), else ``None``."""
        if self.render_mode != "rgb_array":
            return None
        if self._renderer is None:
            self._renderer = SceneRenderer()
        return self._renderer.render(self.world)

    def close(self) -> None:
        """Release the renderer."""
        self._renderer = None
