"""The PettingZoo and Gymnasium environments, their registry and the shield."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

pytest.importorskip("pettingzoo")
gymnasium = pytest.importorskip("gymnasium")

from gymnasium.utils.env_checker import check_env  # noqa: E402
from pettingzoo.test import parallel_api_test  # noqa: E402

from formula_mpc.envs import (  # noqa: E402
    ENV_IDS,
    EnvConfig,
    FormationEnv,
    FormationParallelEnv,
    ShieldedParallelEnv,
)
from formula_mpc.safety_filter import FilterStatus  # noqa: E402


def test_the_library_imports_without_the_env_extra() -> None:
    code = (
        "import sys, formula_mpc.simulate, formula_mpc.world, formula_mpc.run; "
        "assert 'gymnasium' not in sys.modules and 'pettingzoo' not in sys.modules"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


def test_parallel_env_passes_the_pettingzoo_api_test() -> None:
    parallel_api_test(FormationParallelEnv("paper-4", EnvConfig(max_steps=40)), num_cycles=40)


def test_shielded_parallel_env_passes_the_pettingzoo_api_test() -> None:
    env = ShieldedParallelEnv(FormationParallelEnv("paper-4", EnvConfig(max_steps=20)))
    parallel_api_test(env, num_cycles=20)


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_registered_env_passes_the_gymnasium_checker(env_id: str) -> None:
    env = gymnasium.make(env_id, config=EnvConfig(max_steps=10))
    with pytest.warns(UserWarning):  # the checker's advice on unbounded, unnormalised boxes
        check_env(env.unwrapped, skip_render_check=True)


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_same_seed_same_episode_and_the_seed_picks_the_layout(env_id: str) -> None:
    def episode(seed: int) -> tuple[np.ndarray, np.ndarray]:
        env = gymnasium.make(env_id, config=EnvConfig(max_steps=5))
        first, _ = env.reset(seed=seed)
        env.action_space.seed(seed)
        observations = [first]
        for _ in range(5):
            observation, *_ = env.step(env.action_space.sample())
            observations.append(observation)
        return np.array(observations), env.unwrapped.world.obstacles

    a, obstacles_a = episode(1)
    b, obstacles_b = episode(1)
    _, obstacles_c = episode(2)
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(obstacles_a, obstacles_b)
    assert not np.array_equal(obstacles_a, obstacles_c)


def test_observation_reports_the_nearest_obstacle_in_the_body_frame() -> None:
    env = FormationParallelEnv("paper-4")
    observations, _ = env.reset(seed=0)
    world = env.world
    config = env.config
    leader = world.formation.leader
    x = world.states[leader]
    gaps = np.linalg.norm(world.obstacles[:, :2] - x[:2], axis=1) - world.obstacles[:, 2]
    gaps -= world.radius
    nearest = int(np.argmin(gaps))
    at = 3 + 4 + 6 * config.neighbours
    block = observations["L"][at : at + 5]
    c, s = np.cos(x[2]), np.sin(x[2])
    offset = world.obstacles[nearest, :2] - x[:2]
    expected = [c * offset[0] + s * offset[1], -s * offset[0] + c * offset[1]]
    if gaps[nearest] <= world.sim.sensing_radius:
        np.testing.assert_allclose(block[:2], expected, atol=1e-5)
        assert block[3] == pytest.approx(gaps[nearest], abs=1e-5) and block[4] == 1.0
    else:
        assert (block == 0.0).all()
    assert env.observation_space("L").contains(observations["L"])


def test_render_gives_an_rgb_image_of_the_workspace() -> None:
    env = FormationEnv("paper-4", render_mode="rgb_array")
    env.reset(seed=0)
    image = env.render()
    assert image is not None and image.dtype == np.uint8 and image.shape[2] == 3
    height, width = image.shape[:2]
    assert height / width == pytest.approx(4.5 / 10.0, abs=0.02)
    assert image.std() > 0  # something is drawn


def below_s_steps(shield: str | None, episodes: int, max_steps: int) -> int:
    """Steps of a uniform random policy on paper-4 that end closer than s to something;
    every robot filter-feasible when shielded."""
    env = FormationParallelEnv("paper-4", EnvConfig(max_steps=max_steps), shield=shield)
    s = env.world.sim.safety_distance
    count = 0
    for episode in range(episodes):
        env.reset(seed=episode)
        for agent in env.possible_agents:
            env.action_space(agent).seed(episode)
        while env.agents:
            actions = {a: env.action_space(a).sample() for a in env.agents}
            _, _, _, _, infos = env.step(actions)
            count += min(info["clearance"] for info in infos.values()) < s - 1e-9
            if shield is not None:
                assert all(i["filter_status"] != FilterStatus.INFEASIBLE for i in infos.values())
    return count


def test_shield_keeps_a_random_policy_clear_of_everything() -> None:
    assert below_s_steps(None, episodes=5, max_steps=200) > 0  # unshielded, it comes too close
    assert below_s_steps("analytic", episodes=3, max_steps=60) == 0


def test_learner_actions_are_applied_within_the_robots_box() -> None:
    env = FormationEnv("paper-4", config=EnvConfig(max_steps=3))
    env.reset(seed=0)
    _, reward, terminated, truncated, info = env.step(np.array([1.0, 2.0], dtype=np.float32))
    params = env.world.dynamics.params
    assert params.a_min <= info["applied_action"][0] <= params.a_max
    assert np.isfinite(reward) and not terminated and not truncated
