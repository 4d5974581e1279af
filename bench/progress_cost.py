"""The cost of telling the host how far an epoch is from inside it (``epoch_progress``): the same
training epoch compiled with and without its ``PARTS`` callbacks, timed alternately.

    python bench/progress_cost.py --env hopper --num_envs 16 --batch_size 256 \\
        --grad_updates_per_step 4 --steps_per_epoch 500 --buffer_size 100000 \\
        --learning_starts 1024 --num_eval_envs 4 --rounds 5

Prints each round's two times and the ratio of their medians (with / without). The epoch's
state goes on from round to round in both, so neither repeats a cached computation.
"""
import argparse
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
import epoch_job  # noqa: E402  (bench/ is on the path as the script's folder)


def main():
    p = argparse.ArgumentParser()
    epoch_job.add_flags(p)
    p.add_argument("--rounds", type=int, default=5)
    args = p.parse_args()
    import jax
    from gnc_brax.config import make_hyper
    from gnc_brax.loop import make_train
    from gnc_brax import epoch_progress

    config = epoch_job.config_of(args)
    trainer = make_train(config)
    steps = trainer.train_epoch.__self__
    programs, states = {}, {}
    state = jax.jit(trainer.prefill)(jax.jit(trainer.init)(jax.random.PRNGKey(0),
                                                           make_hyper(config.algo, {})))
    for reports in (False, True):  # each flag traces its own program
        steps.reports_progress = reports
        programs[reports] = jax.jit(trainer.train_epoch).lower(state).compile()
        states[reports] = jax.block_until_ready(programs[reports](state)[0])
    times = {False: [], True: []}
    epoch_progress.started()
    for r in range(args.rounds):
        for reports in ((False, True) if r % 2 == 0 else (True, False)):
            start = time.perf_counter()
            states[reports] = jax.block_until_ready(programs[reports](states[reports])[0])
            times[reports].append(time.perf_counter() - start)
        print(f"round {r + 1}: without {times[False][-1]:.3f} s, with {times[True][-1]:.3f} s",
              flush=True)
    ratio = statistics.median(times[True]) / statistics.median(times[False])
    print(f"{args.env}, {args.num_envs} envs, {args.steps_per_epoch} steps an epoch, "
          f"{epoch_progress.PARTS} reports an epoch, device {jax.devices()[0].device_kind}: "
          f"median epoch with / without the reports {ratio:.3f}")


if __name__ == "__main__":
    main()
