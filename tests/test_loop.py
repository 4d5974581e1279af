"""The compiled loop on the tiny env: it learns, repeats, compiles once, and β = 0 is SAC."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gnc_brax.acting import evaluate
from gnc_brax.config import TrainConfig, make_hyper
from gnc_brax.loop import make_train

# Its module fixtures (runs, compiled trainers) are made once per xdist worker: keep it on one.
pytestmark = pytest.mark.xdist_group("test_loop")

TINY = dict(env="point_mass", num_envs=16, batch_size=128, grad_updates_per_step=8,
            hidden_size=64, num_eval_envs=32, buffer_size=20000, learning_starts=400,
            normalize_obs=False)


def run(trainer, seed=0, epochs=None, **hyper):
    init = jax.jit(trainer.init)
    prefill = jax.jit(trainer.prefill)
    epoch = jax.jit(trainer.epoch)
    state = prefill(init(jax.random.PRNGKey(seed), make_hyper(trainer.config.algo, hyper)))
    history = []
    for _ in range(epochs or trainer.config.num_evals):
        state, metrics = epoch(state)
        history.append(jax.device_get(metrics))
    return state, history, epoch


@pytest.fixture(scope="module")
def random_return():
    """Mean return of uniform random actions on the tiny env, the floor to beat."""
    trainer = make_train(TrainConfig(**TINY, num_timesteps=16000, num_evals=4))
    key = jax.random.PRNGKey(123)

    def policy(obs):
        return jax.random.uniform(jax.random.fold_in(key, jnp.sum(obs * 1e3).astype(jnp.int32)),
                                  (obs.shape[0], 2), minval=-1, maxval=1)

    returns, _ = jax.jit(lambda k: evaluate(trainer.env, policy, k, 64, 100))(key)
    return float(jnp.mean(returns))


@pytest.fixture(scope="module")
def gnc_trainer():
    return make_train(TrainConfig(**TINY, algo="gnc", num_timesteps=16000, num_evals=4))


@pytest.fixture(scope="module")
def sac_trainer():
    return make_train(TrainConfig(**TINY, algo="sac", num_timesteps=16000, num_evals=4))


@pytest.mark.parametrize("algo", ["gnc", "sac"])
def test_learns_the_tiny_env(algo, random_return, gnc_trainer, sac_trainer):
    """GNC and SAC learn point_mass: the final evaluation far above a random policy's.

    Measured on CPU (XLA's fusion emitters off, as conftest.py sets), seeds 0 to 5: final
    returns 77.4 to 89.3 for gnc (seed 0, this test's: 88.8) and 89.6 to 90.7 for sac (seed 0:
    90.6); random actions 18 to 21 over evaluation keys. The bar, 70 and 2.5x random, is 7
    below gnc's worst seed and about 50 above random.

    What this test cannot see, measured by planting each bug and rerunning seeds 0 to 3 (final
    returns): eq. (12)'s penalty with +β for -β (gnc 82.1 to 88.7: at Table 1's β = 0.05 it
    moves the target by 0.1 ‖∇_a Q‖); the max of the twin critics in the actor for the min
    (gnc 87.8 to 90.3, sac 89.4 to 91.0: overestimation costs nothing on this task); a target
    that bootstraps through terminations (gnc 84.6 to 88.8, sac 89.7 to 90.6: 1 to 9 of the
    replay's 16,000 transitions are terminal). Where they fail: tests/test_gnc.py's
    ``test_value_penalty_matches_finite_differences`` (the sign) and
    ``test_losses_and_policy_gradient_match_the_paper_from_scratch`` (all three, gnc),
    tests/test_targets.py's ``test_critic_target_on_hand_made_transitions`` (the sign for gnc,
    the mask for sac and gnc) and tests/test_agents_reference.py's
    ``test_sac_family_actor_takes_the_min_of_the_critics`` (the min, for sac, gnc-vp and gnc).
    """
    _, history, _ = run(gnc_trainer if algo == "gnc" else sac_trainer)
    final = float(history[-1]["eval_return"])
    # The best possible is 100 (the mass at the origin from the first step).
    assert random_return < 30, random_return
    assert final > 70 and final > 2.5 * random_return, (final, random_return)


@pytest.fixture(scope="module")
def three_epochs(gnc_trainer):
    return run(gnc_trainer, epochs=3)


def test_compiles_once_and_keeps_its_structure(gnc_trainer, three_epochs):
    state, _, epoch = three_epochs
    # Traced once in this module, whichever test ran it first and however many epochs ran.
    assert gnc_trainer.trace_counts["epoch"] == 1
    assert epoch._cache_size() == 1
    fresh = jax.eval_shape(gnc_trainer.init, jax.random.PRNGKey(0),
                           make_hyper("gnc", {}))
    assert jax.tree_util.tree_structure(fresh) == jax.tree_util.tree_structure(state)


def test_a_new_beta_reuses_the_program(gnc_trainer, three_epochs):
    """A real call after the first epochs, with another β: no trace, no XLA compile."""
    from jax._src.dispatch import BACKEND_COMPILE_EVENT, JAXPR_TRACE_EVENT
    state, history, epoch = three_epochs
    events = []
    listener = lambda name, *args, **kwargs: events.append(name)
    jax.monitoring.register_event_duration_secs_listener(listener)
    traces = gnc_trainer.trace_counts["epoch"]
    try:
        state, metrics = epoch(state.replace(hyper=make_hyper("gnc", {"beta": 0.2})))
        jax.block_until_ready(metrics)
    finally:
        jax.monitoring.unregister_event_duration_listener(listener)
    assert BACKEND_COMPILE_EVENT not in events and JAXPR_TRACE_EVENT not in events, events
    assert gnc_trainer.trace_counts["epoch"] == traces and epoch._cache_size() == 1
    assert int(metrics["epoch"]) == 4 and np.isfinite(float(metrics["eval_return"]))


def test_the_start_states_of_a_run_are_fresh(three_epochs):
    """point_mass starts at rest (zero velocity) and never is after a step: the replay's rows
    at rest are the start states the run's episodes began from. 16 envs, 100-step episodes,
    about 750 steps: far more distinct start states than envs."""
    state, _, _ = three_epochs
    obs = np.asarray(state.replay.data.obs).reshape(-1, 4)[:int(state.replay.size)]
    starts = {tuple(o) for o in obs[np.all(obs[:, 2:] == 0, axis=1)]}
    assert len(starts) > 5 * 16, len(starts)


def test_same_seed_same_result_other_seed_differs(gnc_trainer):
    a_state, a_hist, _ = run(gnc_trainer, seed=3, epochs=2)
    b_state, b_hist, _ = run(gnc_trainer, seed=3, epochs=2)
    c_state, c_hist, _ = run(gnc_trainer, seed=4, epochs=2)
    for x, y in zip(jax.tree_util.tree_leaves(a_state.agent["policy"]),
                    jax.tree_util.tree_leaves(b_state.agent["policy"])):
        np.testing.assert_array_equal(x, y)
    assert [float(h["eval_return"]) for h in a_hist] == [float(h["eval_return"]) for h in b_hist]
    first_a = jax.tree_util.tree_leaves(a_state.agent["policy"])[0]
    first_c = jax.tree_util.tree_leaves(c_state.agent["policy"])[0]
    assert not np.allclose(first_a, first_c)
    assert float(a_hist[-1]["eval_return"]) != float(c_hist[-1]["eval_return"])


def test_gnc_with_zero_beta_is_sac(gnc_trainer, sac_trainer):
    """β = 0 zeroes both GNC terms; the rest of the update is SAC's with the same fixed α."""
    gnc_state, gnc_hist, _ = run(gnc_trainer, epochs=1, beta=0.0)
    sac_state, sac_hist, _ = run(sac_trainer, epochs=1)  # sac reads no β
    pick = lambda state: (state.agent["policy"], state.agent["critic"])
    for x, y in zip(jax.tree_util.tree_leaves(pick(gnc_state)),
                    jax.tree_util.tree_leaves(pick(sac_state))):
        np.testing.assert_allclose(x, y, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(gnc_hist[-1]["eval_return"], sac_hist[-1]["eval_return"],
                               rtol=1e-4)
    # and a positive β changes the run
    beta_state, _, _ = run(gnc_trainer, epochs=1, beta=0.5)
    assert not np.allclose(jax.tree_util.tree_leaves(beta_state.agent["policy"])[0],
                           jax.tree_util.tree_leaves(sac_state.agent["policy"])[0])


def test_a_cpu_epoch_tells_how_far_it_is_from_inside(monkeypatch, runs=2):
    """Issue 54: a long CPU epoch is one XLA call; it reports at ``every`` steps, with its own
    step count, and a sweep's vmap keeps the reports a branch (one call a report for all
    runs), not a select run at every step. (A single run's epoch is the same scan unbatched.)"""
    from gnc_brax import epoch_progress
    told = []
    monkeypatch.setattr(epoch_progress, "reached", lambda done, total: told.append((int(done), total)))
    trainer = make_train(TrainConfig(**{**TINY, "num_envs": 4, "grad_updates_per_step": 1,
                                        "batch_size": 16, "hidden_size": 16, "learning_starts": 64},
                                     num_timesteps=64 + 2 * 4 * 45, num_evals=2))
    total = trainer.schedule.steps_per_epoch
    assert total == 45
    hyper = make_hyper("gnc", {})
    keys = jax.random.split(jax.random.PRNGKey(0), runs) if runs else jax.random.PRNGKey(0)
    lift = (lambda f, **kw: jax.vmap(f, **kw)) if runs else (lambda f, **kw: f)
    state = jax.jit(lift(trainer.prefill))(jax.jit(lift(trainer.init, in_axes=(0, None)))(keys, hyper))
    jax.block_until_ready(jax.jit(lift(trainer.train_epoch))(state))
    jax.effects_barrier()
    every = epoch_progress.every(total)
    assert told == [(every * k, total) for k in range(1, total // every + 1)]
