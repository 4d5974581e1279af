"""One online run: its checks (devices, memory), its config.json and its run kind for the one
host loop (``host_loop.drive``): unvmapped, its programs compiled side by side."""
import dataclasses
import os
import sys
import time
from pathlib import Path
from typing import Callable, Optional, Sequence

import jax
import numpy as np

from envs import spec_for
from gnc_brax import logs, replay, distributed
from gnc_brax.run import console
from gnc_brax.records import runlog, checkpoint
from gnc_brax.records.provenance import code_version, device_description, versions
from gnc_brax.config import ConfigError, TrainConfig, make_hyper, schedule
from gnc_brax.run.driver import Interrupted, NonFiniteError, run_clock  # noqa: F401 (re-exported)
from gnc_brax.run.host_loop import drive
from gnc_brax.run.kind import RunKind
from gnc_brax.records.members import RunSpec
from gnc_brax.run.programs import NAMES, Programs
from gnc_brax.records.resumed import resume_config  # noqa: F401  (re-exported: its old home)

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


def estimate_buffer_bytes(config: TrainConfig, num_runs: int = 1, env=None) -> int:
    """``env``: the run's ``EnvSpec`` where it is a user's object (``envs.spec_for``)."""
    spec = spec_for(config.env, env)
    return num_runs * replay.buffer_bytes(schedule(config).buffer_capacity, spec.obs_size,
                                          spec.action_size)


def tree_bytes(tree) -> int:
    return sum(int(np.prod(x.shape)) * np.dtype(x.dtype).itemsize
               for x in jax.tree_util.tree_leaves(tree))


def check_memory(config: TrainConfig, num_runs: int = 1, state_bytes: Optional[int] = None,
                 env=None) -> None:
    """The run's state (``state_bytes``: its replay buffer, networks, optimizer states, envs),
    or its replay buffer alone, against the device's free memory, before anything compiles."""
    buffer = estimate_buffer_bytes(config, num_runs, env)
    need = state_bytes * num_runs if state_bytes else buffer  # the state holds the buffer
    have = device_memory_bytes()
    if have is not None and need > MEMORY_FRACTION * have:
        runs = f" for {num_runs} runs" if num_runs > 1 else ""
        if not state_bytes:
            raise ConfigError(f"the run's replay buffer needs {buffer / 2**30:.2f} GiB{runs} but "
                              f"the device has {have / 2**30:.2f} GiB free; lower --buffer_size")
        rest = need - buffer
        lower = "--buffer_size" if buffer >= rest else "--hidden_size (or the layer counts)"
        raise ConfigError(
            f"the run's state needs {need / 2**30:.2f} GiB{runs} (replay buffer "
            f"{buffer / 2**30:.2f} GiB, networks, optimizers and envs {rest / 2**30:.2f} GiB) "
            f"but the device has {have / 2**30:.2f} GiB free; lower {lower}")


def resolve_devices(config: TrainConfig) -> int:
    """Devices of the data-parallel mesh: local ones, or every process's in a multi-process run
    (which takes them all)."""
    if distributed.is_multiprocess():
        n = jax.device_count()
        if config.devices not in (0, n):
            raise ConfigError(f"a run of {jax.process_count()} processes uses all their {n} "
                              f"devices: pass --devices all")
    else:
        available = jax.local_device_count()
        n = available if config.devices == 0 else config.devices
        if n > available:
            raise ConfigError(f"--devices {n}: only {available} local device"
                              f"{'s' if available > 1 else ''} here")
    for name in ("num_envs", "batch_size"):  # both are split evenly over the devices
        if getattr(config, name) % n:
            raise ConfigError(f"--{name} {getattr(config, name)} is not divisible by {n} devices")
    if config.replay_shards is not None and config.replay_shards % n:
        raise ConfigError(f"--replay_shards {config.replay_shards} is not a multiple of {n} "
                          f"devices")
    return n


def data_parallel_sharding(state_shape, num_devices: int):
    """Envs and replay rows split over the devices along their leading axis; everything else
    (parameters, optimizer states, normalizer, keys, counters) replicated. XLA's SPMD
    partitioner then runs each device's envs locally and all-reduces the gradients of the
    global batch, so the parameters stay identical on every device."""
    from jax.sharding import Mesh, NamedSharding, PartitionSpec
    mesh = Mesh(np.array(distributed.mesh_devices()[:num_devices]), ("data",))
    split = NamedSharding(mesh, PartitionSpec("data"))
    same = NamedSharding(mesh, PartitionSpec())

    def pick(path, leaf):
        top = getattr(path[0], "name", None)
        batched = top == "env_state" or (top == "replay" and getattr(path[1], "name", None) == "data")
        return split if batched and leaf.ndim >= 1 and leaf.shape[0] % num_devices == 0 else same

    return jax.tree_util.tree_map_with_path(pick, state_shape), same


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
            "buffer_bytes": estimate_buffer_bytes(config, env=trainer.spec),
            # The paper's Algorithm 1 makes one update per transition; with many envs it is a
            # choice, printed here.
            "updates_per_transition": config.grad_updates_per_step / config.num_envs,
        },
        "versions": versions(),
        "code": code_version(),
        "device": device_description(),
        "command": " ".join(sys.argv),
        **({"given": trainer.given} if trainer.given else {}),
        **({"env_build": trainer.spec.rebuild} if trainer.spec.rebuild else {}),
    }


CPU_SIZED_ENVS = 64  # a MuJoCo env with more parallel envs than this is a GPU-sized job


def cpu_hint(spec, print_fn: Callable[[str], None], num_envs: int = 1024) -> None:
    """One line where a GPU-sized job (a MuJoCo env, many parallel envs) is about to compile
    on a CPU: what to expect (XLA's own 'Very slow compile?' alarm among it) and a job that
    suits this machine. A few envs of a small task (the README's dmc/CartpoleBalance) is not."""
    if jax.default_backend() == "cpu" and not spec.cpu_sized and num_envs > CPU_SIZED_ENVS:
        print_fn(f"note: {spec.name} with {num_envs} envs is a GPU-sized job: on this CPU its "
                 f"programs take minutes to compile (XLA may print 'Very slow compile?': that "
                 f"is this) and training is slow; to try the project here: python train.py "
                 f"--env point_mass")


def run_identity(config: TrainConfig, hyper_values: dict) -> dict:
    return runlog.identity(dataclasses.asdict(config), hyper_values)


def train_run(config: TrainConfig, hyper_values: dict, out: Path, *, overwrite: bool = False,
              print_fn: Callable[[str], None] = print, env=None,
              checkpoints: Optional["checkpoint.Schedule"] = None,
              resume: Optional[dict] = None,
              stop_after_epochs: Optional[int] = None,
              loggers: Sequence[str] = logs.DEFAULT,
              on_record: Optional[Callable[[dict], None]] = None, eval_env=None,
              randomization_fn: Optional[Callable] = None) -> dict:
    """One run from the resolved settings to a finished run folder, or from its latest
    checkpoint with ``resume`` (its config.json as ``records.resumed`` read it), through the one
    host loop (``host_loop.drive``) as a batch of one. ``checkpoints`` says when to write
    (default: every 10 minutes of wall clock, after the last epoch and on a stop).
    ``stop_after_epochs`` acts like a SIGTERM there (for tests).
    ``loggers``: where the records go beside metrics.jsonl (a resume keeps the run's own);
    ``on_record`` is called with each epoch's record once it is written. ``env`` (the
    request's ``EnvSpec``), ``eval_env``, ``randomization_fn``: as ``loop.make_train``'s."""
    from gnc_brax.loop import make_train  # lazy: mujoco
    clock = run_clock()  # (start, its words)
    num_devices = resolve_devices(config)
    check_memory(config, env=env)  # the replay buffer alone: refused before the env is built
    trainer = make_train(config, env=env, eval_env=eval_env, randomization_fn=randomization_fn)
    config = dataclasses.replace(config, impl=trainer.impl)  # config.json: the one used
    template = jax.eval_shape(trainer.init, jax.random.PRNGKey(config.seed),
                              make_hyper(config.algo, hyper_values))  # shapes, nothing allocated
    check_memory(config, state_bytes=tree_bytes(template), env=trainer.spec)
    kind = SingleRun(config, hyper_values, trainer, template, num_devices, clock, print_fn)
    run = RunSpec(name="run", seed=config.seed, hyper=hyper_values, swept={})
    result = drive(kind, [run], Path(out), 1, root_info=kind.root_info, checkpoints=checkpoints,
                   resume=resume, overwrite=overwrite, stop_after=stop_after_epochs,
                   print_fn=print_fn, loggers=loggers, on_record=on_record, clock=clock)
    return {"run_dir": result["root"], "state": result["state"],
            "metrics": runlog.read_metrics(Path(result["root"])), "trainer": trainer}


class SingleRun(RunKind):
    """One online run: unvmapped (a vmapped matmul rounds differently: a single run keeps its
    own numbers, which the golden records hold bit for bit), its envs and replay rows over
    ``num_devices`` (data parallel), its five programs compiled side by side (``Programs``),
    stopped at a divergence; written into its root folder."""
    step_field, lone, batched, compiles_ahead = "env_steps", True, False, True
    stop_on_diverged, resume_call = True, "gnc_brax.train"

    def __init__(self, config: TrainConfig, hyper_values: dict, trainer, template,
                 num_devices: int, clock, print_fn):
        self.config, self.hyper_values, self.trainer = config, hyper_values, trainer
        self.num_devices, self.clock, self.print_fn = num_devices, clock, print_fn
        self.shardings, self.same = (data_parallel_sharding(template, num_devices)
                                     if num_devices > 1 else (None, None))
        self.root_info = resolved_config(config, hyper_values, trainer)  # its config.json
        self.total_steps = trainer.schedule.total_env_steps(config)
        self.label = f"{config.algo} on {config.env}"
        self.num_epochs = config.num_evals
        self.steps_per_epoch = trainer.schedule.steps_per_epoch * config.num_envs
        self.max_skipped = config.max_skipped if config.on_nonfinite == "skip" else None
        self.compiled = {}  # the programs and their compile seconds, once started

    def init(self, key, hyper):
        return self.trainer.init(key, hyper)

    def hypers(self, runs):
        return make_hyper(self.config.algo, runs[0].hyper)

    def saved(self, state):
        return self.trainer.saved(state)

    def describe_nonfinite(self, mask):
        return self.trainer.describe_nonfinite(mask)

    def start(self, key, hyper, state, wall_offset, print_fn, tag, first):
        resume = state is not None
        console.doing("tracing and compiling the programs")
        t0 = time.perf_counter()
        names = ("redraw_starts", "train_epoch", "evaluate") if resume else NAMES
        programs = Programs(self.trainer, key, hyper, self.shardings, self.same, print_fn,
                            names=names, what=f"{self.config.env} {self.config.algo} "
                                              f"x{self.num_devices}")
        try:
            if self.trainer.impl == "warp":
                # Warp's step launches a CUDA graph; made while XLA autotunes the programs
                # still compiling on the card, it fails ("Red zone modified", then Warp's
                # "invalid argument"): nothing runs before every program is compiled.
                for name in names:
                    programs.get(name)
            if state is None:
                state = programs.get("prefill")(programs.get("init")(key, hyper))
            self.compiled.update(redraw=programs.get("redraw_starts"),
                                 train=programs.get("train_epoch"),
                                 evaluate=programs.get("evaluate"))
            jax.block_until_ready(state)
        except BaseException:
            programs.abandon()
            raise
        self.compiled["s"] = time.perf_counter() - t0
        since = time.perf_counter() - self.clock[0]
        print_fn(f"compiled{'' if resume else ' and prefilled'} in {self.compiled['s']:.1f}s; "
                 f"training {'resumes' if resume else 'starts'} {since:.1f}s after "
                 f"{self.clock[1]}" + (f", at {runlog.format_duration(wall_offset + since)} of "
                                       f"the run's wall clock" if resume else ""))
        return state

    def epoch(self, state):
        state, metrics = self.compiled["train"](self.compiled["redraw"](state))
        return state, {**metrics, **self.compiled["evaluate"](state)}

    def placement(self, template, sharding):
        return self.shardings

    def run_info(self, r):
        return self.root_info

    def identity(self, root_info):
        return run_identity(self.config, self.hyper_values)

    def check_resume(self, run_dir, done, progress):
        expected = self.trainer.schedule.env_steps_after(self.config, done)
        if progress.get("env_steps", expected) != expected:
            raise ConfigError(f"checkpoint {done} records {progress['env_steps']} env steps "
                              f"where its run has {expected}; refusing it")

    def record(self, record):
        return {**record, "grad_steps": int(record["grad_steps"]),
                "compile_s": self.compiled["s"]}

    def final(self, record):
        return {"final_eval_return": record.get("eval_return"),
                "env_steps": record.get("env_steps"), "compile_s": self.compiled.get("s")}

    def announce(self, run_dir):
        self.print_fn(run_header(self.config, self.root_info, self.total_steps,
                                 self.num_devices))
        self.print_fn(f"run folder: {run_dir}")
        cpu_hint(self.trainer.spec, self.print_fn, self.config.num_envs)

    def progress(self, epoch, records, seconds_left):  # a diverged run stopped: one record
        return runlog.progress_line(epoch, self.config.num_evals, records[0], self.total_steps,
                                    seconds_left)

    def closing(self, run_dir, record, wall_s):
        return closing_line(run_dir, record, wall_s)


def algo_label(algo: str, hyper: dict) -> str:
    """An algorithm of β (gnc and its ablations) with its β (at 0 no GNC term is there: SAC's
    update), else the name."""
    beta = hyper.get("beta")
    if beta is None:
        return algo
    return f"{algo} (β = 0: SAC's update)" if float(beta) == 0 else f"{algo} (β = {float(beta):g})"


def run_header(config: TrainConfig, root_info: dict, total_steps: int, num_devices: int) -> str:
    """A single run's first line: what trains, how much, on what."""
    resolved = root_info["resolved"]
    return (f"{algo_label(config.algo, root_info.get('hyper', {}))} on {config.env}: "
            f"{config.num_envs} envs, "
            f"{runlog.format_count(total_steps)} steps"
            + ("" if total_steps == config.num_timesteps else
               f" (--num_timesteps {config.num_timesteps} down to whole epochs)")
            + f", batch {config.batch_size}, {config.grad_updates_per_step} updates/env "
            f"step ({resolved['updates_per_transition']:.4g} per transition), "
            f"buffer {runlog.format_bytes(resolved['buffer_bytes'])}, device "
            f"{root_info['device']['kind']}"
            + (f" x{num_devices} (data parallel)" if num_devices > 1 else ""))


def closing_line(run_dir, record: dict, wall_s: float) -> str:
    return (f"done: eval return {record.get('eval_return', float('nan')):.1f} after "
            f"{runlog.format_count(record.get('env_steps', 0))} steps in "
            f"{runlog.format_duration(wall_s)}; results in {run_dir}")


