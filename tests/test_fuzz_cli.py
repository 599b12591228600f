"""Hostile input as the command line gets it: every case ends in a clean run (exit 0) or in
exactly one line ``formula: error: ...`` with exit 2, never a traceback or a hang.

Generated cases (hypothesis, derandomised so that a run is reproducible) mutate a tiny
valid scenario file, write raw YAML, build ``--params`` objects, draw argument lists,
damage weights files and damage a run record; each is run through ``formula_mpc.cli.main``
in this process (a few go through a real ``python -m formula_mpc.cli`` subprocess). Every
accepted case simulates at most a few steps, so the whole file stays fast.
"""

from __future__ import annotations

import contextlib
import copy
import io
import json
import math
import os
import shutil
import struct
import subprocess
import sys
import time
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from formula_mpc.barriers.neural import DEFAULT_WEIGHTS
from formula_mpc.cli import main
from formula_mpc.scenarios.yaml_loader import load_yaml

CASE_SECONDS = 15.0
"""Longest one case may take before it counts as a hang [s]."""

FUZZ = settings(
    derandomize=True,
    database=None,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)

TINY: dict[str, Any] = {
    "name": "tiny",
    "workspace": {"x_min": -2.0, "x_max": 2.0, "y_min": -1.0, "y_max": 1.0},
    "dt": 0.05,
    "duration": 0.1,
    "robots": [
        {"name": "A", "role": "leader", "start": [-1.0, 0.0, 0.0], "goal": [1.0, 0.0]},
        {"name": "B", "role": "follower", "slot": [-0.5, 0.0], "hears_leader": True},
    ],
    "obstacles": [{"x": 0.0, "y": 0.6, "r": 0.1}],
}
"""A valid two-robot scenario of two steps."""

CHEAP_METHODS = ("apf", "clf", "clf-cbf-qp", "mpc-cbf")
ALL_METHODS = (*CHEAP_METHODS, "mpc-clf", "formula")
GROUPS = ("safety", "barrier", "clf", "apf", "leader", "mpc", "deadlock", "bogus")
FIELDS = (
    "alpha1",
    "alpha2",
    "margin",
    "slack_weight",
    "kind",
    "weights",
    "sha256",
    "allow_uncertified",
    "beta",
    "position_gain",
    "cruise_speed",
    "horizon_steps",
    "error_weights",
    "input_weights",
    "max_iterations",
    "step_tolerance",
    "solver",
    "enabled",
    "turn_angle",
    "stall_window",
    "gamma",
    "lookahead",
    "nope",
)

HOSTILE_NUMBERS = st.sampled_from(
    [
        0,
        -1,
        1,
        3,
        2**63,
        -(10**30),
        10**400,
        0.0,
        -0.0,
        5e-324,
        1e-4,
        0.05,
        1.0,
        1e308,
        math.inf,
        -math.inf,
        math.nan,
    ]
)
HOSTILE = st.one_of(
    HOSTILE_NUMBERS,
    st.none(),
    st.booleans(),
    st.floats(allow_nan=True, allow_infinity=True),
    st.integers(-(10**20), 10**20),
    st.text(max_size=12),
    st.sampled_from(["010", "1:30", "NaN", "inf", "yes", "", "paper-4", "../../etc/passwd"]),
    st.lists(HOSTILE_NUMBERS, max_size=6),
    st.dictionaries(st.text(max_size=4), HOSTILE_NUMBERS, max_size=3),
)
"""Values of every type and size, the non-finite numbers included."""

SCENARIO_PATHS = (
    "name",
    "description",
    "dt",
    "duration",
    "goal_tolerance",
    "safety_distance",
    "sensing_radius",
    "seed",
    "workspace",
    "workspace.x_min",
    "workspace.x_max",
    "workspace.walls",
    "robot",
    "robot.radius",
    "robot.v_max",
    "robot.a_min",
    "robots",
    "robots.0",
    "robots.0.start",
    "robots.0.goal",
    "robots.0.name",
    "robots.0.role",
    "robots.1.slot",
    "robots.1.neighbors",
    "robots.1.hears_leader",
    "robots.1.start",
    "obstacles",
    "obstacles.0",
    "obstacles.0.r",
    "obstacles.0.x",
    "layout",
    "perturbation",
    "controller",
    "controller.name",
    "controller.params",
    "surprise",
)

LAYOUTS = st.fixed_dictionaries(
    {
        "kind": st.sampled_from(["corridor-clutter", "maze"]),
        "corridor_half_width": st.sampled_from([0.05, 0.3, 0.5, 5.0]),
        "edge_count": st.sampled_from([0, 1, 3, 50, 2000, 20_000]),
        "clutter_count": st.sampled_from([0, 2, 100, 10_000]),
        "max_tries": st.sampled_from([1, 10, 50, 10**6]),
    }
)


# -- running a case ---------------------------------------------------------------


def run_cli(argv: Sequence[str]) -> tuple[int, str]:
    """``main(argv)`` with stdout and stderr captured: (exit status, stderr)."""
    err, out = io.StringIO(), io.StringIO()
    tic = time.perf_counter()
    with (
        contextlib.redirect_stderr(err),
        contextlib.redirect_stdout(out),
        warnings.catch_warnings(record=True) as caught,
    ):
        warnings.simplefilter("always")
        try:
            code = main(list(argv))
        except SystemExit as exc:  # argparse: --help, --version and usage errors
            code = exc.code if isinstance(exc.code, int) else 2
    elapsed = time.perf_counter() - tic
    assert elapsed < CASE_SECONDS, f"{argv}: took {elapsed:.1f} s"
    for warning in caught:
        assert "\n" not in str(warning.message).strip(), str(warning.message)
    return code, err.getvalue()


def assert_clean(argv: Sequence[str], *, must_fail: bool = False) -> int:
    """Run ``argv``; require exit 0, or exit 2 with exactly one ``formula: error:`` line."""
    code, err = run_cli(argv)
    assert code in (0, 2), f"{argv}: exit {code}\n{err}"
    if code == 2:
        lines = err.splitlines()
        errors = [line for line in lines if line.startswith("formula: error: ")]
        assert len(lines) == 1 and len(errors) == 1, f"{argv}: stderr is not one line:\n{err}"
        assert "formula: error: formula:" not in err
    if must_fail:
        assert code == 2, f"{argv}: expected a refusal"
    return code


@pytest.fixture(scope="module")
def work(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A folder for the cases' files and outputs."""
    return tmp_path_factory.mktemp("fuzz")


def _run_args(scenario: Path | str, out: Path, method: str = "clf-cbf-qp") -> list[str]:
    return [
        "run",
        "--scenario",
        str(scenario),
        "--controller",
        method,
        "--out",
        str(out),
        "--no-plots",
        "--quiet",
    ]


def _child(node: Any, part: str) -> Any:
    """The container at ``part`` of ``node`` (a mapping entry made if missing), or ``None``."""
    if isinstance(node, list):
        return node[int(part)] if part.isdigit() and int(part) < len(node) else None
    if isinstance(node, dict):
        child = node.setdefault(part, {})
        return child if isinstance(child, dict | list) else None
    return None


def _set(document: dict[str, Any], path: str, value: Any) -> None:
    """Set a dotted path (list indices as numbers) in ``document``, where it exists."""
    *parents, last = path.split(".")
    node: Any = document
    for part in parents:
        node = _child(node, part)
    if isinstance(node, list) and last.isdigit() and int(last) < len(node):
        node[int(last)] = value
    elif isinstance(node, dict):
        node[last] = value


def _keep_short(document: dict[str, Any]) -> None:
    """An accepted case simulates a few steps: a duration that would be a valid long run
    is cut to four steps (durations past the step limit are kept, they are refused)."""
    dt, duration = document.get("dt"), document.get("duration")
    numbers = all(isinstance(v, int | float) and not isinstance(v, bool) for v in (dt, duration))
    if numbers and math.isfinite(dt) and math.isfinite(duration) and dt > 0 and duration > 0:
        steps = duration / dt
        if 4 < steps <= 1_000_000:
            document["duration"] = 4 * dt


# -- generated cases --------------------------------------------------------------


@settings(FUZZ, max_examples=200)
@given(
    edits=st.lists(
        st.tuples(st.sampled_from(SCENARIO_PATHS), st.one_of(HOSTILE, LAYOUTS)),
        min_size=1,
        max_size=3,
    ),
    method=st.sampled_from(CHEAP_METHODS),
)
def test_generated_scenario_files_end_cleanly(
    work: Path, edits: list[tuple[str, Any]], method: str
) -> None:
    document = copy.deepcopy(TINY)
    for path, value in edits:
        _set(document, path, value)
    _keep_short(document)
    file = work / "scenario.yaml"
    file.write_text(yaml.safe_dump(document))
    assert_clean(_run_args(file, work / "out-scenario", method))


RAW_FRAGMENTS = st.sampled_from(
    [
        "dt: 010\n",
        "duration: 1:30\n",
        "dt: !!python/object/apply:os.system ['true']\n",
        "name: !custom x\n",
        "a: &a [*a]\n",
        "a: &x [1]\nb: *x\n",
        "[" * 200 + "]" * 200 + "\n",
        "{" * 50 + "\n",
        "dt: .nan\n",
        "dt: 1e-400\n",
        "dt: 5e-324\n",
        "robots: []\n",
        "robots: yes\n",
        "\x00\x01\xff",
        "\ufeffname: bom\n",
        "--- \n--- \n",
        "name: tiny\nname: twice\n",
        "  bad indent\n nope\n",
        "obstacles: " + "[{x: 0, y: 0, r: 0.1}, " * 3 + "]\n",
        "%YAML 1.1\n---\nname: v\n",
        "duration: " + "9" * 5000 + "\n",
        "dt: 1e999999\n",
        "description: 2026-01-01\n",
        "name: !!binary aGVsbG8=\n",
        "robots: !!set {a, b}\n",
        "1: one\n",
        "? [a, b]\n: c\n",
    ]
)
APPENDED = ("description: 2026-01-01\n", "1: one\n", "? [a, b]\n: c\n", "x: !!set {a}\n", "dt: 1\n")


@settings(FUZZ, max_examples=80)
@given(fragments=st.lists(RAW_FRAGMENTS, min_size=1, max_size=4), keep=st.booleans())
def test_generated_raw_yaml_ends_cleanly(work: Path, fragments: list[str], keep: bool) -> None:
    base = yaml.safe_dump(TINY) if keep else ""
    file = work / "raw.yaml"
    file.write_bytes((base + "".join(fragments)).encode("utf-8", "surrogatepass"))
    assert_clean(_run_args(file, work / "out-raw"))


PARAM_GROUP = st.dictionaries(st.sampled_from(FIELDS), HOSTILE, max_size=3)
PARAMS = st.dictionaries(
    st.sampled_from(GROUPS), st.one_of(PARAM_GROUP, HOSTILE), min_size=1, max_size=3
)


def _nest(inner: st.SearchStrategy[Any]) -> st.SearchStrategy[Any]:
    return st.one_of(st.lists(inner, min_size=1, max_size=2), st.dictionaries(st.just("a"), inner))


DEEP = st.recursive(st.integers(0, 3), _nest, max_leaves=40)
"""Nested lists and objects, some deeper than ``--params`` accepts."""


@settings(FUZZ, max_examples=120)
@given(
    params=st.one_of(PARAMS, DEEP, st.lists(HOSTILE, max_size=2)),
    method=st.sampled_from(ALL_METHODS),
    no_deadlock=st.booleans(),
    as_text=st.sampled_from(
        [
            None,
            "{",
            '{"a": NaN}',
            "[" * 5000 + "]" * 5000,
            "x" * 70_000,
            '{"safety": {"alpha1": ' + "9" * 5000 + "}}",
        ]
    ),
)
def test_generated_params_end_cleanly(
    work: Path, params: Any, method: str, no_deadlock: bool, as_text: str | None
) -> None:
    text = as_text if as_text is not None else json.dumps(params, allow_nan=True)
    argv = [*_run_args(work / "tiny.yaml", work / "out-params", method), "--params", text]
    if no_deadlock:
        argv.append("--no-deadlock")
    (work / "tiny.yaml").write_text(yaml.safe_dump(TINY))
    assert_clean(argv)


TOKENS = st.sampled_from(
    [
        "--scenario",
        "--controller",
        "--seed",
        "--out",
        "--params",
        "--no-deadlock",
        "--no-plots",
        "--quiet",
        "--allow-edited",
        "--bogus",
        "-x",
        "--",
        "",
        "nosuch",
        "-1",
        "2147483648",
        "abc",
        "1e9",
        "{}",
        "[]",
        '{"mpc":',
        "/dev/null",
        "/proc/self/nope",
        "x" * 300,
        "apf",
        "formula",
        "\u00e9\u00e8",
    ]
)


@settings(FUZZ, max_examples=80)
@given(
    command=st.sampled_from(["run", "scenarios", "controllers", "nope"]),
    tokens=st.lists(TOKENS, max_size=5),
)
def test_generated_argument_lists_end_cleanly(work: Path, command: str, tokens: list[str]) -> None:
    (work / "tiny.yaml").write_text(yaml.safe_dump(TINY))
    a_file = work / "a-file"
    a_file.write_text("not a folder\n")
    fixed = _run_args(work / "tiny.yaml", work / "out-argv")[1:] if command == "run" else []
    rewritten = [str(a_file / "under") if t == "/proc/self/nope" else t for t in tokens]
    assert_clean([command, *fixed, *rewritten])


def _weights_bytes() -> bytes:
    return DEFAULT_WEIGHTS.read_bytes()


@settings(FUZZ, max_examples=40)
@given(
    damage=st.sampled_from(["truncate", "flip", "header_len", "append", "garbage", "header"]),
    where=st.integers(0, 40_000),
    sidecar=st.booleans(),
)
def test_generated_weights_files_end_cleanly(
    work: Path, damage: str, where: int, sidecar: bool
) -> None:
    data = bytearray(_weights_bytes())
    if damage == "truncate":
        data = data[: where % len(data)]
    elif damage == "flip":
        data[where % len(data)] ^= 0xFF
    elif damage == "header_len":
        data[:8] = struct.pack("<Q", where * 1_000_003)
    elif damage == "append":
        data += b"\0" * where
    elif damage == "garbage":
        data = bytearray(os.urandom(where % 512))
    else:
        (length,) = struct.unpack("<Q", bytes(data[:8]))
        header = json.loads(bytes(data[8 : 8 + length]))
        header[sorted(k for k in header if k != "__metadata__")[0]]["data_offsets"] = [0, where]
        text = json.dumps(header).encode()
        data = bytearray(struct.pack("<Q", len(text)) + text + bytes(data[8 + length :]))
    weights = work / "fuzzed.safetensors"
    weights.write_bytes(bytes(data))
    side = weights.with_suffix(".json")
    if sidecar:
        shutil.copyfile(DEFAULT_WEIGHTS.with_suffix(".json"), side)
    else:
        side.unlink(missing_ok=True)
    (work / "tiny.yaml").write_text(yaml.safe_dump(TINY))
    params = json.dumps({"barrier": {"weights": str(weights)}})
    argv = [*_run_args(work / "tiny.yaml", work / "out-weights", "formula"), "--params", params]
    assert_clean(argv, must_fail=bytes(data) != _weights_bytes())


@pytest.fixture(scope="module")
def record(work: Path) -> Path:
    """The ``scenario.yaml`` of a recorded run of the tiny scenario."""
    (work / "tiny.yaml").write_text(yaml.safe_dump(TINY))
    assert assert_clean(_run_args(work / "tiny.yaml", work / "recorded")) == 0
    return work / "recorded" / "scenario.yaml"


@settings(FUZZ, max_examples=60)
@given(
    damage=st.sampled_from(["delete", "truncate", "digit", "duplicate", "swap", "append"]),
    where=st.integers(0, 10_000),
    other=st.integers(0, 10_000),
)
def test_generated_damaged_records_are_refused(
    work: Path, record: Path, damage: str, where: int, other: int
) -> None:
    text = record.read_text()
    lines = text.splitlines(keepends=True)
    i, j = where % len(lines), other % len(lines)
    if damage == "delete":
        del lines[i]
    elif damage == "truncate":
        lines = [text[: where % len(text)]]
    elif damage == "digit":
        digits = [k for k, c in enumerate(text) if c.isdigit()]
        k = digits[where % len(digits)]
        lines = [text[:k] + str((int(text[k]) + 1 + other % 9) % 10) + text[k + 1 :]]
    elif damage == "duplicate":
        lines.insert(i, lines[i])
    elif damage == "append":
        lines.append(APPENDED[other % len(APPENDED)])
    else:
        lines[i], lines[j] = lines[j], lines[i]
    damaged = "".join(lines)
    folder = work / "damaged"
    folder.mkdir(exist_ok=True)
    (folder / "scenario.yaml").write_text(damaged)
    (folder / "metrics.json").write_text("{}\n")
    try:
        unchanged = load_yaml(damaged) == load_yaml(text)
    except yaml.YAMLError:
        unchanged = False
    replay = ["run", "--scenario", str(folder / "scenario.yaml"), "--out", str(work / "o")]
    assert_clean([*replay, "--no-plots", "--quiet"], must_fail=not unchanged)


# -- hand-written cases -----------------------------------------------------------


def _scenario(work: Path, name: str, **changes: Any) -> Path:
    document = copy.deepcopy(TINY)
    document.update(changes)
    path = work / f"{name}.yaml"
    path.write_text(yaml.safe_dump(document))
    return path


def test_hand_written_hostile_scenarios_are_refused_in_one_line(work: Path) -> None:
    still = copy.deepcopy(TINY["robots"])
    still[0]["goal"] = still[0]["start"][:2]
    layout = {"kind": "corridor-clutter", "corridor_half_width": 0.3, "edge_count": 1}
    team = [
        {"name": f"r{i}", "role": "leader", "start": [-1.9 + 0.0075 * i, 0.0, 0.0]}
        for i in range(512)
    ]
    cases = {
        "dt-denormal": {"dt": 5e-324},
        "dt-huge": {"dt": 5.0},
        "dt-nan": {"dt": math.nan},
        "zero-path-layout": {"robots": still, "layout": layout},
        "many-obstacles": {"layout": {**layout, "edge_count": 10_000, "clutter_count": 10_000}},
        "memory": {"robots": team, "dt": 1e-4, "duration": 100.0},
        "deadlock-not-mapping": {"controller": {"name": "formula", "params": {"deadlock": 3}}},
        "tuple-weights": {
            "controller": {"name": "mpc-clf", "params": {"mpc": {"error_weights": "abcd"}}}
        },
    }
    for name, changes in cases.items():
        tic = time.perf_counter()
        argv = _run_args(_scenario(work, name, **changes), work / "out")
        if "controller" in changes:  # replay the method the file names
            argv = [a for a in argv if a not in ("--controller", "clf-cbf-qp")]
        code, err = run_cli(argv)
        assert code == 2 and err.count("\n") == 1, (name, err)
        if "controller" not in changes:  # refused before a method (and its weights) loads
            assert time.perf_counter() - tic < 2.0, name
    _, err = run_cli(_run_args(work / "dt-nan.yaml", work / "out"))
    assert "got NaN" in err


def test_hand_written_hostile_files_are_refused_in_one_line(work: Path) -> None:
    big = work / "big.yaml"
    big.write_text("a: " + "x" * (2 << 20))
    ambiguous = work / "octal.yaml"
    ambiguous.write_text(yaml.safe_dump(TINY).replace("duration: 0.1", "duration: 010"))
    for path in (big, ambiguous, work, Path("/dev/zero"), work / "missing.yaml"):
        assert_clean(_run_args(path, work / "out"), must_fail=True)
    _, err = run_cli(_run_args(ambiguous, work / "out"))
    assert "'010' is ambiguous (YAML 1.1 reads it as 8)" in err


def test_an_oversized_weights_file_is_refused_without_reading_it(work: Path) -> None:
    huge = work / "huge.safetensors"
    with huge.open("wb") as handle:
        handle.truncate(8 << 30)  # sparse: 8 GiB on paper, nothing on disk
    shutil.copyfile(DEFAULT_WEIGHTS.with_suffix(".json"), huge.with_suffix(".json"))
    params = json.dumps({"barrier": {"weights": str(huge)}})
    tic = time.perf_counter()
    code, err = run_cli(
        [*_run_args(work / "tiny.yaml", work / "out", "formula"), "--params", params]
    )
    assert code == 2 and "exceeds the 4194304-byte limit" in err
    assert time.perf_counter() - tic < 2.0
    huge.unlink()


@pytest.mark.parametrize(
    "argv",
    [
        ["reproduce", "--scheduler", "bogus"],
        ["reproduce", "--scheduler", "tcp://127.0.0.1:1"],
        ["reproduce", "--scheduler", "tcp://host:99999"],
        ["reproduce", "--preset", "nope"],
        ["reproduce", "--workers", "0"],
        ["reproduce", "--workers", "many"],
        ["train", "--preset", "huge"],
        ["run", "--seed", "x"],
        [],
    ],
)
def test_bad_command_lines_are_refused_in_one_line(work: Path, argv: list[str]) -> None:
    if argv[:1] == ["reproduce"]:
        argv = [*argv, "--out", str(work / "sweep"), "--quiet"]
    assert_clean(argv, must_fail=True)


# -- the real command -------------------------------------------------------------


def _subprocess(argv: Sequence[str]) -> subprocess.CompletedProcess[str]:
    src = str(Path(__file__).resolve().parents[1] / "src")
    env = {**os.environ, "PYTHONPATH": src + os.pathsep + os.environ.get("PYTHONPATH", "")}
    return subprocess.run(
        [sys.executable, "-m", "formula_mpc.cli", *argv],
        capture_output=True,
        text=True,
        env=env,
        timeout=120,
        check=False,
    )


def test_the_real_command_refuses_hostile_input_in_one_line(work: Path, record: Path) -> None:
    edited = work / "edited.yaml"
    edited.write_text(record.read_text().replace("dt: 0.05", "dt: 0.04"))
    deep = "[" * 20_000 + "]" * 20_000
    cases = [
        _run_args(edited, work / "sub"),
        [*_run_args(work / "tiny.yaml", work / "sub"), "--params", deep],
        ["run", "--scenario", str(work / "tiny.yaml"), "--out", str(work / "sub"), "--bogus"],
    ]
    for argv in cases:
        done = _subprocess(argv)
        assert done.returncode == 2, done.stderr
        assert done.stderr.count("\n") == 1 and done.stderr.startswith("formula: error: ")
        assert "Traceback" not in done.stderr
    done = _subprocess([*_run_args(edited, work / "sub"), "--allow-edited"])
    assert done.returncode == 0, done.stderr
    assert json.loads((work / "sub" / "metrics.json").read_text())["edited_record"] is True
