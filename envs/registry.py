"""Name -> environment, with the per-env defaults that the paper and the loop need."""
import dataclasses
import functools
from typing import Callable, Dict, Optional

Env = "brax.envs.base.Env"  # brax is imported only when an env is built: errors stay fast


from envs import playground
from envs.quiet import quiet_imports
from envs.playground import PlaygroundEnv


class UnknownEnvError(ValueError):
    pass


@dataclasses.dataclass(frozen=True)
class EnvSpec:
    name: str
    make: Callable[..., Env]
    episode_length: int
    action_cube: bool  # critic input [s, a, a^3]; the paper drops a^3 on Humanoid (Sec. 5.2)
    obs_size: int  # for --list_envs without tracing the physics; checked when the env is built
    action_size: int
    description: str
    # Defaults for the env's training run; a flag given on the command line overrides them.
    train_defaults: Dict[str, object] = dataclasses.field(default_factory=dict)
    cpu_sized: bool = False  # compiles in seconds and trains in minutes on a CPU
    mjx: bool = True  # its physics is MJX's, so it runs on either implementation (--impl)
    # Settings the env's own config fixes (a Playground env's episode_length): the run's
    # values, recorded as such; a flag that contradicts one is refused.
    own: Dict[str, object] = dataclasses.field(default_factory=dict)
    # How a user's Playground object is built again from data (``playground.recipe``), for
    # config.json: --eval and --resume rebuild it from there. None: only the object rebuilds it.
    rebuild: Optional[dict] = None


def _on(impl: str, worlds: int, env: Env) -> Env:
    if impl == "jax":
        return env
    from envs import warp  # lazy: jax
    with quiet_imports():
        return warp.on_warp_brax(env, worlds)


def _brax(name: str) -> Callable[..., Env]:
    def make(impl: str = "jax", worlds: int = 1, **kwargs) -> Env:
        with quiet_imports():
            from brax import envs as brax_envs
            env = brax_envs.get_environment(name, backend="mjx", **kwargs)
        return _on(impl, worlds, env)
    return make


def _point_mass(pipeline: str, **defaults) -> Callable[..., Env]:
    def make(impl: str = "jax", worlds: int = 1, **kwargs) -> Env:
        with quiet_imports():
            from envs.tiny import PointMass  # lazy: jax
            env = PointMass(pipeline=pipeline, **{**defaults, **kwargs})
        return _on(impl, worlds, env)
    return make


def _drift(impl: str = "jax", worlds: int = 1, **kwargs) -> Env:
    with quiet_imports():
        from envs.tiny import Drift  # lazy: jax
        return Drift(**kwargs)


_MUJOCO = dict(episode_length=1000)
_POINT_MASS = dict(episode_length=100, action_cube=True, obs_size=4, action_size=2, mjx=False,
                   train_defaults=dict(num_envs=16, num_timesteps=16000, batch_size=128,
                                       grad_updates_per_step=8, hidden_size=64, num_evals=4,
                                       num_eval_envs=16, buffer_size=20000, learning_starts=400,
                                       normalize_obs=False), cpu_sized=True)
_SPECS = [
    EnvSpec("ant", _brax("ant"), action_cube=True, obs_size=27, action_size=8,
            description="Brax Ant on MJX", **_MUJOCO),
    EnvSpec("halfcheetah", _brax("halfcheetah"), action_cube=True, obs_size=17, action_size=6,
            description="Brax HalfCheetah on MJX", **_MUJOCO),
    EnvSpec("hopper", _brax("hopper"), action_cube=True, obs_size=11, action_size=3,
            description="Brax Hopper on MJX", **_MUJOCO),
    EnvSpec("walker2d", _brax("walker2d"), action_cube=True, obs_size=17, action_size=6,
            description="Brax Walker2d on MJX", **_MUJOCO),
    EnvSpec("humanoid", _brax("humanoid"), action_cube=False, obs_size=244, action_size=17,
            description="Brax Humanoid on MJX (no a^3 critic feature, as in the paper)",
            **_MUJOCO),
    EnvSpec("inverted_double_pendulum", _brax("inverted_double_pendulum"), action_cube=True,
            obs_size=8, action_size=1, description="Brax InvertedDoublePendulum on MJX: "
            "balance two poles on a cart (terminates when the tip falls)", **_MUJOCO),
    EnvSpec("point_mass", _point_mass("closed_form"), description="tiny: push a point mass to "
            "the origin (tests, CI); MuJoCo's step in closed form", **_POINT_MASS),
    EnvSpec("point_mass_mjx", _point_mass("mjx"), description="point_mass through MJX's "
            "general pipeline: the same numbers, slower to compile",
            **{**_POINT_MASS, "mjx": True}),
    EnvSpec("drift", _drift, episode_length=50, action_cube=True, obs_size=2, action_size=1,
            description="tiny: the README's first example, a point on a line pushed to 0 "
            "(Q known in closed form)", cpu_sized=True, mjx=False,
            train_defaults=dict(num_envs=16, num_timesteps=4000, batch_size=64, hidden_size=32,
                                num_evals=4, num_eval_envs=16, buffer_size=4000,
                                learning_starts=256)),
    # Starts just inside the disc, so episodes terminate within a few steps: the golden runs
    # train on it, so that a dropped terminal mask changes their numbers.
    EnvSpec("point_mass_edge", _point_mass("closed_form", start_radius=(1.4, 1.5)),
            description="point_mass started at the edge of its disc: frequent terminations "
            "(tests of the terminal mask)", **_POINT_MASS),
]


def _dmc(task: str) -> Callable[..., Env]:
    def make(impl: str = "jax", worlds: int = 1, **kwargs) -> Env:
        return PlaygroundEnv(task, impl=impl, worlds=worlds, **kwargs)
    return make


# MuJoCo Playground's DM Control suite (the "playground" extra); the paper drops a^3 on Humanoid.
_SPECS += [EnvSpec(playground.PREFIX + task, _dmc(task), episode_length=length,
                   action_cube=not task.startswith("Humanoid"), obs_size=obs, action_size=act,
                   description=f"DM Control {task} (MuJoCo Playground {playground.VERSION})")
           for task, (obs, act, length) in playground.SIZES.items()]
REGISTRY: Dict[str, EnvSpec] = {spec.name: spec for spec in _SPECS}
# The package.module:function names the user gave in this process (a flag, an argument). A
# name read from a run folder's or a dataset's files alone is never imported: such a file may
# come from someone else, and importing its name runs its code.
NAMED: set = set()


def named(name):
    """``name`` (an env name the user gave, or None) -> itself, its factory importable."""
    if isinstance(name, str):
        NAMED.add(name)
    return name


PYTHON_PREFIX = "python:"  # an env object handed over in this process (gnc_brax.train)


def recorded_spec(info: dict) -> Optional[EnvSpec]:
    """A run's config.json (``info``) read for --eval or --resume: where its env was a
    Playground object the run recorded a recipe for (``env_build``), that env built again from
    the data; else None (a name of the registry's, or an object only the user can hand over)."""
    name, build = (info.get("config") or {}).get("env"), info.get("env_build")
    if not (isinstance(name, str) and name.startswith(PYTHON_PREFIX) and isinstance(build, dict)):
        return None
    if not playground.installed():
        raise UnknownEnvError(f"env {name} is a MuJoCo Playground task's, built again from the "
                              f"run's recipe: install its extra with {playground.EXTRA}")
    return user_spec(playground.rebuilt(build), name, rebuild=build)


def spec_for(name: str, env=None) -> EnvSpec:
    """The spec of the run's env ``name``: ``env`` where it is that env's ``EnvSpec`` (a user's
    object travels with the request that names it: ``user_spec``) or, for a name of an object
    handed over (``python:...``), the object itself; else the registry's."""
    if isinstance(env, EnvSpec) and env.name == name:
        return env
    if env is not None and not isinstance(env, EnvSpec) and name.startswith(PYTHON_PREFIX):
        return user_spec(env, name)
    return get_spec(name)


def adapt(env) -> Env:
    """A user's env as Brax's ``Env``: a Brax env as it is, a MuJoCo Playground ``MjxEnv``
    through the adapter ``dmc/`` tasks use."""
    if type(env).__module__.split(".")[0] != "brax" and playground.installed():
        with quiet_imports():
            from mujoco_playground._src.mjx_env import MjxEnv
        if isinstance(env, MjxEnv):
            return PlaygroundEnv(type(env).__name__, env=env)
    for need in ("reset", "step", "observation_size", "action_size"):
        if not hasattr(env, need):
            raise TypeError(f"environment {type(env).__name__} has no {need}: pass a "
                            f"brax.envs.Env or a MuJoCo Playground MjxEnv")
    return env


def user_spec(env, name: str, *, episode_length: Optional[int] = None,
              action_cube: bool = True, description: str = "",
              rebuild: Optional[dict] = None) -> EnvSpec:
    """An env of the user's as a spec named ``name``, which is not registered anywhere: the
    request that names it carries it (``spec_for``). ``make`` returns it (``env`` an object) or
    calls it (a factory). Its episode length: ``episode_length``, else its own config's (a
    Playground env's), else 1000."""
    factory = callable(env) and (isinstance(env, type) or not hasattr(env, "reset"))
    built = adapt(env() if factory else env)
    obs = built.observation_size
    if not isinstance(obs, int):
        raise TypeError(f"environment {type(built).__name__}: observation_size {obs!r}; "
                        f"only flat observations (an int size) are supported")
    own = playground.own_settings(built) if isinstance(built, PlaygroundEnv) else {}
    if rebuild is None and isinstance(built, PlaygroundEnv) and name.startswith(PYTHON_PREFIX):
        rebuild = playground.recipe(built._given)
    make_env = (lambda **kw: adapt(env(**kw))) if factory else (lambda **kw: built)
    spec = EnvSpec(name, make_env, action_cube=action_cube, obs_size=int(obs),
                   episode_length=episode_length or own.get("episode_length", 1000),
                   action_size=int(built.action_size), own=own, rebuild=rebuild,
                   description=description or f"{type(built).__name__} (the user's)")
    return spec


@functools.lru_cache(maxsize=None)  # one build per name: its sizes are read from the env
def _factory(name: str) -> EnvSpec:
    """``package.module:function``: the function is imported and called to build the env."""
    import importlib
    module, _, attr = name.partition(":")
    try:
        factory = getattr(importlib.import_module(module), attr)
    except (ImportError, AttributeError) as e:
        raise UnknownEnvError(f"env {name!r}: can't import {attr} from {module} "
                              f"({type(e).__name__}: {e})") from None
    if not callable(factory):
        raise UnknownEnvError(f"env {name!r}: {attr} is not callable")
    try:
        return user_spec(factory, name, description=f"{name}() (the user's factory)")
    except TypeError as e:
        raise UnknownEnvError(f"env {name!r}: {e}") from None


def get_spec(name: str) -> EnvSpec:
    if name.startswith(playground.PREFIX) and name in REGISTRY and not playground.installed():
        raise UnknownEnvError(f"env {name} is MuJoCo Playground's: install its extra with "
                              f"{playground.EXTRA}")
    if name not in REGISTRY and ":" in name and not name.startswith(
            (playground.PREFIX, PYTHON_PREFIX)):
        if name not in NAMED:
            raise UnknownEnvError(
                f"env {name!r} is code (package.module:function) that files named, not you: it "
                f"is imported only when you name it: --env {name} (from Python, the name as "
                f"environment)")
        return _factory(name)
    if name.startswith(PYTHON_PREFIX):
        raise UnknownEnvError(f"env {name} was an env object handed to gnc_brax.train; pass it "
                              f"again: gnc_brax.train(env, resume=RUN_DIR) trains on, "
                              f"gnc_brax.load_policy(RUN_DIR, environment=env) gives a "
                              f"finished run's policy")
    try:
        return REGISTRY[name]
    except KeyError:
        ours = sorted(n for n in REGISTRY if not n.startswith(playground.PREFIX))
        raise UnknownEnvError(
            f"unknown env {name!r}; available: {', '.join(ours)}, and "
            f"{playground.PREFIX}TASK for the DM Control tasks (see --list_envs), or "
            f"package.module:function for an env of yours") from None


def make(name, impl: str = "jax", worlds: int = 1, **kwargs) -> Env:
    """Builds the env ``name`` (or of the ``EnvSpec`` ``name``) on MJX's ``impl`` ("jax" or
    "warp"; ``worlds``: Warp's buffers are sized for vmapped calls of that many) and checks its
    sizes against the spec's."""
    spec = name if isinstance(name, EnvSpec) else get_spec(name)
    name = spec.name
    if impl != "jax" and not spec.mjx:
        raise UnknownEnvError(f"env {name} has no MJX physics (its step is closed form), so "
                              f"--impl {impl} would change nothing")
    env = (spec.make(impl=impl, worlds=worlds, **kwargs) if REGISTRY.get(name) is spec
           else on_impl(spec.make(**kwargs), name, impl, worlds))
    if env.action_size != spec.action_size:
        raise RuntimeError(f"{name}: action size {env.action_size}, registry says "
                           f"{spec.action_size}")
    return env


def _user_impl(env, name: str, impl: str, worlds: int) -> Env:
    """A user's env on ``impl``: a Brax MJX ``PipelineEnv`` or a Playground task is put on
    Warp here; anything else keeps its own physics, refused when Warp is asked for."""
    if impl == "jax":
        return env
    if isinstance(env, PlaygroundEnv):
        return PlaygroundEnv(env.name, env=env._given, impl=impl, worlds=worlds)
    if getattr(env, "backend", None) == "mjx" and hasattr(env, "_pipeline"):
        return _on(impl, worlds, env)
    raise UnknownEnvError(f"env {name} ({type(env).__name__}) is neither a Brax MJX env nor a "
                          f"Playground task, so gnc_brax can't put it on --impl {impl}")


def on_impl(env, name: str, impl: str, worlds: int) -> Env:
    """An env object (the user's, or one built earlier) on ``impl`` with Warp's buffers for
    ``worlds``: one already on Warp is resized, one on JAX put on Warp (``_user_impl``)."""
    from envs import warp  # lazy: jax
    if warp.physics_of(env) is not None:
        if impl != "warp":
            raise UnknownEnvError(f"env {name} was built on MJX's Warp implementation; build "
                                  f"it on JAX's for --impl {impl}")
        return warp.for_worlds(env, worlds)
    return _user_impl(env, name, impl, worlds)


def impl_available(impl: str) -> bool:
    if impl == "jax":
        return True
    from envs import warp  # lazy: jax
    return warp.installed()


def list_envs() -> str:
    width = max(len(n) for n in REGISTRY)
    lines = [f"{'name':<{width}} {'obs':>5} {'act':>4} {'episode':>8}  description"]
    for spec in REGISTRY.values():
        lines.append(f"{spec.name:<{width}} {spec.obs_size:>5} {spec.action_size:>4} "
                     f"{spec.episode_length:>8}  {spec.description}")
    if not playground.installed():
        lines.append(f"(the {playground.PREFIX} envs need MuJoCo Playground: {playground.EXTRA})")
    return "\n".join(lines)


def env_of(environment) -> tuple:
    """-> (name recorded in config.json, the ``EnvSpec`` of a user's object or None). A string
    is a registry name or ``package.module:function``; an object becomes a spec that the
    request carries (``user_spec``): nothing is registered for the process."""
    if isinstance(environment, str):
        return named(environment), None
    cls = type(environment)
    name = f"{PYTHON_PREFIX}{cls.__module__}.{cls.__qualname__}"
    return name, user_spec(environment, name)
