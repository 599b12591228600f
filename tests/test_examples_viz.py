"""The animation and MCAP examples run, in a short mode, as a user runs them."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _run_example(name: str, out: Path) -> str:
    env = {**os.environ, "PYTHONPATH": str(ROOT / "src"), "MPLBACKEND": "Agg"}
    command = [
        sys.executable,
        str(ROOT / "examples" / name),
        "--duration",
        "1.0",
        "--out",
        str(out),
    ]
    done = subprocess.run(
        command, env=env, capture_output=True, text=True, timeout=300, check=False
    )
    assert done.returncode == 0, done.stderr
    return done.stdout


def test_make_animation_writes_a_gif_of_one_frame_per_two_states(tmp_path: Path) -> None:
    printed = _run_example("make_animation.py", tmp_path / "run")
    # 1 s at dt 0.05: 21 states, every 2nd -> 11 frames
    assert re.search(r"20 steps -> .*animation\.gif: 11 frames of 512x\d+ px", printed), printed
    assert (tmp_path / "run" / "animation.gif").stat().st_size > 0


def test_open_mcap_log_prints_the_message_count_of_every_topic(tmp_path: Path) -> None:
    pytest.importorskip("mcap")
    printed = _run_example("open_mcap_log.py", tmp_path / "run")
    assert re.search(r"^\s+21\s+/robots/L/pose \(foxglove\.PoseInFrame\)$", printed, re.M), printed
    assert re.search(r"^\s+20\s+/robots/L/control \(formula_mpc\.RobotStep\)$", printed, re.M)
    assert re.search(r"^\s+21\s+/scene \(foxglove\.SceneUpdate\)$", printed, re.M)
