"""relform.VecEnv: shapes, buffers, episodes and statistics, reward components, errors."""

import numpy as np
import pytest

import relform

SHORT = {"scenario": {"episode_length": 30}}


def test_shapes_and_dtypes_follow_the_scenario():
    env = relform.VecEnv(num_envs=3, seed=1)
    assert (env.num_envs, env.num_agents, env.slots, env.num_actions) == (3, 4, 4, 7)
    obs, info = env.reset()
    assert obs.shape == (3, 4, env.obs_width) and obs.dtype == np.float32
    assert info["shared_obs"].shape == (3, 4, env.shared_obs_width)
    assert info["active"].dtype == np.bool_ and info["active"].all()
    obs, rewards, terminated, truncated, info = env.step(np.ones((3, 4), dtype=np.int32))
    assert rewards.shape == (3, 4) and rewards.dtype == np.float32
    assert terminated.shape == truncated.shape == (3,) and terminated.dtype == np.bool_
    assert len(env.action_table) == env.num_actions


def test_a_step_writes_into_the_same_buffers():
    env = relform.VecEnv(num_envs=2, seed=1)
    first, _ = env.reset()
    kept = first.copy()
    obs, rewards, *_ = env.step(np.ones((2, 4), dtype=np.int64))
    again, rewards_again, *_ = env.step(np.ones((2, 4), dtype=np.int64))
    assert obs is first and again is first and rewards is rewards_again
    assert not np.array_equal(kept, obs), "the buffer holds the new observations"


def test_a_seed_replays_its_episodes_and_reset_with_it_starts_over():
    def rollout(env, steps=20):
        rng = np.random.default_rng(0)
        out = [env.reset(seed=7)[0].copy()]
        for _ in range(steps):
            out.append(env.step(rng.integers(0, env.num_actions, (env.num_envs, env.slots)))[0].copy())
        return np.stack(out)

    a, b = relform.VecEnv(num_envs=4, seed=3), relform.VecEnv(num_envs=4, seed=99, threads=2)
    b.step(np.ones((4, 4), dtype=np.int64))
    _, info = b.reset()
    assert not info["reward_form"].any() and not info["episodes"], "a reset pays nothing"
    np.testing.assert_array_equal(rollout(a), rollout(b))
    np.testing.assert_array_equal(rollout(a), rollout(a))
    assert not np.array_equal(relform.VecEnv(num_envs=4, seed=8).reset()[0], rollout(a)[0])


def test_episode_statistics_sum_the_steps_rewards_and_components():
    # Constant actions for two 30-step episodes: each episode's returns are the sums of the
    # team's rewards and components the steps handed out, and the final observation is kept.
    env = relform.VecEnv(config=SHORT, num_envs=2, seed=5, level=1)
    env.reset()
    actions = np.ones((2, 4), dtype=np.int64)
    sums = np.zeros((2, 4))
    episodes = []
    for t in range(60):
        obs, rewards, terminated, truncated, info = env.step(actions)
        mean = lambda a: a.mean(axis=1)  # every agent is active: the team's mean
        sums += np.stack([mean(rewards), mean(info["reward_form"]), mean(info["reward_navi"]), mean(info["reward_avoid"])], 1)
        if (terminated | truncated).any():
            assert (terminated | truncated).all() and truncated.all(), "the time limit cut every env"
            assert not np.array_equal(info["final_obs"], obs), "the next episode has begun"
            for record in info["episodes"]:
                e = record["env"]
                assert record["length"] == 30
                np.testing.assert_allclose(
                    [record["return_total"], record["return_form"], record["return_navi"], record["return_avoid"]],
                    sums[e], rtol=1e-4, atol=1e-4,
                )
                sums[e] = 0
            episodes += info["episodes"]
    assert [r["env"] for r in episodes] == [0, 1, 0, 1]


def test_the_papers_reward_is_the_team_mean_of_equation_three(repo):
    # configs/paper.toml is the paper's eq. 3: r_i = r_form + α·r_navi,i + β·r_avoid,i, and
    # every agent learns from the team's mean (`reward.shared`).
    env = relform.VecEnv(config=repo / "configs" / "paper.toml", num_envs=3, seed=2, level=2)
    env.reset()
    alpha, beta = env.config["reward"]["alpha"], env.config["reward"]["beta"]
    assert (alpha, beta) == (5.0, 10.0)
    rng = np.random.default_rng(1)
    for _ in range(40):
        _, rewards, _, _, info = env.step(rng.integers(0, 7, (3, 4)))
        own = info["reward_form"] + alpha * info["reward_navi"] + beta * info["reward_avoid"]
        np.testing.assert_allclose(rewards, np.repeat(own.mean(1, keepdims=True), 4, 1), rtol=1e-5, atol=1e-6)


def test_bad_input_raises_value_errors_that_name_it(tmp_path):
    with pytest.raises(ValueError, match="agentz"):
        relform.VecEnv(config={"agentz": 3})
    with pytest.raises(ValueError, match="`agents` = 1"):
        relform.VecEnv(config={"agents": 1})
    with pytest.raises(ValueError, match="scenario.level"):
        relform.VecEnv(level=9)
    with pytest.raises(ValueError, match="num_envs|envs"):
        relform.VecEnv(num_envs=0)
    bad = tmp_path / "bad.toml"
    bad.write_text("[formation]\nside = -1.0\n")
    with pytest.raises(ValueError, match="formation.side"):
        relform.VecEnv(config=bad)
    with pytest.raises(OSError, match="missing.toml"):
        relform.VecEnv(config=tmp_path / "missing.toml")
    with pytest.raises(TypeError, match="config must be"):
        relform.VecEnv(config=3)
    env = relform.VecEnv(num_envs=2)
    env.reset()
    with pytest.raises(ValueError, match=r"shape \[2, 5\].*\(2, 4\)"):
        env.step(np.zeros((2, 5), dtype=np.int64))
    with pytest.raises(ValueError, match="action 7 of env 1, agent 2"):
        a = np.zeros((2, 4), dtype=np.int64)
        a[1, 2] = 7
        env.step(a)
    with pytest.raises(ValueError, match="action -1 of env 0, agent 0"):
        env.step(np.full((2, 4), -1))
    with pytest.raises(ValueError, match="env 2 does not exist"):
        env.render(2)


def test_a_config_dict_is_read_as_the_toml_file_it_stands_for(repo):
    from_file = relform.VecEnv(config=repo / "configs" / "mpe-3-triangle.toml", seed=4)
    from_dict = relform.VecEnv(config=from_file.config, seed=4)
    assert from_dict.config == from_file.config and from_dict.num_agents == 3
    np.testing.assert_array_equal(from_file.reset()[0], from_dict.reset()[0])


def test_a_disconnected_agent_leaves_the_active_mask(repo):
    env = relform.VecEnv(config=repo / "configs" / "mpe-5-adaptation.toml", num_envs=1)
    env.reset()
    for t in range(145):
        _, rewards, _, _, info = env.step(np.ones((1, 5), dtype=np.int64))
    assert list(info["active"][0]) == [True, True, True, True, False]
    assert rewards[0, 4] == 0.0 and info["reward_form"][0, 4] == 0.0


def test_render_draws_an_rgb_frame():
    env = relform.VecEnv(num_envs=2, level=2)
    env.reset()
    frame = env.render(1)
    assert frame.shape == (720, 720, 3) and frame.dtype == np.uint8
    assert len(np.unique(frame.reshape(-1, 3), axis=0)) > 3
