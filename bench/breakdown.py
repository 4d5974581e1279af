"""Where an epoch's time goes: each stage of our loop timed alone, at the counts of one epoch.

    python bench/breakdown.py --env humanoid --num_envs 1024 --batch_size 512 \
        --grad_updates_per_step 8 --algo gnc --json $OUT/breakdown.json

Stages, each its own compiled program over the same number of steps as one training epoch:
physics (the vmapped env step under random actions), policy inference (sampling actions for
the training envs), buffer insert, replay sampling (alone), updates (the full gradient step,
sampling included), evaluation (one evaluation as the epoch runs it, at the policy's current
episode lengths, and the full-length worst case), and the whole epoch. ``rest`` is what the
stages do not account for (the scan's bookkeeping, host round-trips).

With ``--runs N`` (issue 27 part 2, where a sweep costs more than it should) every stage is timed
twice in the one process: for one run, and vmapped over N runs as a sweep's program is
(``gnc_brax.sweeps``: seeds 0..N-1, the same hyperparameters); the ratio column says which stage
does not fill the card.

    python bench/breakdown.py --env hopper --runs 10 --json $OUT/breakdown_sweep.json
"""
import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
import epoch_job  # noqa: E402 (bench/, this script's folder)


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
    epoch_job.add_flags(p)
    p.add_argument("--runs", type=int, default=1, help="also time every stage over N runs")
    p.add_argument("--json", default=None)
    args = p.parse_args()
    if args.runs < 1:
        p.error("--runs must be at least 1")

    import jax
    import jax.numpy as jnp
    from gnc_brax.acting import evaluate
    from gnc_brax import normalizer, replay
    from gnc_brax.config import make_hyper
    from gnc_brax.loop import make_train

    n = args.steps_per_epoch
    config = epoch_job.config_of(args, num_critics=2)
    trainer = make_train(config)
    hyper = make_hyper(config.algo, {})
    venv, size = trainer.venv, trainer.action_size
    keys = jax.random.split(jax.random.PRNGKey(1), n)

    def physics(env_state, keys):
        def one(s, k):
            action = jax.random.uniform(k, (config.num_envs, size), minval=-1, maxval=1)
            return venv.step(s, action)[0], None
        return jax.lax.scan(one, env_state, keys)[0]

    def inference(st, keys):
        obs = normalizer.apply(st.normalizer, st.env_state.core.obs, config.normalize_obs)

        def one(total, k):
            a = trainer.agent.explore(st.agent, st.hyper, obs + total * 0.0, k)
            return total + jnp.sum(a) * 1e-9, None
        return jax.lax.scan(one, jnp.zeros(()), keys)[0]

    def insert(rb, keys):
        tr = jax.tree_util.tree_map(lambda x: x[:config.num_envs], rb.data)
        return jax.lax.scan(lambda r, k: (replay.insert(r, tr), None), rb, keys)[0]

    updates_keys = jax.random.split(jax.random.PRNGKey(2), n * config.grad_updates_per_step)

    def sampling(rb, keys):
        def one(total, k):
            return total + jnp.sum(replay.sample(rb, k, config.batch_size).reward), None
        return jax.lax.scan(one, jnp.zeros(()), keys)[0]

    def updates(st, keys):
        return jax.lax.scan(trainer.sgd_step, st, keys)[0].agent["critic"]

    def evaluation(st, key):
        return evaluate(trainer.env, lambda o: trainer.policy_fn(st, o), key,
                        config.num_eval_envs, trainer.episode_length)

    # The worst case: every episode runs to the limit (a trained, standing policy).
    never_done = type("NeverDone", (), {
        "reset": staticmethod(trainer.env.reset), "action_size": trainer.env.action_size,
        "step": staticmethod(lambda s, a: (lambda t: t.replace(done=0.0 * t.done))(
            trainer.env.step(s, a)))})()

    def evaluation_full(st, key):
        return evaluate(never_done, lambda o: trainer.policy_fn(st, o), key,
                        config.num_eval_envs, trainer.episode_length)

    def timings(runs: int) -> dict:
        """Each stage's seconds for ``runs`` runs at once (vmapped when more than one)."""
        if runs == 1:
            state = jax.jit(trainer.prefill)(jax.jit(trainer.init)(jax.random.PRNGKey(0), hyper))
            per_run = jax.jit
        else:
            seeds = jax.vmap(jax.random.PRNGKey)(jnp.arange(runs))
            hypers = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (runs,) + jnp.shape(x)),
                                            hyper)
            state = jax.jit(jax.vmap(trainer.prefill))(jax.jit(jax.vmap(trainer.init))(seeds,
                                                                                      hypers))
            per_run = lambda f: jax.jit(jax.vmap(f, in_axes=(0, None)))
        out = {}
        out["physics"] = timed(per_run(physics), state.env_state, keys)
        out["policy inference"] = timed(per_run(inference), state, keys)
        out["buffer insert"] = timed(per_run(insert), state.replay, keys)
        out["replay sampling"] = timed(per_run(sampling), state.replay, updates_keys)
        out["updates (sampling included)"] = timed(per_run(updates), state, updates_keys)
        eval_key = jax.random.PRNGKey(3)
        out["evaluation"] = timed(per_run(evaluation), state, eval_key)
        out["eval_mean_length"] = float(jnp.mean(per_run(evaluation)(state, eval_key)[1]))
        out["eval_full_length_s"] = timed(per_run(evaluation_full), state, eval_key, repeats=1)
        epoch = jax.jit(trainer.epoch if runs == 1 else jax.vmap(trainer.epoch))
        out["epoch_s"] = timed(epoch, state)
        del state
        return out

    def rows_of(t: dict) -> dict:
        stages = ("physics", "policy inference", "buffer insert", "updates (sampling included)",
                  "evaluation")
        rows = {k: t[k] for k in stages}
        rows["rest"] = t["epoch_s"] - sum(rows.values())
        return rows

    one = timings(1)
    many = timings(args.runs) if args.runs > 1 else None
    device = jax.devices()[0].device_kind
    steps = n * config.num_envs
    print(f"\n{device}: {args.algo} on {args.env}, {args.num_envs} envs, batch "
          f"{args.batch_size}, {args.grad_updates_per_step} updates/env step; one epoch of {n} "
          f"env steps ({steps} transitions per run)")
    head = f"{'stage':<30} {'s/epoch':>9} {'share':>7}"
    if many:
        head += f" {f'{args.runs} runs s':>10} {'share':>7} {'x one':>7}"
    print(head)
    r1, rn = rows_of(one), rows_of(many) if many else None
    for k, v in r1.items():
        line = f"{k:<30} {v:>9.3f} {v / one['epoch_s']:>7.1%}"
        if many:
            line += (f" {rn[k]:>10.3f} {rn[k] / many['epoch_s']:>7.1%} "
                     f"{rn[k] / v if v > 0 else float('nan'):>7.2f}")
        print(line)
    line = f"{'whole epoch':<30} {one['epoch_s']:>9.3f} {1:>7.1%}"
    if many:
        line += f" {many['epoch_s']:>10.3f} {1:>7.1%} {many['epoch_s'] / one['epoch_s']:>7.2f}"
    print(line + f"   ({steps / one['epoch_s']:.0f} env steps/s one run)")
    for label, t in (("one run", one), (f"{args.runs} runs", many)):
        if t:
            print(f"({label}: replay sampling alone {t['replay sampling']:.3f} s; evaluation at "
                  f"mean episode length {t['eval_mean_length']:.0f}: {t['evaluation']:.3f} s, at "
                  f"the full {trainer.episode_length} steps: {t['eval_full_length_s']:.3f} s)")
    if args.json:
        result = {"device": device, "settings": vars(args), "seconds": r1,
                  "epoch_s": one["epoch_s"], "replay_sampling_s": one["replay sampling"],
                  "eval_mean_length": one["eval_mean_length"],
                  "eval_full_length_s": one["eval_full_length_s"],
                  "env_steps_per_s": steps / one["epoch_s"]}
        if many:
            result["runs"] = {"seconds": rn, **{k: many[k] for k in (
                "epoch_s", "replay sampling", "eval_mean_length", "eval_full_length_s")},
                "ratio_to_one": {k: rn[k] / r1[k] for k in r1 if r1[k] > 0},
                "epoch_ratio_to_one": many["epoch_s"] / one["epoch_s"]}
        Path(args.json).write_text(json.dumps(result, indent=2))

if __name__ == "__main__":
    main()
