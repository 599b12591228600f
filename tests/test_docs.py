"""Documentation that must not drift from the code."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_defaults_table_lists_every_current_default() -> None:
    generated = subprocess.run(
        [sys.executable, str(ROOT / "scripts" / "defaults_table.py")],
        check=True,
        capture_output=True,
        text=True,
    ).stdout
    committed = (ROOT / "docs" / "defaults.md").read_text()
    assert generated == committed, "run: python scripts/defaults_table.py > docs/defaults.md"


def test_readme_gives_exactly_the_two_setup_commands_first() -> None:
    readme = (ROOT / "README.md").read_text()
    setup = readme.split("## Set up", 1)[1].split("##", 1)[0]
    commands = [line.strip() for line in setup.splitlines() if line.strip().startswith("make ")]
    assert commands == ["make demo", "make test"]
    ci = (ROOT / ".ci" / "run").read_text()
    assert "make test" in ci
