"""Short run folders for the tests of the tools that read them (animation, MCAP log)."""

from __future__ import annotations

from pathlib import Path

from formula_mpc.run import run
from formula_mpc.scenarios import load_scenario, scenario_to_yaml

SHORT_RUN = Path(__file__).parent / "data" / "short-run.yaml"
"""paper-2 at layout seed 0 (3 robots, 18 obstacles), 5 s."""


def short_scenario_file(folder: Path, duration: float = 1.5) -> Path:
    """``short-run.yaml`` cut to ``duration`` seconds, written into ``folder``."""
    scenario = load_scenario(SHORT_RUN).model_copy(update={"duration": duration})
    path = folder / "short.yaml"
    path.write_text(scenario_to_yaml(scenario))
    return path


def short_run(folder: Path, controller: str = "formula", duration: float = 1.5) -> Path:
    """A complete run folder of ``short-run.yaml`` cut to ``duration`` seconds."""
    scenario = load_scenario(SHORT_RUN).model_copy(update={"duration": duration})
    run(scenario, controller, out=folder, plots=False)
    return folder
