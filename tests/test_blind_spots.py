"""Five bugs that only the golden records (or an accident) used to catch (issue 40, part 4),
each against a reference of its own, written from the paper or the data structure's contract:

* TD3+BC's critic target without the terminal mask (``gnc_brax/agents/td3_bc.py``);
* the learned temperature's loss with its sign flipped (``gnc_brax/agents/sac.py``,
  ``alpha_loss``);
* the Polyak update reversed, ``τ·target + (1 - τ)·online`` (``gnc_brax/updates.py``), seen
  at τ = 0.25, where the two forms differ (at τ = 0.5 they agree);
* replay sampling from ``[0, position)`` instead of ``[0, size)`` once the ring has wrapped
  (``gnc_brax/replay.py``);
* SAC's reward scale dropped from the critic target (``gnc_brax/agents/sac.py``).

The references are plain NumPy in float64 on the parameter arrays (the MLPs as matrix
products, SAC's tanh-Gaussian by hand, Adam's first step written out), a Python list for the
ring. The only things taken from our code are the parameter trees' layout and the noise a key
draws (``jax.random.normal(key, shape)``), as tests/test_agents_reference.py does. Each test
also checks that its bug's reference differs from the right one by a wide margin, so that the
comparison can see it.
"""
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gnc_brax import agents, replay
from gnc_brax.config import TrainConfig, algo_defaults, make_hyper
from gnc_brax.offline_config import OfflineConfig
from gnc_brax.types import Transition
from gnc_brax.updates import target_update
from tests.test_agents_reference import _batch, _transition  # four transitions, as there

OBS, ACT, HIDDEN = 4, 2, 16
# Exact in float32, as make_hyper stores them.
GAMMA, REWARD_SCALE, ALPHA, TAU = 0.75, 3.0, 0.25, 0.25


# --- the reference networks, NumPy in float64 ---------------------------------------------

def _np(tree):
    return jax.tree_util.tree_map(lambda x: np.asarray(x, np.float64), tree)


def _mlp(p, x):
    """Dense -> ReLU for every hidden layer, then the last Dense: [B, in] -> [B, out]."""
    last = len(p) - 1
    for i in range(last):
        x = np.maximum(x @ p[f"Dense_{i}"]["kernel"] + p[f"Dense_{i}"]["bias"], 0.0)
    return x @ p[f"Dense_{last}"]["kernel"] + p[f"Dense_{last}"]["bias"]


def _q(critics, obs, action, cube):
    """Every critic (stacked on a leading axis) on [s, a] or [s, a, a³]: [num_critics, B]."""
    x = np.concatenate([obs, action] + ([action ** 3] if cube else []), axis=-1)
    layers = critics["params"]
    count = layers["Dense_0"]["kernel"].shape[0]
    one = lambda i: {name: {k: w[i] for k, w in layer.items()} for name, layer in layers.items()}
    return np.stack([_mlp(one(i), x)[:, 0] for i in range(count)])


def _mean_action(policy, obs):
    """The deterministic actor: tanh of the mean network."""
    return np.tanh(_mlp(policy["params"]["mean"], obs))


def _squashed_sample(policy, obs, eps):
    """SAC's tanh-squashed Gaussian (Haarnoja et al. 2018, App. C): u = loc + std·ε,
    std = softplus(.) + 1e-3, a = tanh(u), log π(a|s) = log N(u) - Σ log(1 - tanh²(u))."""
    loc = _mlp(policy["params"]["mean"], obs)
    std = np.log1p(np.exp(_mlp(policy["params"]["std"], obs))) + 1e-3
    u = loc + std * eps
    log_prob = np.sum(-0.5 * eps ** 2 - np.log(std) - 0.5 * np.log(2 * np.pi)
                      - np.log(1.0 - np.tanh(u) ** 2), axis=-1)
    return np.tanh(u), log_prob


def _jiggle(tree, rng, scale=0.3):
    """Each array moved by noise: non-zero biases, critics far apart from each other."""
    return jax.tree_util.tree_map(
        lambda x: x + jnp.asarray(scale * rng.normal(size=x.shape), x.dtype), tree)


def _critic_loss(critic, batch, y, cube):
    """Eq. (11) as our losses average it: mean_b ½ Σ_i (Q_i(s, a) - y)²."""
    return np.mean(0.5 * np.sum((_q(critic, batch["obs"], batch["action"], cube) - y) ** 2,
                                axis=0))


# --- the agents ---------------------------------------------------------------------------

def _online_agent(algo, **settings):
    config = TrainConfig(env="point_mass", algo=algo, hidden_size=HIDDEN, critic_layers=3,
                         policy_layers=2, num_critics=2, action_cube=True, **settings)
    return agents.family(algo).make(algo, config, OBS, ACT)


@functools.lru_cache(maxsize=None)
def _td3_bc(policy_freq=2):
    """TD3+BC as the offline CLI builds it (its defaults), on [s, a] as in Fujimoto & Gu."""
    statics = set(OfflineConfig.__dataclass_fields__)
    defaults = {k: v for k, v in algo_defaults("td3-bc").items() if k in statics}
    config = OfflineConfig(**{**defaults, "algo": "td3-bc", "env": "point_mass",
                              "hidden_size": HIDDEN, "action_cube": False,
                              "policy_freq": policy_freq})
    agent = agents.family("td3-bc").make("td3-bc", config, OBS, ACT)
    return agent, jax.jit(agent.update)


def _td3_bc_state(agent, hyper, seed):
    """Fresh Adam states, every network moved off its initialization, targets != online."""
    state = agent.init(jax.random.PRNGKey(seed), hyper)
    rng = np.random.default_rng(seed)
    for name in ("policy", "target_policy", "critic", "target_critic"):
        state[name] = _jiggle(state[name], rng)
    return state


# --- 1. TD3+BC's critic target keeps the terminal mask ------------------------------------

def _td3_bc_target(target_policy, target_critic, batch, noise, hyper, *, mask=True):
    """TD3+BC (Fujimoto & Gu 2021, TD3's target): y = c·r + γ (1 - d) min_i
    Q'_i(s', clip(π'(s') + clip(σε, -c_ε, c_ε), -1, 1)). ``mask=False``: the planted bug."""
    noise = np.clip(hyper["policy_noise"] * noise, -hyper["noise_clip"], hyper["noise_clip"])
    next_action = np.clip(_mean_action(target_policy, batch["next_obs"]) + noise, -1.0, 1.0)
    next_value = np.min(_q(target_critic, batch["next_obs"], next_action, False), axis=0)
    keep = 1.0 - batch["terminated"] if mask else 1.0
    return hyper["reward_scale"] * batch["reward"] + hyper["gamma"] * keep * next_value


def test_td3_bc_target_does_not_bootstrap_a_termination():
    """Catches TD3+BC's target without the terminal mask ``(1 - terminated)``. Reference:
    TD3's target (Fujimoto et al. 2018, eq. 15; TD3+BC keeps it) in NumPy on the parameter
    arrays, the critic loss of one update compared with it; a termination's next state must
    not move the loss, a truncation's must."""
    agent, update = _td3_bc()
    values = dict(gamma=GAMMA, reward_scale=REWARD_SCALE, policy_noise=0.25, noise_clip=0.375)
    hyper = make_hyper("td3-bc", values)
    state = _td3_bc_state(agent, hyper, 1)
    out = state["target_critic"]["params"]
    last = f"Dense_{len(out) - 1}"
    out[last]["bias"] = out[last]["bias"] + 2.0  # Q' ~ 2: bootstrapping would move y by ~1.5
    batch, key = _batch(), jax.random.PRNGKey(5)
    one_row = lambda b: {k: v[b:b + 1] for k, v in batch.items()}
    loss = lambda b: float(update(state, hyper, _transition(b), key, 0)[1]["critic_loss"])

    noise = np.asarray(jax.random.normal(key, (1, ACT)), np.float64)  # the smoothing noise
    c, tp, tc = _np(state["critic"]), _np(state["target_policy"]), _np(state["target_critic"])
    reference = lambda row, mask=True: _critic_loss(
        c, row, _td3_bc_target(tp, tc, row, noise, values, mask=mask), False)
    for b, what in enumerate(("termination", "truncation", "plain step", "plain step")):
        np.testing.assert_allclose(loss(one_row(b)), reference(one_row(b)), rtol=2e-5,
                                   err_msg=f"TD3+BC's critic loss, {what}")
    # The check sees the bug: on the terminal row the unmasked loss is far from the right one.
    want, unmasked = reference(one_row(0)), reference(one_row(0), mask=False)
    assert abs(unmasked - want) > 0.05 * want, (unmasked, want)
    # And directly: a termination's next state changes nothing, a truncation's does.
    moved = lambda b: dict(one_row(b), next_obs=np.full((1, OBS), 3.0))
    np.testing.assert_allclose(loss(moved(0)), loss(one_row(0)), rtol=1e-6,
                               err_msg="a termination bootstrapped from its next state")
    assert abs(loss(moved(1)) - loss(one_row(1))) > 0.05 * loss(one_row(1))


# --- 2. the learned temperature descends the entropy gap ----------------------------------

@pytest.mark.parametrize("std_bias,moves", [(-4.0, "up"), (1.0, "down")],
                         ids=["entropy_below_target", "entropy_above_target"])
def test_learned_temperature_follows_the_entropy_target(std_bias, moves):
    """Catches the temperature loss with its sign flipped. Reference: SAC's automatic
    entropy tuning (Haarnoja et al. 2018, "SAC: algorithms and applications", eq. 18),
    J(α) = E_a~π[-α log π(a|s) - α H̄] with H̄ = -|A|, whose gradient in log α is
    g = α (-mean log π - H̄); Adam's first step from zero moments moves log α by
    -lr·g / (|g| + 1e-8). log π is the tanh-Gaussian by hand at the noise the actor's key
    draws. A policy of tiny std (entropy below H̄) must raise α, one of wide std lower it."""
    lr = 0.01
    agent = _online_agent("sac", learn_alpha=True)
    hyper = make_hyper("sac", dict(alpha=0.1, lr_alpha=lr))
    state = agent.init(jax.random.PRNGKey(0), hyper)
    rng = np.random.default_rng(3)
    state["policy"] = _jiggle(state["policy"], rng, 0.1)
    std_out = state["policy"]["params"]["std"]
    last = f"Dense_{len(std_out) - 1}"
    std_out[last]["bias"] = std_out[last]["bias"] + std_bias  # the policy's std, small or wide
    batch, key = _batch(), jax.random.PRNGKey(11)
    new, metrics, _ = jax.jit(agent.update)(state, hyper, _transition(batch), key, 0)

    eps = np.asarray(jax.random.normal(jax.random.split(key)[1], (4, ACT)), np.float64)
    _, log_prob = _squashed_sample(_np(state["policy"]), batch["obs"], eps)
    log_alpha = float(state["log_alpha"])
    g = np.exp(log_alpha) * np.mean(-log_prob - (-ACT))
    assert (g < 0) == (moves == "up") and abs(g) > 1e-3, g  # the case is the one it says
    want = -lr * g / (abs(g) + 1e-8)
    np.testing.assert_allclose(-float(metrics["entropy"]), np.mean(log_prob), rtol=1e-4)
    got = float(new["log_alpha"]) - log_alpha
    np.testing.assert_allclose(got, want, rtol=1e-3, atol=1e-6,
                               err_msg=f"log α should have moved {moves} by lr")


# --- 3. Polyak averaging: target <- τ·online + (1 - τ)·target -----------------------------

def _polyak(target, online, tau):
    """Lillicrap et al. 2016 (DDPG, Alg. 1): θ' <- τ θ + (1 - τ) θ'."""
    return jax.tree_util.tree_map(lambda t, o: tau * o + (1 - tau) * t, _np(target), _np(online))


def _far_apart(target, online):
    """The reversed form differs from the right one by |1 - 2τ|·|online - target|: make sure
    that is large enough to see."""
    gap = max(float(np.max(np.abs(o - t))) for t, o in zip(
        jax.tree_util.tree_leaves(_np(target)), jax.tree_util.tree_leaves(_np(online))))
    assert abs(1 - 2 * TAU) * gap > 0.05, gap


def _close_trees(got, want, what):
    got, want = jax.tree_util.tree_flatten_with_path(got)[0], jax.tree_util.tree_leaves(want)
    assert len(got) == len(want), what
    for (path, a), b in zip(got, want):
        np.testing.assert_allclose(np.asarray(a, np.float64), b, rtol=1e-5, atol=1e-6,
                                   err_msg=f"{what} {jax.tree_util.keystr(path)}")


@pytest.mark.parametrize("where", ["target_update", "sac", "td3-bc"])
def test_polyak_update_moves_the_target_by_tau(where):
    """Catches the Polyak update reversed (target <- τ·target + (1 - τ)·online). Reference:
    DDPG's soft update θ' <- τ θ + (1 - τ) θ' in NumPy at τ = 0.25 (at τ = 0.5, as in
    test_td3.py, both forms agree): on ``target_update`` itself, and on the targets one
    update of SAC (its critic's) and of TD3+BC (its critics' and actor's) returns."""
    if where == "target_update":
        rng = np.random.default_rng(0)
        target = {"w": jnp.asarray(rng.normal(size=(3, 2)), jnp.float32), "b": jnp.zeros(2)}
        online = {"w": jnp.asarray(rng.normal(size=(3, 2)), jnp.float32), "b": jnp.ones(2)}
        _far_apart(target, online)
        _close_trees(target_update(target, online, TAU), _polyak(target, online, TAU), "τ")
        _close_trees(target_update(target, online, 1.0), _np(online), "a copy (τ = 1)")
        _close_trees(target_update(target, online, TAU, False), _np(target), "do=False")
        return
    batch, key = _transition(_batch()), jax.random.PRNGKey(2)
    if where == "sac":
        agent = _online_agent("sac")
        update = jax.jit(agent.update)
        hyper = make_hyper("sac", dict(tau=TAU))
        state = agent.init(jax.random.PRNGKey(1), hyper)
        state["target_critic"] = _jiggle(state["target_critic"], np.random.default_rng(1))
        pairs = [("target_critic", "critic")]
    else:
        agent, update = _td3_bc(policy_freq=1)
        hyper = make_hyper("td3-bc", dict(tau=TAU, target_period=1))
        state = _td3_bc_state(agent, hyper, 1)
        pairs = [("target_critic", "critic"), ("target_policy", "policy")]
    new = update(state, hyper, batch, key, 0)[0]
    for target, online in pairs:
        _far_apart(state[target], new[online])
        _close_trees(new[target], _polyak(state[target], new[online], TAU), f"{where} {target}")


# --- 4. a wrapped ring is sampled over all it holds ---------------------------------------

CAPACITY, ROWS_PER_INSERT, INSERTS = 12, 4, 4  # 16 rows into 12: the ring has wrapped


def _ring_reference(shards):
    """What each shard must hold: the last capacity/shards rows written to it, shard d taking
    the d-th block of each insert's rows (a plain list per shard)."""
    per_insert, per_shard = ROWS_PER_INSERT // shards, CAPACITY // shards
    held = [[] for _ in range(shards)]
    for i in range(INSERTS):
        rows = list(range(i * ROWS_PER_INSERT, (i + 1) * ROWS_PER_INSERT))
        for d in range(shards):
            held[d] = (held[d] + rows[d * per_insert:(d + 1) * per_insert])[-per_shard:]
    return [sorted(h) for h in held]


@pytest.mark.parametrize("shards", [1, 2])
@pytest.mark.parametrize("sampler", ["sample", "sample_many"])
def test_a_wrapped_ring_is_sampled_uniformly_over_what_it_holds(sampler, shards):
    """Catches sampling from ``[0, position)`` instead of ``[0, size)`` once the ring has
    wrapped (position < size). Reference: the transitions the ring must still hold (the last
    capacity/shards written to each shard, from a Python list); 8192 draws per shard must
    cover exactly those, each within 5σ of its uniform share (binomial), rows whole."""
    state = replay.init(CAPACITY, 3, 2)
    for i in range(INSERTS):
        v = jnp.arange(i * ROWS_PER_INSERT, (i + 1) * ROWS_PER_INSERT, dtype=jnp.float32)
        state = replay.insert(state, Transition(
            obs=v[:, None] * jnp.ones((1, 3)), action=v[:, None] * jnp.ones((1, 2)), reward=v,
            next_obs=v[:, None] * jnp.ones((1, 3)) + 0.5, terminated=jnp.zeros_like(v),
            truncated=jnp.zeros_like(v)), shards=shards)
    assert 0 < int(state.position) < int(state.size) == CAPACITY // shards  # wrapped
    draws = 8192  # per shard
    if sampler == "sample":
        batch = draws * shards // 4
        got = [replay.sample(state, k, batch, shards) for k in jax.random.split(
            jax.random.PRNGKey(0), 4)]
        rows = lambda t: np.concatenate([np.asarray(x).reshape(shards, batch // shards, -1)
                                         for x in t], axis=1)  # [shards, draws, ...]
    else:
        batch = 64 * shards
        many = replay.sample_many(state, jax.random.PRNGKey(0), draws // 64, batch, shards)
        got = [many]  # [batches, batch]: each batch's d-th block of 64 from shard d
        rows = lambda t: np.moveaxis(np.asarray(t[0]).reshape(draws // 64, shards, 64, -1),
                                     1, 0).reshape(shards, draws, -1)
    reward = rows([g.reward for g in got])[..., 0]
    obs, next_obs = rows([g.obs for g in got]), rows([g.next_obs for g in got])
    np.testing.assert_array_equal(obs, np.repeat(reward[..., None], 3, -1))
    np.testing.assert_array_equal(next_obs, obs + 0.5)
    for d, held in enumerate(_ring_reference(shards)):
        values, counts = np.unique(reward[d], return_counts=True)
        assert values.tolist() == held, f"shard {d} drew {values.tolist()}, holds {held}"
        p = 1.0 / len(held)
        bound = 5 * np.sqrt(draws * p * (1 - p))
        assert np.all(np.abs(counts - draws * p) < bound), (counts, draws * p, bound)


# --- 5. SAC's target carries the reward scale ---------------------------------------------

@pytest.mark.parametrize("algo", ["sac", "gnc-pr"])
def test_sac_target_scales_the_reward(algo):
    """Catches SAC's reward scale dropped from the critic target. Reference: SAC's soft
    target (Haarnoja et al. 2018, eq. 3 with the reward scale of Sec. 5.2):
    y = c·r + γ (1 - d) [min_i Q'_i(s', a') - α log π(a'|s')], a' ~ π(.|s') the
    tanh-Gaussian by hand at the noise the key draws, in NumPy; c = 3 (gnc-pr's target is
    SAC's: its β acts on the actor alone)."""
    agent = _online_agent(algo)
    nets, critic_loss = agent.extra["networks"], agent.extra["critic_loss"]
    rng = np.random.default_rng(4)
    keys = jax.random.split(jax.random.PRNGKey(4), 3)
    critic, target_critic, policy = (_jiggle(f(k), rng) for f, k in zip(
        (nets.critic_init, nets.critic_init, nets.policy_init), keys))
    hyper = make_hyper(algo, dict(gamma=GAMMA, reward_scale=REWARD_SCALE))
    batch, key = _batch(), jax.random.PRNGKey(6)
    got = float(jax.jit(critic_loss)(critic, target_critic, policy, jnp.float32(ALPHA), hyper,
                                     _transition(batch), key))

    eps = np.asarray(jax.random.normal(key, (4, ACT)), np.float64)
    next_action, next_log_prob = _squashed_sample(_np(policy), batch["next_obs"], eps)
    next_value = (np.min(_q(_np(target_critic), batch["next_obs"], next_action, True), axis=0)
                  - ALPHA * next_log_prob)
    bootstrap = GAMMA * (1.0 - batch["terminated"]) * next_value
    y = lambda scale: scale * batch["reward"] + bootstrap
    want = _critic_loss(_np(critic), batch, y(REWARD_SCALE), True)
    unscaled = _critic_loss(_np(critic), batch, y(1.0), True)
    assert abs(unscaled - want) > 0.05 * want, (unscaled, want)  # the check sees the bug
    np.testing.assert_allclose(got, want, rtol=2e-5, err_msg=f"{algo}'s critic loss")
