"""MJX's Warp implementation (``impl="warp"``, MuJoCo Warp) under the envs we train on.

Warp keeps two kinds of scratch: each world's constraint rows (``njmax`` a world) and one
contact buffer that all worlds of a vmapped call share (``naconmax`` contacts across worlds,
with one counter ``nacon``). Both are rebuilt by every step. So an env state here carries
neither: they are made before each call, sized for the call's worlds, and dropped after it.
The state's structure does not depend on how many worlds step it, vmaps over envs and runs see
only per-world leaves, and a checkpoint holds no scratch.

Sizes: ``capacity`` rolls the model out under MuJoCo's C engine (random controls from
perturbed starts, falls included) and keeps twice the most contacts and constraint rows a
world reached, never less than MuJoCo Warp's own guess. An overflow is not silent: Warp sets
its per-world ``overflow`` bits, ``overflow_bits`` reads them, and the loop stops the run.
"""
import dataclasses
from typing import Optional, Tuple

import jax
import jax.numpy as jnp
import numpy as np

# MuJoCo Warp's OverflowType bits that mean "a buffer was too small" (not ITERATIONS: a solver
# that used all its iterations is MuJoCo's ordinary behaviour, the same under JAX).
_CAPACITY_BITS = {1: "constraints (njmax)", 2: "constraint nonzeros (njmax_nnz)",
                  4: "broadphase pairs (naconmax)", 8: "contacts (naconmax)",
                  16: "convex collision (naccdmax)", 32: "height field contacts"}
CAPACITY_MASK = sum(_CAPACITY_BITS)


def installed() -> bool:
    import importlib.util
    return importlib.util.find_spec("warp") is not None


def describe_overflow(bits: int) -> str:
    return ", ".join(name for bit, name in _CAPACITY_BITS.items() if bits & bit) or "none"


def capacity(mj_model, steps: int = 3000, seed: int = 0, model=None) -> Tuple[int, int]:
    """(contacts, constraint rows) a world needs, with headroom: twice the most that a MuJoCo
    C rollout of random controls reached (episodes of 500 steps from perturbed starts), at
    least the geom pairs its broadphase may report and MuJoCo Warp's own guess."""
    import mujoco
    from mujoco.mjx.third_party.mujoco_warp._src import io as mjw_io
    rng = np.random.default_rng(seed)
    data = mujoco.MjData(mj_model)
    low, high = (mj_model.actuator_ctrlrange.T if mj_model.nu else (np.zeros(0), np.zeros(0)))
    most_con = most_efc = 0
    for t in range(steps):
        if t % 500 == 0:
            mujoco.mj_resetData(mj_model, data)
            data.qpos[:] = mj_model.qpos0 + rng.uniform(-0.1, 0.1, mj_model.nq)
            data.qvel[:] = rng.uniform(-0.5, 0.5, mj_model.nv)
        data.ctrl[:] = rng.uniform(low, high)
        mujoco.mj_step(mj_model, data)
        most_con, most_efc = max(most_con, data.ncon), max(most_efc, data.nefc)
    pairs = _broadphase_pairs(mj_model, model)  # a world's broadphase fills the buffer too
    return (max(2 * most_con, pairs, mjw_io._default_nconmax(mj_model), 1),
            max(2 * most_efc, mjw_io._default_njmax(mj_model), 1))


def _broadphase_pairs(mj_model, model=None) -> int:
    """``model``: its Warp model where one is put already."""
    from mujoco import mjx
    model = model if model is not None else mjx.put_model(mj_model, impl="warp")
    return int(model._impl.nxn_geom_pair_filtered.shape[0])


def _scratch_fields(data) -> Tuple[str, ...]:
    """Warp's fields that every step rebuilds: the contact buffer and counters that one vmapped
    call shares across its worlds, and each world's constraint rows (arrays only)."""
    from mujoco.mjx.warp import types as warp_types
    return tuple(k for k in vars(data._impl) if isinstance(getattr(data._impl, k), jax.Array)
                 and (k in warp_types.DATA_NON_VMAP or k.startswith("efc__")))


def _constant(x) -> Tuple[tuple, object, float]:
    x = np.asarray(x)
    if not x.size:
        return x.shape, x.dtype, 0
    if not np.all(x == x.flat[0]):
        raise ValueError("a Warp scratch field that is not constant at make_data")
    return x.shape, x.dtype, x.flat[0].item()


@dataclasses.dataclass(frozen=True)
class WarpPhysics:
    """A Warp ``mjx.Model`` and the ``Data`` template of calls of up to ``worlds`` worlds.

    The template's scratch fields are kept as (shape, dtype, value) and made inside the trace
    (a broadcast), not baked into the program as constants of ``worlds`` x contacts."""
    model: object
    template: object  # Data without its scratch fields
    scratch: Tuple[Tuple[str, tuple, object, float], ...]
    contacts: int  # per world
    constraints: int  # per world
    worlds: int

    @classmethod
    def build(cls, mj_model, worlds: int, contacts: Optional[int] = None,
              constraints: Optional[int] = None) -> "WarpPhysics":
        from mujoco import mjx
        model = mjx.put_model(mj_model, impl="warp")
        if contacts is None or constraints is None:
            c, e = capacity(mj_model, model=model)
            contacts, constraints = contacts or c, constraints or e
        # Overflows are read from the overflow bits and stop the run with one message; Warp's
        # own print would repeat for every world of every step until then.
        model = model.replace(opt=model.opt.replace(_impl=model.opt._impl.replace(
            warn_overflow=0)))
        data = mjx.make_data(mj_model, impl="warp", naconmax=contacts * max(worlds, 1),
                             njmax=constraints)
        names = _scratch_fields(data)
        scratch = tuple((k, *_constant(getattr(data._impl, k))) for k in names)
        physics = cls(model, data, scratch, contacts, constraints, worlds)
        return dataclasses.replace(physics, template=physics.strip(data))

    def strip(self, data):
        # Warp's Data is vmappable field by field: its per-world fields must stay arrays across
        # a vmap's boundary (empty ones), its shared ones are passed through as they are (None,
        # so that no leaf without the batch axis reaches the env state).
        from mujoco.mjx.warp import types as warp_types
        shared = warp_types.DATA_NON_VMAP
        empty = {k: None if k in shared else jnp.zeros((0,), dtype)
                 for k, _, dtype, _ in self.scratch}
        return data.replace(_impl=data._impl.replace(**empty))

    def fill(self, data):
        made = {k: jnp.full(shape, value, dtype) for k, shape, dtype, value in self.scratch}
        return data.replace(_impl=data._impl.replace(**made))

    def init(self, model, qpos, qvel, act=None, ctrl=None):
        from mujoco import mjx
        data = self.fill(self.template).replace(qpos=qpos, qvel=qvel)
        if act is not None:
            data = data.replace(act=act)
        if ctrl is not None:
            data = data.replace(ctrl=ctrl)
        return self.strip(mjx.forward(model, data))

    def step(self, model, data, ctrl):
        from mujoco import mjx
        return self.strip(mjx.step(model, self.fill(data).replace(ctrl=ctrl)))


def check_batchable(paths) -> None:
    """Refuses a ``randomization_fn`` that gives each env its own value of a model field Warp
    keeps one of for all worlds (sizes, types, addresses): Warp would read world 0's only."""
    from mujoco.mjx._src.types import tree_path_to_attr_str
    from mujoco.mjx.warp import types as warp_types
    batchable = warp_types._BATCH_DIM["Model"]  # pylint: disable=protected-access
    for path in paths:
        try:
            name = tree_path_to_attr_str(path)
        except NotImplementedError:  # a path through a list: none of Warp's model fields
            continue
        if name in batchable and not batchable[name]:
            raise ValueError(f"randomization_fn: {name.replace('__', '.')} can't differ between "
                             f"envs on MuJoCo Warp (one value for all worlds); randomize it "
                             f"under --impl jax, or leave it out")


def overflow_bits(data) -> jax.Array:
    """Warp's capacity overflow bits of a (stripped) state, 0 where it fit."""
    return jnp.bitwise_and(data._impl.overflow, CAPACITY_MASK)


def any_overflow(state) -> jax.Array:
    """The OR over a batch of env states of their capacity overflow bits (an int32 scalar)."""
    bits = overflow_bits(state.pipeline_state).astype(jnp.int32)
    return jax.lax.reduce(bits, jnp.int32(0), jax.lax.bitwise_or, tuple(range(bits.ndim)))


class BraxPipeline:
    """Brax's ``brax.mjx.pipeline`` (``init``, ``step``) on Warp, for a ``PipelineEnv``."""

    def __init__(self, physics: WarpPhysics):
        self.physics = physics

    @staticmethod
    def _brax_state(sys, data):
        from brax.base import Motion, Transform
        from brax.mjx.base import State
        x = Transform(pos=data.xpos[1:], rot=data.xquat[1:])
        cvel = Motion(vel=data.cvel[1:, 3:], ang=data.cvel[1:, :3])
        offset = Transform.create(pos=data.xpos[1:, :] - data.subtree_com[sys.body_rootid[1:]])
        fields = {f.name: getattr(data, f.name) for f in dataclasses.fields(data)}
        return State(q=data.qpos, qd=data.qvel, x=x, xd=offset.vmap().do(cvel), contact=None,
                     **fields)

    def _data(self, state):
        from mujoco import mjx
        return mjx.Data(**{f.name: getattr(state, f.name)
                           for f in dataclasses.fields(mjx.Data)})

    def init(self, sys, q, qd, act=None, ctrl=None, unused_debug=False):
        return self._brax_state(sys, self.physics.init(sys, q, qd, act, ctrl))

    def step(self, sys, state, act, unused_debug=False):
        return self._brax_state(sys, self.physics.step(sys, self._data(state), act))


_OPTIONS = ("iterations", "ls_iterations", "tolerance", "ls_tolerance", "impratio", "gravity",
            "density", "viscosity", "magnetic", "wind", "jacobian", "cone", "disableflags",
            "enableflags", "integrator", "solver", "timestep")


def with_options_of(sys):
    """A copy of ``sys.mj_model`` with the solver options ``sys`` steps with: Brax's ant and
    humanoid set theirs on the MJX model only (Newton, 1 iteration, 4 line-search iterations,
    no Euler damping), so the MuJoCo model they keep still has the XML's."""
    import copy
    mj = copy.copy(sys.mj_model)
    for name in _OPTIONS:
        value = np.asarray(getattr(sys.opt, name))
        if value.ndim:
            getattr(mj.opt, name)[:] = value
        else:
            setattr(mj.opt, name, value.item())
    return mj


def on_warp_brax(env, worlds: int = 1, contacts: Optional[int] = None,
                 constraints: Optional[int] = None):
    """A copy of a Brax MJX ``PipelineEnv`` whose physics runs on Warp, its calls of up to
    ``worlds`` worlds, with the solver options its MJX model has."""
    import copy
    physics = WarpPhysics.build(with_options_of(env.sys), worlds, contacts, constraints)
    ours = copy.copy(env)
    ours.sys = env.sys.replace(**physics.model.__dict__)
    ours._pipeline = BraxPipeline(physics)
    ours.warp = physics
    ours.warp_resized = lambda n: on_warp_brax(env, n, physics.contacts, physics.constraints)
    return ours


def physics_of(env) -> Optional[WarpPhysics]:
    """The env's ``WarpPhysics`` (through wrappers), None for an env on JAX's implementation."""
    for _ in range(16):
        if getattr(env, "warp", None) is not None:
            return env.warp
        inner = getattr(env, "env", None) or getattr(env, "_env", None)
        if inner is None:
            return None
        env = inner
    return None


def for_worlds(env, worlds: int):
    """``env`` with Warp's shared buffers sized for calls of ``worlds`` worlds (the trainer's
    largest vmapped call: runs x envs x start slots); an env on JAX as it is."""
    physics = physics_of(env)
    if physics is None or physics.worlds == worlds:
        return env
    if not hasattr(env, "warp_resized"):
        raise TypeError(f"{type(env).__name__} wraps a Warp env; pass the env itself")
    return env.warp_resized(worlds)
