"""Animations of a run folder: a GIF (and an MP4 where ffmpeg is installed).

Each frame shows the workspace walls, the obstacles (a moving one where it is at that
state, with its faint full path), every robot's faint full path, and at one recorded state:
the robots as discs of their radius with a heading tick, the formation links of the
communication graph (follower to each robot it hears), the safety filter's
status as the disc's outline (black: inactive or no filter, orange: active, red:
infeasible), the deadlock resolver's state as a dashed ring (replayed from the recorded
data with the method's own detector settings, exactly as the controller applied it; only
for a method with a resolver) and the time stamp.

The status and the deadlock flag of a frame are those of the step that starts at its
state; the final state, which starts no step, shows those of the last step.

Frames are drawn by hand on one Agg canvas: the static layer is rendered once and restored
for every frame, and only the moving artists are drawn on top of it, so the cost of a frame
does not grow with the number of obstacles. Frames are quantized to one shared palette
(taken from the first frame, whose legend holds every status colour).
"""

from __future__ import annotations

import math
import shutil
import subprocess
from dataclasses import dataclass
from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.collections import EllipseCollection, LineCollection
from matplotlib.lines import Line2D
from matplotlib.patches import Circle, Rectangle
from numpy.typing import NDArray
from PIL import Image

from formula_mpc.errors import InputError
from formula_mpc.metrics import recorded_deadlock_flags
from formula_mpc.obstacle_motion import moving_mask
from formula_mpc.run_output import output_dir, read_run, write_atomic
from formula_mpc.safety_filter import FilterStatus
from formula_mpc.scenarios import Scenario
from formula_mpc.simulate import Trajectory
from formula_mpc.viz.run_plots import robot_colours

DEFAULT_FPS = 10.0
"""Frames per second of the animation when neither ``fps`` nor ``every`` is given; the
frame skip is then chosen so that the animation plays in real time [1/s]."""
MAX_FPS = 50.0
"""Fastest accepted frame rate (GIF delays are whole hundredths of a second) [1/s]."""
FIGURE_WIDTH_IN = 6.4
"""Figure width [in]; the height follows the workspace's aspect ratio."""
DPI = 80
"""Pixels per inch of the frames."""
HEADING_LENGTH = 1.7
"""Length of the heading tick from the disc's centre, in robot radii."""
RING_SCALE = 1.8
"""Diameter of the deadlock ring, in robot diameters."""

STATUS_EDGE = {
    int(FilterStatus.NONE): ("k", 0.8),
    int(FilterStatus.INACTIVE): ("k", 0.8),
    int(FilterStatus.ACTIVE): ("#ff8c00", 2.0),
    int(FilterStatus.INFEASIBLE): ("#e00000", 2.6),
}
"""Outline colour and width [pt] of a robot's disc by filter status."""
DEADLOCK_COLOUR = "#7b2cbf"


@dataclass(frozen=True)
class FramePlan:
    """Which recorded states become frames, and how fast they play.

    Attributes:
        states: Indices of the recorded states drawn, increasing, shape ``(F,)``: every
            ``every``-th state from the first, and the last state.
        every: Frame skip: recorded states per frame.
        fps: Frames per second [1/s].
    """

    states: NDArray[np.int64]
    every: int
    fps: float


def frame_plan(n_states: int, dt: float, fps: float | None, every: int | None) -> FramePlan:
    """The frames of a run of ``n_states`` recorded states ``dt`` apart.

    With neither ``fps`` nor ``every`` the animation plays in real time at about
    :data:`DEFAULT_FPS`; with one of them, the other is chosen for real time (``every`` at
    least 1); with both, both are used as given.

    Raises:
        InputError: for a frame rate outside ``(0, MAX_FPS]`` or a skip below 1.
    """
    if fps is not None and not (math.isfinite(fps) and 0.0 < fps <= MAX_FPS):
        raise InputError(f"--fps: must be in (0, {MAX_FPS:g}] frames per second, got {fps}")
    if every is not None and every < 1:
        raise InputError(f"--every: must be a whole number >= 1, got {every}")
    if every is None:
        every = max(1, round(1.0 / ((fps or DEFAULT_FPS) * dt)))
    if fps is None:
        fps = min(MAX_FPS, 1.0 / (every * dt))
    states = np.arange(0, n_states, every, dtype=np.int64)
    if states[-1] != n_states - 1:
        states = np.append(states, n_states - 1)
    return FramePlan(states=states, every=every, fps=float(fps))


def mp4_available() -> bool:
    """Whether an ``ffmpeg`` executable (matplotlib's ``animation.ffmpeg_path``) is found."""
    return shutil.which(matplotlib.rcParams["animation.ffmpeg_path"]) is not None


class FrameRenderer:
    """One run's figure: the static layer drawn once, the moving artists drawn per frame
    by :meth:`render`; :meth:`close` frees the figure."""

    def __init__(self, trajectory: Trajectory, scenario: Scenario, title: str) -> None:
        ws = scenario.workspace
        width, height = ws.x_max - ws.x_min, ws.y_max - ws.y_min
        fig_height = max(2.0, FIGURE_WIDTH_IN * height / width + 0.45)
        self.fig = plt.figure(figsize=(FIGURE_WIDTH_IN, fig_height), dpi=DPI)
        ax = self.fig.add_axes((0.01, 0.01, 0.98, 1.0 - 0.5 / fig_height))
        ax.set_xlim(ws.x_min - 0.05, ws.x_max + 0.05)
        ax.set_ylim(ws.y_min - 0.05, ws.y_max + 0.05)
        ax.set_aspect("equal")
        ax.set_axis_off()
        ax.add_patch(
            Rectangle(
                (ws.x_min, ws.y_min),
                width,
                height,
                fill=False,
                edgecolor="k",
                linewidth=1.2,
                linestyle="-" if ws.walls else "--",
            )
        )
        circles = scenario.obstacle_array().reshape(-1, 3)
        self.track = trajectory.obstacles
        self.moving_obstacles = moving_mask(self.track, len(circles))
        for x, y, r in circles[~self.moving_obstacles]:
            ax.add_patch(Circle((x, y), r, facecolor="0.6", edgecolor="0.3", linewidth=0.6))
        for m in np.flatnonzero(self.moving_obstacles):
            path = self.track[:, m, :2]  # type: ignore[index]
            ax.plot(path[:, 0], path[:, 1], color="0.45", linewidth=0.6, alpha=0.3)
        moving_diameter = 2.0 * circles[self.moving_obstacles, 2]
        self.obstacle_discs = EllipseCollection(
            moving_diameter,
            moving_diameter,
            np.zeros(len(moving_diameter)),
            units="xy",
            offsets=np.zeros((len(moving_diameter), 2)),
            offset_transform=ax.transData,
            facecolors="0.6",
            edgecolors="0.3",
            linewidths=0.6,
            zorder=2,
        )
        colours = robot_colours(scenario.roles())
        for i, colour in enumerate(colours):
            path = trajectory.states[:, i, :2]
            ax.plot(path[:, 0], path[:, 1], color=colour, linewidth=0.6, alpha=0.3)
        for goal in scenario.goals():
            if goal is not None:
                ax.plot(goal[0], goal[1], marker="*", color="k", markersize=8)
        n = scenario.n_robots
        diameter = np.full(n, 2.0 * scenario.robot_params().radius)
        formation = scenario.formation()
        self.links = formation.links() if formation is not None else ()
        self.link_lines = LineCollection([], colors="0.35", linewidths=0.6, linestyles=":")
        self.rings = EllipseCollection(
            diameter * RING_SCALE,
            diameter * RING_SCALE,
            np.zeros(n),
            units="xy",
            offsets=np.zeros((n, 2)),
            offset_transform=ax.transData,
            facecolors="none",
            edgecolors=DEADLOCK_COLOUR,
            linewidths=1.4,
            linestyles="--",
        )
        self.discs = EllipseCollection(
            diameter,
            diameter,
            np.zeros(n),
            units="xy",
            offsets=np.zeros((n, 2)),
            offset_transform=ax.transData,
            facecolors=colours,
            edgecolors="k",
            linewidths=0.8,
            zorder=3,
        )
        self.headings = LineCollection([], colors="k", linewidths=1.0, zorder=4)
        self.clock = ax.text(
            0.99, 1.0, "", transform=ax.transAxes, ha="right", va="bottom", fontsize=9
        )
        for artist in (
            self.obstacle_discs,
            self.link_lines,
            self.rings,
            self.discs,
            self.headings,
        ):
            ax.add_collection(artist)
        self.moving = (
            self.obstacle_discs,
            self.link_lines,
            self.rings,
            self.discs,
            self.headings,
            self.clock,
        )
        for artist in self.moving:
            artist.set_animated(True)
        ax.text(0.0, 1.0, title, transform=ax.transAxes, ha="left", va="bottom", fontsize=9)
        handles = [
            Line2D([], [], marker="o", linestyle="none", markerfacecolor="w",
                   markeredgecolor=STATUS_EDGE[2][0], markeredgewidth=2, label="filter active"),
            Line2D([], [], marker="o", linestyle="none", markerfacecolor="w",
                   markeredgecolor=STATUS_EDGE[3][0], markeredgewidth=2,
                   label="filter infeasible"),
            Line2D([], [], marker="o", linestyle="none", markerfacecolor="none",
                   markeredgecolor=DEADLOCK_COLOUR, markersize=9, label="deadlock resolver"),
        ]  # fmt: skip
        self.fig.legend(
            handles=handles,
            loc="upper center",
            bbox_to_anchor=(0.6, 1.0),
            ncol=3,
            fontsize=7,
            frameon=False,
            handletextpad=0.2,
            columnspacing=1.0,
        )
        self.ax = ax
        self.radius = scenario.robot_params().radius
        self.fig.canvas.draw()
        self.background = self.fig.canvas.copy_from_bbox(self.fig.bbox)

    def render(
        self,
        t: float,
        state: NDArray[np.float64],
        status: NDArray,
        deadlock: NDArray | None,
        index: int = 0,
    ) -> NDArray[np.uint8]:
        """The RGB pixels of one frame, shape ``(H, W, 3)``; ``state`` is ``(N, 4)``, the
        recorded state number ``index`` (where the moving obstacles are drawn)."""
        position = state[:, :2]
        heading = np.stack([np.cos(state[:, 2]), np.sin(state[:, 2])], axis=-1)
        self.discs.set_offsets(position)
        edges = [STATUS_EDGE.get(int(code), STATUS_EDGE[0]) for code in status]
        self.discs.set_edgecolors([colour for colour, _ in edges])
        self.discs.set_linewidths([width for _, width in edges])
        tips = position + HEADING_LENGTH * self.radius * heading
        self.headings.set_segments(np.stack([position, tips], axis=1))
        self.link_lines.set_segments([position[[i, j]] for i, j in self.links])
        self.clock.set_text(f"t = {t:5.2f} s")
        canvas = self.fig.canvas
        canvas.restore_region(self.background)
        if self.moving_obstacles.any():
            self.obstacle_discs.set_offsets(self.track[index, self.moving_obstacles, :2])  # type: ignore[index]
            self.ax.draw_artist(self.obstacle_discs)
        self.ax.draw_artist(self.link_lines)
        if deadlock is not None and deadlock.any():
            self.rings.set_offsets(position)
            self.rings.set_edgecolors([DEADLOCK_COLOUR if d else "none" for d in deadlock])
            self.ax.draw_artist(self.rings)
        self.ax.draw_artist(self.discs)
        self.ax.draw_artist(self.headings)
        self.ax.draw_artist(self.clock)
        return np.asarray(canvas.buffer_rgba())[..., :3].copy()

    def close(self) -> None:
        plt.close(self.fig)


def _output_path(run_dir: Path, out: str | Path | None) -> Path:
    path = run_dir / "animation.gif" if out is None else Path(out)
    if path.suffix.lower() not in (".gif", ".mp4"):
        raise InputError(f"--out: {path} must end in .gif or .mp4")
    if path.is_dir():
        raise InputError(f"--out: {path} is a folder")
    output_dir(path.parent, "--out")
    if path.suffix.lower() == ".mp4" and not mp4_available():
        raise InputError("--out: writing MP4 needs ffmpeg, which is not installed")
    return path


def animate_run(
    run_dir: str | Path,
    out: str | Path | None = None,
    fps: float | None = None,
    every: int | None = None,
    *,
    mp4: bool | None = None,
) -> Path:
    """Write an animation of the run folder ``run_dir`` (see the module docstring).

    Args:
        run_dir: A run folder (``scenario.yaml`` and ``trajectory.csv``).
        out: The animation file, ``.gif`` or ``.mp4``; default ``run_dir/animation.gif``.
        fps: Frames per second; default: :data:`DEFAULT_FPS`, or real time for an
            ``every`` given [1/s].
        every: Recorded states per frame; default: real time at ``fps``.
        mp4: With a ``.gif`` ``out``, also write the MP4 beside it (same name, ``.mp4``);
            ``None``: exactly when ffmpeg is installed. ``True`` without ffmpeg is refused.

    Returns:
        The path of ``out``.

    Raises:
        InputError: (one line) for a missing or damaged run folder, a bad ``out``, frame
            rate or skip, or an MP4 without ffmpeg.
    """
    run_dir = Path(run_dir)
    trajectory, scenario = read_run(run_dir)
    path = _output_path(run_dir, out)
    if mp4 and not mp4_available():
        raise InputError("--mp4: writing MP4 needs ffmpeg, which is not installed")
    write_gif = path.suffix.lower() == ".gif"
    mp4_path = path.with_suffix(".mp4") if write_gif else path
    write_mp4 = not write_gif or (mp4 if mp4 is not None else mp4_available())
    plan = frame_plan(len(trajectory.times), scenario.dt, fps, every)
    n_steps = trajectory.n_steps
    flags = recorded_deadlock_flags(trajectory, scenario) if n_steps else None
    method = scenario.controller.name if scenario.controller is not None else "?"
    title = f"{scenario.name} / {method} / seed {scenario.seed}"
    frames = FrameRenderer(trajectory, scenario, title)
    encoder = None
    images: list[Image.Image] = []
    palette: Image.Image | None = None
    try:
        for k in plan.states:
            step = min(int(k), n_steps - 1)
            status = trajectory.filter_status[step] if n_steps else np.zeros(scenario.n_robots)
            deadlock = flags[step] if flags is not None else None
            pixels = frames.render(
                float(trajectory.times[k]), trajectory.states[k], status, deadlock, int(k)
            )
            if write_mp4:
                if encoder is None:
                    encoder = _Mp4Encoder(mp4_path, pixels.shape, plan.fps)
                encoder.write(pixels)
            if write_gif:
                image = Image.fromarray(pixels)
                if palette is None:
                    palette = image.quantize(colors=255, method=Image.Quantize.MEDIANCUT)
                images.append(image.quantize(palette=palette, dither=Image.Dither.NONE))
    finally:
        frames.close()
        if encoder is not None:
            encoder.close()
    if write_gif:
        _save_gif(images, path, plan.fps)
    return path


def _save_gif(images: list[Image.Image], path: Path, fps: float) -> None:
    import io

    buffer = io.BytesIO()
    images[0].save(
        buffer,
        format="GIF",
        save_all=True,
        append_images=images[1:],
        duration=round(1000.0 / fps),
        loop=0,
    )
    write_atomic(path, buffer.getvalue())


class _Mp4Encoder:
    """Raw RGB frames piped to ffmpeg (H.264, yuv420p, even frame size)."""

    def __init__(self, path: Path, shape: tuple[int, ...], fps: float) -> None:
        height, width = shape[:2]
        self.path = path
        self.tmp = path.with_name(f".{path.name}.tmp.mp4")
        command = [
            matplotlib.rcParams["animation.ffmpeg_path"],
            "-y", "-loglevel", "error",
            "-f", "rawvideo", "-pix_fmt", "rgb24", "-s", f"{width}x{height}",
            "-r", f"{fps:g}", "-i", "-",
            "-vf", "pad=ceil(iw/2)*2:ceil(ih/2)*2",
            "-vcodec", "libx264", "-pix_fmt", "yuv420p",
            str(self.tmp),
        ]  # fmt: skip
        self.process = subprocess.Popen(command, stdin=subprocess.PIPE, stderr=subprocess.PIPE)

    def write(self, pixels: NDArray[np.uint8]) -> None:
        assert self.process.stdin is not None
        self.process.stdin.write(np.ascontiguousarray(pixels).tobytes())

    def close(self) -> None:
        assert self.process.stdin is not None
        self.process.stdin.close()
        error = self.process.stderr.read().decode(errors="replace") if self.process.stderr else ""
        if self.process.wait() != 0:
            self.tmp.unlink(missing_ok=True)
            raise InputError(f"ffmpeg could not write {self.path}: {error.strip()[:200]}")
        self.tmp.replace(self.path)
