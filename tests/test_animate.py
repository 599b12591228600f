"""Animations of a run folder: frames, sizes, what a frame shows, and hostile input."""

from __future__ import annotations

import shutil
from pathlib import Path

import matplotlib
import numpy as np
import pytest
from matplotlib.colors import to_rgb
from PIL import Image

from formula_mpc.cli import main
from formula_mpc.errors import InputError
from formula_mpc.run_output import read_run
from formula_mpc.viz.animate import (
    DEADLOCK_COLOUR,
    DPI,
    FIGURE_WIDTH_IN,
    STATUS_EDGE,
    FrameRenderer,
    animate_run,
    frame_plan,
    mp4_available,
)
from formula_mpc.viz.run_plots import robot_colours
from short_runs import short_run, short_scenario_file


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return short_run(tmp_path_factory.mktemp("run"))


def test_default_frame_plan_plays_a_50_s_run_in_real_time_at_10_fps() -> None:
    plan = frame_plan(n_states=1001, dt=0.05, fps=None, every=None)
    assert plan.every == 2
    assert plan.fps == pytest.approx(10.0)
    assert len(plan.states) == 501
    assert len(plan.states) / plan.fps == pytest.approx(50.1)  # [s] of animation


def test_frame_plan_takes_every_kth_state_and_always_the_last() -> None:
    plan = frame_plan(n_states=10, dt=0.05, fps=None, every=4)
    assert plan.states.tolist() == [0, 4, 8, 9]
    assert plan.fps == pytest.approx(5.0)  # real time: one frame per 0.2 s
    assert frame_plan(9, 0.05, 20.0, None).states.tolist() == list(range(9))


@pytest.mark.parametrize(("fps", "every"), [(0.0, None), (-1.0, None), (1e3, None), (None, 0)])
def test_frame_plan_refuses_rates_and_skips_out_of_range(
    fps: float | None, every: int | None
) -> None:
    with pytest.raises(InputError):
        frame_plan(100, 0.05, fps, every)


def test_gif_has_one_frame_per_subsampled_state_of_the_figure_size(
    run_dir: Path, tmp_path: Path
) -> None:
    trajectory, scenario = read_run(run_dir)
    out = animate_run(run_dir, tmp_path / "a.gif", every=3)
    plan = frame_plan(len(trajectory.times), scenario.dt, None, 3)
    with Image.open(out) as gif:
        assert gif.format == "GIF"
        assert gif.n_frames == len(plan.states) == -(-len(trajectory.times) // 3)
        assert gif.size[0] == round(FIGURE_WIDTH_IN * DPI)
        assert gif.info["duration"] == round(1000 / plan.fps)
        for k in range(gif.n_frames):  # every frame decodes
            gif.seek(k)
            gif.convert("RGB")


def test_animation_defaults_to_animation_gif_in_the_run_folder(run_dir: Path) -> None:
    out = animate_run(run_dir)
    assert out == run_dir / "animation.gif"
    with Image.open(out) as gif:
        assert gif.n_frames == len(
            frame_plan(len(read_run(run_dir)[0].times), 0.05, None, None).states
        )


def _pixel(renderer: FrameRenderer, frame: np.ndarray, x: float, y: float) -> np.ndarray:
    """The RGB colour [0, 1] of the frame at the world point ``(x, y)``."""
    px, py = renderer.ax.transData.transform((x, y))
    return frame[frame.shape[0] - 1 - round(py), round(px)] / 255.0


def _has_colour(patch: np.ndarray, colour: str, tol: float = 0.08) -> bool:
    return bool((np.abs(patch / 255.0 - to_rgb(colour)).max(axis=-1) < tol).any())


def test_a_frame_draws_each_robot_at_its_state_with_status_outline_and_deadlock_ring(
    run_dir: Path,
) -> None:
    trajectory, scenario = read_run(run_dir)
    renderer = FrameRenderer(trajectory, scenario, "test")
    try:
        state = trajectory.states[10]
        n = scenario.n_robots
        quiet = renderer.render(0.5, state, np.ones(n, dtype=np.int8), np.zeros(n, dtype=bool))
        colours = robot_colours(scenario.roles())
        for i in range(n):
            assert np.allclose(_pixel(renderer, quiet, *state[i, :2]), to_rgb(colours[i]), atol=0.1)
        status = np.array([3] + [2] * (n - 1), dtype=np.int8)
        deadlock = np.array([True] + [False] * (n - 1))
        flagged = renderer.render(0.5, state, status, deadlock)
        r = scenario.robot_params().radius
        px, py = renderer.ax.transData.transform(state[0, :2])
        scale = (
            renderer.ax.transData.transform((r, 0))[0] - renderer.ax.transData.transform((0, 0))[0]
        )
        row, col = flagged.shape[0] - 1 - round(py), round(px)
        half = round(2.2 * scale)
        around = flagged[row - half : row + half + 1, col - half : col + half + 1]
        before = quiet[row - half : row + half + 1, col - half : col + half + 1]
        assert _has_colour(around, STATUS_EDGE[3][0]) and not _has_colour(before, STATUS_EDGE[3][0])
        assert _has_colour(around, DEADLOCK_COLOUR) and not _has_colour(before, DEADLOCK_COLOUR)
    finally:
        renderer.close()


def test_animate_writes_mp4_beside_the_gif_where_ffmpeg_is_installed(
    run_dir: Path, tmp_path: Path
) -> None:
    if not mp4_available():
        pytest.skip("ffmpeg is not installed: MP4 is not written")
    out = animate_run(run_dir, tmp_path / "a.gif", every=4)
    assert out.with_suffix(".mp4").stat().st_size > 0


def test_mp4_without_ffmpeg_is_refused_in_one_line(
    run_dir: Path,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    monkeypatch.setitem(matplotlib.rcParams, "animation.ffmpeg_path", "no-such-ffmpeg-binary")
    assert main(["animate", str(run_dir), "--out", str(tmp_path / "a.mp4")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "ffmpeg" in err
    assert main(["animate", str(run_dir), "--out", str(tmp_path / "a.gif"), "--every", "5"]) == 0
    assert "no MP4" in capsys.readouterr().out
    assert not (tmp_path / "a.mp4").exists()


def _damaged(run_dir: Path, tmp_path: Path, how: str) -> Path:
    folder = tmp_path / how
    shutil.copytree(run_dir, folder)
    (folder / "animation.gif").unlink(missing_ok=True)
    csv = folder / "trajectory.csv"
    lines = csv.read_text().splitlines()
    if how == "missing-csv":
        csv.unlink()
    elif how == "truncated-row":
        lines[5] = ",".join(lines[5].split(",")[:4])
        csv.write_text("\n".join(lines) + "\n")
    elif how == "not-a-number":
        cells = lines[7].split(",")
        cells[3] = "x1.5"
        lines[7] = ",".join(cells)
        csv.write_text("\n".join(lines) + "\n")
    elif how == "wrong-header":
        csv.write_text("a,b,c\n1,2,3\n")
    elif how == "missing-rows":
        csv.write_text("\n".join(lines[:-1]) + "\n")
    elif how == "empty":
        csv.write_text("")
    elif how == "binary":
        csv.write_bytes(b"\xff\xfe\x00garbage")
    elif how == "missing-scenario":
        (folder / "scenario.yaml").unlink()
    return folder


@pytest.mark.parametrize(
    "how",
    [
        "missing-csv",
        "truncated-row",
        "not-a-number",
        "wrong-header",
        "missing-rows",
        "empty",
        "binary",
        "missing-scenario",
    ],
)
def test_a_damaged_run_folder_is_refused_in_one_line_with_exit_2(
    run_dir: Path, tmp_path: Path, how: str, capsys: pytest.CaptureFixture[str]
) -> None:
    folder = _damaged(run_dir, tmp_path, how)
    for command in (["animate", str(folder)], ["export-mcap", str(folder)]):
        assert main(command) == 2, command
        err = capsys.readouterr().err
        assert err.startswith("formula: error: ") and err.count("\n") == 1, err
    assert not (folder / "animation.gif").exists()


def test_a_missing_run_folder_is_refused_in_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["animate", str(tmp_path / "nowhere")]) == 2
    assert (
        capsys.readouterr().err == f"formula: error: {tmp_path / 'nowhere'}: no such run folder\n"
    )


def test_an_unusable_out_is_refused_in_one_line(
    run_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("")
    for out in (str(tmp_path / "a.png"), str(blocker / "a.gif"), str(tmp_path)):
        assert main(["animate", str(run_dir), "--out", out]) == 2, out
        assert capsys.readouterr().err.count("\n") == 1


def test_run_with_animate_and_mcap_writes_both_after_the_contract_files(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    pytest.importorskip("mcap")
    scenario = short_scenario_file(tmp_path, duration=1.0)
    out = tmp_path / "run"
    argv = ["run", "--scenario", str(scenario), "--controller", "clf-cbf-qp", "--out", str(out)]
    assert main([*argv, "--quiet", "--no-plots", "--animate", "--mcap"]) == 0
    printed = capsys.readouterr().out
    assert "animation.gif" in printed and "run.mcap" in printed
    with Image.open(out / "animation.gif") as gif:
        assert gif.n_frames == len(frame_plan(21, 0.05, None, None).states)
    assert (out / "run.mcap").stat().st_size > 0
    assert (out / "metrics.json").is_file()
