"""The data that flows between the envs, the replay buffer, the datasets and the agents."""
import jax
from flax import struct


@struct.dataclass
class Transition:
    obs: jax.Array
    action: jax.Array
    reward: jax.Array
    next_obs: jax.Array  # the true final observation at the end of an episode
    terminated: jax.Array  # 1.0: the episode ended in a terminal state, the target does not bootstrap
    truncated: jax.Array  # 1.0: the time limit ended the episode, the target bootstraps
