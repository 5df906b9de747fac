"""One relform environment as a PettingZoo ``ParallelEnv``.

Agents are ``agent_0`` … ``agent_{N-1}``. An agent that disconnects mid-episode (the scenario's
``disconnection`` settings), or a car frozen where it crashed, is terminated in that step and
leaves ``agents``; when the team arrives every agent is terminated, when the time limit cuts
the episode every agent is truncated. Observations are float32 vectors of the scenario's
observation width; ``state()`` is every slot's observation in slot order (the centralized
critic's input, up to its agent-specific ordering). Each agent's ``info`` holds its reward by
component (``reward_form``, ``reward_navi``, ``reward_avoid``), and the last step's infos hold
the episode's statistics under ``episode``.
"""

from __future__ import annotations

import functools

import numpy as np
from gymnasium import spaces
from pettingzoo.utils.env import ParallelEnv

from relform._relform import VecEnv


def parallel_env(config=None, seed=0, level=None, render_mode=None):
    """The PettingZoo environment of the scenario ``config`` (None, a TOML path or a dict)."""
    return RelformParallelEnv(config=config, seed=seed, level=level, render_mode=render_mode)


class RelformParallelEnv(ParallelEnv):
    metadata = {"name": "relform_formation_v0", "render_modes": ["rgb_array"], "is_parallelizable": True}

    def __init__(self, config=None, seed=0, level=None, render_mode=None):
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode {render_mode!r}: relform renders 'rgb_array' or nothing")
        self.render_mode = render_mode
        self._env = VecEnv(config=config, num_envs=1, seed=seed, level=level)
        self._seed = seed
        self._slots = self._env.slots
        self.possible_agents = [f"agent_{i}" for i in range(self._env.num_agents)]
        self._index = {agent: i for i, agent in enumerate(self.possible_agents)}
        self.agents = []
        self._obs = None
        width = self._env.obs_width
        self._observation_space = spaces.Box(-np.inf, np.inf, (width,), np.float32)
        self._action_space = spaces.Discrete(self._env.num_actions)
        self.state_space = spaces.Box(-np.inf, np.inf, (self._slots * width,), np.float32)

    @functools.lru_cache(maxsize=None)
    def observation_space(self, agent):
        return self._observation_space

    @functools.lru_cache(maxsize=None)
    def action_space(self, agent):
        return self._action_space

    def reset(self, seed=None, options=None):
        obs, info = self._env.reset(seed=seed)
        active = info["active"][0]
        self.agents = [a for a in self.possible_agents if active[self._index[a]]]
        self._obs = obs[0].copy()
        return {a: self._obs[self._index[a]] for a in self.agents}, {a: {} for a in self.agents}

    def step(self, actions):
        unknown = set(actions) - set(self.agents)
        if unknown:
            raise ValueError(f"actions for agents that are not acting: {sorted(unknown)} (acting: {self.agents})")
        batch = np.zeros((1, self._slots), dtype=np.int64)
        for agent, action in actions.items():
            batch[0, self._index[agent]] = int(action)
        obs, rewards, terminated, truncated, info = self._env.step(batch)
        ended = bool(terminated[0] or truncated[0])
        # The final observation of an ended episode (the env itself has begun the next).
        self._obs = (info["final_obs"] if ended else obs)[0].copy()
        active = info["active"][0]
        observations, rew, terms, truncs, infos = {}, {}, {}, {}, {}
        for agent in self.agents:
            i = self._index[agent]
            observations[agent] = self._obs[i]
            rew[agent] = float(rewards[0, i])
            terms[agent] = bool(terminated[0]) or (not ended and not active[i])
            truncs[agent] = bool(truncated[0])
            infos[agent] = {
                "reward_form": float(info["reward_form"][0, i]),
                "reward_navi": float(info["reward_navi"][0, i]),
                "reward_avoid": float(info["reward_avoid"][0, i]),
            }
            if ended and info["episodes"]:
                infos[agent]["episode"] = info["episodes"][0]
        self.agents = [a for a in self.agents if not (terms[a] or truncs[a])]
        return observations, rew, terms, truncs, infos

    def state(self):
        return self._obs.reshape(-1)

    def render(self):
        if self.render_mode is None:
            return None
        return self._env.render(0)

    def close(self):
        pass
