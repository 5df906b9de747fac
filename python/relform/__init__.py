"""relform from Python: the paper's multi-agent formation world and its trained policies.

- ``VecEnv``: E environments stepped in Rust on whole numpy batches (the interpreter released).
- ``parallel_env``: one environment as a PettingZoo ``ParallelEnv``.
- ``GymVectorEnv``: a Gymnasium-style vector env over every agent of every environment, for
  single-policy (parameter-sharing) learners.
- ``load_policy``: a trained or shipped safetensors policy deciding on those observations.

The world, its configuration and its errors are those of the ``relform`` command line: a
scenario TOML file or a dict of the same keys, and a bad key raises ``ValueError`` naming it.
"""

from relform._relform import HIDDEN, Policy, VecEnv, load_policy

__all__ = ["HIDDEN", "Policy", "VecEnv", "load_policy", "parallel_env", "GymVectorEnv"]


def __getattr__(name):
    # The wrappers import pettingzoo and gymnasium, which the core package does not need.
    if name == "parallel_env":
        from relform.pettingzoo import parallel_env

        return parallel_env
    if name == "GymVectorEnv":
        from relform.gymnasium import GymVectorEnv

        return GymVectorEnv
    raise AttributeError(f"module 'relform' has no attribute {name!r}")
