"""Every example runs headless, in its short mode."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def run_example(name: str) -> str:
    env = {**os.environ, "PYTHONPATH": str(ROOT / "src"), "MPLBACKEND": "Agg"}
    done = subprocess.run(
        [sys.executable, str(ROOT / "examples" / name), "--short"],
        check=True,
        capture_output=True,
        text=True,
        env=env,
        timeout=300,
    )
    return done.stdout


def test_step_your_own_policy_runs_without_collisions() -> None:
    out = run_example("step_your_own_policy.py")
    assert "40 steps" in out
    assert "collisions: 0" in out


def test_train_random_search_runs_and_keeps_clearance() -> None:
    pytest.importorskip("gymnasium")
    pytest.importorskip("pettingzoo")
    out = run_example("train_random_search.py")
    lines = [line for line in out.splitlines() if line.startswith("iteration")]
    assert len(lines) == 2
    clearances = [float(line.split("clearance")[1].split()[0]) for line in lines]
    assert min(clearances) >= 0.05
