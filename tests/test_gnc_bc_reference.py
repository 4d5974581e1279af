"""GNC-BC's update (Sec. 4.4) against eqs. (11), (12), (16) and (17) written from scratch, in
float64.

The reference knows nothing of our code but the parameter trees' layout (flax's ``Dense_i``
names, the critics stacked on a leading axis): the networks are plain matrix products, ∇_a Q is
jax.grad of one sample's Q, Adam's first step is written out, and the update runs in the order
of TD3 (+BC)'s code, which ours follows:

* eq. (12) per target critic, then their minimum (TD3's clipped double Q), at
  a' = clip(π_θ'(s') + clip(σ ε, -c, c), -1, 1) (σ = 0, GNC-BC's default, is eq. (12)'s
  a' = π_θ'(s'));
* eq. (11)'s target r·scale + γ (1 - terminated) min_i Q^t_i: a termination does not bootstrap,
  a time-limit truncation does (from the true s'); the twin critics' losses summed;
* one Adam step of the critics, then eq. (16) on the first critic just updated (TD3's actor):
  minimize mean (π(s) - a)² - λ mean [Q_1 - β/√|A| Σ_i ∂Q_1/∂a_i], λ of eq. (17),
  ξ / mean|Q_1| held constant, with Q_1 at the policy's actions as in TD3+BC's code
  (``lmbda = alpha / Q.abs().mean().detach()``, ``F.mse_loss(pi, action)``);
* App. G's targets: ω' ← ω, θ' ← θ on every 100th update, untouched otherwise.

Our update's losses, gradients, λ and the parameters it returns are compared with the
reference's at 1e-10 relative (of each array's scale), on a batch with terminations,
truncations and a transition that is both, with β ≠ 0 and a critic whose Q takes both signs.
"""
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gnc_brax import agents
from gnc_brax.config import algo_defaults, make_hyper
from gnc_brax.offline_config import OfflineConfig
from gnc_brax.types import Transition
from gnc_brax.updates import adam_init

OBS, ACT, B, HIDDEN = 4, 3, 8, 8
CRITIC_LAYERS, POLICY_LAYERS = 3, 2  # GNC-BC's defaults (App. E's critic), the policy's
TERMINATED = np.array([0, 1, 0, 0, 1, 0, 0, 1], np.float64)
TRUNCATED = np.array([0, 0, 1, 0, 1, 0, 1, 0], np.float64)  # row 4: both (a termination)
RTOL = 1e-10
# Exact in float32 (make_hyper stores float32); β ≠ 0 and σ > c, so the noise clip acts.
HYPER = dict(beta=0.5, xi=2.5, gamma=0.75, reward_scale=2.0)
SMOOTHED = dict(policy_noise=0.375, noise_clip=0.25)


@pytest.fixture
def x64():
    with jax.enable_x64(True):
        yield


def _f64(tree):
    return jax.tree_util.tree_map(lambda x: jnp.asarray(x, jnp.float64), tree)


# --- the reference, from the paper --------------------------------------------------------

def _mlp(p, x, layers):
    for i in range(layers):
        x = jnp.maximum(x @ p[f"Dense_{i}"]["kernel"] + p[f"Dense_{i}"]["bias"], 0.0)
    return x @ p[f"Dense_{layers}"]["kernel"] + p[f"Dense_{layers}"]["bias"]


def _q(critic, s, a):
    """One critic, one sample: Q(s, a) on App. E's input [s, a, a³]."""
    return _mlp(critic["params"], jnp.concatenate([s, a, a ** 3]), CRITIC_LAYERS)[0]


def _pi(policy, s):
    """The deterministic actor: tanh of the policy's mean network."""
    return jnp.tanh(_mlp(policy["params"]["mean"], s, POLICY_LAYERS))


def _each(critics):
    return [jax.tree_util.tree_map(lambda x: x[i], critics) for i in range(2)]


_dq_da = jax.grad(_q, argnums=2)


def _target(target_critic, target_policy, r, done, cut, s2, eps, h, bugs):
    """Eq. (12) per target critic, their minimum, and eq. (11)'s bootstrapped target."""
    noise = jnp.clip(h["policy_noise"] * eps, -h["noise_clip"], h["noise_clip"])
    a2 = jnp.clip(_pi(target_policy, s2) + noise, -1.0, 1.0)
    penalized = [_q(c, s2, a2) - h["beta"] * jnp.sqrt(jnp.sum(_dq_da(c, s2, a2) ** 2))
                 for c in _each(target_critic)]
    # A termination does not bootstrap, a truncation (cut) does; bugs: (a) mask = 0 bootstraps
    # a termination too, cut_stops = 1 stops at a truncation as well.
    done = jnp.maximum(bugs["mask"] * done, bugs["cut_stops"] * cut)
    not_done = 1.0 - done
    return h["reward_scale"] * r + h["gamma"] * not_done * jnp.min(jnp.stack(penalized))


def _critic_loss(critic, y, batch):
    """Eq. (11), ½ E[(y - Q_i(s, a))²], summed over the twin critics."""
    return sum(0.5 * jnp.mean((jax.vmap(lambda s, a: _q(c, s, a))(batch.obs, batch.action)
                               - y) ** 2) for c in _each(critic))


def _adam_first_step(params, grads, lr, b1=0.9, b2=0.999, eps=1e-8):
    """Adam (Kingma & Ba; optax's defaults) from zero moments: one step."""
    def step(p, g):
        m, v = (1 - b1) * g, (1 - b2) * g ** 2
        m_hat, v_hat = m / (1 - b1), v / (1 - b2)
        return p - lr * m_hat / (jnp.sqrt(v_hat) + eps)
    return jax.tree_util.tree_map(step, params, grads)


def _actor_objective(policy, critic1, batch, lam, h, beta_sign):
    """Eq. (16) as a loss: mean (π(s) - a)² - λ mean [Q_1 - β/√|A| Σ_i ∂Q_1/∂a_i]."""
    def value(s):
        a = _pi(policy, s)
        return _q(critic1, s, a) - beta_sign * h["beta"] / jnp.sqrt(ACT) * jnp.sum(
            _dq_da(critic1, s, a))
    bc = jnp.mean((jax.vmap(lambda s: _pi(policy, s))(batch.obs) - batch.action) ** 2)
    return bc - lam * jnp.mean(jax.vmap(value)(batch.obs)), bc


def reference_update(params, h, batch, eps, sync, bugs):
    """One GNC-BC update from scratch. ``bugs`` (floats; ``PAPER`` for none) plants (a) no
    terminal mask (mask = 0), a truncation that does not bootstrap (cut_stops = 1), (b) β's sign
    flipped in eq. (16) (beta_sign = -1), (d) λ from mean Q instead of mean |Q| (abs_q = 0)."""
    y = jax.lax.stop_gradient(jax.vmap(
        lambda r, d, c, s2, e: _target(params["target_critic"], params["target_policy"], r, d,
                                       c, s2, e, h, bugs))(
        batch.reward, batch.terminated, batch.truncated, batch.next_obs, eps))
    c_loss, c_grads = jax.value_and_grad(_critic_loss)(params["critic"], y, batch)
    q_mean = jnp.mean(jax.vmap(lambda s, a: _q(_each(params["critic"])[0], s, a))(
        batch.obs, batch.action))
    critic = _adam_first_step(params["critic"], c_grads, h["lr_critic"])
    critic1 = _each(critic)[0]
    q_pi = jax.vmap(lambda s: _q(critic1, s, _pi(params["policy"], s)))(batch.obs)
    scale = jnp.where(bugs["abs_q"] > 0, jnp.mean(jnp.abs(q_pi)), jnp.mean(q_pi))
    lam = h["xi"] / scale
    (a_loss, bc), a_grads = jax.value_and_grad(_actor_objective, has_aux=True)(
        params["policy"], critic1, batch, lam, h, bugs["beta_sign"])
    policy = _adam_first_step(params["policy"], a_grads, h["lr_actor"])
    hard = lambda old, new: jax.tree_util.tree_map(lambda o, n: jnp.where(sync, n, o), old, new)
    new = dict(critic=critic, policy=policy,
               target_critic=hard(params["target_critic"], critic),
               target_policy=hard(params["target_policy"], policy))
    return new, dict(critic_loss=c_loss, actor_loss=a_loss, q_mean=q_mean, bc_mse=bc,
                     lam=lam, q_pi=q_pi), dict(critic=c_grads, actor=a_grads)


PAPER = dict(mask=1.0, cut_stops=0.0, beta_sign=1.0, abs_q=1.0)


# --- the comparison -----------------------------------------------------------------------

@functools.lru_cache(maxsize=None)
def _programs():
    """Our agent as the offline CLI builds it (GNC-BC's defaults, a³ input on), its state's
    parameter shapes, and both updates, each compiled once (β, σ, ... and the step are
    traced; Adam's zero state is made inside)."""
    statics = {f for f in OfflineConfig.__dataclass_fields__}
    defaults = {k: v for k, v in algo_defaults("gnc-bc").items() if k in statics}
    config = OfflineConfig(**{**defaults, "algo": "gnc-bc", "env": "point_mass",
                              "hidden_size": HIDDEN, "action_cube": True})
    assert config.critic_layers == CRITIC_LAYERS and config.policy_layers == POLICY_LAYERS
    assert config.num_critics == 2 and config.policy_freq == 1
    assert config.pr_gradient == "exact"
    agent = agents.family("gnc-bc").make("gnc-bc", config, OBS, ACT)
    shapes = jax.eval_shape(agent.init, jax.random.PRNGKey(0), make_hyper("gnc-bc", {}))

    def ours(nets, hyper, batch, key, step):
        state = dict(nets, policy_opt=adam_init(nets["policy"], hyper.lr_actor),
                     critic_opt=adam_init(nets["critic"], hyper.lr_critic))
        return agent.update(state, hyper, batch, key, step)

    def ref(nets, h, batch, key, sync, bugs):
        eps = jax.random.normal(key, (B, ACT), jnp.float64)  # the smoothing noise ours draws
        return reference_update(nets, h, batch, eps, sync, bugs) + (eps,)

    return shapes, jax.jit(ours), jax.jit(ref)


def _setup(extra_hyper):
    shapes, ours, ref = _programs()
    rng = np.random.default_rng(2)  # a seed whose critic takes both signs at π(s)

    def draw(tree):  # He-scaled kernels, biases ~ N(0, 0.1²)
        return jax.tree_util.tree_map_with_path(lambda path, x: jnp.asarray(rng.normal(
            scale=(2 / x.shape[-2]) ** 0.5 if path[-1].key == "kernel" else 0.1, size=x.shape)),
            tree)

    nets = {name: draw(shapes[name]) for name in ("policy", "target_policy", "critic",
                                                  "target_critic")}  # the targets != online
    hyper = _f64(make_hyper("gnc-bc", {**HYPER, **extra_hyper}))
    assert float(hyper.tau) == 1.0 and float(hyper.target_period) == 100  # App. G's defaults
    batch = Transition(obs=jnp.asarray(rng.normal(size=(B, OBS))),
                       action=jnp.asarray(rng.uniform(-0.9, 0.9, size=(B, ACT))),
                       reward=jnp.asarray(rng.normal(size=B)),
                       next_obs=jnp.asarray(rng.normal(size=(B, OBS))),
                       terminated=jnp.asarray(TERMINATED), truncated=jnp.asarray(TRUNCATED))
    h = {name: getattr(hyper, name) for name in hyper.__dataclass_fields__}
    return ours, ref, nets, hyper, h, batch, jax.random.PRNGKey(7)


def _close(x, y, what):
    x, y = np.asarray(x), np.asarray(y)
    assert x.shape == y.shape, what
    np.testing.assert_allclose(x, y, rtol=RTOL, atol=RTOL * max(np.max(np.abs(y)), 1e-300),
                               err_msg=what)


def _close_trees(x, y, what):
    xs, ys = jax.tree_util.tree_flatten_with_path(x)[0], jax.tree_util.tree_leaves(y)
    assert len(xs) == len(ys), what
    for (path, a), b in zip(xs, ys):
        _close(a, b, f"{what} {jax.tree_util.keystr(path)}")


def _check(extra_hyper, step, bugs=PAPER):
    ours, ref, params, hyper, h, batch, key = _setup(extra_hyper)
    new, metrics, (losses, grads) = ours(params, hyper, batch, key, step)
    sync = (step + 1) % 100 == 0
    r_new, r_metrics, r_grads, eps = ref(params, h, batch, key, sync, bugs)
    # The case tells what it should: Q takes both signs at the policy's actions (mean Q is
    # not mean |Q|), and the noise clip acts.
    q_pi = np.asarray(r_metrics["q_pi"])
    assert q_pi.min() < 0 < q_pi.max() and abs(q_pi.mean()) < 0.8 * np.abs(q_pi).mean()
    if extra_hyper.get("policy_noise", 0) > 0:
        assert np.any(np.abs(extra_hyper["policy_noise"] * np.asarray(eps))
                      > extra_hyper["noise_clip"])
    _close(losses["critic"], r_metrics["critic_loss"], "critic loss (eq. 11)")
    _close(metrics["critic_loss"], r_metrics["critic_loss"], "critic_loss metric")
    _close(metrics["q_mean"], r_metrics["q_mean"], "q_mean")
    _close_trees(grads["critic"], r_grads["critic"], "critic gradient")
    _close(metrics["lam"], r_metrics["lam"], "λ (eq. 17)")
    _close(metrics["bc_mse"], r_metrics["bc_mse"], "BC term")
    _close(losses["actor"], r_metrics["actor_loss"], "actor loss (eq. 16)")
    _close_trees(grads["actor"], r_grads["actor"], "actor gradient")
    for name in ("critic", "policy"):  # the Adam steps, compared as steps
        step_of = lambda tree: jax.tree_util.tree_map(jnp.subtract, tree, params[name])
        _close_trees(step_of(new[name]), step_of(r_new[name]), f"{name} step")
    for name in ("target_critic", "target_policy"):
        _close_trees(new[name], r_new[name], name)


@pytest.mark.parametrize("smoothing", [False, True], ids=["paper", "smoothed"])
@pytest.mark.parametrize("step", [0, 99], ids=["no_copy", "hard_copy"])
def test_gnc_bc_update_matches_the_paper_from_scratch(x64, smoothing, step):
    """Losses, gradients, λ, the Adam steps and the targets of one update, against the
    reference: σ = 0 (GNC-BC's default, eq. (12)'s a' = π'(s')) and TD3's clipped smoothing
    noise; an update that leaves the targets (step 0) and the 100th, that copies them."""
    _check(SMOOTHED if smoothing else {}, step)


BUGS = {"no_terminal_mask": dict(mask=0.0), "truncation_stops": dict(cut_stops=1.0),
        "beta_sign": dict(beta_sign=-1.0), "mean_q": dict(abs_q=0.0)}


@pytest.mark.parametrize("bug", list(BUGS))
def test_the_gnc_bc_reference_check_tells_a_planted_bug(x64, bug):
    """The check above, against a reference with one bug planted, must fail: the batch and the
    networks make each of them visible."""
    with pytest.raises(AssertionError, match="Not equal to tolerance"):
        _check({}, 0, dict(PAPER, **BUGS[bug]))
