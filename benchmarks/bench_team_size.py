"""Benchmark how the whole control step grows with the team: square grids of 9 to 49 robots.

Run on demand (not a test)::

    python benchmarks/bench_team_size.py                  # 3x3, 5x5, 7x7 grids
    python benchmarks/bench_team_size.py --sizes 3 5 7 9 --rounds 5
    python benchmarks/bench_team_size.py --method formula --sizes 5 7 --rounds 1

``paper-8``'s team is a 3x3 grid behind its leader; this benchmark builds ``g x g`` grids
of the same spacing (0.5 m; the leader front-centre, every follower hearing its grid
neighbours, the robots beside and behind the leader hearing it) in a clutter scaled with
the workspace (``paper-8``'s obstacle density and corridor), records a closed loop of
MPC-CLF (with ``MPCConfig.filtered()``'s solver settings, FORMULA's) and the
analytic-barrier QP filter on each (``--method formula``: FORMULA itself, with its
learned barrier, certified fallback and deadlock resolver), and replays every ``--every``-th
recorded step of the mission (until the leader reaches its goal) as
``bench_control_step.py`` does: the team step as the simulator runs it (``act_team``: the
team's MPCs in one batch, then ``SafetyFilter.certify`` on the batch), and the CLF+CBF-QP
baseline on the same observations (the reference of the ratio column).
Each step is timed in ``--rounds`` interleaved rounds; the table gives, per team size,
the median over steps of each step's fastest round (process CPU time) and of its median
round, the time per robot, and the step's share of the control period ``dt`` (50 ms:
what a real-time loop on one core must stay below). For a full-length run (no
``--duration``) it also says whether the whole team arrived (the metrics' ``success``)
and how many robots end within the goal tolerance of their slot in the rigid formation
around the leader (:func:`slot_distances`).
"""

from __future__ import annotations

import argparse
import time
from typing import Any

import numpy as np

from _machine import machine
from _replay import fastest, typical
from bench_control_step import Recorder, clf_cbf_qp_step, filtered, team_step_of, timed
from formula_mpc.controllers import make_controller
from formula_mpc.metrics import compute_metrics
from formula_mpc.scenarios import Scenario
from formula_mpc.scenarios.generators import resolve_scenario
from formula_mpc.scenarios.schema import scenario_from_dict
from formula_mpc.simulate import simulate

TARGET_MS = 50.0
"""The largest team's step must fit one 20-Hz control period on one core [ms]."""
SPACING = 0.5
"""Grid spacing of the formation, ``paper-8``'s [m]."""
CLUTTER_DENSITY = 14 / 45.0
"""``paper-8``'s clutter obstacles per square metre of workspace [1/m^2]."""


def grid_scenario(size: int, seed: int) -> Scenario:
    """A ``size x size`` grid team (``size`` odd, >= 3) crossing a seeded clutter.

    The leader is the front row's middle robot; followers stand in columns behind it,
    ``SPACING`` apart, each hearing its four grid neighbours (the leader's neighbours hear
    the leader). ``size = 3`` is ``paper-8``'s team (slots and hearing; other names and
    order) in its workspace, on its path, with its obstacle counts; larger grids get a
    workspace wider and longer by the formation's growth, a path longer by the same (so
    that the stretch between the start and goal footprints, where the 8 edge obstacles
    stand, stays ``paper-8``'s), the same corridor (0.35 m), clutter at ``paper-8``'s
    density, and a duration in proportion to the path.
    """
    if size < 3 or size % 2 == 0:
        raise ValueError(f"grid size must be odd and >= 3, got {size}")
    centre = size // 2
    depth = (size - 1) * SPACING  # the formation's length behind the leader [m]
    width = depth + 3.5  # paper-8's 4.5 m for 3 x 3
    start_x = depth + 0.5
    length = 7.5 + depth - SPACING * 2  # paper-8's 7.5 m for 3 x 3
    workspace = {"x_min": 0.0, "x_max": start_x + length + 1.0, "y_min": 0.0, "y_max": width}
    y = width / 2

    def name(column: int, row: int) -> str:
        return "L" if (column, row) == (0, centre) else f"F{column}_{row}"

    robots: list[dict[str, Any]] = []
    for column in range(size):
        for row in range(size):
            if (column, row) == (0, centre):
                robots.insert(
                    0,
                    {
                        "name": "L",
                        "role": "leader",
                        "start": [start_x, y, 0.0],
                        "goal": [start_x + length, y],
                    },
                )
                continue
            around = ((column - 1, row), (column + 1, row), (column, row - 1), (column, row + 1))
            near = [(c, r) for c, r in around if 0 <= c < size and 0 <= r < size]
            robots.append(
                {
                    "name": name(column, row),
                    "role": "follower",
                    "slot": [-column * SPACING, (row - centre) * SPACING],
                    "hears_leader": (0, centre) in near,
                    "neighbors": [name(c, r) for c, r in near if (c, r) != (0, centre)],
                }
            )
    area = (workspace["x_max"] - workspace["x_min"]) * width
    scenario = scenario_from_dict(
        {
            "name": f"grid-{size}x{size}",
            "description": f"Leader and {size * size - 1} followers in a {size}x{size} grid.",
            "workspace": workspace,
            "duration": round(50.0 * length / 7.5, 1),
            "robots": robots,
            "layout": {
                "kind": "corridor-clutter",
                "corridor_half_width": 0.35,
                "edge_count": 8,
                "clutter_count": round(CLUTTER_DENSITY * area),
                "max_tries": 1500,
            },
        },
        source=f"grid-{size}x{size}",
    )
    return resolve_scenario(scenario, seed)


def slot_distances(scenario: Scenario, states: np.ndarray) -> np.ndarray:
    """Each robot's distance to its slot in the rigid formation around the leader as it
    stands (its position and heading in ``states``), shape ``(N,)`` [m]; the leader's own
    entry is its distance to its goal. Unlike ``success``, which asks each follower to sit
    at its nominal position (its neighbours' positions plus offsets, so errors can add up
    along the grid), this measures the grid as a whole."""
    leader = scenario.roles().index("leader")
    x, y, theta = states[leader, :3]
    c, s = np.cos(theta), np.sin(theta)
    slots = scenario.slots()
    targets = np.column_stack(
        [x + c * slots[:, 0] - s * slots[:, 1], y + s * slots[:, 0] + c * slots[:, 1]]
    )
    out = np.linalg.norm(states[:, :2] - targets, axis=1)
    out[leader] = np.linalg.norm(states[leader, :2] - np.asarray(scenario.goals()[leader]))
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[3, 5, 7], help="odd grid sizes")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--every", type=int, default=10, help="replay every k-th recorded step")
    parser.add_argument("--rounds", type=int, default=3, help="timed replays of every step")
    parser.add_argument(
        "--method",
        choices=["mpc-clf+filter", "formula"],
        default="mpc-clf+filter",
        help="the team's stack: MPC-CLF with the analytic filter, or FORMULA itself",
    )
    parser.add_argument(
        "--duration",
        type=float,
        default=None,
        help="simulate only this long [s] (timing only: arrival is then not judged)",
    )
    args = parser.parse_args()
    if args.rounds < 1:
        parser.error("--rounds must be at least 1")
    if args.every < 1:
        parser.error("--every must be at least 1")
    if any(size < 3 or size % 2 == 0 for size in args.sizes):
        parser.error(f"--sizes must be odd and at least 3, got {args.sizes}")

    print(machine())
    rows = []
    for size in args.sizes:
        scenario = grid_scenario(size, args.seed)
        if args.duration is not None:
            scenario = scenario.model_copy(update={"duration": args.duration})
        period_ms = 1e3 * scenario.sim_config().dt  # the control period, the same for all
        stack = (
            filtered(scenario, {})
            if args.method == "mpc-clf+filter"
            else make_controller("formula", scenario.robot_params(), scenario.sim_config())
        )
        recorder = Recorder(stack, scenario.n_robots, [])
        started = time.perf_counter()
        trajectory = simulate(scenario, recorder)
        elapsed = time.perf_counter() - started
        metrics = compute_metrics(trajectory, scenario)
        # The mission: the steps until the leader arrives (a team that then waits for
        # stragglers in front of obstacles would otherwise fill the replay with cheap steps).
        arrival = metrics["time_to_goal_s"][scenario.roles().index("leader")]
        mission = len(recorder.steps) if arrival is None else round(arrival / scenario.dt)
        steps = [s for s in recorder.steps[1:mission] if len(s) == scenario.n_robots]
        steps = steps[:: args.every]
        far = slot_distances(scenario, trajectory.states[-1])
        tolerance = scenario.sim_config().goal_tolerance
        at_slot = int((far <= tolerance).sum())
        print(
            f"{scenario.name}: {scenario.n_robots} robots, {len(scenario.obstacles)} obstacles; "
            f"recorded {trajectory.n_steps} steps in {elapsed:.1f} s (collisions "
            f"{metrics['collisions']}, leader at its goal after "
            f"{'never' if arrival is None else f'{arrival:.1f} s'}, whole team arrived "
            f"{metrics['success']}, at the end {at_slot} of {scenario.n_robots} robots within "
            f"{tolerance} m of their slot around the leader or goal (farthest {far.max():.2f} "
            f"m), "
            f"formation error {metrics['avg_formation_error']:.3f} m, "
            f"filter active {metrics['filter_active_fraction']:.0%} of robot-steps, SQP "
            f"iterations {np.nanmean(trajectory.extras['iterations']):.2f} per solve); "
            f"replaying {len(steps)} steps of the mission x {args.rounds} rounds",
            flush=True,
        )
        if not steps:
            raise SystemExit(f"{scenario.name}: no step to replay (lower --every)")
        baseline = make_controller("clf-cbf-qp", scenario.robot_params(), scenario.sim_config())
        variants = {
            "team": team_step_of(stack),
            "clf-cbf-qp": clf_cbf_qp_step(baseline, [state.spec for _, state in steps[0]]),
        }
        for step in variants.values():  # warm-up
            step(steps[0])
        cpu: dict[str, list[list[float]]] = {name: [[] for _ in steps] for name in variants}
        for _ in range(args.rounds):
            for k, recorded in enumerate(steps):
                for name, step in variants.items():
                    cpu[name][k].append(timed(step, recorded)[1])
        best, seen = fastest(cpu["team"]), typical(cpu["team"])
        gauge = float(np.median(fastest(cpu["clf-cbf-qp"])))
        arrived = metrics["success"] if args.duration is None else "n/a"
        at_end = f"{at_slot}/{scenario.n_robots}" if args.duration is None else "n/a"
        rows.append((scenario.n_robots, len(steps), best, seen, gauge, arrived, at_end))
        print(
            f"  team step {np.median(best):.2f} ms cpu best ({np.median(best) / size**2:.3f} "
            f"per robot), CLF+CBF-QP {gauge:.2f} ms",
            flush=True,
        )

    print(
        f"\nwhole control step ({args.method}, team step) by team size; ms, median over "
        f"steps of each step's fastest / median of {args.rounds} rounds; period: dt = "
        f"{period_ms:.0f} ms; ratio: team step / CLF+CBF-QP's on the same steps)"
    )
    print(
        f"{'robots':>7}{'steps':>7}{'cpu best':>10}{'best p95':>10}{'cpu typ':>10}"
        f"{'per robot':>11}{'of period':>11}{'CLF+CBF-QP':>12}{'ratio':>8}{'arrived':>9}"
        f"{'at slot':>9}"
    )
    for robots, count, best, seen, gauge, arrived, at_end in rows:
        median = float(np.median(best))
        print(
            f"{robots:>7}{count:>7}{median:>10.2f}{np.percentile(best, 95):>10.2f}"
            f"{np.median(seen):>10.2f}{median / robots:>11.3f}{median / period_ms:>11.1%}"
            f"{gauge:>12.2f}{median / gauge:>8.2f}{arrived!s:>9}{at_end:>9}"
        )
    worst = max((float(np.median(best)) for _, _, best, *_ in rows), default=0.0)
    verdict = "meets" if worst <= TARGET_MS else "misses"
    print(f"\ntarget: every team step median <= {TARGET_MS} ms (20 Hz on one core): {verdict} it")


if __name__ == "__main__":
    main()
