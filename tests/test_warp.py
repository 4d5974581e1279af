"""MuJoCo Warp (``--impl warp``, envs/warp.py) on the CPU: the same physics as JAX's
implementation from the same start, a buffer too small caught and the run stopped, and a tiny
training run that compiles once, resumes bit for bit on this machine and learns."""
import json
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs import playground, warp

pytestmark = [pytest.mark.skipif(not warp.installed(), reason="warp-lang is not installed (it "
                                 "comes with the README's set-up; pip install warp-lang)"),
              pytest.mark.xdist_group("test_warp")]  # its fixtures are made once, on one worker

ROOT = Path(__file__).resolve().parent.parent
QUIET = dict(print_fn=lambda _: None)


def rollout(env, worlds: int, steps: int, seed: int = 0):
    """``worlds`` episodes of ``steps`` random actions (the same keys for any env) -> the
    final states and the (obs, reward, done) of every step, [worlds, steps, ...]."""
    def one(key):
        k_reset, k_steps = jax.random.split(key)

        def body(state, k):
            action = jax.random.uniform(k, (env.action_size,), minval=-1, maxval=1)
            state = env.step(state, action)
            return state, (state.obs, state.reward, state.done)
        return jax.lax.scan(body, env.reset(k_reset), jax.random.split(k_steps, steps))
    return jax.jit(jax.vmap(one))(jax.random.split(jax.random.PRNGKey(seed), worlds))


@pytest.fixture(scope="module")
def hopper_on_both():
    from envs import make
    return make("hopper"), make("hopper", impl="warp", worlds=4)


def test_hopper_on_warp_follows_jax_from_the_same_start(hopper_on_both):
    """100 env steps (400 physics steps) of 4 hoppers, random actions, falls and terminations
    included: Warp's observations within 1e-3 of JAX's (measured: 5e-5, float32 rounding of
    two solvers' orders of operations), the same terminations. A step that lost the action
    (ctrl not set) or the constraint rows moves them by 1e-1 and more, from the first steps.
    Past step 50 one world may split off: a contact that one solver's rounding switches on a
    step before the other's sends it elsewhere (an AMD Zen 5 host, AVX-512: world 3 at step
    70, 1e-5 to 1e-1 in one step; 2026-12-24), which depends on the CPU's rounding."""
    on_jax, on_warp = hopper_on_both
    _, (obs_j, rew_j, done_j) = rollout(on_jax, 4, 100)
    final, (obs_w, rew_w, done_w) = rollout(on_warp, 4, 100)
    far = ((jnp.max(jnp.abs(obs_j - obs_w), axis=-1) >= 1e-3)
           | (jnp.abs(rew_j - rew_w) >= 1e-3))  # [worlds, steps]
    assert not bool(jnp.any(far[:, :50])), jnp.argwhere(far)
    assert int(jnp.sum(jnp.any(far, axis=1))) <= 1, jnp.argwhere(far)
    np.testing.assert_array_equal(np.asarray(done_j), np.asarray(done_w))
    assert float(jnp.sum(done_j)) > 0  # the hoppers fell: contacts and terminations were met
    assert int(warp.any_overflow(final)) == 0


@pytest.mark.parametrize("name", ["humanoid", "ant", "hopper"])
def test_warp_steps_with_the_solver_options_the_env_has_on_jax(name):
    """Brax's humanoid and ant set Newton, 1 iteration, 4 line-search iterations and no Euler
    damping on their MJX model only; Warp's model must have them too, not the XML's 8 (4) and
    50: the same task on either implementation."""
    from envs import make
    on_jax, on_warp = make(name), make(name, impl="warp")
    for option in ("iterations", "ls_iterations", "solver", "disableflags", "timestep", "cone",
                   "integrator", "tolerance", "ls_tolerance", "gravity"):
        np.testing.assert_array_equal(np.asarray(getattr(on_warp.sys.opt, option), float),
                                      np.asarray(getattr(on_jax.sys.opt, option), float),
                                      err_msg=option)
    assert name == "hopper" or int(on_warp.sys.opt.iterations) == 1


def test_a_buffer_too_small_is_seen_not_silent(hopper_on_both):
    """One contact and one constraint row per world: a fallen hopper needs more, Warp drops
    the rest, and its overflow bits say so (the loop stops the run on them)."""
    from brax import envs as brax_envs
    small = warp.on_warp_brax(brax_envs.get_environment("hopper", backend="mjx"), worlds=4,
                              contacts=1, constraints=1)
    final, _ = rollout(small, 4, 60)
    bits = int(warp.any_overflow(final))
    assert bits & 1, warp.describe_overflow(bits)  # constraint rows (njmax)
    assert "constraints" in warp.describe_overflow(bits)
    assert hopper_on_both[1].warp.contacts >= 2 and hopper_on_both[1].warp.constraints >= 19
    # The evaluation reports it too (its episodes never reset, so the bits stay).
    from gnc_brax.acting import evaluate
    policy = lambda obs: jnp.zeros((obs.shape[0], small.action_size))
    *_, extra = jax.jit(lambda k: evaluate(small, policy, k, 4, 30, report_overflow=True))(
        jax.random.PRNGKey(0))
    assert int(extra["physics_overflow"]) & 1


def test_a_run_whose_physics_outgrows_warp_is_stopped(tmp_path):
    """The same hopper handed to ``gnc_brax.train``: the run stops after its first epoch with
    one line naming the buffer, and its status says so."""
    import gnc_brax
    from brax import envs as brax_envs
    from gnc_brax.run.driver import PhysicsOverflowError
    small = warp.on_warp_brax(brax_envs.get_environment("hopper", backend="mjx"), contacts=1,
                              constraints=1)
    with pytest.raises(PhysicsOverflowError, match="MuJoCo Warp ran out of constraints"):
        gnc_brax.train(small, impl="warp", num_envs=4, num_timesteps=8 + 2 * 4 * 5,
                       num_evals=2, min_replay_size=8, batch_size=8, num_eval_envs=2,
                       episode_length=20, hidden_size=8, out=str(tmp_path / "r"), **QUIET)
    status = json.loads((tmp_path / "r" / "status.json").read_text())
    assert not status["finished"] and "ran out of constraints" in status["error"]


def test_a_playground_task_on_warp_follows_jax():
    """CartpoleBalance through the Playground adapter on its own ``impl``: 50 steps within
    1e-3 of the task on JAX's implementation."""
    if not playground.installed():
        pytest.skip("MuJoCo Playground is not installed: " + playground.EXTRA)
    from envs import make
    _, (obs_j, rew_j, _) = rollout(make("dmc/CartpoleBalance"), 2, 50)
    _, (obs_w, rew_w, _) = rollout(make("dmc/CartpoleBalance", impl="warp", worlds=2), 2, 50)
    assert float(jnp.max(jnp.abs(obs_j - obs_w))) < 1e-3
    assert float(jnp.max(jnp.abs(rew_j - rew_w))) < 1e-3


TINY = dict(env="point_mass_mjx", impl="warp", num_envs=16, num_timesteps=8000,
            batch_size=128, grad_updates_per_step=8, hidden_size=64, num_evals=4,
            num_eval_envs=16, buffer_size=20000, learning_starts=400, normalize_obs=False)


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """The tiny run on Warp whole, and the same stopped after 2 epochs and resumed."""
    from gnc_brax.config import TrainConfig, default_hyper
    from gnc_brax.records import checkpoint
    from gnc_brax.records.resumed import resumed as resumed_request
    from gnc_brax.run.runner import Interrupted, train_run
    base = tmp_path_factory.mktemp("warp")
    config, hyper = TrainConfig(**TINY), default_hyper("gnc")
    every = checkpoint.Schedule(every=1)
    whole = train_run(config, hyper, base / "whole", checkpoints=every, **QUIET)
    with pytest.raises(Interrupted):
        train_run(config, hyper, base / "split", stop_after_epochs=2, checkpoints=every,
                  **QUIET)
    r = resumed_request(base / "split")
    train_run(r.config, r.hyper, base / "split", resume=r.info, checkpoints=r.checkpoints,
              **QUIET)
    return base, whole


@pytest.mark.slow  # three tiny runs on Warp's CPU kernels: about 2.5 min
def test_a_warp_run_learns_compiles_once_and_says_its_impl(runs):
    """point_mass through MJX on Warp: the final evaluation far above random actions' 18 to 21
    (tests/test_loop.py). Measured on an AMD EPYC (AVX2), seeds 0 to 3 of these 8000 steps as
    one vmapped sweep: 67.3 to 85.4; the bar, 50, is 17 below the worst and 30 above random."""
    base, whole = runs
    trainer, metrics = whole["trainer"], whole["metrics"]
    assert trainer.impl == "warp" and trainer.trace_counts["epoch"] == 1
    # Its buffers hold the largest call's worlds (16 envs and their 2 start slots); a sweep
    # of 3 runs gets them three times over.
    assert trainer.env.warp.worlds == 16 * 3
    assert trainer.for_runs(3).env.warp.worlds == 3 * 16 * 3
    assert metrics[-1]["eval_return"] > 50, metrics[-1]["eval_return"]
    assert all(m["physics_overflow"] == 0 and m["physics_overflow_eval"] == 0 for m in metrics)
    assert json.loads((base / "whole" / "config.json").read_text())["config"]["impl"] == "warp"


@pytest.mark.slow
def test_a_warp_run_resumes_bit_for_bit(runs):
    from gnc_brax.records import runlog
    base, _ = runs
    whole, split = base / "whole", base / "split"
    assert (whole / "params.msgpack").read_bytes() == (split / "params.msgpack").read_bytes()
    from tests.test_checkpoint import TIMING as timing
    a, b = runlog.read_metrics(whole), runlog.read_metrics(split)
    assert [m["epoch"] for m in b] == [1, 2, 3, 4]
    for x, y in zip(a, b):
        assert {k: v for k, v in x.items() if k not in timing} == \
               {k: v for k, v in y.items() if k not in timing}


@pytest.mark.parametrize("argv, says", [
    (["--env", "point_mass", "--impl", "warp"], "no MJX physics"),
    (["--env", "hopper", "--impl", "warp", "--devices", "2"], "one device"),
    (["--env", "hopper", "--impl", "cuda"], "--impl"),
])
def test_warp_where_it_cannot_run_is_one_line_exit_2(argv, says, tmp_path):
    done = subprocess.run([sys.executable, "train.py", *argv, "--out", str(tmp_path / "r")],
                          cwd=ROOT, capture_output=True, text=True)
    assert done.returncode == 2 and done.stderr.count("\n") == 1, done.stderr
    assert says in done.stderr and not (tmp_path / "r").exists()


def test_auto_is_jax_on_a_cpu_and_said_in_help():
    from gnc_brax.config import TrainConfig, resolve_impl
    assert resolve_impl(TrainConfig(env="hopper")) == "jax"  # Warp on a CPU is the slower one
    assert resolve_impl(TrainConfig(env="hopper", impl="warp")) == "warp"
    done = subprocess.run([sys.executable, "train.py", "--help"], cwd=ROOT,
                          capture_output=True, text=True)
    assert "--impl" in done.stdout and "warp on a GPU" in " ".join(done.stdout.split())


def test_randomizing_a_field_warp_keeps_once_is_refused():
    """Warp keeps some model arrays once for all worlds (of Brax's hopper's leaves: the height
    field's data): giving each env its own would make every world read world 0's, so it is
    refused; friction (per world in Warp) is accepted."""
    from envs import make
    from envs.randomization import Physics
    env = make("hopper", impl="warp", worlds=8)
    nothing = lambda sys: jax.tree_util.tree_map(lambda _: None, sys)

    def own_heights(sys, rng):
        n = rng.shape[0]
        data = jnp.broadcast_to(sys.hfield_data, (n,) + sys.hfield_data.shape)
        return sys.replace(hfield_data=data), nothing(sys).replace(hfield_data=0)

    def own_friction(sys, rng):
        scale = jax.vmap(lambda k: jax.random.uniform(k, minval=0.5, maxval=1.5))(rng)
        return (sys.replace(geom_friction=sys.geom_friction * scale[:, None, None]),
                nothing(sys).replace(geom_friction=0))

    with pytest.raises(ValueError, match="hfield_data can't differ between envs on MuJoCo"):
        Physics(env, own_heights, 8)
    Physics(env, own_friction, 8)


def test_a_run_from_before_impl_resumes_on_jax(tmp_path):
    """A folder written before --impl existed (no impl in its config.json) stepped on MJX's JAX
    implementation: it resumes there, not on what auto would choose (Warp, on a GPU), whose
    state its checkpoint could not hold."""
    from gnc_brax.config import TrainConfig, default_hyper
    from gnc_brax.records.resumed import resumed as resumed_request
    from gnc_brax.run.runner import Interrupted, train_run
    config = TrainConfig(env="point_mass", num_envs=8, num_timesteps=64 + 2 * 8 * 4,
                         num_evals=2, batch_size=16, learning_starts=64, hidden_size=8,
                         num_eval_envs=4, buffer_size=512)
    with pytest.raises(Interrupted):
        train_run(config, default_hyper("gnc"), tmp_path / "r", stop_after_epochs=1, **QUIET)
    path = tmp_path / "r" / "config.json"
    info = json.loads(path.read_text())
    assert info["config"].pop("impl") == "jax"  # auto, resolved on this CPU
    path.write_text(json.dumps(info))
    # And its checkpoint's identity as such a version recorded it: without impl.
    progress = tmp_path / "r" / "checkpoints" / "1" / "progress" / "metadata"
    recorded = json.loads(progress.read_text())
    recorded["identity"]["config"].pop("impl", None)
    progress.write_text(json.dumps(recorded))
    r = resumed_request(tmp_path / "r")
    assert r.config.impl == "jax"
    result = train_run(r.config, r.hyper, tmp_path / "r", resume=r.info,
                       checkpoints=r.checkpoints, **QUIET)
    assert [m["epoch"] for m in result["metrics"]] == [1, 2]


class _FirstRun(Exception):
    pass


@pytest.mark.parametrize("impl", ["warp", "jax"])
def test_warp_runs_nothing_while_programs_compile(impl, monkeypatch, tmp_path):
    """On a GPU, Warp's CUDA graph made while XLA autotunes a program still compiling fails
    ("Red zone modified", then Warp's "invalid argument" in the main job's prefill, H200,
    2026-12-24): under Warp every program is compiled before the first runs; under JAX the init
    and the prefill run while the rest compile, as before. Stopped at the first program run."""
    from gnc_brax.config import TrainConfig, default_hyper
    from gnc_brax.run import programs, runner
    events = []

    class Watched(programs.Programs):
        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            got = self.get

            def get(name):
                events.append(("get", name))
                got(name)  # waits for its compile, as the runner's get does

                def run(*a, **k):
                    events.append(("run", name))
                    raise _FirstRun
                return run
            self.get = get

    monkeypatch.setattr(runner, "Programs", Watched)
    config = TrainConfig(**{**TINY, "impl": impl, "num_envs": 4, "num_eval_envs": 2,
                            "num_timesteps": 400 + 2 * 4 * 100, "num_evals": 2})
    with pytest.raises(_FirstRun):
        runner.train_run(config, default_hyper("gnc"), tmp_path / "r", **QUIET)
    first_run = events.index(("run", "init"))
    compiled_first = {name for kind, name in events[:first_run] if kind == "get"}
    everything = {"init", "prefill", "redraw_starts", "train_epoch", "evaluate"}
    assert compiled_first == (everything if impl == "warp" else {"init", "prefill"}), events


def _mjx_names():
    from envs.registry import REGISTRY
    return [name for name, spec in REGISTRY.items() if spec.mjx]


@pytest.mark.slow  # every MJX env we list, on Warp's CPU kernels: about 8 min
@pytest.mark.parametrize("name", _mjx_names())
def test_every_listed_mjx_env_steps_on_warp(name):
    """Each listed env built with ``impl="warp"`` steps 2 worlds for 10 random-action steps,
    finite and within its buffers; a Brax env's first 3 steps follow JAX's within 1e-4 of the
    observations' scale. Brax's ant and humanoid solve with 1 iteration, and the two
    implementations' unconverged solves part by 1-2% of that scale from the first step (AMD
    EPYC, 2026-12-24); at 50 iterations and 50 line searches they agree within 3e-7, which is
    what is checked for them."""
    import copy
    from envs import make
    on_warp = make(name, impl="warp", worlds=2)
    final, (obs, _, _) = rollout(on_warp, 2, 10)
    assert bool(jnp.all(jnp.isfinite(obs))) and int(warp.any_overflow(final)) == 0
    if name.startswith("dmc/") or name == "point_mass_mjx":
        return  # Playground's tasks: test_a_playground_task_on_warp_follows_jax
    on_jax = make(name)
    if int(on_jax.sys.opt.iterations) < 2:
        converged = {"opt.iterations": 50, "opt.ls_iterations": 50}
        on_jax = copy.copy(on_jax)
        on_jax.sys = on_jax.sys.tree_replace(converged)
        on_warp = warp.on_warp_brax(on_jax, 2)
        final, (obs, _, _) = rollout(on_warp, 2, 10)
    _, (obs_jax, _, _) = rollout(on_jax, 2, 10)
    scale = float(jnp.max(jnp.abs(obs_jax)))
    assert float(jnp.max(jnp.abs(obs[:, :3] - obs_jax[:, :3]))) < 1e-4 * scale
