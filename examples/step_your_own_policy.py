"""Step a world yourself: your own function drives the leader, FORMULA the followers.

Each follower runs FORMULA's team step (``act_team``) on its own observation; the leader
runs ``my_leader_policy`` below, with no safety filter, so the followers treat it as a
robot that does not keep its half of the shared barrier conditions (docs/world.md)::

    python examples/step_your_own_policy.py            # the whole run, 45 s simulated
    python examples/step_your_own_policy.py --short    # 40 steps
"""

from __future__ import annotations

import argparse
import os

import numpy as np

from formula_mpc.controllers import make_controller
from formula_mpc.dynamics import wrap_angle
from formula_mpc.metrics import compute_metrics
from formula_mpc.world import World


def my_leader_policy(state: np.ndarray, goal: np.ndarray) -> np.ndarray:
    """Turn towards the goal and cruise at 0.3 m/s: ``[a, omega]``."""
    bearing = np.arctan2(goal[1] - state[1], goal[0] - state[0])
    return np.array([2.0 * (0.3 - state[3]), 2.0 * wrap_angle(bearing - state[2])])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--short", action="store_true", default=bool(os.environ.get("SHORT")))
    parser.add_argument("--scenario", default="paper-4")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    world = World(args.scenario)
    observations = world.reset(seed=args.seed)
    scenario = world.scenario
    formula = make_controller("formula", scenario.robot_params(), scenario.sim_config())
    leader = world.formation.leader
    goal = world.specs[leader].goal
    followers = [i for i in range(world.n_robots) if i != leader]
    states = [formula.init(world.specs[i]) for i in followers]

    steps = 40 if args.short else world.max_steps
    for _ in range(steps):
        inputs = np.zeros((world.n_robots, 2))
        infos: list = [None] * world.n_robots  # None: not a library controller
        inputs[leader] = my_leader_policy(observations[leader].state, goal)
        results = formula.act_team([observations[i] for i in followers], states)
        for k, (i, (u, state, info)) in enumerate(zip(followers, results, strict=True)):
            inputs[i], states[k], infos[i] = u, state, info
        observations, step = world.step(inputs, infos)
        if step.settled or step.truncated:
            break

    trajectory = world.trajectory()
    metrics = compute_metrics(trajectory, scenario)
    print(f"{trajectory.n_steps} steps, t = {trajectory.times[-1]:.2f} s")
    print(f"leader to goal: {np.linalg.norm(trajectory.states[-1, leader, :2] - goal):.2f} m")
    for key in ("min_distance", "collisions", "avg_formation_error", "success"):
        if key in metrics:
            print(f"{key}: {metrics[key]}")


if __name__ == "__main__":
    main()
