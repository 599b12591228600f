"""``formula``: the command-line interface. Each subcommand calls one library function."""

from __future__ import annotations

import argparse
import json
import sys
import warnings
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import NoReturn

from formula_mpc._version import __version__
from formula_mpc.errors import InputError

EXIT_BAD_INPUT = 2
"""Exit status for bad input (a one-line message)."""
EXIT_TRAINING_REFUSED = 1
"""Exit status of ``formula train`` when the certificate refuses the trained weights."""

_METRIC_ROWS = (
    ("safety_rate", "safety rate"),
    ("safety_rate_feasible", "safety rate (feasible steps)"),
    ("avg_formation_error", "avg formation error [m]"),
    ("avg_min_distance", "avg min distance [m]"),
    ("min_distance", "min distance [m]"),
    ("collisions", "collisions [steps]"),
    ("goal_reached", "goal reached"),
    ("steps", "steps"),
    ("filter_infeasible", "filter infeasible [robot-steps]"),
    ("workspace_exits", "workspace exits [states]"),
    ("barrier_kind", "barrier"),
    ("barrier_fallbacks", "barrier fallbacks [evaluations]"),
    ("control_time_ms_median", "control time median [ms]"),
)


def _format_value(value: object) -> str:
    if isinstance(value, float):
        return f"{value:.4f}"
    return "n/a" if value is None else str(value)


def metrics_table(metrics: dict[str, object]) -> str:
    """A short two-column text table of the headline metrics."""
    width = max(len(label) for _, label in _METRIC_ROWS)
    return "\n".join(
        f"  {label:<{width}}  {_format_value(metrics.get(key))}" for key, label in _METRIC_ROWS
    )


MAX_PARAMS_CHARS = 65_536
"""Longest ``--params`` JSON accepted [characters]."""
MAX_PARAMS_DEPTH = 8
"""Deepest nesting of objects and lists accepted in ``--params`` (groups hold fields,
fields hold at most a list)."""


def _json_depth(text: str) -> int:
    """Deepest bracket nesting of JSON text, counted without parsing (strings skipped)."""
    depth = deepest = 0
    in_string = escaped = False
    for char in text:
        if in_string:
            if escaped:
                escaped = False
            elif char == "\\":
                escaped = True
            elif char == '"':
                in_string = False
        elif char == '"':
            in_string = True
        elif char in "[{":
            depth += 1
            deepest = max(deepest, depth)
        elif char in "]}":
            depth -= 1
    return deepest


def _parse_params(text: str | None) -> dict[str, object]:
    if not text:
        return {}
    if len(text) > MAX_PARAMS_CHARS:
        raise InputError(f"--params: {len(text)} characters exceed the {MAX_PARAMS_CHARS} limit")
    if _json_depth(text) > MAX_PARAMS_DEPTH:
        raise InputError(f"--params: nesting is deeper than {MAX_PARAMS_DEPTH} levels")
    try:
        params = json.loads(text)
    except json.JSONDecodeError as exc:
        raise InputError(f"--params is not valid JSON: {exc.msg} at column {exc.colno}") from exc
    except ValueError as exc:  # e.g. an integer of more digits than Python converts
        raise InputError(f"--params: {one_line(exc)}") from exc
    if not isinstance(params, dict):
        raise InputError('--params must be a JSON object, e.g. \'{"safety": {"alpha1": 1.5}}\'')
    return params


parse_params = _parse_params
"""``--params`` JSON text checked and parsed (a one-line :class:`InputError` otherwise)."""


def _cmd_run(args: argparse.Namespace) -> int:
    from formula_mpc.run import run

    if args.mcap:
        from formula_mpc.mcap_log import require_mcap

        require_mcap()  # refused before the simulation, not after
    params = _parse_params(args.params) if args.params else None
    overrides = {"deadlock": {"enabled": False}} if args.no_deadlock else None
    result = run(
        args.scenario,
        args.controller,
        seed=args.seed,
        out=args.out,
        params=params,
        overrides=overrides,
        plots=not args.no_plots,
        progress=not args.quiet,
        max_wall_time=args.max_wall_time,
        allow_edited=args.allow_edited,
    )
    scenario = result.scenario
    print(f"{scenario.name} (seed {scenario.seed}) with {result.controller}:")
    print(metrics_table(result.metrics))
    if result.timed_out:
        print(f"timed out after {args.max_wall_time:g} s: wrote the steps simulated so far")
    print(f"wrote {', '.join(sorted(result.paths))} to {args.out}")
    if args.animate:
        _print_animation(args.out, None, None, None)
    if args.mcap:
        from formula_mpc.mcap_log import export_mcap

        print(f"wrote {export_mcap(args.out)}")
    return 0


def _print_animation(run_dir: str, out: str | None, fps: float | None, every: int | None) -> None:
    from formula_mpc.viz.animate import animate_run, mp4_available

    path = animate_run(run_dir, out, fps, every)
    if path.suffix.lower() == ".gif":
        if mp4_available():
            print(f"wrote {path} and {path.with_suffix('.mp4')}")
        else:
            print(f"wrote {path} (no MP4: ffmpeg is not installed)")
    else:
        print(f"wrote {path}")


def _cmd_animate(args: argparse.Namespace) -> int:
    _print_animation(args.run_dir, args.out, args.fps, args.every)
    return 0


def _cmd_export_mcap(args: argparse.Namespace) -> int:
    from formula_mpc.mcap_log import export_mcap

    print(f"wrote {export_mcap(args.run_dir, args.out)}")
    return 0


def _cmd_reproduce(args: argparse.Namespace) -> int:
    from formula_mpc.experiments import reproduce

    try:
        result = reproduce(
            args.preset,
            args.out,
            workers=args.workers,
            scheduler=args.scheduler,
            seeds=args.seeds,
            progress=not args.quiet,
            retry_errors=args.retry_errors,
            max_wall_time=args.max_wall_time,
        )
    except KeyboardInterrupt:
        print("formula: interrupted; rerun the same command to resume", file=sys.stderr)
        return 130
    for message in result.plan.skipped:
        print(f"note: {message}")
    if result.damaged:
        listed = "; ".join(result.damaged[:5]) + ("; ..." if len(result.damaged) > 5 else "")
        print(f"reran {len(result.damaged)} damaged runs: {listed}")
    if result.timed_out:
        print(f"note: {result.timed_out} runs timed out (status timeout in results.csv)")
    print(
        f"{len(result.rows)} runs ({result.ran} run now, {result.reused} reused, "
        f"{result.errors} with errors) on {result.workers} worker(s) in {result.elapsed_s:.1f} s"
    )
    table1 = result.paths.get("table1.md")
    if table1 is not None:
        rows = [
            line
            for line in Path(table1).read_text().split("## ", 2)[0].splitlines()
            if line.startswith("|")
        ]
        print("\n".join(rows))
    faults = result.paths.get("faults.md")
    if faults is not None:
        print(
            "\n".join(
                line for line in Path(faults).read_text().splitlines() if line[:2] in ("##", "| ")
            )
        )
    tables = [str(p) for name, p in result.paths.items() if not name.startswith("figures/")]
    n_figures = sum(name.startswith("figures/") for name in result.paths)
    print(f"wrote {', '.join(tables)} and {n_figures} figures in {Path(args.out) / 'figures'}")
    return 0


def _cmd_train(args: argparse.Namespace) -> int:
    try:
        from formula_mpc.training import train
    except ImportError as exc:
        raise InputError(
            f"training needs the train extra ({exc.name} is missing): "
            "pip install torch==2.13.0 && pip install -e '.[train]'"
        ) from exc
    from formula_mpc.config import TrainConfig

    config = TrainConfig.small() if args.preset == "small" else TrainConfig()
    if args.seed is not None:
        try:
            config = replace(config, seed=args.seed)
        except ValueError as exc:
            raise InputError(f"--seed: {exc}") from exc
    from formula_mpc.barriers.certificate import CertificateError

    try:
        report = train(config, args.out, progress=not args.quiet)
    except CertificateError as exc:
        print(f"formula: error: {one_line(exc)}", file=sys.stderr)
        return EXIT_TRAINING_REFUSED
    validation = report.validation
    print(
        f"wrote {report.weights} (sha256 {report.sha256[:16]}...), {report.sidecar}, "
        f"{report.figure}"
    )
    print(json.dumps(validation, indent=2)[:2000])
    return 0


def _cmd_scenarios(args: argparse.Namespace) -> int:
    from formula_mpc.scenarios import scenario_descriptions

    descriptions = scenario_descriptions()
    width = max(map(len, descriptions), default=0)
    for name, description in descriptions.items():
        print(f"{name:<{width}}  {description}")
    return 0


def _cmd_controllers(args: argparse.Namespace) -> int:
    from formula_mpc.controllers import controller_names

    for name in controller_names():
        print(name)
    return 0


class _Parser(argparse.ArgumentParser):
    """An argument parser whose usage errors are one line (``formula: error: ...``) with
    exit status 2, like every other bad input; ``--help`` is unchanged."""

    def error(self, message: str) -> NoReturn:
        command = self.prog.split(maxsplit=1)[1:]
        where = f"{command[0]}: " if command else ""
        self.exit(EXIT_BAD_INPUT, f"formula: error: {where}{one_line(message)}\n")


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``formula``."""
    parser = _Parser(
        prog="formula",
        description="Safe multi-robot formation control: FORMULA and its baselines.",
        epilog="Example: formula run --scenario paper-4 --controller clf-cbf-qp --seed 0 "
        "--out runs/demo",
    )
    parser.add_argument("--version", action="version", version=f"formula-mpc {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p_run = sub.add_parser("run", help="simulate one scenario with one method and write its folder")
    p_run.add_argument(
        "--scenario",
        default="paper-4",
        help="registered name (see `formula scenarios`) or a YAML file",
    )
    p_run.add_argument(
        "--controller",
        default=None,
        help="method name (see `formula controllers`); default: the one "
        "recorded in a run's scenario.yaml, else clf-cbf-qp",
    )
    p_run.add_argument("--seed", type=int, default=0, help="layout seed of a generated scenario")
    p_run.add_argument("--out", default="runs/demo", help="output folder")
    p_run.add_argument(
        "--params", default=None, help="JSON object of method parameter overrides by group"
    )
    p_run.add_argument(
        "--no-deadlock",
        action="store_true",
        help="run FORMULA without its deadlock resolver (ablation)",
    )
    p_run.add_argument(
        "--allow-edited",
        action="store_true",
        help="replay a run's scenario.yaml whose digest does not match (edited or damaged); "
        "the replay is marked edited",
    )
    p_run.add_argument("--no-plots", action="store_true", help="skip the PNG figures")
    p_run.add_argument("--quiet", action="store_true", help="no progress bar")
    p_run.add_argument(
        "--max-wall-time",
        type=float,
        default=None,
        metavar="SECONDS",
        help="end the run after this wall-clock time, writing the steps so far (timed_out)",
    )
    p_run.add_argument(
        "--animate",
        action="store_true",
        help="also write animation.gif (and animation.mp4 where ffmpeg is installed)",
    )
    p_run.add_argument(
        "--mcap", action="store_true", help="also write run.mcap (needs formula-mpc[log])"
    )
    p_run.set_defaults(func=_cmd_run)

    p_anim = sub.add_parser(
        "animate",
        help="write a GIF (and an MP4 where ffmpeg is installed) of a run folder",
        description="Robots, headings, obstacles, walls, formation links, filter status "
        "(outline), deadlock resolver (ring) and time. Default: real time at 10 frames/s.",
    )
    p_anim.add_argument("run_dir", metavar="RUN_DIR", help="a run folder of `formula run`")
    p_anim.add_argument(
        "--out", default=None, help="a .gif or .mp4 file (default: RUN_DIR/animation.gif)"
    )
    p_anim.add_argument("--fps", type=float, default=None, help="frames per second")
    p_anim.add_argument(
        "--every", type=int, default=None, metavar="K", help="draw every K-th recorded state"
    )
    p_anim.set_defaults(func=_cmd_animate)

    p_mcap = sub.add_parser(
        "export-mcap",
        help="write a run folder as an MCAP log for Foxglove (needs formula-mpc[log])",
    )
    p_mcap.add_argument("run_dir", metavar="RUN_DIR", help="a run folder of `formula run`")
    p_mcap.add_argument("--out", default=None, help="log file (default: RUN_DIR/run.mcap)")
    p_mcap.set_defaults(func=_cmd_export_mcap)

    p_rep = sub.add_parser(
        "reproduce",
        help="run the paper's experiment (Table I, Figs. 7-8) as a resumable sweep",
        description="Runs every (scenario, method, seed) of the preset, skipping runs "
        "already complete in --out, then writes results.csv, table1.md, deadlock.md, "
        "ablation.md, paired.md and figures/ (faults.md, faults.csv and "
        "figures/faults.png for --preset faults). Safe to interrupt and rerun.",
    )
    p_rep.add_argument(
        "--preset",
        default="quick",
        help="quick (minutes), random (the random worlds alone), full (100 seeds) or "
        "faults (every method against noise, message drop, delay and obstacle speed)",
    )
    p_rep.add_argument("--out", default="runs/reproduce", help="output folder")
    p_rep.add_argument(
        "--workers",
        type=int,
        default=None,
        help="worker processes; 1 = serial without Dask (default: every CPU if Dask is "
        "installed, else 1)",
    )
    p_rep.add_argument(
        "--scheduler", default=None, help="address of an existing Dask scheduler, tcp://HOST:PORT"
    )
    p_rep.add_argument("--seeds", type=int, default=None, help="seeds per cell (overrides preset)")
    p_rep.add_argument(
        "--retry-errors", action="store_true", help="rerun runs whose recorded result is an error"
    )
    p_rep.add_argument("--quiet", action="store_true", help="no progress bar")
    p_rep.add_argument(
        "--max-wall-time",
        type=float,
        default=None,
        metavar="SECONDS",
        help="wall-clock limit of each run; a run that reaches it is recorded as timeout",
    )
    p_rep.set_defaults(func=_cmd_reproduce)

    p_train = sub.add_parser(
        "train", help="train the neural CBF (two stages) and write weights + validation report"
    )
    p_train.add_argument("--out", default="weights", help="output folder")
    p_train.add_argument(
        "--preset",
        choices=("default", "small"),
        default="default",
        help="default: the shipped weights' config; small: a quick check",
    )
    p_train.add_argument("--seed", type=int, default=None, help="override the training seed")
    p_train.add_argument("--quiet", action="store_true", help="no progress bars")
    p_train.set_defaults(func=_cmd_train)

    p_scen = sub.add_parser("scenarios", help="list the registered scenarios")
    p_scen.set_defaults(func=_cmd_scenarios)
    p_ctrl = sub.add_parser("controllers", help="list the registered methods")
    p_ctrl.set_defaults(func=_cmd_controllers)
    from formula_mpc.nodes.commands import add_node_commands

    add_node_commands(sub)  # robot, world, deploy (docs/zenoh.md)
    return parser


def _one_line_warning(
    message: Warning | str,
    category: type[Warning],
    filename: str,
    lineno: int,
    line: str | None = None,
) -> str:
    """Warnings on the command line: one line each, no source location."""
    return f"formula: warning: {message}\n"


def one_line(message: object) -> str:
    """A message on one line: whitespace runs (newlines included) become one space, and a
    leading ``formula: error:`` (already the prefix of every CLI message) is dropped."""
    text = " ".join(str(message).split())
    return text.removeprefix("formula: error: ")


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point; returns the process exit code: 2 for bad input (:class:`InputError`,
    a missing file, a usage error), reported in exactly one line ``formula: error: ...``;
    any other exception is a bug and keeps its traceback."""
    args = build_parser().parse_args(argv)
    formatwarning, warnings.formatwarning = warnings.formatwarning, _one_line_warning
    try:
        return int(args.func(args))
    except (InputError, FileNotFoundError) as exc:
        print(f"formula: error: {one_line(exc)}", file=sys.stderr)
        return EXIT_BAD_INPUT
    finally:
        warnings.formatwarning = formatwarning


if __name__ == "__main__":
    sys.exit(main())
