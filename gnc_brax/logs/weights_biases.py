"""``--logger wandb``: the records of metrics.jsonl logged to a Weights & Biases run, one per
run folder (a sweep's members each their own), against the same step as TensorBoard.

Offline mode (files under RUN_DIR/wandb, uploaded later by ``wandb sync``) unless the user has
configured W&B: ``WANDB_MODE`` set, or an API key in ``WANDB_API_KEY`` or in ~/.netrc (what
``wandb login`` writes). Nothing here needs the network unless the user asked for it.

W&B's history only grows, so the folder keeps, in ``wandb_run.json``, the W&B run's id and the
last epoch logged. A resume continues that W&B run where it left off when it logged nothing
past the checkpoint (a SIGTERM'd run: the checkpoint is written at the stop). A run that crashed
after logging epochs that its resume discards starts a new W&B run holding the kept records, so
that no W&B run mixes two histories.
"""
import netrc
import secrets
import os
from pathlib import Path
from typing import Callable, Iterable, Optional
from urllib.parse import urlparse

from gnc_brax.records import manifest, runlog, schemas
from gnc_brax.errors import ConfigError
from gnc_brax.logs.events import scalars

STATE = "wandb_run.json"
PROJECT = "gnc_brax"


def check_installed() -> None:
    try:
        import wandb  # noqa: F401
    except ImportError:
        raise ConfigError("--logger wandb needs the wandb package: pip install -e \".[wandb]\" "
                          "(or pip install wandb)") from None


MODES = ("online", "offline", "disabled", "dryrun", "shared")  # what wandb.init accepts


def check_ready() -> None:
    """Before anything compiles: wandb installed, WANDB_MODE one that W&B knows, and in online
    mode its server reachable (else the run would fail after compiling, leaving a folder that
    could not be resumed)."""
    check_installed()
    chosen = mode()
    if chosen not in MODES:
        raise ConfigError(f"WANDB_MODE={chosen!r} is not a W&B mode: give one of "
                          f"{', '.join(MODES)}")
    if chosen in ("online", "shared"):
        import socket
        url = urlparse(os.environ.get("WANDB_BASE_URL", "https://api.wandb.ai"))
        port = url.port or (443 if url.scheme == "https" else 80)
        try:
            socket.create_connection((url.hostname, port), timeout=REACH_S).close()
        except OSError as e:
            raise ConfigError(f"--logger wandb is online but {url.hostname}:{port} can't be "
                              f"reached ({e.strerror or type(e).__name__}); set "
                              f"WANDB_MODE=offline to log locally and wandb sync later") from None


REACH_S = 5.0  # seconds to wait for W&B's server before refusing the run


def mode() -> str:
    """The user's W&B mode: their WANDB_MODE, online where an API key is configured, else
    offline."""
    if os.environ.get("WANDB_MODE"):
        return os.environ["WANDB_MODE"]
    if os.environ.get("WANDB_API_KEY"):
        return "online"
    host = urlparse(os.environ.get("WANDB_BASE_URL", "https://api.wandb.ai")).hostname
    try:
        found = netrc.netrc(os.environ.get("NETRC")).authenticators(host)
    except (OSError, netrc.NetrcParseError):
        found = None
    return "online" if found else "offline"


class WandbRun:
    def __init__(self, folder: Path, info: dict, step_field: str, kept: Iterable[dict],
                 print_fn: Callable[[str], None]):
        import wandb
        folder, kept = Path(folder), list(kept)
        self.step_field, self._state_path = step_field, folder / STATE
        previous = self._read_state()
        kept_epoch = kept[-1]["epoch"] if kept else 0
        if previous and previous["epoch"] <= kept_epoch:
            run_id, logged, resume = previous["id"], previous["epoch"], "allow"
        else:
            run_id, logged, resume = secrets.token_hex(4), 0, None
            if previous:
                print_fn(f"W&B: run {previous['id']} logged epochs past the checkpoint "
                         f"(to {previous['epoch']}); run {run_id} holds this run's history")
        self._mode = mode()
        here = folder.resolve()
        # A sweep's member (SWEEP/runs/NAME): its W&B run is NAME in the group SWEEP.
        group = here.parent.parent.name if here.parent.name == "runs" else None
        self._wandb_dir = manifest.subfolder(folder, "wandb")
        self._before = set(os.listdir(self._wandb_dir))  # a resumed run's earlier files aside
        self.run = wandb.init(
            project=os.environ.get("WANDB_PROJECT", PROJECT),
            name=f"{group}/{here.name}" if group else here.name, group=group,
            id=run_id, resume=resume, dir=str(folder), mode=self._mode, config=info,
            reinit="create_new", settings=wandb.Settings(silent=True, console="off"))
        self._epoch = logged
        self._save_state()
        self._enter_wandb_files()
        where = (f"offline, in {folder / 'wandb'} (upload with: wandb sync {folder / 'wandb'})"
                 if self._mode == "offline" else f"{self._mode}, project {self.run.project}")
        print_fn(f"W&B run {run_id}: {where}")
        for record in kept:
            if record["epoch"] > logged:
                self.write(record)

    def _read_state(self) -> Optional[dict]:
        try:  # damaged: a new W&B run, as with none
            return schemas.read_file(self._state_path, schemas.WandbState)
        except ValueError:
            return None

    def _save_state(self) -> None:
        runlog.write_json(self._state_path, {"id": self.run.id, "epoch": self._epoch})

    def write(self, record: dict) -> None:
        values = {k: v for k, v in scalars(record).items() if k != self.step_field}
        self.run.log(values, step=int(record[self.step_field]))
        self._epoch = int(record["epoch"])
        self._save_state()

    def _enter_wandb_files(self) -> None:
        for name in sorted(set(os.listdir(self._wandb_dir)) - self._before):
            if not name.startswith(manifest.NAME):
                manifest.enter(self._wandb_dir, name, "tree", appeared=True)

    def close(self) -> None:
        self.run.finish()
        self._enter_wandb_files()
