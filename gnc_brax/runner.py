"""The host side of a run: checks, compile, the loop over epochs, the run folder."""
import dataclasses
import os
import platform
import sys
import time
from pathlib import Path
from typing import Callable, Optional

import jax
import numpy as np
from flax import serialization

from envs import get_spec
from gnc_brax import replay, runlog
from gnc_brax.config import ConfigError, Hyper, TrainConfig, schedule

MEMORY_FRACTION = 0.8  # of the device's free memory that the replay buffers may take


def device_memory_bytes() -> Optional[int]:
    """Free memory of the first device: the accelerator's, or the host's available RAM."""
    device = jax.devices()[0]
    try:
        stats = device.memory_stats()
    except Exception:  # some backends do not report
        stats = None
    if stats and "bytes_limit" in stats:
        return int(stats["bytes_limit"]) - int(stats.get("bytes_in_use", 0))
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError):
        return None


def estimate_buffer_bytes(config: TrainConfig, num_runs: int = 1) -> int:
    spec = get_spec(config.env)
    return num_runs * replay.buffer_bytes(schedule(config).buffer_capacity, spec.obs_size,
                                          spec.action_size)


def check_memory(config: TrainConfig, num_runs: int = 1) -> None:
    need = estimate_buffer_bytes(config, num_runs)
    have = device_memory_bytes()
    if have is not None and need > MEMORY_FRACTION * have:
        runs = f" for {num_runs} runs" if num_runs > 1 else ""
        raise ConfigError(
            f"the replay buffer needs {need / 2**30:.2f} GiB{runs} but the device has "
            f"{have / 2**30:.2f} GiB free; lower --buffer_size")


def versions() -> dict:
    import importlib.metadata as md
    out = {"python": platform.python_version()}
    for name in ("jax", "jaxlib", "brax", "mujoco", "mujoco-mjx", "flax", "optax", "numpy"):
        try:
            out[name] = md.version(name)
        except md.PackageNotFoundError:
            out[name] = None
    return out


def device_description() -> dict:
    devices = jax.devices()
    return {"platform": devices[0].platform, "kind": devices[0].device_kind,
            "count": len(devices)}


def resolved_config(config: TrainConfig, hyper_values: dict, trainer) -> dict:
    sched = trainer.schedule
    return {
        "config": dataclasses.asdict(config),
        "hyper": hyper_values,
        "resolved": {
            "episode_length": trainer.episode_length,
            "obs_size": trainer.obs_size,
            "action_size": trainer.networks.action_size,
            "prefill_env_steps": sched.prefill_steps * config.num_envs,
            "env_steps_per_epoch": sched.steps_per_epoch * config.num_envs,
            "buffer_capacity": sched.buffer_capacity,
            "buffer_bytes": estimate_buffer_bytes(config),
            # The paper's Algorithm 1 makes one update per transition; with many envs it is a
            # choice, printed here.
            "updates_per_transition": config.grad_updates_per_step / config.num_envs,
        },
        "versions": versions(),
        "device": device_description(),
        "command": " ".join(sys.argv),
    }


def prepare_run_dir(out: Path, overwrite: bool) -> Path:
    out = Path(out)
    if out.exists() and any(out.iterdir()) and not overwrite:
        what = "a finished run" if runlog.is_finished(out) else "files of another run"
        raise ConfigError(f"--out {out} already holds {what}; pass --overwrite to replace it")
    if out.exists() and overwrite:
        for name in (runlog.METRICS, runlog.STATUS, runlog.PARAMS, runlog.CONFIG):
            if (out / name).exists():
                (out / name).unlink()
    out.mkdir(parents=True, exist_ok=True)
    return out


def final_params(state) -> bytes:
    return serialization.msgpack_serialize(serialization.to_state_dict({
        "policy": state.policy_params, "critic": state.critic_params,
        "target_critic": state.target_critic_params, "normalizer": state.normalizer,
        "log_alpha": state.log_alpha}))


def train_run(config: TrainConfig, hyper_values: dict, out: Path, *, overwrite: bool = False,
              print_fn: Callable[[str], None] = print) -> dict:
    """One run from the command line's resolved settings to a finished run folder."""
    from gnc_brax.config import make_hyper
    from gnc_brax.loop import make_train

    start = time.perf_counter()
    check_memory(config)
    run_dir = prepare_run_dir(out, overwrite)
    trainer = make_train(config)
    info = resolved_config(config, hyper_values, trainer)
    runlog.write_json(run_dir / runlog.CONFIG, info)
    runlog.write_json(run_dir / runlog.STATUS, {"finished": False})
    r = info["resolved"]
    print_fn(f"{config.algo} on {config.env}: {config.num_envs} envs, "
             f"{runlog.format_count(config.num_timesteps)} steps, batch {config.batch_size}, "
             f"{config.grad_updates_per_step} updates/env step "
             f"({r['updates_per_transition']:.4g} per transition), buffer "
             f"{r['buffer_bytes'] / 2**30:.2f} GiB, device {info['device']['kind']}")
    print_fn(f"run folder: {run_dir}")

    hyper = make_hyper(**hyper_values)
    key = jax.random.PRNGKey(config.seed)
    t0 = time.perf_counter()
    state = jax.jit(trainer.init)(key, hyper)
    state = jax.jit(trainer.prefill, donate_argnums=0)(state)
    epoch = jax.jit(trainer.epoch, donate_argnums=0).lower(state).compile()
    jax.block_until_ready(state)
    compile_s = time.perf_counter() - t0
    print_fn(f"compiled and prefilled in {compile_s:.1f}s")

    steps_per_epoch = trainer.schedule.steps_per_epoch * config.num_envs
    record = {}
    epoch_times = []
    for i in range(1, config.num_evals + 1):
        t = time.perf_counter()
        state, metrics = epoch(state)
        metrics = jax.device_get(metrics)
        dt = time.perf_counter() - t
        epoch_times.append(dt)
        record = {k: float(v) for k, v in metrics.items()}
        record.update(epoch=i, env_steps=int(metrics["env_steps"]),
                      grad_steps=int(metrics["grad_steps"]),
                      wall_s=time.perf_counter() - start, epoch_s=dt,
                      sps=steps_per_epoch / dt, compile_s=compile_s)
        runlog.append_metrics(run_dir, record)
        left = np.mean(epoch_times[-3:]) * (config.num_evals - i)
        print_fn(runlog.progress_line(i, config.num_evals, record, config.num_timesteps, left))

    runlog.atomic_write(run_dir / runlog.PARAMS, final_params(state))
    summary = {"finished": True, "final_eval_return": record.get("eval_return"),
               "env_steps": record.get("env_steps"), "wall_s": time.perf_counter() - start,
               "compile_s": compile_s}
    runlog.write_json(run_dir / runlog.STATUS, summary)
    print_fn(f"done: eval return {record.get('eval_return', float('nan')):.1f} after "
             f"{runlog.format_count(record.get('env_steps', 0))} steps in "
             f"{runlog.format_duration(summary['wall_s'])}; results in {run_dir}")
    return {"run_dir": str(run_dir), "state": state, "metrics": runlog.read_metrics(run_dir),
            "trainer": trainer}
