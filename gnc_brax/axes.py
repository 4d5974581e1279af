"""A sweep's axes: ``--sweep beta=0,0.1`` (or ``gnc_brax.sweep``'s lists) checked into
(name, values) pairs, and the runs they and the seeds make, each named by its exact values."""
import dataclasses
import itertools
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np

from gnc_brax.config import ConfigError, TrainConfig, check_read, default_hyper, validate_hyper
from gnc_brax.records.members import RunSpec


def sweep_pairs(items: Sequence[str]) -> List[Tuple[str, List[str]]]:
    """``["beta=0,0.1"]`` -> ``[("beta", ["0", "0.1"])]``: --sweep's text split, not checked."""
    pairs = []
    for item in items:
        name, sep, values = item.partition("=")
        if not sep or not values.strip():
            raise ConfigError(f"--sweep {item!r}: write NAME=V1,V2,... (e.g. beta=0,0.05,0.1)")
        pairs.append((name.strip().lstrip("-"), values.split(",")))
    return pairs


def parse_axes(items: Sequence[str], algo: str, config_cls=TrainConfig,
               settings: Optional[dict] = None) -> List[Tuple[str, List[float]]]:
    """``["beta=0,0.1", "alpha=0.1,0.2"]`` -> ``[("beta", [0, .1]), ("alpha", [.1, .2])]``."""
    return checked_axes(sweep_pairs(items), algo, config_cls, settings)


def checked_axes(pairs, algo: str, config_cls=TrainConfig,
                 settings: Optional[dict] = None) -> List[Tuple[str, List[float]]]:
    """(name, values) pairs, each value a number or its text -> the sweep's axes; only traced
    hyperparameters that ``algo`` reads with ``settings`` (the run's config)."""
    static = {f.name for f in dataclasses.fields(config_cls)}
    sweepable = ", ".join(default_hyper(algo))
    axes, seen = [], set()
    for name, values in pairs:
        if name in static:
            raise ConfigError(
                f"--sweep {name}: can't be swept, it is static (it fixes array shapes or the "
                f"program, which all runs of a sweep share); sweepable: {sweepable}")
        check_read(config_cls, algo, [name], settings or {})
        if name not in default_hyper(algo):
            raise ConfigError(f"--sweep {name}: unknown hyperparameter; sweepable: {sweepable}")
        if name in seen:
            raise ConfigError(f"--sweep {name} given twice")
        seen.add(name)
        parsed = []
        for given in values:
            try:
                if isinstance(given, bool):  # float(True) is 1.0: a slip, not a value
                    raise ValueError
                value = float(given)
            except (TypeError, ValueError):
                raise ConfigError(f"--sweep {name}: not a number: {given!r}") from None
            validate_hyper(algo, {name: value})
            twin = [v for v in parsed if np.float32(v) == np.float32(value)]
            if twin:
                same = "the same value" if twin[0] == value else \
                    "the same value in float32, the precision runs use"
                raise ConfigError(f"--sweep {name}: {twin[0]!r} and {value!r} are {same}; "
                                  f"each value once")
            parsed.append(value)
        axes.append((name, parsed))
    return axes


def exact_text(value: float) -> str:
    """'0.1', '1e+09', '0.1000001': short where that reads back as the value, else repr (which
    always does), so that two values never share a run name."""
    short = f"{value:g}"
    return short if float(short) == value else repr(float(value))


def expand(axes, num_seeds: int, first_seed: int, base_hyper: Dict[str, float]) -> List[RunSpec]:
    names = [name for name, _ in axes]
    runs = []
    for values in itertools.product(*[v for _, v in axes]):
        swept = dict(zip(names, values))
        for seed in range(first_seed, first_seed + num_seeds):
            label = "_".join(f"{k}={exact_text(v)}" for k, v in swept.items())
            name = f"{label}_seed={seed}" if label else f"seed={seed}"
            runs.append(RunSpec(name, seed, {**base_hyper, **swept}, swept))
    return runs
