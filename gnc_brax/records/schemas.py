"""The files we read back, each through one schema: config.json, a metrics.jsonl line,
status.json, compare.json, pbt.json, wandb_run.json, a folder's manifest, a dataset's attributes and the cross-task view's references. A value a user edited or a tool damaged
is one ``ConfigError`` naming the file, the line and the field, never a traceback later.

pydantic (v2): its strict mode refuses what hand edits make ("8" or 8.0 for an int, 0 for a
bool), it checks our config dataclasses' own annotations (``TrainConfig``, ``OfflineConfig``),
so the field types are declared once, and each error carries the field's path for the message.
msgspec is faster at file sizes we never read; jsonschema would declare every type a second time.
Fields we write but never read pass through, typed as JSON.
"""
import dataclasses
import functools
import json
import math
import re
from pathlib import Path
from typing import Annotated, Any, Dict, List, Literal, Optional, Union

import pydantic
from pydantic import AfterValidator, BaseModel, BeforeValidator, ConfigDict, Field

from gnc_brax.errors import ConfigError, one_line

JSON = Union[None, bool, int, float, str, List[Any], Dict[str, Any]]
Scalar = Union[None, bool, int, float, str]


def _finite(v: float) -> float:
    if not math.isfinite(v):
        raise ValueError("must be a finite number")
    return v


Finite = Annotated[float, AfterValidator(_finite)]
Count = Annotated[int, Field(ge=0)]
Positive = Annotated[int, Field(gt=0)]
# HDF5 holds None as "" (``datasets.save``).
Blank = BeforeValidator(lambda v: None if isinstance(v, str) and v == "" else v)


class _Record(BaseModel):
    model_config = ConfigDict(strict=True, extra="allow")


class CheckpointSchedule(_Record):
    every: Optional[Positive] = None
    interval_s: Optional[Annotated[Finite, Field(gt=0)]] = None
    keep: Positive = 2


class RunSection(_Record):
    checkpoint: Optional[CheckpointSchedule] = None
    loggers: List[str] = []
    checkpoint_every: Optional[Positive] = None  # folders from before the time-based schedule
    keep_checkpoints: Optional[Positive] = None


class Axis(_Record):
    name: str
    values: List[Finite] = Field(min_length=1)


class PbtSection(_Record):  # config.json's sweep.pbt: --pbt's settings
    every: Positive


class Sweep(_Record):
    pbt: Optional[PbtSection] = None
    axes: List[Axis] = []
    seeds: Positive = 1
    runs: List[str] = []
    runs_per_batch: Optional[Positive] = None
    devices: Optional[Count] = None


class SweepRun(_Record):
    seed: Count
    swept: Dict[str, Finite] = {}


class DatasetRef(_Record):
    path: str
    transitions: Count
    sha256: Optional[str] = None
    obs_size: Optional[Positive] = None
    action_size: Optional[Positive] = None
    metadata: Dict[str, JSON] = {}
    ref_random_return: Optional[Finite] = None
    ref_expert_return: Optional[Finite] = None


class ConfigFile(_Record):
    config: Dict[str, JSON]
    hyper: Dict[str, Finite] = {}
    given: Dict[str, str] = {}
    run: Optional[RunSection] = None
    sweep: Optional[Sweep] = None
    sweep_run: Optional[SweepRun] = None
    offline: bool = False
    dataset: Optional[DatasetRef] = None


class MetricsLine(_Record):
    __pydantic_extra__: Dict[str, Scalar]
    epoch: Positive
    env_steps: Optional[Count] = None
    updates: Optional[Count] = None
    eval_return: Optional[float] = None  # null: an evaluation that came out non-finite
    eval_return_std: Optional[float] = None
    wall_s: Optional[float] = None
    sps: Optional[float] = None
    normalized_score: Optional[float] = None
    diverged: Optional[bool] = None
    grad_steps: Optional[Count] = None
    pbt_exploit: Optional[Count] = None  # PBT's fields (pbt_report.py)
    pbt_copied_from: Optional[str] = None


class TaskReference(_Record):  # bench/random_scores.py's file, one entry a task
    random: Finite
    best: Optional[Finite] = None
    best_source: Optional[str] = None


class ReferencesFile(pydantic.RootModel):  # the cross-task view's normalization references
    root: Dict[str, TaskReference]


class StatusFile(_Record):
    __pydantic_extra__: Dict[str, Scalar]
    finished: bool = False
    status: Optional[Literal["finished", "stopped", "diverged"]] = None
    diverged: Optional[Count] = None
    runs: Optional[Count] = None
    wall_s: Optional[float] = None
    epoch: Optional[Positive] = None  # where it stopped or diverged
    env_step: Optional[Count] = None  # where it diverged (online; offline: update)
    update: Optional[Count] = None
    quantity: Optional[str] = None
    params_sha256: Optional[str] = None  # of the params.msgpack the run wrote (--eval checks)


class CompareFile(_Record):
    envs: List[str] = []
    algos: List[str] = []
    sweep: List[str] = []
    seeds: Optional[Positive] = None
    num_timesteps: Optional[Positive] = None
    flags: str = ""
    argv: List[str] = []


class LineageSegment(_Record):
    first_epoch: Positive
    last_epoch: Positive
    member: str


class PbtFile(_Record):  # pbt.json: gnc_brax/pbt_report.py
    every: Positive
    explored: List[str]
    best: str
    lineage: List[LineageSegment]
    schedule: Dict[str, List[Optional[float]]]
    exploits: Count
    diverged: Count


class WandbState(_Record):  # wandb_run.json: the W&B run a resume continues
    id: str
    epoch: Count


class ManifestFile(_Record):  # gnc_brax/records/manifest.py
    gnc_brax_manifest: Literal[1]
    entries: Dict[str, Literal["file", "tree", "folder"]]
    trees: Dict[str, List[str]] = {}  # a sealed tree's files, as its library wrote them
    found: List[str] = []  # a folder from before manifests: what it held at the manifest's start


class DatasetAttrs(_Record):
    __pydantic_extra__: Dict[str, JSON]
    env: Annotated[Optional[str], Blank] = None
    ref_random_return: Annotated[Optional[Finite], Blank] = None
    ref_expert_return: Annotated[Optional[Finite], Blank] = None
    transitions: Optional[Count] = None  # the record of the contents (datasets.check_record)
    sha256: Optional[str] = None


def _describe(error: pydantic.ValidationError) -> str:
    first = error.errors(include_url=False)[0]
    msg = re.sub(r" or instance of \w+", "", first["msg"]).removeprefix("Value error, ")
    field = ".".join(str(p) for p in first["loc"])
    return f"field {field}: {msg.lower()}" if field else f"not a JSON object ({msg.lower()})"


def check(schema, value, where: str, error=ConfigError) -> dict:
    """``value`` (parsed JSON) against ``schema`` -> the dict of the keys it had, checked."""
    try:
        return schema.model_validate(value).model_dump(exclude_unset=True)
    except pydantic.ValidationError as e:
        raise error(one_line(f"{where}: {_describe(e)}")) from None


def _load(path: Path):
    try:
        return json.loads(path.read_text())
    except OSError as e:
        raise ConfigError(one_line(f"{path}: can't be read ({e.strerror or type(e).__name__})")
                          ) from None
    except ValueError as e:
        raise ConfigError(one_line(f"{path}: not JSON ({e})")) from None


def read_file(path, schema) -> dict:
    """A JSON file through ``schema``: a file that is not JSON, or not of that shape, is one
    ConfigError that names it."""
    return check(schema, _load(Path(path)), str(path))


def read_config(path, settings: bool = True) -> dict:
    """config.json: its sections by ``ConfigFile``, and with ``settings`` its ``config`` by the
    run's own config dataclass (each field's type, range and choices)."""
    return checked_config(_load(Path(path)), path, settings)


def written_config(text: str, path) -> dict:
    """``read_config`` of the text just written to config.json at ``path``, from the text."""
    return checked_config(json.loads(text), path)


def checked_config(value, path, settings: bool = True) -> dict:
    """``read_config`` of config.json's parsed text ``value`` (the file at ``path``)."""
    if isinstance(value, dict) and "config" not in value:  # another tool's config.json
        raise ConfigError(one_line(f"{path}: not a run folder's config.json (it has no field "
                                   f"config)"))
    info = check(ConfigFile, value, str(path))
    if not settings:
        return info
    where = f"{path}: field config"
    if info.get("offline"):
        from gnc_brax.offline_config import OfflineConfig as cls  # lazy: jax
    else:
        from gnc_brax.config import TrainConfig as cls  # lazy: jax
    _settings_schema(cls)(info["config"], where)
    return info


@functools.lru_cache(maxsize=None)
def _settings_schema(cls):
    """A checker of a config dataclass's fields by their annotations (strict), then by the
    range and choices in their metadata; a name the dataclass lacks is refused."""
    from gnc_brax.agents.base import check_value  # lazy: jax
    fields = {f.name: f for f in dataclasses.fields(cls)}
    # A field whose default is None takes None, whatever its annotation says.
    adapters = {n: pydantic.TypeAdapter(Optional[f.type] if f.default is None else f.type)
                for n, f in fields.items()}

    def run(values: dict, where: str) -> None:
        for name, value in values.items():
            if name not in fields:
                raise ConfigError(one_line(f"{where}.{name}: no such setting in this version"))
            try:
                adapters[name].validate_python(value, strict=True)
                check_value(fields[name], value)
            except pydantic.ValidationError as e:
                msg = e.errors(include_url=False)[0]["msg"].lower()
                raise ConfigError(one_line(f"{where}.{name}: {msg}, got {value!r}")) from None
            except ConfigError as e:
                raise ConfigError(one_line(f"{where}.{name}: {e}")) from None
            except TypeError:  # a choice check on an unhashable value
                raise ConfigError(one_line(f"{where}.{name}: got {value!r}")) from None
    return run


def parse_metrics(text: str, where: str) -> list:
    """metrics.jsonl's records, each through ``MetricsLine``. A torn last line (a crash in
    mid-write, or a run still writing it) is left out; any other bad line is a ConfigError."""
    lines = [line for line in text.splitlines() if line.strip()]
    out = []
    for i, line in enumerate(lines):
        try:
            value = json.loads(line)
        except ValueError:
            if i == len(lines) - 1:
                break
            raise ConfigError(f"{where}: line {i + 1} is damaged (not JSON)") from None
        out.append(check(MetricsLine, value, f"{where}: line {i + 1}"))
    return out
