"""The run folder: its config, its final parameters, and the trained networks they fill.

``restore`` and ``policy_of`` are the two places that know how the core builds a run's networks
and its evaluation policy.
"""
import dataclasses
import hashlib
import sys
from pathlib import Path
from typing import Any, List, Optional

import numpy as np

from gnc_brax.records import runlog
from gnc_brax.config import TrainConfig, validate_config, default_hyper, make_hyper

PROG = "train.py --eval"


from gnc_brax.errors import ConfigError
from gnc_brax.records.provenance import code_version
from gnc_brax import normalizer
from envs import registry
from envs.registry import named


class InspectError(ConfigError):
    """One line for the user instead of a traceback (``exit_code``: 2, bad input, unless
    said otherwise)."""

    def __init__(self, message: str, exit_code: int = 2):
        super().__init__(message)
        self.exit_code = exit_code


def code_changed(info: dict) -> str:
    """Why a re-evaluation may differ from the run's own: the commit it was trained at."""
    then, now = info.get("code") or {}, code_version()
    if not then.get("git_commit"):
        return "has the env's or the policy's code changed since the run?"
    if then["git_commit"] != now["git_commit"] or now["dirty"] or then.get("dirty"):
        return (f"trained at commit {then['git_commit'][:12]}"
                f"{' with local changes' if then.get('dirty') else ''}, evaluated at "
                f"{(now['git_commit'] or 'no commit')[:12]}"
                f"{' with local changes' if now['dirty'] else ''}")
    return "same commit: the versions or the device differ (config.json has the run's)"


@dataclasses.dataclass(frozen=True)
class Run:
    path: Path
    info: dict  # config.json
    config: TrainConfig
    metrics: List[dict]
    spec: Any = None  # the env's EnvSpec where the registry does not know it (envs.spec_for)

    @property
    def last_epoch(self) -> int:
        return int(self.metrics[-1]["epoch"]) if self.metrics else self.config.num_evals


def open_run(run_dir, env: Optional[str] = None, replayed: bool = False, user=None) -> Run:
    """Cheap checks and the run's config; nothing traced or compiled yet. ``env``: the run's
    env as the user named it (``--env``), which makes a factory of theirs importable; ``user``:
    the ``EnvSpec`` of the env object handed over (``gnc_brax.load_policy``);
    ``replayed``: its evaluations are to be replayed (``--eval``), which code handed over
    from Python (``given``) rules out, said before anything else of its env."""
    path = Path(run_dir)
    if not path.exists():
        raise InspectError(f"no such run folder: {path}")
    if not path.is_dir():
        raise InspectError(f"{path} is not a folder")
    config_path = path / runlog.CONFIG
    if not config_path.exists():
        if (path / "runs").is_dir():
            raise InspectError(f"{path} is a sweep folder; pass one of its runs, "
                               f"e.g. {path / 'runs' / '<name>'}")
        raise InspectError(f"{path} is not a run folder (no {runlog.CONFIG})")
    try:
        info = runlog.read_config(path)
        values = dict(info["config"])
    except ConfigError as e:
        raise InspectError(str(e)) from None
    members = (info.get("sweep") or {}).get("runs") or []
    if members:
        raise InspectError(f"{path} is a sweep's folder of {len(members)} runs; pass one of "
                           f"them, e.g. {path / 'runs' / members[0]}")
    if isinstance(info, dict) and info.get("offline"):
        raise InspectError(f"{path} is an offline run ({values.get('algo')}); --eval replays "
                           f"online runs: its evaluations and normalized scores are in "
                           f"{path / runlog.METRICS}")
    if replayed and info.get("given"):  # code the folder names but cannot hold
        parts = ", ".join(f"{k} {v}" for k, v in sorted(info["given"].items()))
        raise InspectError(f"{path} was trained from Python with {parts}: its evaluations "
                           f"can't be replayed here; load it with gnc_brax.load_policy")
    if env is not None and named(env) != values.get("env"):
        raise InspectError(f"--env {env}: the run in {path} trained {values.get('env')}")
    known = {f.name for f in dataclasses.fields(TrainConfig)}
    unknown = sorted(set(values) - known)
    if unknown:  # a run of another version of the code: its other settings still apply
        print(f"{PROG}: warning: {config_path} has settings this version does not know, "
              f"ignored: {', '.join(unknown)}", file=sys.stderr)
    try:
        # A folder from before --impl stepped on MJX's JAX implementation.
        config = TrainConfig(**{"impl": "jax", **{k: v for k, v in values.items() if k in known}})
        # Its env where the registry can't name it: the object handed over again, or one
        # built again from the run's recipe (a Playground object's).
        spec = (user if user is not None and user.name == config.env
                else registry.recorded_spec(info))
        validate_config(config, spec)
    except (TypeError, ValueError) as e:  # ConfigError and UnknownEnvError are ValueErrors
        raise InspectError(f"{config_path}: {e}")
    try:
        metrics = runlog.read_metrics(path)
    except (OSError, ValueError) as e:
        raise InspectError(f"{path / runlog.METRICS} is corrupt ({type(e).__name__}: {e})")
    return Run(path=path, info=info, config=config, metrics=metrics, spec=spec)


def load_params(run: Run) -> dict:
    """The run's final parameters as the state dict that the host loop wrote (keys
    policy, critic, target_critic, normalizer, log_alpha). The one place that knows the file
    format: params.msgpack now, maybe a checkpoint later."""
    from flax import serialization
    params_path = run.path / runlog.PARAMS
    if not params_path.exists():
        finished = runlog.is_finished(run.path)
        raise InspectError(f"{run.path} has no {runlog.PARAMS}"
                           + ("" if finished else " (the run has not finished)"))
    data = params_path.read_bytes()
    try:
        state_dict = serialization.msgpack_restore(data)
    except Exception as e:  # msgpack raises many kinds on bad bytes
        raise InspectError(f"{params_path} is corrupt ({type(e).__name__}: {e})")
    if not isinstance(state_dict, dict):
        raise InspectError(f"{params_path} is corrupt (not a state dict)")
    try:
        written = runlog.read_status(run.path).get("params_sha256")
    except (ConfigError, OSError):
        written = None  # a status.json missing or damaged: its own checks say so
    if written is not None and hashlib.sha256(data).hexdigest() != written:
        raise InspectError(f"{params_path} is not the file this run wrote (its sha256 is not "
                           f"the one status.json records): copied from another run? Evaluate "
                           f"that run's own folder")
    return state_dict


def restore(run: Run, state_dict: dict):
    """-> (trainer, params): the env and agent of the run, and its final parameters in the
    structure of what the agent saves (``Trainer.saved``), checked against it. Parts an older
    version saved beside them are ignored; the policy and the normalizer must be there."""
    import jax
    from flax import serialization
    from gnc_brax.loop import make_train  # lazy: mujoco
    trainer = make_train(run.config, env=run.spec)
    own = default_hyper(run.config.algo)
    hyper = make_hyper(run.config.algo, {k: v for k, v in run.info.get("hyper", {}).items()
                                         if k in own and isinstance(v, (int, float))})
    saved = trainer.saved(jax.eval_shape(trainer.init, jax.random.PRNGKey(0), hyper))
    mismatch = InspectError(f"{run.path / runlog.PARAMS} does not match the networks of the "
                            f"run's config ({run.path / runlog.CONFIG})")
    if not isinstance(state_dict, dict) or not {"policy", "normalizer"} <= set(state_dict):
        raise mismatch
    template = {k: v for k, v in saved.items() if k in state_dict}
    try:
        params = serialization.from_state_dict(template, state_dict)
        shapes = lambda tree: jax.tree_util.tree_map(
            lambda x: (tuple(np.shape(x)), np.dtype(x.dtype)), tree)
        if shapes(params) != shapes(template):
            raise mismatch
    except (ValueError, TypeError, KeyError, AttributeError):
        raise mismatch from None
    return trainer, params


def policy_of(trainer, params):
    """The deterministic policy ``obs -> action`` that the run's evaluations used
    (``Trainer.policy_fn`` on the saved parts instead of a training state)."""
    norm_on = trainer.config.normalize_obs
    return lambda obs: trainer.agent.act(
        params, None, normalizer.apply(params["normalizer"], obs, norm_on), None)
