"""gnc_brax from Python, in the call shape of Brax's ``train`` functions:

    make_policy, params, metrics = gnc_brax.train(environment=env, num_timesteps=1_000_000,
                                                  progress_fn=lambda step, m: print(step, m))
    policy = jax.jit(make_policy(params))          # (obs, key) -> (action, extras)

The same settings, checks, loop and run folder as ``train.py``: the keywords' values are checked
by the kind of the flag each stands for and go through the rules the CLI's flags go through
(``request.from_keywords``, a ``RunRequest``; no command line is made of them), so a bad one
raises the ``ValueError`` the CLI would print, in the keyword's words. Every
keyword is checked before anything compiles: a callback that is not callable, a flag of
``train.py`` that no keyword stands for (``eval``, ``compile_cache``, ...), a run's own
setting given beside ``resume``, a Brax name given beside ours are refused, naming it.
"""
import functools
import numbers
import os
import re
import tempfile
from pathlib import Path
from typing import Any, Callable, Optional, Union

from gnc_brax.errors import ConfigError
from gnc_brax.run import console
from gnc_brax.request import BRAX_NAMES, from_keywords
from envs import registry
from envs.registry import env_of

def checked_given(eval_env, randomization_fn):
    """-> ``eval_env`` adapted as ``environment`` is; a TypeError naming the argument."""
    if randomization_fn is not None and not callable(randomization_fn):
        raise TypeError(f"randomization_fn: {randomization_fn!r} is not callable")
    if eval_env is None:
        return None
    try:
        return registry.adapt(eval_env)
    except TypeError as e:
        raise TypeError(f"eval_env: {e}") from None


class NotCallable(ConfigError, TypeError):
    """A callback argument that is not callable: a TypeError, and bad input as ConfigError."""


def check_callables(**given) -> None:
    """Each of ``given`` callable or None (none wanted): refused before anything runs, naming
    the argument, not after a compile and an epoch."""
    for name, value in given.items():
        if value is not None and not callable(value):
            raise NotCallable(f"{name}: {value!r} is not callable")


def check_overwrite(overwrite, **folders) -> None:
    """``overwrite`` a bool, each of ``folders`` (out, resume) a path or None."""
    if not isinstance(overwrite, bool):
        raise ConfigError(f"overwrite must be True or False, got {overwrite!r}")
    for name, folder in folders.items():
        if folder is not None and not isinstance(folder, (str, os.PathLike)):
            raise ConfigError(f"{name} must be a folder's path (a str or Path), got {folder!r}")


# train.py's flags that no keyword of gnc_brax.train or gnc_brax.sweep stands for (each would
# be parsed and then ignored), with what to do from Python instead.
NOT_KEYWORDS = {
    "eval": "gnc_brax.load_policy(RUN_DIR) reads a run's policy back",
    "offline": "offline training is train.py --offline DATASET's",
    "list_envs": "envs.list_envs() lists them",
    "compile_cache": "jax.config.update('jax_compilation_cache_dir', FOLDER) sets JAX's",
    "coordinator": "a multi-process launch is train.py's",
    "num_processes": "a multi-process launch is train.py's",
    "process_id": "a multi-process launch is train.py's",
    "sweep": "give each swept value as a list to gnc_brax.sweep (beta=[0, 0.1])",
    "env": "the env is the first argument, environment",
}
SWEEP_ONLY = ("seeds", "runs_per_batch")  # gnc_brax.sweep's, not one run's


def check_keywords(given: dict, call: str) -> None:
    """Refuses a keyword that would go to train.py's parser and then change nothing."""
    for name in given:
        if name in NOT_KEYWORDS:
            raise ConfigError(f"{name} is not an argument of {call}: {NOT_KEYWORDS[name]}")
        if call == "gnc_brax.train" and name in SWEEP_ONLY:
            raise ConfigError(f"{name} is not an argument of gnc_brax.train, which trains one "
                              f"run: gnc_brax.sweep runs several")
    for brax, ours in BRAX_NAMES.items():  # both would be flags, and the last one would win
        both = [n for n in ours if given.get(n) is not None]
        if given.get(brax) is not None and both:
            raise ConfigError(f"{brax} and {both[0]} both set {both[0]}: give one")


def keyword_words(text: str, given=()) -> str:
    """A refusal in the words of the keywords a Python caller passed, not of train.py's flags:
    ``num_envs``, the Brax name where one was given (``min_replay_size``, not
    ``--learning_starts``), ``overwrite=True``, "unknown keyword x". A command line it suggests
    (``python train.py --resume ...``) keeps its flags."""
    words, sep, command = text.partition("python train.py")
    back = {ours: brax for brax, names in BRAX_NAMES.items() if brax in given for ours in names}
    words = words.replace("--overwrite", "overwrite=True")
    words = re.sub(r"unrecognized arguments: --([A-Za-z0-9_]+)(?: \S+)?",
                   r"unknown keyword \1", words)
    words = re.sub(r"--([a-z][a-z0-9_]*)", lambda m: back.get(m.group(1), m.group(1)), words)
    return words + sep + command


def in_keywords(fn):
    """``fn``'s refusals (ConfigError, a ValueError) in the words of the keywords its caller
    passed (``keyword_words``)."""
    @functools.wraps(fn)
    def call(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except ConfigError as e:  # the same error (its class, a TypeError too, and fields)
            e.args = (keyword_words(str(e), kwargs),) + e.args[1:]
            raise
    return call


def resumed_settings(resume: str, num_timesteps: Optional[int], name: str, given: list,
                     user=None, **same: Any):
    """``gnc_brax.train(resume=...)``'s ``Resumed``: the run's own request; ``given``, the
    keywords that would change it, refused; ``user``: the spec of the env object handed over
    again; ``same`` (algo, seed), where given, its own."""
    from gnc_brax.records.resumed import resumed  # lazy: jax
    if given:
        raise ConfigError(f"resume continues the run as it was configured (only "
                          f"num_timesteps may raise its budget); drop {', '.join(given)}")
    r = resumed(resume, num_timesteps, refused={  # gnc_brax.sweep, train.py --resume do those
        kind: f"resume {resume}: a folder of a {kind}, not of one online run"
        for kind in ("sweep", "offline")}, user=user)
    config, hyper, checkpoints = r.config, r.hyper, r.checkpoints
    if config.env != name:
        raise ConfigError(f"resume {resume}: the run trained env {config.env}, not {name}")
    for key, value in same.items():
        if value is not None and value != getattr(config, key):
            raise ConfigError(f"resume {resume}: the run trained {key} "
                              f"{getattr(config, key)}, not {value!r}")
    return r


@in_keywords
def train(environment, *, algo: Optional[str] = None, num_timesteps: Optional[int] = None,
          episode_length: Optional[int] = None, num_envs: Optional[int] = None,
          num_eval_envs: Optional[int] = None, learning_rate: Optional[float] = None,
          discounting: Optional[float] = None, seed: Optional[int] = None,
          batch_size: Optional[int] = None, num_evals: Optional[int] = None,
          normalize_observations: Optional[bool] = None,
          tau: Optional[float] = None, min_replay_size: Optional[int] = None,
          max_replay_size: Optional[int] = None, grad_updates_per_step: Optional[int] = None,
          progress_fn: Optional[Callable[[int, dict], None]] = lambda *args: None,
          eval_env=None, randomization_fn: Optional[Callable] = None,
          out: Optional[str] = None, resume: Optional[str] = None, overwrite: bool = False,
          print_fn: Optional[Callable[[str], None]] = print, **fields: Any):
    """Trains ``algo`` on ``environment`` -> ``(make_policy, params, metrics)``.

    ``environment``: a ``brax.envs.Env`` (``brax.envs.get_environment("ant")``, your own
    ``PipelineEnv`` subclass), a MuJoCo Playground ``MjxEnv`` (adapted as ``--env dmc/...``),
    a registry name (``"hopper"``) or an importable ``"package.module:function"``.
    Brax's arguments keep Brax's names and meaning: ``learning_rate`` sets the actor's and the
    critic's, ``discounting`` is γ, ``min_replay_size`` the random-action prefill,
    ``max_replay_size`` the buffer; left as None they take Table 1's values (``train.py
    --help``), not Brax's. ``fields``: any other flag of ``train.py`` by its name (``beta``,
    ``alpha``, ``hidden_size``, ``policy``, ...). ``progress_fn(num_steps, metrics)`` after
    every evaluation, with the epoch's record. ``eval_env``: the env the evaluations run in
    (default ``environment``). ``randomization_fn(sys, rng) -> (sys, in_axes)``, as Brax's and
    Playground's: ``rng`` holds one key per env and each training and evaluation env gets its
    own physics, drawn from the seed (``envs/randomization.py``). ``out``: the run folder (``--eval``,
    ``--render``, ``--resume`` work on it; None: a temporary folder, removed on return).
    ``resume``: a run folder to continue (pass the same env object again for an env the
    registry does not know; every other argument but ``num_timesteps``, which raises the
    budget, is the run's own and is refused). ``overwrite``: replace the run in ``out`` (only a
    folder one of our runs wrote). ``algo`` and ``seed``: None is gnc and 0. Every other flag
    of ``train.py`` that is a setting of the run (``checkpoint_interval``, ``logger``, ...) is
    a keyword too; its launch flags are not. ``metrics``: the last evaluation's record.
    ``params``: what the run saves (policy, critics, normalizer). ``make_policy(params, deterministic=True)`` ->
    a jittable ``policy(obs, key) -> (action, {})`` with the normalizer inside.
    """
    from gnc_brax import logs  # lazy: jax
    from gnc_brax.records import runlog  # lazy: jax
    from gnc_brax.inspection.policy import make_policy_fn  # lazy: jax
    from gnc_brax.run.runner import train_run  # lazy: jax
    check_callables(progress_fn=progress_fn, print_fn=print_fn)
    print_fn = console.guarded(print_fn)  # a script piped to grep: a closed stdout costs nothing
    check_overwrite(overwrite, out=out, resume=resume)
    values = dict(episode_length=episode_length, num_envs=num_envs, num_eval_envs=num_eval_envs,
                  learning_rate=learning_rate, discounting=discounting, batch_size=batch_size,
                  num_evals=num_evals, normalize_observations=normalize_observations, tau=tau,
                  min_replay_size=min_replay_size, max_replay_size=max_replay_size,
                  grad_updates_per_step=grad_updates_per_step, **fields)
    check_keywords(values, "gnc_brax.train")
    name, user = env_of(environment)
    eval_env = checked_given(eval_env, randomization_fn)
    if resume is not None:
        given = sorted(k for k, v in values.items() if v is not None)
        given += (["out"] if out is not None else []) + (["overwrite"] if overwrite else [])
        r = resumed_settings(resume, num_timesteps, name, given, user, algo=algo, seed=seed)
        config, hyper, checkpoints, env, recorded = r.config, r.hyper, r.checkpoints, r.env, r.info
        out, loggers = Path(resume), logs.DEFAULT  # (a resume keeps the run's own loggers)
    else:
        request = from_keywords(user or name, dict(algo=algo, seed=seed,
                                                   num_timesteps=num_timesteps, **values))
        config, hyper, env, recorded = request.config, request.hyper, request.env, None
        checkpoints, loggers = request.checkpoints, request.loggers
    temporary = tempfile.TemporaryDirectory(prefix="gnc_brax_run_") if out is None else None
    try:
        run_dir = Path(temporary.name) / "run" if temporary else Path(out)
        with console.heard(print_fn):  # never silent for 30 s, as train.py
            result = train_run(config, hyper, run_dir, env=env, resume=recorded,
                               eval_env=eval_env, randomization_fn=randomization_fn,
                               checkpoints=checkpoints, overwrite=overwrite, loggers=loggers,
                               print_fn=print_fn or (lambda *_: None),
                               on_record=lambda record: (progress_fn or (lambda *_: None))(
                                   record["env_steps"], record))
        params = result["trainer"].saved(result["state"])
        trainer = result["trainer"]
    finally:
        if temporary:
            temporary.cleanup()
    return make_policy_fn(trainer, hyper), params, runlog.plain(result["metrics"][-1])


@in_keywords
def sweep(environment, *, algo: Optional[str] = None, seeds: Optional[int] = None,
          out: Optional[str] = None, resume: Optional[str] = None, overwrite: bool = False,
          eval_env=None,
          randomization_fn: Optional[Callable] = None, pbt: Union[bool, int] = False,
          print_fn: Optional[Callable[[str], None]] = print, **values: Any) -> dict:
    """The CLI's vmapped sweep: every argument given as a list (``beta=[0, 0.05, 0.1]``) is a
    swept traced value, ``seeds`` seeds each (default 1), all runs one program (``algo``: the
    CLI's default, gnc); the rest, ``eval_env`` and ``randomization_fn`` as ``train``'s (each
    member draws its envs' physics from its own seed). ``resume``: a sweep's folder to go on
    as configured (the same env, ``eval_env`` and ``randomization_fn``; nothing else).
    ``overwrite``: replace the sweep in ``out`` (only a folder our runs wrote). ``pbt``: True,
    or the evaluations between exploits: ``train.py --pbt`` (the result's ``"pbt"`` is
    pbt.json: the best member's lineage and schedule).
    -> ``{"members": {name: {"swept", "seed", "status", "metrics"}}, "summary": [one row per
    setting: seeds, diverged, mean, std, 95% CI], "diverged": [names]}``: a diverged member is
    counted and scored by its last finite evaluation, never dropped."""
    from gnc_brax import logs, pbt_report  # lazy: jax
    from gnc_brax.records import runlog  # lazy: jax
    from gnc_brax.records.members import run_status  # lazy: jax
    from gnc_brax.loop import make_train  # lazy: jax
    from gnc_brax.sweeps import run_sweep  # lazy: jax
    check_callables(print_fn=print_fn)
    print_fn = console.guarded(print_fn)
    check_overwrite(overwrite, out=out, resume=resume)
    check_keywords(values, "gnc_brax.sweep")
    if seeds is not None and (isinstance(seeds, bool) or not isinstance(seeds, numbers.Integral)
                              or seeds < 1):
        raise ConfigError(f"seeds must be a positive integer (or None: one seed), got "
                          f"{seeds!r}")
    name, user = env_of(environment)
    eval_env = checked_given(eval_env, randomization_fn)
    recorded = None  # a resumed sweep's config.json, as records.resumed read it
    if resume is not None:
        given = {**({"seeds": seeds} if seeds is not None else {}),
                 **({"overwrite": True} if overwrite else {}),
                 **({"pbt": pbt} if pbt is not False else {})}
        r = resumed_sweep(resume, name, {**values, **given}, out, user)
        config, hyper, axes, seeds, per_batch, checkpoints, pbt_every, env, recorded = (
            r.config, r.hyper, r.axes, r.seeds, r.runs_per_batch, r.checkpoints, r.pbt_every,
            r.env, r.info)
        if algo is not None and algo != config.algo:
            raise ConfigError(f"resume {resume}: the sweep trained {config.algo}, not {algo}")
        out, loggers = resume, logs.DEFAULT  # (a resume keeps the sweep's own loggers)
    else:
        swept = {k: v for k, v in values.items() if isinstance(v, (list, tuple))}
        fixed = {k: v for k, v in values.items() if k not in swept}
        r = from_keywords(user or name, dict(algo=algo, seeds=1 if seeds is None else int(seeds),
                                             **fixed), swept=swept, pbt=pbt)
        config, hyper, axes, seeds, per_batch, pbt_every, env = (
            r.config, r.hyper, r.axes, r.seeds, r.runs_per_batch, r.pbt_every, r.env)
        checkpoints, loggers = r.checkpoints, r.loggers
    temporary = tempfile.TemporaryDirectory(prefix="gnc_brax_sweep_") if out is None else None
    try:
        root = Path(temporary.name) / "sweep" if temporary else Path(out)
        with console.heard(print_fn):  # never silent for 30 s, as train.py
            result = run_sweep(
                config, hyper, axes or [], seeds, root, print_fn=print_fn or (lambda *_: None),
                runs_per_batch=per_batch, resume=recorded, checkpoints=checkpoints,
                overwrite=overwrite, loggers=loggers, pbt_every=pbt_every,
                trainer=make_train(config, env=env, eval_env=eval_env,
                                   randomization_fn=randomization_fn))
        members = {}
        for d in sorted(p for p in (Path(result["root"]) / "runs").iterdir() if p.is_dir()):
            info = runlog.read_config(d)["sweep_run"]
            members[d.name] = {"swept": info["swept"], "seed": info["seed"],
                               "status": run_status(d).get("status"),
                               "metrics": runlog.read_metrics(d)}
        lineage = None if pbt_every is None else pbt_report.read(result["root"])
    finally:
        if temporary:
            temporary.cleanup()
    out = {"members": members, "summary": runlog.plain(result["table"]),
           "diverged": list(result["diverged"])}
    if pbt_every is not None:
        out["pbt"] = lineage
    return out


def resumed_sweep(resume, name: str, values: dict, out, user=None) -> tuple:
    """The ``Resumed`` of the sweep in ``resume``; ``user``: the spec of the env object handed
    over again."""
    from gnc_brax.records.resumed import resumed  # lazy: jax
    if values or out is not None:
        given = sorted(values) + (["out"] if out is not None else [])
        raise ConfigError(f"resume continues the sweep as it was configured; drop "
                          f"{', '.join(given)}")
    not_a_sweep = f"resume {resume}: not a sweep's folder (gnc_brax.train resumes a run)"
    r = resumed(resume, refused={"run": not_a_sweep, "offline": not_a_sweep}, user=user)
    if r.config.env != name:
        raise ConfigError(f"resume {resume}: the sweep trained env {r.config.env}, not {name}")
    return r


def load_policy(run_dir, environment=None):
    """A run's ``(make_policy, params)``, read from its folder: a finished run's final
    parameters (params.msgpack), else those of its latest checkpoint (a stopped or still
    running run). ``environment``: for an env the registry does not know, the object that
    ``gnc_brax.train`` was given; a name or object of another env than the run's is refused.
    (``gnc_brax.inspection.policy`` reads it.)"""
    from gnc_brax.inspection.policy import load_policy  # lazy: jax
    return load_policy(run_dir, environment)


__all__ = ["train", "sweep", "load_policy", "BRAX_NAMES"]  # export_onnx: gnc_brax/inspection/export.py
