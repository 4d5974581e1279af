"""Where a run's records go beside metrics.jsonl: TensorBoard event files (by default) and
Weights & Biases (``--logger wandb``, or ``tensorboard,wandb``). Both are views of
metrics.jsonl: a record reaches them after it is written there, and a resumed run first brings
them back to the records its checkpoint keeps."""
from pathlib import Path
from typing import Callable, Iterable, Sequence, Tuple

from gnc_brax.distributed import is_primary
from gnc_brax.errors import ConfigError

CHOICES = ("tensorboard", "wandb")
DEFAULT: Tuple[str, ...] = ("tensorboard",)
HELP = ("where the records go beside metrics.jsonl: tensorboard (event files in the run "
        "folder: tensorboard --logdir RUN_DIR), wandb (offline unless W&B is configured), "
        "both comma-separated, or none [default: tensorboard]")


def parse_loggers(text: str) -> Tuple[str, ...]:
    parts = [n.strip() for n in text.split(",")]
    names = tuple(dict.fromkeys(parts))
    if names == ("none",):
        return ()
    if not all(parts) or len(names) < len(parts) or any(n not in CHOICES for n in names):
        raise ConfigError(f"--logger {text!r}: give tensorboard, wandb, both comma-separated, "
                          f"or none")
    if "wandb" in names:
        from gnc_brax.logs.weights_biases import check_ready  # lazy: tensorboardX
        check_ready()
    return names


def recorded(run_info: dict) -> Tuple[str, ...]:
    """The loggers a run folder's config.json names (folders from before: TensorBoard), checked
    as the flag is (W&B's mode and server) before a resume compiles."""
    names = tuple(run_info.get("run", {}).get("loggers", DEFAULT))
    if "wandb" in names:
        from gnc_brax.logs.weights_biases import check_ready  # lazy: tensorboardX
        check_ready()
    return names


class RunLogs:
    """The loggers of one run folder, opened with the records it already holds."""

    def __init__(self, loggers: Sequence[str], folder: Path, info: dict, step_field: str,
                 kept: Iterable[dict] = (), print_fn: Callable[[str], None] = print):
        self.sinks = []
        if not is_primary():  # process 0 writes the folder
            return
        kept = list(kept)
        try:
            for name in loggers:
                if name == "tensorboard":
                    from gnc_brax.logs.events import EventFile  # lazy: tensorboardX
                    self.sinks.append(EventFile(folder, info, step_field, kept))
                elif name == "wandb":
                    from gnc_brax.logs.weights_biases import WandbRun  # lazy: tensorboardX
                    self.sinks.append(WandbRun(folder, info, step_field, kept, print_fn))
        except BaseException:
            self.close()
            raise

    def write(self, record: dict) -> None:
        for sink in self.sinks:
            sink.write(record)

    def close(self) -> None:
        for sink in self.sinks:
            sink.close()
        self.sinks = []
