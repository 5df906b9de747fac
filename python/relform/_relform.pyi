"""Type stubs of relform's extension module (docstrings in the Rust source: python/src/)."""

from os import PathLike
from typing import Any, Mapping, Optional, Union

import numpy as np
import numpy.typing as npt

HIDDEN: int

Config = Union[None, str, PathLike, Mapping[str, Any]]

class VecEnv:
    """E environments of one scenario stepped together; arrays are the env's own buffers,
    overwritten by the next step or reset (copy what you keep)."""

    num_envs: int
    num_agents: int
    slots: int
    obs_width: int
    shared_obs_width: int
    num_actions: int
    action_table: list[tuple[float, float]]
    episode_length: int
    seed: int
    config: dict[str, Any]

    def __init__(
        self,
        config: Config = None,
        num_envs: int = 1,
        seed: int = 0,
        threads: int = 1,
        level: Optional[int] = None,
    ) -> None: ...
    def reset(self, seed: Optional[int] = None) -> tuple[npt.NDArray[np.float32], dict[str, Any]]: ...
    def step(
        self, actions: npt.ArrayLike
    ) -> tuple[
        npt.NDArray[np.float32],
        npt.NDArray[np.float32],
        npt.NDArray[np.bool_],
        npt.NDArray[np.bool_],
        dict[str, Any],
    ]: ...
    def set_level(self, level: int) -> None: ...
    def render(self, env: int = 0) -> npt.NDArray[np.uint8]: ...

class Policy:
    """A trained policy's actor network, with the caller holding its recurrent state."""

    scenario: dict[str, Any]
    slots: int
    obs_width: int
    num_actions: int
    input_scale: list[float]

    def initial_state(self, num_envs: int) -> npt.NDArray[np.float32]: ...
    def predict(
        self,
        obs: npt.ArrayLike,
        state: Optional[npt.ArrayLike] = None,
        episode_start: Optional[npt.ArrayLike] = None,
        deterministic: bool = False,
    ) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.float32]]: ...

def load_policy(path: Union[str, PathLike], seed: int = 0) -> Policy: ...
