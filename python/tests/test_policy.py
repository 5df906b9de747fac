"""relform.load_policy: the shipped policies decide from Python, checked against a numpy
reimplementation of the network (paper Fig. 3: LayerNorm, 3 × Linear-ReLU-LayerNorm, GRU,
LayerNorm, head) read from the same safetensors file."""

import json
import struct

import numpy as np
import pytest

import relform


def read_safetensors(path):
    """Every tensor of a safetensors file: an 8-byte header length, a JSON header, raw data."""
    data = open(path, "rb").read()
    (n,) = struct.unpack("<Q", data[:8])
    header = json.loads(data[8 : 8 + n])
    body = data[8 + n :]
    return {
        name: np.frombuffer(body[a:b], dtype=np.float32).reshape(meta["shape"])
        for name, meta in header.items()
        if name != "__metadata__"
        for a, b in [meta["data_offsets"]]
    }


class NumpyActor:
    """The actor network of relform's policy, in numpy."""

    def __init__(self, path, input_scale):
        t = read_safetensors(path)
        self.p = {k[len("params.actor.") :]: v.astype(np.float64) for k, v in t.items() if k.startswith("params.actor.")}
        self.scale = np.asarray(input_scale, dtype=np.float64)

    def norm(self, x, name):
        mu, var = x.mean(-1, keepdims=True), x.var(-1, keepdims=True)
        return (x - mu) / np.sqrt(var + 1e-5) * self.p[f"{name}.weight"] + self.p[f"{name}.bias"]

    def linear(self, x, name):
        return x @ self.p[f"{name}.weight"].T + self.p[f"{name}.bias"]

    def step(self, obs, h, start):
        sigmoid = lambda v: 1 / (1 + np.exp(-v))
        y = self.norm(obs * self.scale, "input_norm")
        for k in range(3):
            y = self.norm(np.maximum(self.linear(y, f"layers.{k}.linear"), 0), f"layers.{k}.norm")
        h = h * (~start)[:, None]
        gx, gh = self.linear(y, "gru.input"), self.linear(h, "gru.recurrent")
        H = h.shape[1]
        r = sigmoid(gx[:, :H] + gh[:, :H])
        z = sigmoid(gx[:, H : 2 * H] + gh[:, H : 2 * H])
        n = np.tanh(gx[:, 2 * H :] + r * gh[:, 2 * H :])
        h = (1 - z) * n + z * h
        return self.linear(self.norm(h, "gru_norm"), "head"), h


def test_the_policy_decides_as_the_network_it_loaded_over_episodes(repo):
    path = repo / "models" / "mpe-4-square.safetensors"
    policy = relform.load_policy(path, seed=0)
    reference = NumpyActor(path, policy.input_scale)
    env = relform.VecEnv(config=policy.scenario, num_envs=3, seed=11, level=1)
    obs, _ = env.reset()
    state, ref_state = None, np.zeros((12, relform.HIDDEN))
    start = np.ones(3, dtype=bool)
    for t in range(60):
        if t == 30:
            start[1] = True  # env 1's agents start over mid-run
        actions, state = policy.predict(obs, state, episode_start=start, deterministic=True)
        logits, ref_state = reference.step(obs.reshape(12, -1).astype(np.float64), ref_state, np.repeat(start, 4))
        np.testing.assert_allclose(state.reshape(12, -1), ref_state, atol=2e-4)
        np.testing.assert_array_equal(actions.reshape(-1), logits.argmax(1))
        obs, _, terminated, truncated, _ = env.step(actions)
        start = terminated | truncated


def test_a_trained_policy_holds_the_formation_a_random_one_does_not(repo):
    policy = relform.load_policy(repo / "models" / "mpe-4-square.safetensors", seed=1)
    def second_half_error(decide):
        env = relform.VecEnv(config=policy.scenario, num_envs=8, seed=2024, level=0)
        obs, _ = env.reset()
        state, start, errors = None, np.ones(8, dtype=bool), []
        while len(errors) < 8:
            actions, state = decide(obs, state, start)
            obs, _, terminated, truncated, info = env.step(actions)
            start = terminated | truncated
            errors += [e["second_half_formation_error_normalized"] for e in info["episodes"]]
        return np.mean(errors)
    rng = np.random.default_rng(0)
    random_error = second_half_error(lambda obs, s, st: (rng.integers(0, 7, obs.shape[:2]), None))
    trained_error = second_half_error(lambda obs, s, st: policy.predict(obs, s, episode_start=st))
    assert trained_error < 0.1 < random_error, (trained_error, random_error)


def test_sampling_is_seeded_and_mismatched_inputs_are_refused(repo):
    path = repo / "models" / "mpe-4-square.safetensors"
    policy = relform.load_policy(path)
    obs, _ = relform.VecEnv(config=policy.scenario, num_envs=5, seed=3).reset()
    a1, _ = relform.load_policy(path, seed=4).predict(obs)
    a2, _ = relform.load_policy(path, seed=4).predict(obs)
    np.testing.assert_array_equal(a1, a2)
    assert a1.shape == (5, 4) and a1.dtype == np.int64
    short = obs.shape[2] - 1
    with pytest.raises(ValueError, match=rf"obs has shape \[5, 4, {short}\]"):
        policy.predict(obs[:, :, :short])
    with pytest.raises(ValueError, match="state has shape"):
        policy.predict(obs, np.zeros((5, 4, 3), dtype=np.float32))
    with pytest.raises(ValueError, match="episode_start has shape"):
        policy.predict(obs, None, np.ones(2, dtype=bool))
    with pytest.raises(OSError):
        relform.load_policy(repo / "models" / "nothing.safetensors")
    with pytest.raises(ValueError, match="not a relform checkpoint|safetensors|header"):
        relform.load_policy(repo / "configs" / "mpe-4-square.toml")
