"""Times the Python multi-agent simulators a relform user would otherwise pick, on this machine,
and relform at the same work — its `bench sim` (Rust alone) and its Python package
(`relform.VecEnv`, what a Python user sees, call overhead included) — in one run; prints JSON
lines and Markdown tables.

Run by scripts/bench-peers.sh inside a throwaway virtualenv. Each measurement runs in its own
process (so thread settings and JIT caches do not leak between them) pinned to the cores it may
use. Random actions are drawn before timing, so sampling is not part of the measurement.
"""

import argparse
import json
import os
import subprocess
import sys
import time

SECONDS = float(os.environ.get("PEER_SECONDS", "5"))


def timed(step, seconds=SECONDS):
    """Runs `step` (returning env-steps done) for a warm-up, then `seconds`; env-steps/s."""
    start = time.perf_counter()
    while time.perf_counter() - start < seconds / 4:
        step()
    start, done = time.perf_counter(), 0
    while time.perf_counter() - start < seconds:
        done += step()
    return done / (time.perf_counter() - start)


def mpe2_simple_spread():
    import numpy as np
    from mpe2 import simple_spread_v3

    env = simple_spread_v3.parallel_env(N=4, max_cycles=10**9, continuous_actions=False)
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    table = [{a: int(rng.integers(5)) for a in env.agents} for _ in range(256)]
    k = [0]

    def step():
        env.step(table[k[0] % 256])
        k[0] += 1
        return 1

    return {"envs": 1, "threads": 1, "env_steps_per_s": timed(step)}


def vmas_navigation(envs, threads):
    import torch
    import vmas

    torch.set_num_threads(threads)
    env = vmas.make_env("navigation", num_envs=envs, device="cpu", continuous_actions=True, seed=0, n_agents=4)
    env.reset()
    g = torch.Generator().manual_seed(0)
    actions = [[torch.rand(envs, 2, generator=g) * 2 - 1 for _ in range(4)] for _ in range(8)]
    k = [0]

    def step():
        env.step(actions[k[0] % 8])
        k[0] += 1
        return envs

    return {"envs": envs, "threads": threads, "env_steps_per_s": timed(step)}


def jaxmarl_simple_spread(envs):
    import jax
    import jax.numpy as jnp
    import jaxmarl

    env = jaxmarl.make("MPE_simple_spread_v3", num_agents=4, num_landmarks=4)
    keys = jax.random.split(jax.random.PRNGKey(0), envs)
    _, state = jax.vmap(env.reset)(keys)
    steps_per_call = 100

    @jax.jit
    def roll(state, key):
        def body(carry, _):
            state, key = carry
            key, k_act, k_step = jax.random.split(key, 3)
            acts = {a: jax.random.randint(jax.random.fold_in(k_act, i), (envs,), 0, 5) for i, a in enumerate(env.agents)}
            _, state, _, _, _ = jax.vmap(env.step)(jax.random.split(k_step, envs), state, acts)
            return (state, key), None

        (state, key), _ = jax.lax.scan(body, (state, key), None, length=steps_per_call)
        return state, key

    carry = [state, jax.random.PRNGKey(1)]

    def step():
        carry[0], carry[1] = roll(carry[0], carry[1])
        jax.block_until_ready(carry[0])
        return envs * steps_per_call

    return {"envs": envs, "threads": 1, "env_steps_per_s": timed(step)}


def relform_python(envs, threads, rays, level):
    """relform.VecEnv at `relform bench sim`'s work: 4 agents, `rays` lidar rays, agent i bound
    to slot i, actions drawn before timing."""
    import numpy as np
    import relform

    config = {"agents": 4, "lidar": {"rays": rays}, "formation": {"optimal_assignment": False}}
    env = relform.VecEnv(config=config, num_envs=envs, seed=0, threads=threads, level=level)
    env.reset()
    rng = np.random.default_rng(1)
    actions = [rng.integers(0, env.num_actions, (envs, env.slots)) for _ in range(64)]
    k = [0]

    def step():
        env.step(actions[k[0] % 64])
        k[0] += 1
        return envs

    return {"envs": envs, "threads": threads, "rays": rays, "level": level, "env_steps_per_s": timed(step)}


def one(spec):
    name, envs, threads = spec["peer"], spec.get("envs"), spec.get("threads", 1)
    if name == "relform_python":
        out = relform_python(envs, threads, spec["rays"], spec["level"])
    elif name == "mpe2_simple_spread":
        out = mpe2_simple_spread()
    elif name == "vmas_navigation":
        out = vmas_navigation(envs, threads)
    elif name == "jaxmarl_simple_spread":
        out = jaxmarl_simple_spread(envs)
    else:
        raise SystemExit(f"unknown peer {name}")
    print(json.dumps({"peer": name, "agents": 4, **out}), flush=True)


PEERS = [
    {"peer": "mpe2_simple_spread", "threads": 1},
    {"peer": "vmas_navigation", "envs": 1024, "threads": 1},
    {"peer": "vmas_navigation", "envs": 1024, "threads": 2},
    {"peer": "vmas_navigation", "envs": 4096, "threads": 1},
    {"peer": "vmas_navigation", "envs": 4096, "threads": 2},
    {"peer": "jaxmarl_simple_spread", "envs": 1024, "threads": 1},
]

# relform at the peers' work, from Rust (`relform bench sim`) and, where `python` is set, from its
# Python package: (label, peer it is compared with, rays, level, envs, threads, python).
WORKS = [
    ("no lidar, 1 env, 1 thread (mpe2's work)", "mpe2_simple_spread", 0, 0, [1], [1], True),
    ("paper defaults, 1 thread (vs mpe2 per core)", "mpe2_simple_spread", 60, 3, [1024], [1], False),
    ("12 rays, no obstacles (VMAS navigation's work)", "vmas_navigation", 12, 0, [1024, 4096], [1, 2], True),
    ("paper defaults: 60 rays, level 3", "vmas_navigation", 60, 3, [1024, 4096], [1, 2], True),
    ("no lidar, no obstacles (JaxMARL's work)", "jaxmarl_simple_spread", 0, 0, [1024], [1], True),
]


def bench_sim_args(rays, level, envs, threads):
    join = lambda xs: ",".join(map(str, xs))
    return ["--rays", str(rays), "--level", str(level), "--envs", join(envs), "--threads", join(threads)]


def run_peer(spec):
    env = dict(os.environ)
    threads = spec.get("threads", 1)
    cores = "0" if threads == 1 else "0,1"
    env.update(OMP_NUM_THREADS=str(threads), MKL_NUM_THREADS=str(threads))
    if spec["peer"].startswith("jaxmarl"):
        env["XLA_FLAGS"] = "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"
        env["JAX_PLATFORMS"] = "cpu"
    cmd = ["taskset", "-c", cores, sys.executable, __file__, "--one", json.dumps(spec)]
    out = subprocess.run(cmd, env=env, check=True, capture_output=True, text=True).stdout
    return [json.loads(line) for line in out.splitlines() if line.startswith("{")]


def run_relform(binary, args):
    cmd = [binary, "bench", "sim", "--agents", "4", "--seconds", str(SECONDS), *args]
    out = subprocess.run(cmd, check=True, capture_output=True, text=True).stdout
    return [json.loads(line) for line in out.splitlines() if line.startswith("{")]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--one")
    ap.add_argument("--relform")
    a = ap.parse_args()
    if a.one:
        return one(json.loads(a.one))

    peers = []
    for spec in PEERS:
        for line in run_peer(spec):
            print(json.dumps(line), flush=True)
            peers.append(line)
    ours = []
    for label, peer, rays, level, envs, threads, _ in WORKS:
        for line in run_relform(a.relform, bench_sim_args(rays, level, envs, threads)):
            line = {"relform": label, "compared_with": peer, **line}
            print(json.dumps(line), flush=True)
            ours.append(line)
    from_python = []
    python_specs = [
        (label, peer, {"rays": rays, "level": level, "envs": e, "threads": t})
        for label, peer, rays, level, envs, threads, python in WORKS
        if python
        for t in threads
        for e in envs
    ]
    for label, peer, spec in python_specs:
        for line in run_peer({"peer": "relform_python", **spec}):
            line = {"relform_python": label, "compared_with": peer, **line}
            print(json.dumps(line), flush=True)
            from_python.append(line)

    def peer_figure(name, envs, threads):
        for p in peers:
            if p["peer"] == name and (envs is None or p["envs"] == envs) and p["threads"] == threads:
                return p["env_steps_per_s"]
        return None

    def compared(o):
        name = o["compared_with"]
        if name == "mpe2_simple_spread":
            return name, peer_figure(name, None, 1)
        if name == "vmas_navigation":
            return name, peer_figure(name, o["envs"], o["threads"])
        return name, peer_figure(name, o["envs"], 1)

    def rust_figure(label, envs, threads):
        for o in ours:
            if o["relform"] == label and o["envs"] == envs and o["threads"] == threads:
                return o["env_steps_per_s"]
        return None

    ratio = lambda x, ref: f"{x / ref:.1f}x" if ref else "n/a"
    figure = lambda x: f"{x:,.0f}" if x else "n/a"
    print()
    print("| relform work | envs | threads | relform env-steps/s | peer | peer env-steps/s | ratio |")
    print("|---|---:|---:|---:|---|---:|---:|")
    for o in ours:
        name, ref = compared(o)
        print(f"| {o['relform']} | {o['envs']} | {o['threads']} | {o['env_steps_per_s']:,.0f} | {name} | {figure(ref)} | {ratio(o['env_steps_per_s'], ref)} |")
    print()
    print("| relform work, from Python | envs | threads | relform.VecEnv env-steps/s | of Rust's | peer | peer env-steps/s | ratio |")
    print("|---|---:|---:|---:|---:|---|---:|---:|")
    for o in from_python:
        name, ref = compared(o)
        rust = rust_figure(o["relform_python"], o["envs"], o["threads"])
        share = f"{o['env_steps_per_s'] / rust:.0%}" if rust else "n/a"
        print(f"| {o['relform_python']} | {o['envs']} | {o['threads']} | {o['env_steps_per_s']:,.0f} | {share} | {name} | {figure(ref)} | {ratio(o['env_steps_per_s'], ref)} |")


if __name__ == "__main__":
    main()
