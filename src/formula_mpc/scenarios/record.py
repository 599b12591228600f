"""Run records: a run's ``scenario.yaml`` with a digest, so that a replay can trust it.

A run writes its fully resolved scenario with a ``record`` entry first::

    record: {format: formula-run/1, version: 0.3.0, sha256: 9f86d0...}

``sha256`` is the hex SHA-256 of the canonical serialisation of the whole document as it
reads back, with ``record.sha256`` itself left out: JSON with sorted keys, no spaces,
ASCII only (``NaN``/``Infinity`` for non-finite floats). Any change to the content (a value
edited, a line deleted, the file truncated) changes the digest.

A scenario file is a *record* when it has a ``record`` entry, or when it lies in a run
folder (beside ``metrics.json`` or ``trajectory.csv``): there a missing header counts as
damage too. A record whose digest does not match is refused; with ``allow_edited`` it is
replayed and the replay is marked (``record.edited_from`` in the new ``scenario.yaml`` and
``edited_record: true`` in ``metrics.json``). Files without a header outside run folders
are hand-written scenarios and are read as they are.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from formula_mpc.scenarios.errors import ScenarioError
from formula_mpc.scenarios.yaml_loader import dump_yaml, load_yaml

RECORD_FORMAT = "formula-run/1"
"""Value of ``record.format`` that this reader understands."""
RUN_FOLDER_FILES = ("metrics.json", "trajectory.csv")
"""Files whose presence beside a ``scenario.yaml`` makes it a run record."""


@dataclass(frozen=True)
class RecordCheck:
    """What a scenario file's record header says about it.

    Attributes:
        is_record: The file is a run record (a header, or a run folder).
        edited: The digest is missing or does not match the content.
        claimed: The digest the header claims (``None`` without one).
    """

    is_record: bool
    edited: bool
    claimed: str | None


def digest(document: dict[str, Any]) -> str | None:
    """SHA-256 of ``document`` without ``record.sha256`` (module docstring); ``None`` for
    content that has no canonical form (keys that are not strings, values that are not
    JSON data), which no writer produces."""
    content = dict(document)
    header = content.get("record")
    if isinstance(header, dict):
        content["record"] = {k: v for k, v in header.items() if k != "sha256"}
    try:
        text = json.dumps(content, sort_keys=True, separators=(",", ":"), ensure_ascii=True)
    except (TypeError, ValueError):
        return None
    return hashlib.sha256(text.encode("ascii")).hexdigest()


def record_yaml(document: dict[str, Any], header: dict[str, Any]) -> str:
    """YAML text of a run record: ``record`` (``header`` plus ``format`` and ``sha256``)
    first, then ``document``; the digest is computed on the text as it reads back."""
    head = {"format": RECORD_FORMAT, **header}
    body = {k: v for k, v in document.items() if k != "record"}
    unsigned = load_yaml(dump_yaml({"record": head, **body}))
    head["sha256"] = digest(unsigned)
    if head["sha256"] is None:
        raise ValueError("a run record must be JSON data with string keys")
    return dump_yaml({"record": head, **body})


def check_record(data: dict[str, Any], path: Path | None) -> RecordCheck:
    """Whether ``data`` (a parsed scenario file at ``path``) is a record and intact.

    Raises:
        ScenarioError: for a ``record`` entry that is not a mapping or has another format.
    """
    source = path.name if path is not None else "<scenario>"
    header = data.get("record")
    in_run_folder = path is not None and any(
        (path.parent / name).exists() for name in RUN_FOLDER_FILES
    )
    if header is None:
        return RecordCheck(is_record=in_run_folder, edited=in_run_folder, claimed=None)
    if not isinstance(header, dict):
        raise ScenarioError(f"{source}: record: must be a mapping, got {type(header).__name__}")
    if header.get("format") != RECORD_FORMAT:
        raise ScenarioError(
            f"{source}: record.format: {header.get('format')!r} is not {RECORD_FORMAT!r}"
        )
    claimed = header.get("sha256")
    claimed = claimed if isinstance(claimed, str) else None
    actual = digest(data)
    edited = claimed is None or actual is None or claimed != actual
    return RecordCheck(is_record=True, edited=edited, claimed=claimed)


def accept_record(
    data: dict[str, Any], path: Path | None, *, allow_edited: bool = False
) -> RecordCheck:
    """Check a parsed scenario file's record and remove its header from ``data``.

    Raises:
        ScenarioError: (one line) for an edited or damaged record unless ``allow_edited``.
    """
    check = check_record(data, path)
    header = data.pop("record", None)
    if check.edited and not allow_edited:
        source = path.name if path is not None else "<scenario>"
        if header is None:
            what = "has no record header but lies in a run folder"
        elif check.claimed is None:
            what = "has no record.sha256"
        else:
            what = "does not match its record digest"
        raise ScenarioError(
            f"{source}: this run record {what}: it was edited or damaged; replay it anyway "
            "with --allow-edited (the replay is marked edited), or remove the record entry "
            "and move it out of the run folder to use it as a scenario of your own"
        )
    return check
