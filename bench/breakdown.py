"""Where an epoch's time goes: each stage of our loop timed alone, at the counts of one epoch.

    python bench/breakdown.py --env humanoid --num_envs 1024 --batch_size 512 \
        --grad_updates_per_step 8 --algo gnc --json $OUT/breakdown.json

Stages, each its own compiled program over the same number of steps as one training epoch:
physics (the vmapped env step under random actions), policy inference (sampling actions for
the training envs), buffer insert, replay sampling (alone), updates (the full gradient step,
sampling included), evaluation (one evaluation as the epoch runs it, at the policy's current
episode lengths, and the full-length worst case), and the whole epoch. ``rest`` is what the
stages do not account for (the scan's bookkeeping, host round-trips).
"""
import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))


def timed(fn, *args, repeats: int = 3) -> float:
    """Seconds of the fastest of ``repeats`` calls of ``fn`` (compiled and warmed up first)."""
    import jax
    jax.block_until_ready(fn(*args))
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(fn(*args))
        best = min(best, time.perf_counter() - start)
    return best


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--env", default="humanoid")
    p.add_argument("--algo", default="gnc")
    p.add_argument("--num_envs", type=int, default=1024)
    p.add_argument("--batch_size", type=int, default=512)
    p.add_argument("--grad_updates_per_step", type=int, default=8)
    p.add_argument("--steps_per_epoch", type=int, default=200)
    p.add_argument("--num_eval_envs", type=int, default=128)
    p.add_argument("--buffer_size", type=int, default=1_000_000)
    p.add_argument("--learning_starts", type=int, default=8192)
    p.add_argument("--config", default="{}", help="JSON of extra TrainConfig fields")
    p.add_argument("--json", default=None)
    args = p.parse_args()

    import jax
    import jax.numpy as jnp
    from gnc_brax.acting import evaluate
    from gnc_brax import normalizer, replay
    from gnc_brax.config import TrainConfig, make_hyper
    from gnc_brax.loop import make_train

    n = args.steps_per_epoch
    config = TrainConfig(env=args.env, algo=args.algo, num_envs=args.num_envs,
                         batch_size=args.batch_size,
                         grad_updates_per_step=args.grad_updates_per_step,
                         num_eval_envs=args.num_eval_envs, buffer_size=args.buffer_size,
                         learning_starts=args.learning_starts, steps_per_epoch=n,
                         num_timesteps=args.learning_starts + 4 * n * args.num_envs,
                         num_evals=4, num_critics=2, **json.loads(args.config))
    trainer = make_train(config)
    state = jax.jit(trainer.prefill)(jax.jit(trainer.init)(jax.random.PRNGKey(0),
                                                           make_hyper(config.algo, {})))
    venv, size = trainer.venv, trainer.action_size
    keys = jax.random.split(jax.random.PRNGKey(1), n)
    out = {}

    @jax.jit
    def physics(env_state, keys):
        def one(s, k):
            action = jax.random.uniform(k, (config.num_envs, size), minval=-1, maxval=1)
            return venv.step(s, action)[0], None
        return jax.lax.scan(one, env_state, keys)[0]

    @jax.jit
    def inference(st, keys):
        obs = normalizer.apply(st.normalizer, st.env_state.core.obs, config.normalize_obs)

        def one(total, k):
            a = trainer.agent.explore(st.agent, st.hyper, obs + total * 0.0, k)
            return total + jnp.sum(a) * 1e-9, None
        return jax.lax.scan(one, jnp.zeros(()), keys)[0]

    @jax.jit
    def insert(rb, keys):
        tr = jax.tree_util.tree_map(lambda x: x[:config.num_envs], rb.data)
        return jax.lax.scan(lambda r, k: (replay.insert(r, tr), None), rb, keys)[0]

    updates_keys = jax.random.split(jax.random.PRNGKey(2), n * config.grad_updates_per_step)

    @jax.jit
    def sampling(rb, keys):
        def one(total, k):
            return total + jnp.sum(replay.sample(rb, k, config.batch_size).reward), None
        return jax.lax.scan(one, jnp.zeros(()), keys)[0]

    @jax.jit
    def updates(st, keys):
        return jax.lax.scan(trainer.sgd_step, st, keys)[0].agent["critic"]

    @jax.jit
    def evaluation(st, key):
        return evaluate(trainer.env, lambda o: trainer.policy_fn(st, o), key,
                        config.num_eval_envs, trainer.episode_length)

    # The worst case: every episode runs to the limit (a trained, standing policy).
    never_done = type("NeverDone", (), {
        "reset": staticmethod(trainer.env.reset), "action_size": trainer.env.action_size,
        "step": staticmethod(lambda s, a: (lambda t: t.replace(done=0.0 * t.done))(
            trainer.env.step(s, a)))})()

    @jax.jit
    def evaluation_full(st, key):
        return evaluate(never_done, lambda o: trainer.policy_fn(st, o), key,
                        config.num_eval_envs, trainer.episode_length)

    epoch = jax.jit(trainer.epoch)
    out["physics"] = timed(physics, state.env_state, keys)
    out["policy inference"] = timed(inference, state, keys)
    out["buffer insert"] = timed(insert, state.replay, keys)
    out["replay sampling"] = timed(sampling, state.replay, updates_keys)
    out["updates (sampling included)"] = timed(updates, state, updates_keys)
    eval_s = timed(evaluation, state, jax.random.PRNGKey(3))
    eval_len = float(jnp.mean(evaluation(state, jax.random.PRNGKey(3))[1]))
    full_s = timed(evaluation_full, state, jax.random.PRNGKey(3), repeats=1)
    epoch_s = timed(epoch, state)
    stages = {k: v for k, v in out.items() if k != "replay sampling"}
    rows = dict(stages)
    rows["evaluation"] = eval_s
    rows["rest"] = epoch_s - sum(stages.values()) - eval_s
    device = jax.devices()[0].device_kind
    steps = n * config.num_envs
    print(f"\n{device}: {args.algo} on {args.env}, {args.num_envs} envs, batch "
          f"{args.batch_size}, {args.grad_updates_per_step} updates/env step; one epoch of {n} "
          f"env steps ({steps} transitions)")
    print(f"{'stage':<30} {'s/epoch':>9} {'share':>7}")
    for k, v in rows.items():
        print(f"{k:<30} {v:>9.3f} {v / epoch_s:>7.1%}")
    print(f"{'whole epoch':<30} {epoch_s:>9.3f} {1:>7.1%}   ({steps / epoch_s:.0f} env steps/s)")
    print(f"(replay sampling alone: {out['replay sampling']:.3f} s; evaluation at mean episode "
          f"length {eval_len:.0f}: {eval_s:.3f} s, at the full {trainer.episode_length} steps: "
          f"{full_s:.3f} s)")
    if args.json:
        Path(args.json).write_text(json.dumps({
            "device": device, "settings": vars(args), "seconds": rows, "epoch_s": epoch_s,
            "replay_sampling_s": out["replay sampling"], "eval_mean_length": eval_len,
            "eval_full_length_s": full_s, "env_steps_per_s": steps / epoch_s}, indent=2))


if __name__ == "__main__":
    main()
