"""The GPU epoch job that bench/breakdown.py and bench/epoch_profile.py time: its flags
(defaults: humanoid's GPU run of BENCHMARKS.md) and its TrainConfig, four epochs long."""
import json


def add_flags(p) -> None:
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


def config_of(args, **fixed):
    """The job's TrainConfig: the flags, ``fixed`` fields, then --config's."""
    from gnc_brax.config import TrainConfig  # lazy: jax
    n = args.steps_per_epoch
    return TrainConfig(env=args.env, algo=args.algo, num_envs=args.num_envs,
                       batch_size=args.batch_size,
                       grad_updates_per_step=args.grad_updates_per_step,
                       num_eval_envs=args.num_eval_envs, buffer_size=args.buffer_size,
                       learning_starts=args.learning_starts, steps_per_epoch=n,
                       num_timesteps=args.learning_starts + 4 * n * args.num_envs, num_evals=4,
                       **{**fixed, **json.loads(args.config)})
