"""``randomization_fn`` (envs/randomization.py): each env its own physics, kept through its
episodes and auto-resets, the epoch compiled once, the evaluation envs randomized too, and a
resume or ``--eval`` that would drop it refused. On an env class of this file whose physics is a
small pytree, and on a MuJoCo Playground ``MjxEnv`` subclass of this file (its actuator gear)."""
import json
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from brax.envs.base import Env, State
from flax import struct

import gnc_brax
from gnc_brax import api
from envs import playground

ROOT = Path(__file__).resolve().parent.parent
TINY = dict(num_envs=8, num_timesteps=160, num_evals=2, batch_size=16, grad_updates_per_step=2,
            min_replay_size=16, num_eval_envs=4, episode_length=10, max_replay_size=64,
            hidden_size=16, critic_layers=1, policy_layers=1, print_fn=None)


@struct.dataclass
class Knobs:
    gain: jax.Array  # how far an action pushes
    drag: jax.Array  # not randomized


class Pushed(Env):
    """x' = x + 0.2 gain a; the observation shows (x, gain), so the gain an env steps with is
    visible in every transition."""

    def __init__(self):
        self.sys = Knobs(gain=jnp.ones(()), drag=jnp.zeros(()))

    def _obs(self, x):
        return jnp.concatenate([x, jnp.reshape(self.sys.gain, (1,))])

    def reset(self, rng):
        x = jax.random.uniform(rng, (1,), minval=-1.0, maxval=1.0)
        zero = jnp.zeros(())
        return State(pipeline_state=x, obs=self._obs(x), reward=zero, done=zero, metrics={},
                     info={})

    def step(self, state, action):
        x = jnp.clip(state.pipeline_state + 0.2 * self.sys.gain * action, -2.0, 2.0)
        return state.replace(pipeline_state=x, obs=self._obs(x), reward=1.0 - jnp.abs(x[0]))

    @property
    def observation_size(self):
        return 2

    @property
    def action_size(self):
        return 1

    @property
    def backend(self):
        return "none"


def random_gain(sys, rng):
    """Brax's form: ``rng`` one key per env -> (sys with a gain per env, in_axes)."""
    gain = jax.vmap(lambda k: jax.random.uniform(k, minval=0.5, maxval=2.0))(rng)
    return sys.replace(gain=gain), Knobs(gain=0, drag=None)


def test_each_env_keeps_its_own_physics_through_its_episodes():
    from envs.randomization import Physics
    from envs.wrappers import PHYSICS_STREAM, VecEnv
    env, n = Pushed(), 6
    venv = VecEnv(env, n, episode_length=3, physics=Physics(env, random_gain, n))
    key = jax.random.PRNGKey(0)
    state = jax.jit(venv.reset)(key)
    # Independently: the gains random_gain draws from the reset's physics key.
    expected = random_gain(env.sys, jax.random.split(jax.random.fold_in(key, PHYSICS_STREAM),
                                                     n))[0].gain
    np.testing.assert_array_equal(state.physics[0], expected)
    assert len(set(np.asarray(expected).tolist())) == n  # all different
    step = jax.jit(venv.step)
    seen = [np.asarray(state.core.obs[:, 1])]
    for t in range(10):  # three auto-resets per env on the way
        state, tr, done, _ = step(state, jnp.ones((n, 1)))
        seen += [np.asarray(tr.obs[:, 1]), np.asarray(tr.next_obs[:, 1]),
                 np.asarray(state.core.obs[:, 1])]
        # Each env moves by its own gain (x clipped at 2 aside).
        moved = np.asarray(tr.next_obs[:, 0] - tr.obs[:, 0])
        free = np.abs(np.asarray(tr.next_obs[:, 0])) < 2.0
        np.testing.assert_allclose(moved[free], 0.2 * np.asarray(expected)[free], rtol=1e-5)
    for gains in seen:
        np.testing.assert_array_equal(gains, expected)
    assert isinstance(env.sys.gain, jax.Array) and float(env.sys.gain) == 1.0  # no tracer left


def test_the_randomized_step_is_traced_once_for_every_program_that_steps_it():
    """As without randomization_fn (test_envs.py): init's probe, the prefill and the epoch share
    one jitted step with each env's physics; the evaluation's envs trace theirs once."""
    from gnc_brax.config import TrainConfig
    from tests.test_envs import step_traces
    from envs.registry import named
    config = TrainConfig(env=named(FACTORY), num_envs=4, batch_size=8, num_eval_envs=2, buffer_size=64,
                         learning_starts=8, num_timesteps=32, num_evals=2, hidden_size=8,
                         episode_length=10)
    assert step_traces(Pushed(), config, randomization_fn=random_gain) == (1, 2)


@pytest.mark.parametrize("fn, says", [
    (lambda sys, rng: (sys, Knobs(gain=None, drag=None)), "no leaf has in_axes 0"),
    (lambda sys, rng: (sys.replace(gain=jnp.ones(3)), Knobs(gain=0, drag=None)),
     r"not \(6, ...\)"),
    (lambda sys, rng: (sys.replace(gain=jnp.ones(6), drag=jnp.ones(())),
                       Knobs(gain=0, drag=None)),
     "differs from the env's own"),
    (lambda sys, rng: (sys, {"gain": 0}), "structure"),
])
def test_a_randomization_fn_that_would_do_nothing_or_wrong_is_refused(fn, says):
    from envs.randomization import Physics
    with pytest.raises(ValueError, match=says):
        Physics(Pushed(), fn, 6)


FACTORY = "tests.test_randomization:Pushed"


def factory_module():
    """This file as the factory's import sees it (pytest imports it under another name): its
    ``random_gain`` makes that copy's ``Knobs``."""
    import importlib
    return importlib.import_module("tests.test_randomization")


@pytest.fixture(scope="module")
def randomized(tmp_path_factory):
    from gnc_brax.request import from_keywords
    from gnc_brax.run.runner import train_run
    out = tmp_path_factory.mktemp("randomized") / "run"
    # By its importable name, so that another process (train.py --eval) can rebuild the env.
    r = from_keywords(FACTORY, {k: v for k, v in TINY.items() if k != "print_fn"})
    config, hyper = r.config, r.hyper
    result = train_run(config, hyper, out, randomization_fn=factory_module().random_gain,
                       print_fn=lambda _: None)
    return out, result


def test_a_randomized_run_compiles_its_epoch_once(randomized):
    out, result = randomized
    trainer, state = result["trainer"], result["state"]
    assert trainer.trace_counts["epoch"] == 1 and len(result["metrics"]) == 2
    gains = np.asarray(state.env_state.physics[0])
    assert gains.shape == (8,) and len(set(gains.tolist())) == 8
    np.testing.assert_array_equal(np.asarray(state.env_state.core.obs[:, 1]), gains)
    # The evaluation envs have their own draw (4 of them), the same at every evaluation.
    from gnc_brax.loop import EVAL_PHYSICS_STREAM
    drawn = trainer.eval_physics.draw(jax.random.fold_in(state.seed_key, EVAL_PHYSICS_STREAM))
    assert drawn[0].shape == (4,) and len(set(np.asarray(drawn[0]).tolist())) == 4
    given = json.loads((out / "config.json").read_text())["given"]
    assert given == {"randomization_fn": "tests.test_randomization:random_gain"}


def test_the_evaluation_steps_with_the_randomized_physics(randomized):
    """The evaluation's return with the drawn gains, against one computed here env by env with
    each env's gain set by hand."""
    from gnc_brax.acting import eval_key, evaluate
    from gnc_brax.loop import EVAL_PHYSICS_STREAM
    _, result = randomized
    trainer, state = result["trainer"], result["state"]
    got = jax.jit(trainer.evaluate)(state)["eval_return"]
    gains = trainer.eval_physics.draw(jax.random.fold_in(state.seed_key,
                                                         EVAL_PHYSICS_STREAM))[0]
    key = eval_key(state.seed_key, state.epochs)
    returns = []
    for i in range(4):  # all four envs with env i's gain; env i's episode is the one wanted
        env = Pushed()
        env.sys = env.sys.replace(gain=gains[i])
        r, _ = evaluate(env, lambda o: trainer.policy_fn(state, o), key, 4,
                        trainer.episode_length)
        returns.append(float(r[i]))
    np.testing.assert_allclose(float(got), np.mean(returns), rtol=1e-5)
    plain, _ = evaluate(Pushed(), lambda o: trainer.policy_fn(state, o), key, 4,
                        trainer.episode_length)
    assert abs(float(jnp.mean(plain)) - np.mean(returns)) > 1e-3  # the gain matters


def test_a_resume_or_eval_without_the_randomization_is_refused(randomized, tmp_path):
    import shutil
    out = tmp_path / "run"
    shutil.copytree(randomized[0], out)
    before = (out / "metrics.jsonl").read_text()
    with pytest.raises(ValueError, match="randomization_fn"):
        gnc_brax.train(FACTORY, resume=str(out), num_timesteps=240, print_fn=None)
    assert (out / "metrics.jsonl").read_text() == before
    _, _, metrics = gnc_brax.train(FACTORY, resume=str(out), num_timesteps=240, print_fn=None,
                                   randomization_fn=factory_module().random_gain)
    assert metrics["epoch"] == 3
    done = subprocess.run([sys.executable, "train.py", "--eval", str(out)], cwd=ROOT,
                          capture_output=True, text=True)
    assert done.returncode == 2 and done.stderr.count("\n") == 1, done.stderr
    assert "gnc_brax.load_policy" in done.stderr


def test_a_sweep_gives_each_member_its_own_physics_and_resumes_only_with_it(tmp_path):
    """Every member draws its envs' gains from its own seed: the observation normalizer each
    member saved holds the mean and spread of the gains its envs stepped with (the gain is the
    observation's second entry, constant through an env's episodes)."""
    from flax import serialization
    from gnc_brax.request import from_keywords
    from gnc_brax.loop import make_train
    from gnc_brax.sweeps import run_sweep
    out = tmp_path / "sweep"
    r = from_keywords(FACTORY, {k: v for k, v in TINY.items() if k != "print_fn"},
                      swept={"beta": [0, 0.05]})
    config, hyper, axes = r.config, r.hyper, r.axes
    trainer = make_train(config, randomization_fn=factory_module().random_gain)
    from gnc_brax.run.driver import Interrupted
    with pytest.raises(Interrupted, match=r"continue with: gnc_brax.sweep\(env, resume='.*', "
                                          r"randomization_fn=...\)"):
        run_sweep(config, hyper, axes, 2, out, trainer=trainer, stop_after_epochs=1,
                  print_fn=lambda _: None)  # stopped after its first epoch, as by a SIGTERM
    with pytest.raises(ValueError, match="this resume none; pass .*gnc_brax.sweep"):
        gnc_brax.sweep(FACTORY, resume=str(out), print_fn=None)
    with pytest.raises(ValueError, match="drop beta"):
        gnc_brax.sweep(FACTORY, resume=str(out), beta=[0.1], print_fn=None,
                       randomization_fn=factory_module().random_gain)
    result = gnc_brax.sweep(FACTORY, resume=str(out), print_fn=None,
                            randomization_fn=factory_module().random_gain)
    assert [len(m["metrics"]) for m in result["members"].values()] == [2] * 4
    assert sorted(m["status"] for m in result["members"].values()) == ["finished"] * 4
    stats = {}
    for name in result["members"]:
        saved = serialization.msgpack_restore((out / "runs" / name / "params.msgpack")
                                              .read_bytes())
        norm = saved["normalizer"]
        stats[name] = (float(norm["mean"][1]), float(norm["var"][1]))
    for name, (mean, var) in stats.items():
        assert 0.5 < mean < 2.0 and var > 1e-3, (name, mean, var)  # drawn, not the gain of 1
    for seed in (0, 1):  # the physics come from the seed, not from β
        np.testing.assert_allclose(stats[f"beta=0_seed={seed}"], stats[f"beta=0.05_seed={seed}"],
                                   rtol=1e-4)
    assert abs(stats["beta=0_seed=0"][0] - stats["beta=0_seed=1"][0]) > 1e-3
    given = json.loads((out / "config.json").read_text())["given"]
    assert given == {"randomization_fn": "tests.test_randomization:random_gain"}


needs_playground = pytest.mark.skipif(not playground.installed(),
                                      reason="MuJoCo Playground is not installed")

SLIDER = """<mujoco><option timestep="0.02"/><worldbody>
  <body name="cart"><joint name="slide" type="slide" axis="1 0 0" damping="0.5"/>
  <geom type="box" size="0.1 0.1 0.1" mass="1"/></body></worldbody>
  <actuator><motor joint="slide" gear="1" ctrlrange="-1 1"/></actuator></mujoco>"""


def make_slider():
    """A Playground ``MjxEnv`` that only this file defines: a cart on a rail, reward for being
    near 0; the observation shows the actuator gear it steps with."""
    import mujoco
    from ml_collections import config_dict
    from mujoco import mjx
    from mujoco_playground._src import mjx_env

    class Slider(mjx_env.MjxEnv):
        def __init__(self):
            super().__init__(config_dict.create(ctrl_dt=0.02, sim_dt=0.02))
            self._mj_model = mujoco.MjModel.from_xml_string(SLIDER)
            self._mjx_model = mjx.put_model(self._mj_model, impl="jax")

        def _obs(self, data):
            return jnp.concatenate([data.qpos, data.qvel, self.mjx_model.actuator_gear[0, :1]])

        def reset(self, rng):
            qpos = jax.random.uniform(rng, (1,), minval=-0.5, maxval=0.5)
            data = mjx_env.make_data(self._mj_model, qpos=qpos, impl="jax")
            data = mjx.forward(self.mjx_model, data)
            zero = jnp.zeros(())
            return mjx_env.State(data, self._obs(data), zero, zero, {}, {})

        def step(self, state, action):
            data = mjx_env.step(self.mjx_model, state.data, action, 1)
            return state.replace(data=data, obs=self._obs(data),
                                 reward=1.0 - jnp.abs(data.qpos[0]))

        xml_path = ""
        action_size = property(lambda self: 1)
        mj_model = property(lambda self: self._mj_model)
        mjx_model = property(lambda self: self._mjx_model)

    return Slider()


def random_gear(model, rng):
    """Playground's form: a gear per env on the mjx.Model."""
    gear = jax.vmap(lambda k: model.actuator_gear.at[0, 0].set(
        jax.random.uniform(k, minval=0.5, maxval=2.0)))(rng)
    in_axes = jax.tree_util.tree_map(lambda _: None, model).tree_replace({"actuator_gear": 0})
    return model.tree_replace({"actuator_gear": gear}), in_axes


@needs_playground
@pytest.mark.slow  # an MJX model's compile: in CI's slow pass
def test_a_playground_env_of_this_file_trains_with_a_gear_per_env(tmp_path):
    from gnc_brax.request import from_keywords
    from gnc_brax.run.runner import train_run
    _, spec = api.env_of(make_slider())
    r = from_keywords(spec, {k: v for k, v in TINY.items() if k != "print_fn"})
    config, hyper = r.config, r.hyper
    result = train_run(config, hyper, tmp_path / "run", env=r.env, randomization_fn=random_gear,
                       print_fn=lambda _: None)
    state = result["state"]
    gears = np.asarray(state.env_state.physics[0][:, 0, 0])
    assert len(set(gears.tolist())) == 8 and np.all((gears >= 0.5) & (gears <= 2.0))
    np.testing.assert_array_equal(np.asarray(state.env_state.core.obs[:, 2]), gears)
    assert result["trainer"].trace_counts["epoch"] == 1
    assert np.isfinite(result["metrics"][-1]["eval_return"])
