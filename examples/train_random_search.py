"""Train a linear policy for one follower by random search, with the safety shield on.

The learner is the first follower of ``paper-4`` among FORMULA teammates
(``formula_mpc/ShieldedFormation-v0``: every action is projected onto FORMULA's barrier
rows before the world steps, so exploration never drives it into anything). The policy
is ``[a, omega] = clip(W obs)``; each iteration tries ``W + sigma D`` and ``W - sigma D``
for a few random directions ``D`` and steps along the better ones (basic random search,
Mania et al. 2018). A few minutes in full; ``--short`` (or ``SHORT=1``) is a smoke test::

    python examples/train_random_search.py
    python examples/train_random_search.py --short
"""

from __future__ import annotations

import argparse
import os
import time

import gymnasium
import numpy as np

import formula_mpc.envs  # noqa: F401  (registers the environments)
from formula_mpc.envs import EnvConfig


def episode_return(env: gymnasium.Env, weights: np.ndarray, seed: int) -> tuple[float, float]:
    """Return and smallest clearance of one episode with the linear policy ``weights``."""
    observation, _ = env.reset(seed=seed)
    low, high = env.action_space.low, env.action_space.high
    total, clearance = 0.0, np.inf
    done = False
    while not done:
        action = np.clip(weights @ observation, low, high).astype(np.float32)
        observation, reward, terminated, truncated, info = env.step(action)
        total += reward
        clearance = min(clearance, info["clearance"])
        done = terminated or truncated
    return total, clearance


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--short", action="store_true", default=bool(os.environ.get("SHORT")))
    parser.add_argument("--iterations", type=int, default=10)
    parser.add_argument("--directions", type=int, default=4)
    parser.add_argument("--episode-steps", type=int, default=120)
    parser.add_argument("--sigma", type=float, default=0.05)
    parser.add_argument("--step-size", type=float, default=0.02)
    args = parser.parse_args()
    if args.short:
        args.iterations, args.directions, args.episode_steps = 2, 1, 10

    env = gymnasium.make(
        "formula_mpc/ShieldedFormation-v0", config=EnvConfig(max_steps=args.episode_steps)
    )
    rng = np.random.default_rng(0)
    size = env.observation_space.shape[0]
    weights = np.zeros((2, size))
    s = env.unwrapped.world.sim.safety_distance
    tic = time.perf_counter()
    for iteration in range(args.iterations):
        directions = rng.standard_normal((args.directions, 2, size))
        plus, minus = [], []
        for d in directions:
            plus.append(episode_return(env, weights + args.sigma * d, seed=iteration)[0])
            minus.append(episode_return(env, weights - args.sigma * d, seed=iteration)[0])
        returns = np.array(plus + minus)
        scale = returns.std() or 1.0
        step = sum((p - m) * d for p, m, d in zip(plus, minus, directions, strict=True))
        weights += args.step_size / (args.directions * scale) * step
        score, clearance = episode_return(env, weights, seed=1000)
        print(
            f"iteration {iteration}: return {score:8.3f}, clearance {clearance:.3f} m "
            f"(s = {s} m), {time.perf_counter() - tic:.0f} s"
        )
    env.close()


if __name__ == "__main__":
    main()
