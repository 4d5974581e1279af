"""The registry's sizes are the envs' own, and its errors list what exists."""
import jax
import pytest

import envs
from envs import REGISTRY, UnknownEnvError, get_spec


@pytest.mark.parametrize("name", list(REGISTRY))
def test_registry_sizes_match_the_env(name):
    env = envs.make(name)
    obs = jax.eval_shape(env.reset, jax.random.PRNGKey(0)).obs
    spec = get_spec(name)
    assert obs.shape == (spec.obs_size,)
    assert env.action_size == spec.action_size


def test_unknown_env_lists_the_available_ones():
    with pytest.raises(UnknownEnvError) as err:
        get_spec("humanoid_v9")
    for name in REGISTRY:
        assert name in str(err.value)


def test_humanoid_drops_the_cube_feature():
    assert get_spec("humanoid").action_cube is False
    assert all(get_spec(n).action_cube for n in ("ant", "halfcheetah", "hopper", "walker2d"))
