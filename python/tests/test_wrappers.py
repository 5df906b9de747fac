"""The PettingZoo ParallelEnv and the Gymnasium-style vector env over relform.VecEnv."""

import numpy as np
import pytest

pettingzoo = pytest.importorskip("pettingzoo", reason="pip install './python[test]'")
from gymnasium.vector import AutoresetMode
from pettingzoo.test import parallel_api_test, parallel_seed_test

import relform


def test_the_parallel_env_passes_pettingzoos_api_test():
    parallel_api_test(relform.parallel_env(seed=0, level=2), num_cycles=1000)


def test_the_parallel_env_passes_the_api_test_as_agents_disconnect(repo):
    parallel_api_test(relform.parallel_env(config=repo / "configs" / "mpe-5-adaptation.toml"), num_cycles=600)


def test_the_parallel_env_is_seeded():
    parallel_seed_test(lambda: relform.parallel_env(level=1))


def test_disconnected_agents_leave_and_the_episode_ends_for_all(repo):
    env = relform.parallel_env(config=repo / "configs" / "mpe-5-adaptation.toml", render_mode="rgb_array")
    obs, infos = env.reset(seed=3)
    assert env.agents == env.possible_agents and len(obs) == 5
    left = []
    for t in range(500):
        acting = list(env.agents)
        obs, rewards, terms, truncs, infos = env.step({a: 1 for a in acting})
        left += [a for a in acting if a not in env.agents and not truncs[a]]
        if not env.agents:
            break
    assert left == ["agent_4", "agent_1"], "the schedule's agents, in its order"
    assert t == 499 and all(truncs.values()), "the 500-step limit cut the episode"
    assert "episode" in next(iter(infos.values()))
    assert env.state().shape == env.state_space.shape
    assert env.render().shape == (720, 720, 3)


def test_the_vector_env_flattens_agents_and_keeps_final_observations():
    env = relform.GymVectorEnv(config={"scenario": {"episode_length": 5}}, num_envs=3, seed=1)
    assert env.metadata["autoreset_mode"] == AutoresetMode.SAME_STEP
    obs, infos = env.reset(seed=2)
    assert env.num_envs == 12 and obs.shape == (12, env.single_observation_space.shape[0])
    for t in range(5):
        obs, rewards, terminated, truncated, infos = env.step(env.action_space.sample())
    assert rewards.shape == (12,) and truncated.all() and not terminated.any()
    assert infos["_final_obs"].all() and not np.array_equal(infos["final_obs"], obs)
    assert len(infos["episodes"]) == 3
