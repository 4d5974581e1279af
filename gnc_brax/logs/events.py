"""A run folder's TensorBoard event file: the scalars of metrics.jsonl against the run's step
count (env steps online, updates offline), its config as text, its traced values as hparams.

The event file is a view of metrics.jsonl, kept equal to it. TensorBoard's record files can
only grow, so a resume that drops records past its checkpoint cannot cut them out: it writes a
new file from the records it keeps, swaps it in by a rename, removes the old one and appends to
the new. No step is then shown twice or lost, whatever TensorBoard build reads the folder.
"""
import json
import math
import os
import socket
import struct
import time
from pathlib import Path
from typing import Iterable

from tensorboardX.proto import event_pb2, summary_pb2
from tensorboardX.record_writer import masked_crc32c
from tensorboardX.summary import hparams, text

from gnc_brax.records import manifest

PREFIX = "events.out.tfevents."
TEXT_TAG = "config"
HPARAM_METRIC = "eval_return"


def scalars(record: dict) -> dict:
    """The record's numbers (a flag as 0/1; null, a non-finite value in JSON, as NaN)."""
    out = {}
    for key, value in record.items():
        if isinstance(value, bool):
            out[key] = float(value)
        elif isinstance(value, (int, float)):
            out[key] = float(value)
        elif value is None:
            out[key] = math.nan
    return out


def hparam_values(info: dict) -> dict:
    """What the HParams dashboard compares runs by: the algorithm, env and seed, every traced
    value."""
    config = info.get("config", {})
    picked = {k: config[k] for k in ("algo", "env", "seed") if k in config}
    return {**picked, **{k: v for k, v in info.get("hyper", {}).items()
                         if isinstance(v, (int, float, str, bool))}}


class EventFile:
    """Opened with the records already in metrics.jsonl (none for a new run)."""

    def __init__(self, folder: Path, info: dict, step_field: str, kept: Iterable[dict]):
        folder, kept = Path(folder), list(kept)
        self.step_field = step_field
        ours = manifest.entries(folder) or {}  # the earlier event files a resume replaces
        old = [folder / n for n in ours if n.startswith(PREFIX) and (folder / n).is_file()]
        name = f"{PREFIX}{int(time.time())}.{socket.gethostname()}.gnc_brax"
        manifest.enter(folder, name)
        tmp = folder / f".{name}.tmp"
        self._file = open(tmp, "wb")
        # Event times from the run's own wall clock (earlier sessions of a resumed run
        # included, the time between them not): the kept records end now, a new record is
        # stamped when it is written.
        self._origin = time.time() - ((kept[-1].get("wall_s") or 0.0) if kept else 0.0)
        self._live = False
        self._write(event_pb2.Event(wall_time=time.time(), file_version="brain.Event:2"))
        config_text = json.dumps(info, indent=2, sort_keys=True, default=str)
        summaries = [text(TEXT_TAG, "\n".join("    " + line for line in config_text.splitlines())),
                     *hparams(hparam_values(info), {HPARAM_METRIC: None})[:2]]
        for summary in summaries:
            self._write(event_pb2.Event(wall_time=self._origin, step=0, summary=summary))
        for record in kept:
            self.write(record, sync=False)
        self._sync()
        os.replace(tmp, folder / name)  # the open file goes on under its new name
        for path in old:
            if path.name != name:
                path.unlink(missing_ok=True)
        self.path = folder / name

    def _write(self, event) -> None:
        data = event.SerializeToString()
        header = struct.pack("<Q", len(data))
        self._file.write(header + struct.pack("<I", masked_crc32c(header)) + data
                         + struct.pack("<I", masked_crc32c(data)))

    def _sync(self) -> None:
        self._file.flush()
        os.fsync(self._file.fileno())

    def write(self, record: dict, sync: bool = True) -> None:
        if sync and not self._live:  # the first new record
            self._origin, self._live = time.time() - (record.get("wall_s") or 0.0), True
        values = [summary_pb2.Summary.Value(tag=k, simple_value=v)
                  for k, v in scalars(record).items() if k != self.step_field]
        wall = self._origin + (record.get("wall_s") or 0.0)
        self._write(event_pb2.Event(wall_time=wall, step=int(record[self.step_field]),
                                    summary=summary_pb2.Summary(value=values)))
        if sync:
            self._sync()

    def close(self) -> None:
        if not self._file.closed:
            self._sync()
            self._file.close()
