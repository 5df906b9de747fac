"""A Gymnasium-style vector environment over every agent of every relform environment.

For single-policy learners (parameter sharing, as relform's own MAPPO): sub-environment k is
agent slot ``k % N`` of environment ``k // N``, so ``num_envs = E · N``. Observations are
(E·N, obs_width) float32, actions (E·N,) action indices, rewards (E·N,) each agent's learning
reward. An environment's episode ends for all of its agents at once, and its next episode begins
in the same step (Gymnasium's ``AutoresetMode.SAME_STEP``): the final observations are in
``infos["final_obs"]`` where ``infos["_final_obs"]`` is set. A slot whose agent does not act
is flagged ``infos["active"] == False`` and its actions are ignored: one whose agent left
(disconnected) is paid 0, a car frozen where it crashed is still paid its slot's share of the
formation, to the episode's end.
"""

from __future__ import annotations

import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv

from relform._relform import VecEnv


class GymVectorEnv(VectorEnv):
    metadata = {"autoreset_mode": AutoresetMode.SAME_STEP, "render_modes": ["rgb_array"]}

    def __init__(self, config=None, num_envs=1, seed=0, threads=1, level=None, render_mode=None):
        self._env = VecEnv(config=config, num_envs=num_envs, seed=seed, threads=threads, level=level)
        self._slots = self._env.slots
        self.num_envs = num_envs * self._slots
        self.render_mode = render_mode
        width = self._env.obs_width
        self.single_observation_space = spaces.Box(-np.inf, np.inf, (width,), np.float32)
        self.single_action_space = spaces.Discrete(self._env.num_actions)
        self.observation_space = spaces.Box(-np.inf, np.inf, (self.num_envs, width), np.float32)
        self.action_space = spaces.MultiDiscrete(np.full(self.num_envs, self._env.num_actions))

    def reset(self, *, seed=None, options=None):
        obs, info = self._env.reset(seed=seed)
        return obs.reshape(self.num_envs, -1), self._infos(info, None)

    def step(self, actions):
        actions = np.asarray(actions).reshape(-1, self._slots)
        obs, rewards, terminated, truncated, info = self._env.step(actions)
        ended = np.repeat(terminated | truncated, self._slots)
        return (
            obs.reshape(self.num_envs, -1),
            rewards.reshape(-1),
            np.repeat(terminated, self._slots),
            np.repeat(truncated, self._slots),
            self._infos(info, ended),
        )

    def _infos(self, info, ended):
        infos = {"active": info["active"].reshape(-1), "episodes": info["episodes"]}
        for part in ("reward_form", "reward_navi", "reward_avoid"):
            infos[part] = info[part].reshape(-1)
        if ended is not None and ended.any():
            infos["final_obs"] = info["final_obs"].reshape(self.num_envs, -1)
            infos["_final_obs"] = ended
        return infos

    def render(self):
        return self._env.render(0) if self.render_mode == "rgb_array" else None
