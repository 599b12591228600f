"""Scenario files: the guarded YAML reader, the registry of packaged scenarios, loading.

Reading guards: a file is at most :data:`MAX_FILE_BYTES`, is parsed with
:func:`~formula_mpc.scenarios.yaml_loader.load_yaml` only (``yaml.SafeLoader`` with YAML 1.2
numbers and booleans; ambiguous YAML 1.1 scalars such as ``010`` or ``1:30`` refused),
must have a mapping at the top level, and may nest at most :data:`MAX_NESTING_DEPTH`
levels (checked iteratively after parsing, with YAML aliases followed at most
:data:`MAX_EXPANDED_NODES` entries deep). Every failure is a
:class:`ScenarioError` with a one-line message.

The registry is an explicit immutable mapping from name to a file in ``scenarios/data``
and a one-line description; ``tests/test_scenarios.py`` proves it matches the files on
disk (every file registered, every entry has its file, each file's ``name`` equals its
key).
"""

from __future__ import annotations

from collections.abc import Mapping
from importlib import resources
from importlib.resources.abc import Traversable
from pathlib import Path
from types import MappingProxyType
from typing import Any, NamedTuple

import yaml

from formula_mpc.scenarios.errors import ScenarioError
from formula_mpc.scenarios.generators import resolve_scenario
from formula_mpc.scenarios.record import RecordCheck, accept_record, check_record
from formula_mpc.scenarios.schema import Scenario, scenario_from_dict
from formula_mpc.scenarios.yaml_loader import dump_yaml, load_yaml

MAX_FILE_BYTES = 1 << 20
"""Largest scenario file accepted [bytes]."""
MAX_NESTING_DEPTH = 20
"""Deepest nesting of mappings and lists accepted in a scenario file."""
MAX_EXPANDED_NODES = 200_000
"""Most containers and entries a file may expand to once YAML aliases are followed."""


def _check_structure(data: Any, source: str) -> None:
    """Reject nesting deeper than MAX_NESTING_DEPTH and alias bombs, without recursion."""
    depth: dict[int, int] = {}
    size: dict[int, int] = {}
    open_nodes: set[int] = set()
    stack: list[tuple[Any, bool]] = [(data, False)]
    while stack:
        node, finished = stack.pop()
        key = id(node)
        items = node.values() if isinstance(node, dict) else node
        children = [c for c in items if isinstance(c, dict | list)]
        if not finished:
            if key in depth:
                continue
            if key in open_nodes:
                raise ScenarioError(f"{source}: a YAML alias refers to itself")
            open_nodes.add(key)
            stack.append((node, True))
            stack.extend((c, False) for c in children)
            continue
        open_nodes.discard(key)
        depth[key] = 1 + max((depth[id(c)] for c in children), default=0)
        size[key] = 1 + len(node) + sum(size[id(c)] for c in children)
        if depth[key] > MAX_NESTING_DEPTH:
            raise ScenarioError(f"{source}: nesting is deeper than {MAX_NESTING_DEPTH} levels")
        if size[key] > MAX_EXPANDED_NODES:
            raise ScenarioError(
                f"{source}: expands to more than {MAX_EXPANDED_NODES} entries (YAML aliases?)"
            )


def parse_scenario_yaml(text: str | bytes, source: str) -> dict[str, Any]:
    """Parse scenario YAML with the loading guards; returns the top-level mapping.

    Raises:
        ScenarioError: for oversized input, invalid YAML, nesting deeper than
            :data:`MAX_NESTING_DEPTH`, or a top level that is not a mapping.
    """
    n_bytes = len(text.encode() if isinstance(text, str) else text)
    if n_bytes > MAX_FILE_BYTES:
        raise ScenarioError(f"{source}: file is larger than {MAX_FILE_BYTES} bytes")
    try:
        data = load_yaml(text)
    except yaml.MarkedYAMLError as exc:
        mark = exc.problem_mark
        where = f" (line {mark.line + 1}, column {mark.column + 1})" if mark else ""
        problem = exc.problem or exc.context
        raise ScenarioError(f"{source}: invalid YAML: {problem}{where}") from None
    except yaml.YAMLError as exc:
        raise ScenarioError(f"{source}: invalid YAML: {exc}") from None
    except RecursionError:
        raise ScenarioError(
            f"{source}: nesting is deeper than {MAX_NESTING_DEPTH} levels"
        ) from None
    if not isinstance(data, dict):
        raise ScenarioError(
            f"{source}: top level must be a mapping of scenario fields, got {type(data).__name__}"
        )
    _check_structure(data, source)
    return data


def _read_file(path: Path) -> dict[str, Any]:
    try:
        with path.open("rb") as stream:
            raw = stream.read(MAX_FILE_BYTES + 1)
    except OSError as exc:
        raise ScenarioError(f"{path.name}: cannot read: {exc.strerror or exc}") from None
    return parse_scenario_yaml(raw, path.name)


def read_scenario_file(path: str | Path, *, allow_edited: bool = False) -> Scenario:
    """Read and validate one scenario file as written (layout not yet generated).

    A run record (:mod:`formula_mpc.scenarios.record`) must match its digest unless
    ``allow_edited``; its ``record`` header is not part of the scenario.

    Raises:
        ScenarioError: for a missing, oversized or invalid file, or an edited record.
    """
    path = Path(path)
    data = _read_file(path)
    accept_record(data, path, allow_edited=allow_edited)
    return scenario_from_dict(data, path.name)


def record_status(name_or_path: str | Path) -> RecordCheck:
    """The record check of a scenario file (a registered name is no record).

    Raises:
        ScenarioError: for a file that cannot be read or parsed.
    """
    if isinstance(name_or_path, str) and name_or_path in SCENARIOS:
        return RecordCheck(is_record=False, edited=False, claimed=None)
    path = Path(name_or_path)
    return check_record(_read_file(path), path)


def scenario_to_yaml(scenario: Scenario) -> str:
    """The resolved scenario (:meth:`Scenario.to_yaml_dict`) as YAML text."""
    return dump_yaml(scenario.to_yaml_dict(), default_flow_style=None)


class ScenarioEntry(NamedTuple):
    """One registered scenario."""

    file: str
    """File name inside ``formula_mpc/scenarios/data``."""
    description: str
    """One line for ``formula scenarios``."""


SCENARIOS: Mapping[str, ScenarioEntry] = MappingProxyType(
    {
        "paper-2": ScenarioEntry(
            "paper-2.yaml", "Leader and 2 followers in a triangle through seeded clutter."
        ),
        "paper-4": ScenarioEntry(
            "paper-4.yaml", "Leader and 4 followers in a wedge through denser clutter."
        ),
        "paper-4-faults": ScenarioEntry(
            "paper-4-faults.yaml",
            "paper-4 with 2 cm sensing noise, 20 % message drop and 100 ms delay.",
        ),
        "paper-4-robot-fault": ScenarioEntry(
            "paper-4-robot-fault.yaml",
            "paper-4 with follower F1 stopping at 5 s; F3 re-attaches to the leader.",
        ),
        "paper-8": ScenarioEntry(
            "paper-8.yaml", "Leader and 8 followers in a 3x3 grid through the densest clutter."
        ),
        "random-2": ScenarioEntry(
            "random-2.yaml",
            "Leader and 2 followers in a triangle among random obstacles, on its path too.",
        ),
        "random-4": ScenarioEntry(
            "random-4.yaml", "Leader and 4 followers in a wedge among denser random obstacles."
        ),
        "random-8": ScenarioEntry(
            "random-8.yaml",
            "Leader and 8 followers in a 3x3 grid among the densest random obstacles.",
        ),
        "intersection": ScenarioEntry(
            "intersection.yaml",
            "Four robots swap sides through the origin: the symmetric deadlock case.",
        ),
        "head-on": ScenarioEntry(
            "head-on.yaml",
            "Two robots swap places on one line, face to face: the two-robot deadlock.",
        ),
        "narrow-passage": ScenarioEntry(
            "narrow-passage.yaml", "Leader and 2 followers pass a wall through one gap 0.5 m wide."
        ),
        "moving-crossing": ScenarioEntry(
            "moving-crossing.yaml",
            "Leader and 2 followers cross the paths of four obstacles moving at 0.3 m/s.",
        ),
    }
)
"""Registered scenario name -> file and description."""


def data_dir() -> Traversable:
    """The packaged folder of scenario files."""
    return resources.files("formula_mpc.scenarios").joinpath("data")


def scenario_names() -> tuple[str, ...]:
    """Names of every registered scenario."""
    return tuple(SCENARIOS)


def scenario_descriptions() -> dict[str, str]:
    """Registered name -> one-line description."""
    return {name: entry.description for name, entry in SCENARIOS.items()}


def read_registered(name: str) -> Scenario:
    """Read and validate a registered scenario's file as written (layout not generated).

    Raises:
        ScenarioError: for an unknown name or an invalid file.
    """
    if name not in SCENARIOS:
        raise ScenarioError(f"unknown scenario {name!r}; registered: {', '.join(SCENARIOS)}")
    file = SCENARIOS[name].file
    with data_dir().joinpath(file).open("rb") as stream:
        raw = stream.read(MAX_FILE_BYTES + 1)
    return scenario_from_dict(parse_scenario_yaml(raw, file), file)


def read_scenario(name_or_path: str | Path, *, allow_edited: bool = False) -> Scenario:
    """A registered name or a YAML path, validated but not resolved.

    A ``str`` is a registered name if it is one, otherwise a path; a ``Path`` is a path.
    ``allow_edited`` replays an edited run record (see :func:`read_scenario_file`).

    Raises:
        ScenarioError: for an unknown name, a missing file, an invalid scenario or an
            edited record.
    """
    if isinstance(name_or_path, str) and name_or_path in SCENARIOS:
        return read_registered(name_or_path)
    path = Path(name_or_path)
    if not path.is_file():
        raise ScenarioError(
            f"unknown scenario {str(name_or_path)!r}: not a registered name "
            f"({', '.join(SCENARIOS)}) and no such file"
        )
    return read_scenario_file(path, allow_edited=allow_edited)


def load_scenario(
    name_or_path: str | Path, seed: int | None = None, *, allow_edited: bool = False
) -> Scenario:
    """Load a scenario and resolve it: obstacles generated, starts explicit, seed recorded.

    Args:
        name_or_path: A registered name (:func:`scenario_names`) or a path to a YAML file.
        seed: Layout seed (default 0 when the scenario has a ``layout``); a scenario
            without a layout ignores it but records it.
        allow_edited: Accept a run record whose digest does not match.

    Returns:
        The resolved scenario (``layout = None``).

    Raises:
        ScenarioError: with a one-line message naming the file and the field.
    """
    return resolve_scenario(read_scenario(name_or_path, allow_edited=allow_edited), seed)
