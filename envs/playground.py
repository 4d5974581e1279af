"""MuJoCo Playground's DM Control suite (``--env dmc/CheetahRun``) behind the Brax ``Env``
interface that ``VecEnv``, evaluation and inspect use.

Playground's ``State`` holds the MJX ``Data`` as ``data`` where Brax's holds it as
``pipeline_state``; the adapter moves it across, so everything downstream sees one state type.
Its physics runs on the implementation asked for (``impl``): MJX's JAX one, or Warp's, its
contact and constraint sizes set here for the trainer's worlds (``envs.warp``) rather than the
task config's, which assume one batch size. DM Control tasks end only by their time limit (a
Playground env sets ``done`` only where the physics went NaN): ``VecEnv`` cuts each episode at
the registry's length and marks it truncated, so every episode end bootstraps.
"""
import copy
import types

from envs.quiet import quiet_imports
from gnc_brax.errors import ConfigError

PREFIX = "dmc/"
EXTRA = 'pip install -e ".[playground]"'
VERSION = "0.2.0"  # the playground release the sizes below and the tests are from

# name -> (observation size, action size, episode length) in playground 0.2.0, so that
# --list_envs needs no model; make() checks them when an env is built.
SIZES = {
    "AcrobotSwingup": (6, 1, 1000), "AcrobotSwingupSparse": (6, 1, 1000),
    "BallInCup": (8, 2, 1000), "CartpoleBalance": (5, 1, 1000),
    "CartpoleBalanceSparse": (5, 1, 1000), "CartpoleSwingup": (5, 1, 1000),
    "CartpoleSwingupSparse": (5, 1, 1000), "CheetahRun": (17, 6, 1000),
    "FingerSpin": (9, 2, 1000), "FingerTurnEasy": (12, 2, 1000),
    "FingerTurnHard": (12, 2, 1000), "FishSwim": (24, 5, 1000), "HopperHop": (15, 4, 1000),
    "HopperStand": (15, 4, 1000), "HumanoidStand": (67, 21, 1000),
    "HumanoidWalk": (67, 21, 1000), "HumanoidRun": (67, 21, 1000),
    "PendulumSwingup": (3, 1, 1000), "PointMass": (4, 2, 1000), "ReacherEasy": (6, 2, 1000),
    "ReacherHard": (6, 2, 1000), "SwimmerSwimmer6": (25, 5, 1000), "WalkerRun": (24, 6, 1000),
    "WalkerStand": (24, 6, 1000), "WalkerWalk": (24, 6, 1000),
}


def installed() -> bool:
    import importlib.util
    return importlib.util.find_spec("mujoco_playground") is not None


def own_settings(env: "PlaygroundEnv") -> dict:
    """What a user's Playground env's own config fixes for the run: its ``episode_length``.
    An ``action_repeat`` above 1 (Playground's training wrapper repeats each action) is one
    line: the run steps the env once per action, so it would train another task."""
    config = getattr(env._given, "_config", None)
    if config is None:
        return {}
    repeat = config.get("action_repeat", 1)
    if repeat != 1:
        raise ConfigError(f"{env.name}: its config's action_repeat is {repeat}; gnc_brax steps "
                          f"the env once per action (Playground's action_repeat is a wrapper of "
                          f"its own training): build it with config_overrides={{'action_repeat': "
                          f"1}}, or lower ctrl_dt")
    length = config.get("episode_length")
    return {} if length is None else {"episode_length": int(length)}


# The physics' placement, set by the run (``on_jax``, ``on_warp``), not a part of the task.
PLACEMENT = ("impl", "naconmax", "njmax")
PLAIN = (bool, int, float, str)


def _same(a, b) -> bool:
    """Two attributes of a task object alike: a bound method by its function, an array by
    its values, the rest by ``==``."""
    import inspect
    import numpy as np
    if inspect.ismethod(a) or inspect.ismethod(b):
        return getattr(a, "__func__", a) is getattr(b, "__func__", b)
    if isinstance(a, (np.ndarray, np.generic)) or isinstance(b, (np.ndarray, np.generic)):
        return np.shape(a) == np.shape(b) and bool(np.all(np.asarray(a) == np.asarray(b)))
    try:
        return bool(a == b)
    except Exception:  # a type whose == is not a bool: not shown alike
        return False


def _task_attributes(env) -> dict:
    return {k: v for k, v in vars(env).items() if not k.startswith(("_mj", "_config"))}


def recipe(env) -> "dict | None":
    """How to build a user's Playground object again from data alone: ``{"suite": NAME,
    "config_overrides": {...}}`` where exactly one DM Control task ``NAME``, loaded with those
    overrides (plain values of its config's own keys), has the object's class, config and every
    other attribute (``CartpoleBalance`` and ``CartpoleBalanceSparse`` share a class and differ
    in a method); None where no task or several do, or an override is not plain data."""
    from mujoco_playground import dm_control_suite
    config = getattr(env, "_config", None)
    if config is None or not hasattr(config, "to_dict"):
        return None
    given, theirs, found = config.to_dict(), _task_attributes(env), []
    for name, build in getattr(dm_control_suite, "_envs", {}).items():
        if type(env) is not getattr(build, "func", build):
            continue
        default = dm_control_suite.get_default_config(name).to_dict()
        if set(default) != set(given):
            continue
        overrides = {k: v for k, v in given.items() if k not in PLACEMENT and v != default[k]}
        if not all(isinstance(v, PLAIN) for v in overrides.values()):
            continue
        with quiet_imports():
            ours = _task_attributes(dm_control_suite.load(
                name, config_overrides={**overrides, "impl": "jax"}))
        if ours.keys() == theirs.keys() and all(_same(ours[k], theirs[k]) for k in ours):
            found.append({"suite": name, "config_overrides": overrides})
    return found[0] if len(found) == 1 else None


def rebuilt(recipe: dict):
    """The object ``recipe`` describes (a run's config.json holds it), on MJX's JAX
    implementation; a recipe that is not one of the suite's tasks with plain overrides of its
    config's keys is one line (it is data, never code: nothing in it is imported)."""
    from mujoco_playground import dm_control_suite
    name, overrides = (recipe or {}).get("suite"), (recipe or {}).get("config_overrides", {})
    if name not in dm_control_suite.ALL_ENVS or not isinstance(overrides, dict):
        raise ConfigError(f"env_build {recipe!r}: not a DM Control task of Playground's with its "
                          f"config_overrides (edited?)")
    keys = set(dm_control_suite.get_default_config(name).to_dict()) - set(PLACEMENT)
    if not all(k in keys and isinstance(v, PLAIN) for k, v in overrides.items()):
        raise ConfigError(f"env_build {recipe!r}: its config_overrides are not plain values of "
                          f"{name}'s config keys (edited?)")
    with quiet_imports():
        return dm_control_suite.load(name, config_overrides={**overrides, "impl": "jax"})


def on_jax(env):
    """A user's ``MjxEnv`` on MJX's JAX implementation (``--impl jax``): Playground 0.2 builds
    its tasks on MuJoCo Warp by default (``registry.load('CartpoleBalance')``), with contact
    sizes for one batch size. A copy with ``impl`` set to jax in its config and its
    ``mjx.Model`` put again for it (the same as building it with ``config_overrides={'impl':
    'jax'}``, reset and step bit for bit); an env that keeps them elsewhere is one line."""
    config = getattr(env, "_config", None)
    impl = getattr(config, "impl", "jax") if config is not None else "jax"
    if str(impl) == "jax":
        return env
    if not hasattr(env, "_mjx_model"):
        raise ConfigError(f"{type(env).__name__} runs on MJX's {impl!r} implementation and keeps "
                          f"no _mjx_model to rebuild for JAX's: build it with "
                          f"config_overrides={{'impl': 'jax'}}")
    from mujoco import mjx
    config = config.copy_and_resolve_references()
    with config.unlocked():
        config.impl = "jax"
    ours = copy.copy(env)
    ours._config = config.lock()
    ours._mjx_model = mjx.put_model(env.mj_model, impl="jax")
    return ours


def on_warp(env, worlds: int):
    """A copy of a user's ``MjxEnv`` on Warp with contact and constraint sizes for calls of
    ``worlds`` worlds (``envs.warp.capacity``; at least the task config's ``njmax``) and the
    ``WarpPhysics`` that strips and refills Warp's scratch around each call."""
    from envs import warp  # lazy: jax
    config = getattr(env, "_config", None)
    if config is None or not hasattr(env, "_mjx_model"):
        raise ConfigError(f"{type(env).__name__} keeps no _config and _mjx_model to put on "
                          f"Warp: build it with config_overrides={{'impl': 'warp'}}")
    contacts, constraints = warp.capacity(env.mj_model)
    constraints = max(constraints, int(getattr(config, "njmax", 0) or 0))
    physics = warp.WarpPhysics.build(env.mj_model, worlds, contacts, constraints)
    config = config.copy_and_resolve_references()
    with config.unlocked():
        config.impl, config.naconmax, config.njmax = "warp", contacts * worlds, constraints
    ours = copy.copy(env)
    ours._config = config.lock()
    ours._mjx_model = physics.model
    return ours, physics


class PlaygroundEnv:
    """One Playground DM Control task; ``overrides`` go to its config (e.g. ``ctrl_dt``)."""

    def __init__(self, name: str, env=None, impl: str = "jax", worlds: int = 1, **overrides):
        """``env``: a Playground ``MjxEnv`` built by the user (a locomotion task, their own
        subclass) instead of the named DM Control task. ``impl``: MJX's "jax" or "warp"."""
        with quiet_imports():
            from brax.envs.base import State
            from mujoco_playground._src.mjx_env import State as PlaygroundState
            if env is None:
                from mujoco_playground import dm_control_suite
                env = dm_control_suite.load(name, config_overrides={"impl": "jax", **overrides})
        self._brax_state, self._playground_state = State, PlaygroundState
        self._given = env
        self.warp = None
        if impl == "warp":
            self._env, self.warp = on_warp(env, worlds)
        else:
            self._env = on_jax(env)
        self.sys = types.SimpleNamespace(mj_model=self._env.mj_model)  # what inspect draws
        self.name = name

    def warp_resized(self, worlds: int) -> "PlaygroundEnv":
        return PlaygroundEnv(self.name, env=self._given, impl="warp", worlds=worlds)

    def _ours(self, s):
        data = s.data if self.warp is None else self.warp.strip(s.data)
        return self._brax_state(pipeline_state=data, obs=s.obs, reward=s.reward, done=s.done,
                                metrics=s.metrics, info=s.info)

    def reset(self, rng):
        return self._ours(self._env.reset(rng))

    def step(self, state, action):
        data = state.pipeline_state if self.warp is None else self.warp.fill(state.pipeline_state)
        theirs = self._playground_state(data, state.obs, state.reward, state.done,
                                        state.metrics, state.info)
        return self._ours(self._env.step(theirs, action))

    @property
    def observation_size(self) -> int:
        return self._env.observation_size

    @property
    def action_size(self) -> int:
        return self._env.action_size

    @property
    def dt(self) -> float:
        return float(self._env.dt)

    @property
    def backend(self) -> str:
        return "mjx"

    @property
    def unwrapped(self):
        return self

    def physics_home(self):
        """Where the task keeps the ``mjx.Model`` its step reads (``randomization_fn``)."""
        return getattr(self._env, "unwrapped", self._env), "_mjx_model"
