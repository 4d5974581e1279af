"""The data that flows between the envs, the replay buffer, the datasets and the agents."""
import dataclasses
from typing import Dict

import jax
import numpy as np
from flax import struct


@struct.dataclass
class Transition:
    obs: jax.Array
    action: jax.Array
    reward: jax.Array
    next_obs: jax.Array  # the true final observation at the end of an episode
    terminated: jax.Array  # 1.0: the episode ended in a terminal state, the target does not bootstrap
    truncated: jax.Array  # 1.0: the time limit ended the episode, the target bootstraps


@dataclasses.dataclass
class Dataset:
    observations: np.ndarray  # float32 [N, S]
    actions: np.ndarray  # float32 [N, A]
    rewards: np.ndarray  # float32 [N]
    next_observations: np.ndarray  # float32 [N, S], the true next state, also at time limits
    terminals: np.ndarray  # bool [N]: the episode ended in a terminal state
    timeouts: np.ndarray  # bool [N]: a time limit (or the end of a stream) ended the episode
    metadata: Dict[str, object] = dataclasses.field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.rewards)

    @property
    def obs_size(self) -> int:
        return self.observations.shape[1]

    @property
    def action_size(self) -> int:
        return self.actions.shape[1]
