"""The node subcommands of ``formula``: ``robot``, ``world`` and ``deploy`` (docs/zenoh.md).

Each calls one library function (:func:`~formula_mpc.nodes.robot_node.run_robot`,
:func:`~formula_mpc.nodes.world_node.run_world`,
:func:`~formula_mpc.nodes.launcher.deploy`); nothing here imports Zenoh.
"""

from __future__ import annotations

import argparse
import sys
from typing import Any

from formula_mpc.errors import InputError


def _common(parser: argparse.ArgumentParser, *, zenoh: bool = True) -> None:
    parser.add_argument("--scenario", default="paper-8", help="registered name or a YAML file")
    parser.add_argument(
        "--controller", default=None, help="method name (default: as `formula run`)"
    )
    parser.add_argument("--seed", type=int, default=0, help="layout seed")
    parser.add_argument("--params", default=None, help="JSON object of parameter overrides")
    parser.add_argument(
        "--realtime",
        action="store_true",
        help="real-time clock at dt (late inputs held, deadline misses counted); default: lockstep",
    )
    if zenoh:
        parser.add_argument(
            "--run", default="formula", help="run name in the keys formula/<run>/..."
        )
        parser.add_argument("--config", default=None, help="a Zenoh JSON5 configuration file")
        parser.add_argument(
            "--listen",
            action="append",
            default=None,
            metavar="ENDPOINT",
            help="Zenoh endpoint to listen on",
        )
        parser.add_argument(
            "--connect",
            action="append",
            default=None,
            metavar="ENDPOINT",
            help="Zenoh endpoint to connect to",
        )


def _params(args: argparse.Namespace) -> dict[str, Any] | None:
    from formula_mpc.cli import parse_params

    return parse_params(args.params) if args.params else None


def _endpoints(
    values: list[str] | None, default: tuple[str, ...], config: str | None
) -> tuple[str, ...]:
    if values:
        return tuple(values)
    return () if config else default


def _cmd_robot(args: argparse.Namespace) -> int:
    from formula_mpc.nodes.robot_node import run_robot
    from formula_mpc.nodes.transport import DEFAULT_ENDPOINT

    return run_robot(
        args.scenario,
        args.name,
        controller=args.controller,
        params=_params(args),
        seed=args.seed,
        run_id=args.run,
        config=args.config,
        listen=_endpoints(args.listen, (), args.config),
        connect=_endpoints(args.connect, (DEFAULT_ENDPOINT,), args.config),
        realtime=args.realtime,
        die_at=args.die_at,
    )


def _print_result(metrics: dict[str, Any], out: str) -> None:
    from formula_mpc.cli import metrics_table

    print(metrics_table(metrics))
    rows = (
        ("clock", "clock"),
        ("run_status", "run"),
        ("deadline_misses", "deadline misses [robot-steps]"),
        ("deadline_miss_fraction", "deadline misses [fraction]"),
        ("messages_lost", "messages lost"),
        ("latency_ms_median", "latency median [ms]"),
        ("latency_ms_p99", "latency p99 [ms]"),
    )
    width = max(len(label) for _, label in rows)
    for key, label in rows:
        value = metrics.get(key)
        shown = f"{value:.4f}" if isinstance(value, float) else str(value)
        print(f"  {label:<{width}}  {shown}")
    print(f"wrote the run to {out}")


def _cmd_world(args: argparse.Namespace) -> int:
    from formula_mpc.nodes.transport import DEFAULT_ENDPOINT
    from formula_mpc.nodes.world_node import RunStoppedError, run_world

    try:
        result = run_world(
            args.scenario,
            args.out,
            controller=args.controller,
            params=_params(args),
            seed=args.seed,
            run_id=args.run,
            config=args.config,
            listen=_endpoints(args.listen, (DEFAULT_ENDPOINT,), args.config),
            connect=_endpoints(args.connect, (), args.config),
            realtime=args.realtime,
            duration=args.duration,
            ready_timeout=args.ready_timeout,
        )
    except RunStoppedError as exc:
        print(f"formula: {exc}", file=sys.stderr)
        return 1
    _print_result(result.metrics, args.out)
    for failure in result.failures:
        print(f"robot {failure['robot']} failed at t = {failure['t']:.2f} s: {failure['reason']}")
    return 0


def _cmd_deploy(args: argparse.Namespace) -> int:
    from formula_mpc.nodes.launcher import deploy

    kill = None
    if args.kill:
        name, _, at = args.kill.partition("@")
        try:
            kill = (name, float(at))
        except ValueError:
            raise InputError(f"--kill: expected NAME@SECONDS, got {args.kill!r}") from None
    try:
        result = deploy(
            args.scenario,
            args.out,
            realtime=args.realtime,
            controller=args.controller,
            seed=args.seed,
            params=_params(args),
            duration=args.duration,
            kill=kill,
            timeout=args.timeout,
        )
    except ValueError as exc:
        raise InputError(str(exc)) from None
    if result.metrics is not None:
        _print_result(result.metrics, args.out)
    for line in result.messages:
        print(f"formula: {line}")
    return result.exit_code


def add_node_commands(sub: Any) -> None:
    """Add ``robot``, ``world`` and ``deploy`` to the ``formula`` subparsers ``sub``."""
    p_robot = sub.add_parser("robot", help="one robot's controller as a Zenoh node")
    _common(p_robot)
    p_robot.add_argument("--name", required=True, help="the robot's name in the scenario")
    p_robot.add_argument(
        "--die-at", type=float, default=None, metavar="SECONDS", help=argparse.SUPPRESS
    )
    p_robot.set_defaults(func=_cmd_robot)

    p_world = sub.add_parser("world", help="the World as a Zenoh node; writes the run folder")
    _common(p_world)
    p_world.add_argument("--out", default="runs/world", help="output folder")
    p_world.add_argument("--duration", type=float, default=None, help="shorten the scenario [s]")
    p_world.add_argument(
        "--ready-timeout", type=float, default=120.0, help="wait for the robot nodes [s]"
    )
    p_world.set_defaults(func=_cmd_world)

    p_deploy = sub.add_parser(
        "deploy", help="run the world and one process per robot on this machine, print the metrics"
    )
    _common(p_deploy, zenoh=False)
    p_deploy.add_argument("--out", default="runs/deploy", help="output folder")
    p_deploy.add_argument("--duration", type=float, default=None, help="shorten the scenario [s]")
    p_deploy.add_argument(
        "--kill", default=None, metavar="NAME@SECONDS", help="kill robot NAME's node at that time"
    )
    p_deploy.add_argument("--timeout", type=float, default=None, help="wall-clock limit [s]")
    p_deploy.set_defaults(func=_cmd_deploy)


__all__ = ["add_node_commands"]
