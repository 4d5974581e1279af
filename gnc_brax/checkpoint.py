"""Full checkpoints with orbax: every array of the TrainingState (parameters, targets, optimizer
states, normalizer, replay buffer, env states, RNG keys, counters) plus the host's progress.

Orbax writes a step into a temporary folder and renames it when complete, so a kill during a
write leaves the previous checkpoint whole; ``latest`` ignores unfinished folders.
"""
from pathlib import Path
from typing import Any, Optional, Tuple

import jax

from gnc_brax.config import ConfigError

FOLDER = "checkpoints"


def _manager(run_dir: Path, keep: int = 2, create: bool = True):
    import orbax.checkpoint as ocp
    options = ocp.CheckpointManagerOptions(max_to_keep=keep, create=create,
                                           enable_async_checkpointing=False)
    return ocp.CheckpointManager(Path(run_dir).absolute() / FOLDER, options=options)


def _payload(state) -> dict:
    """The state's leaves by position; orbax refuses zero-size arrays (MJX has some), which
    restore rebuilds from the template."""
    leaves = jax.tree_util.tree_leaves(state)
    return {f"leaf{i:05d}": x for i, x in enumerate(leaves) if x.size > 0}


def save(run_dir: Path, epoch: int, state: Any, progress: dict, keep: int = 2) -> Path:
    import orbax.checkpoint as ocp
    manager = _manager(run_dir, keep)
    manager.save(epoch, args=ocp.args.Composite(state=ocp.args.StandardSave(_payload(state)),
                                                progress=ocp.args.JsonSave(progress)))
    manager.wait_until_finished()
    manager.close()
    return Path(run_dir) / FOLDER / str(epoch)


def latest(run_dir: Path) -> Optional[int]:
    if not (Path(run_dir) / FOLDER).is_dir():
        return None
    manager = _manager(run_dir, create=False)
    step = manager.latest_step()
    manager.close()
    return step


def restore(run_dir: Path, template: Any, epoch: Optional[int] = None,
            shardings: Any = None) -> Tuple[Any, dict, int]:
    """-> (state, progress, epoch). ``template`` is a pytree of ShapeDtypeStructs (eval_shape of
    init); ``shardings``, a matching pytree, places each leaf (data parallel: every process
    reads only its own shards). A corrupt or foreign checkpoint is a ConfigError, one line."""
    import orbax.checkpoint as ocp
    epoch = latest(run_dir) if epoch is None else epoch
    if epoch is None:
        raise ConfigError(f"{run_dir} has no checkpoint to resume from")
    manager = _manager(run_dir, create=False)
    if shardings is not None:
        template = jax.tree_util.tree_map(
            lambda t, s: jax.ShapeDtypeStruct(t.shape, t.dtype, sharding=s), template, shardings)
    abstract = {k: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=x.sharding)
                for k, x in _payload(template).items()}
    try:
        restored = manager.restore(epoch, args=ocp.args.Composite(
            state=ocp.args.StandardRestore(abstract), progress=ocp.args.JsonRestore()))
    except Exception as e:  # orbax raises many kinds; all mean "this is not our checkpoint"
        first_line = str(e).strip().splitlines()[0][:200] if str(e).strip() else type(e).__name__
        raise ConfigError(f"checkpoint {Path(run_dir) / FOLDER / str(epoch)} can't be read "
                          f"({first_line})") from None
    finally:
        manager.close()
    payload = restored["state"]
    leaves, treedef = jax.tree_util.tree_flatten(template)
    if set(payload) != set(abstract) or any(
            payload[k].shape != abstract[k].shape for k in abstract):
        raise ConfigError(f"checkpoint {epoch} in {run_dir} does not match this run's config")
    import jax.numpy as jnp
    values = [payload.get(f"leaf{i:05d}", None) for i in range(len(leaves))]

    def empty(t):
        if t.sharding is None:
            return jnp.zeros(t.shape, t.dtype)
        return jax.jit(lambda: jnp.zeros(t.shape, t.dtype), out_shardings=t.sharding)()

    values = [empty(t) if v is None else v for v, t in zip(values, leaves)]
    return jax.tree_util.tree_unflatten(treedef, values), dict(restored["progress"]), epoch
