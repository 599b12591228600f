"""Moving obstacles are drawn where they are: animation frames, MCAP scenes, env images,
trajectory plot."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from formula_mpc.envs import FormationEnv
from formula_mpc.mcap_log import export_mcap
from formula_mpc.obstacle_motion import moving_mask
from formula_mpc.run import run
from formula_mpc.run_output import read_run
from formula_mpc.scenarios import scenario_from_dict
from formula_mpc.viz.animate import FrameRenderer
from formula_mpc.viz.run_plots import plot_trajectory

GREY = np.array([0.6, 0.6, 0.6])


def _scenario():
    """A robot driving along y = 1 and two obstacles: one static at (4.5, 2.5), one
    crossing upwards at 0.4 m/s from (3, 0.3), 3 s."""
    return scenario_from_dict(
        {
            "name": "moving-drawing",
            "workspace": {"x_min": 0.0, "x_max": 6.0, "y_min": 0.0, "y_max": 3.0},
            "duration": 3.0,
            "robots": [
                {"name": "L", "role": "leader", "start": [0.5, 1.0, 0.0], "goal": [5.5, 1.0]}
            ],
            "obstacles": [
                {"x": 4.5, "y": 2.5, "r": 0.2},
                {
                    "x": 3.0,
                    "y": 0.3,
                    "r": 0.2,
                    "motion": {"kind": "constant-velocity", "velocity": [0.0, 0.4]},
                },
            ],
        },
        source="moving-drawing.yaml",
    )


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder = tmp_path_factory.mktemp("moving-run")
    run(_scenario(), "clf-cbf-qp", out=folder, plots=False)
    return folder


def test_moving_mask_marks_exactly_the_obstacles_that_leave_their_start(run_dir: Path) -> None:
    trajectory, _ = read_run(run_dir)
    assert moving_mask(trajectory.obstacles).tolist() == [False, True]
    assert moving_mask(None, 3).tolist() == [False, False, False]


def test_an_animation_frame_draws_the_moving_obstacle_at_its_recorded_position(
    run_dir: Path,
) -> None:
    trajectory, scenario = read_run(run_dir)
    renderer = FrameRenderer(trajectory, scenario, "moving")
    try:
        first, last = 0, len(trajectory.times) - 1
        start, end = trajectory.obstacles[first, 1, :2], trajectory.obstacles[last, 1, :2]
        assert np.linalg.norm(end - start) > 0.5  # it has moved well over its radius
        for k, here, away in ((first, start, end), (last, end, start)):
            frame = renderer.render(
                float(trajectory.times[k]), trajectory.states[k], np.ones(1), None, k
            )

            def colour(point: np.ndarray, frame: np.ndarray = frame) -> np.ndarray:
                px, py = renderer.ax.transData.transform(point)
                return frame[frame.shape[0] - 1 - round(py), round(px)] / 255.0

            np.testing.assert_allclose(colour(here), GREY, atol=0.05)
            assert np.abs(colour(away) - GREY).max() > 0.2  # not drawn where it is not
            np.testing.assert_allclose(colour(np.array([4.5, 2.5])), GREY, atol=0.05)
    finally:
        renderer.close()


def test_every_mcap_scene_holds_the_moving_obstacle_where_it_is(
    run_dir: Path, tmp_path: Path
) -> None:
    reader = pytest.importorskip("mcap.reader")
    path = export_mcap(run_dir, tmp_path / "run.mcap")
    trajectory, _ = read_run(run_dir)
    with open(path, "rb") as stream:
        scenes = [
            json.loads(message.data)
            for _, channel, message in reader.make_reader(stream).iter_messages()
            if channel.topic == "/scene"
        ]
    assert len(scenes) == len(trajectory.times)
    for k, scene in enumerate(scenes):
        entities = {e["id"]: e for e in scene["entities"]}
        (cylinder,) = entities["moving_obstacles"]["cylinders"]
        centre = [cylinder["pose"]["position"][axis] for axis in ("x", "y")]
        np.testing.assert_allclose(centre, trajectory.obstacles[k, 1, :2], atol=1e-9)
        assert cylinder["size"]["x"] == pytest.approx(0.4)
    static = {e["id"]: e for e in scenes[0]["entities"]}["obstacles"]["cylinders"]
    assert [[c["pose"]["position"]["x"], c["pose"]["position"]["y"]] for c in static] == [
        [4.5, 2.5]
    ]


def test_the_environment_image_follows_the_moving_obstacle() -> None:
    env = FormationEnv(_scenario(), render_mode="rgb_array")
    env.reset(seed=0)

    def colour(image: np.ndarray, point: np.ndarray) -> np.ndarray:
        """Pixel at a world point; the image spans the 6 m x 3 m workspace exactly."""
        height, width = image.shape[:2]
        column = int(point[0] / 6.0 * width)
        row = int((1.0 - point[1] / 3.0) * height)
        return image[min(row, height - 1), min(column, width - 1)] / 255.0

    before = env.render()
    start = env.world.obstacles[1, :2].copy()
    for _ in range(20):  # 1 s: the obstacle moves 0.4 m, twice its radius
        env.step(np.zeros(env.action_space.shape, dtype=np.float32))
    after = env.render()
    end = env.world.obstacles[1, :2].copy()
    env.close()
    assert before is not None and after is not None
    assert np.linalg.norm(end - start) == pytest.approx(0.4)
    np.testing.assert_allclose(colour(before, start), 0.55, atol=0.03)
    np.testing.assert_allclose(colour(after, end), 0.55, atol=0.03)
    assert np.abs(colour(after, start) - 0.55).max() > 0.2


def test_the_trajectory_plot_draws_the_moving_obstacle_at_its_end(run_dir: Path) -> None:
    trajectory, scenario = read_run(run_dir)
    figure = plot_trajectory(trajectory, scenario)
    ax = figure.axes[0]
    filled = [p.center for p in ax.patches if getattr(p, "fill", False) and p.get_radius() == 0.2]
    np.testing.assert_allclose(
        sorted(map(tuple, filled)),
        sorted([(4.5, 2.5), tuple(trajectory.obstacles[-1, 1, :2])]),
        atol=1e-9,
    )
