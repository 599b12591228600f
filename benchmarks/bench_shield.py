"""A random policy on ``paper-4`` in the PettingZoo environment, with and without the shield.

Counts, over seeded episodes, the steps that end in contact (some robot's clearance below
zero: the episode then terminates) and the steps that end closer than ``s``; with the
shield both should be zero. Every episode's layout seed and the action sampler's seed are
the episode number, so a run is reproducible::

    python benchmarks/bench_shield.py                  # 100 episodes of 200 steps
    python benchmarks/bench_shield.py --episodes 5 --max-steps 50
"""

from __future__ import annotations

import argparse
import time
from dataclasses import dataclass

import numpy as np

from _machine import machine
from formula_mpc.envs import EnvConfig, FormationParallelEnv


@dataclass(frozen=True)
class Tally:
    """What a set of episodes did."""

    episodes: int
    steps: int
    contact_steps: int
    below_s_steps: int
    contact_episodes: int
    infeasible_robot_steps: int
    seconds: float


def run(episodes: int, max_steps: int, shield: str | None, scenario: str = "paper-4") -> Tally:
    """``episodes`` random-policy episodes (uniform actions in each robot's box)."""
    env = FormationParallelEnv(scenario, EnvConfig(max_steps=max_steps), shield=shield)
    s = env.world.sim.safety_distance
    steps = contact = below = contact_episodes = infeasible = 0
    tic = time.perf_counter()
    for episode in range(episodes):
        env.reset(seed=episode)
        for agent in env.possible_agents:
            env.action_space(agent).seed(episode)
        touched = False
        while env.agents:
            actions = {a: env.action_space(a).sample() for a in env.agents}
            _, _, _, _, infos = env.step(actions)
            clearance = np.array([info["clearance"] for info in infos.values()])
            infeasible += sum(info["filter_status"] == 3 for info in infos.values())
            steps += 1
            contact += bool((clearance < 0.0).any())
            below += bool((clearance < s - 1e-9).any())
            touched |= bool((clearance < 0.0).any())
        contact_episodes += touched
    return Tally(
        episodes, steps, contact, below, contact_episodes, infeasible, time.perf_counter() - tic
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--max-steps", type=int, default=200)
    parser.add_argument("--barrier", default="analytic", choices=["analytic", "neural"])
    args = parser.parse_args()
    print(machine())
    print(f"paper-4, random policy, {args.episodes} episodes of at most {args.max_steps} steps")
    print(
        "shield     episodes  steps  contact_steps  below_s_steps  contact_episodes  "
        "infeasible_robot_steps  seconds"
    )
    for shield in (None, args.barrier):
        t = run(args.episodes, args.max_steps, shield)
        print(
            f"{shield or 'none':<10} {t.episodes:>8} {t.steps:>6} {t.contact_steps:>14} "
            f"{t.below_s_steps:>14} {t.contact_episodes:>17} {t.infeasible_robot_steps:>23} "
            f"{t.seconds:>8.1f}"
        )


if __name__ == "__main__":
    main()
