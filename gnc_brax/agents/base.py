"""What every agent is: an ``Agent`` of pure functions, and its settings declared as dataclass
fields whose metadata carries the help, the range and which of the family's algorithms read it.

A family module (``sac``, ``td3``, ``td3_bc``, ``iql``, ``bcq``) defines

* ``ALGOS``: the algorithm names it serves, and ``ONLINE`` (online or offline);
* ``Settings``: static fields (they shape the program);
* ``Hyper``: a ``flax.struct`` dataclass of traced fields (a sweep vmaps them);
* ``DEFAULTS``: per-algorithm defaults over the fields' own;
* ``make(algo, config, obs_size, action_size) -> Agent``.

The trainers (``gnc_brax.loop``, ``gnc_brax.offline_loop``) drive an ``Agent`` and know no
algorithm by name.
"""
import dataclasses
import math
from typing import Any, Callable, Dict, NamedTuple, Optional, Tuple

import numpy as np

from gnc_brax.errors import ConfigError

class Range(NamedTuple):
    """A field's range: its test and the words of the error line; for a float, its bounds
    (``clip`` keeps a population-based training's moved value inside them)."""
    test: Callable[[Any], bool]
    words: str
    low: float = -math.inf
    high: float = math.inf
    low_open: bool = False
    high_open: bool = False

    def clip(self, value: float) -> float:
        """``value`` moved into the range, in float32 (the runs' precision): onto a closed
        bound, or the float32 next to an open one."""
        x = np.float32(value)
        low, high = np.float32(self.low), np.float32(self.high)
        inf = np.float32(np.inf)
        if self.low_open and x <= low:
            x = np.nextafter(low, inf)
        elif x < low:
            x = low
        if self.high_open and x >= high:
            x = np.nextafter(high, -inf)
        elif x > high:
            x = high
        return float(x)


POSITIVE = Range(lambda v: v > 0, "> 0", 0.0, low_open=True)
NON_NEGATIVE = Range(lambda v: v >= 0, ">= 0", 0.0)
FLOAT32_MAX = 3.4028234663852886e38
SEED = Range(lambda v: isinstance(v, int) and not isinstance(v, bool) and 0 <= v < 2 ** 32,
             "an integer in [0, 2^32)")
UNIT = Range(lambda v: 0 < v <= 1, "in (0, 1]", 0.0, 1.0, low_open=True)
DISCOUNT = Range(lambda v: 0 <= v < 1, "in [0, 1)", 0.0, 1.0, high_open=True)
OPEN_UNIT = Range(lambda v: 0 < v < 1, "in (0, 1)", 0.0, 1.0, low_open=True, high_open=True)
CLOSED_UNIT = Range(lambda v: 0 <= v <= 1, "in [0, 1]", 0.0, 1.0)
POSITIVE_INT = Range(lambda v: isinstance(v, int) and not isinstance(v, bool) and v > 0,
                     "a positive integer")
PERIOD = Range(lambda v: v >= 1 and v == int(v), "an integer >= 1")  # no float bounds: not moved


def setting(default, help: str, *, range=None, choices=None, algos=None):
    """A static field. ``algos``: the family's algorithms that read it (default: all)."""
    return dataclasses.field(default=default, metadata=dict(
        help=help, range=range, choices=choices, algos=algos))


def hyper(default: float, help: str, range=NON_NEGATIVE, algos=None, initial_with=None):
    """A traced field: a float32 scalar in the program (a run axis in a sweep).
    ``initial_with``: the setting under which it is only the initial value of a learned one
    (``--pbt`` can't move it then)."""
    return dataclasses.field(default=default, metadata=dict(help=help, range=range,
                                                            algos=algos,
                                                            initial_with=initial_with))


def readers(f: dataclasses.Field, family_algos) -> Tuple[str, ...]:
    return tuple(f.metadata.get("algos") or family_algos)


def check_value(f: dataclasses.Field, value) -> None:
    """One line for a value out of the field's range or choices."""
    if value is None:
        return
    if f.metadata.get("choices") and value not in f.metadata["choices"]:
        raise ConfigError(f"--{f.name} must be one of {', '.join(f.metadata['choices'])}, "
                          f"got {value!r}")
    if isinstance(value, float) and math.isfinite(value) and abs(value) > FLOAT32_MAX:
        raise ConfigError(f"--{f.name} {value!r} overflows float32, the precision training "
                          f"computes in (largest {FLOAT32_MAX:.3g})")
    span = f.metadata.get("range")
    if span is None:
        return
    if isinstance(value, float) and not math.isfinite(value):
        raise ConfigError(f"--{f.name} must be a finite number, got {value!r}")
    if not span[0](value):
        raise ConfigError(f"--{f.name} must be {span[1]}, got {value!r}")


class Critics(NamedTuple):
    """What ``gnc_brax.mechanism`` reads of an online agent, all pure functions."""
    value: Callable  # (state, obs, action) -> q[B]: the critics' estimate, min_i Q_i
    actor_q: Callable  # (state, obs, action) -> q[B]: the critic the actor ascends
    policy: Callable  # (state, hyper, obs, key) -> (action, log_prob[B]): the critics' policy
    alpha: Callable  # (state, hyper) -> the soft return's temperature (0: deterministic)


@dataclasses.dataclass(frozen=True)
class Agent:
    """An algorithm as pure, jittable functions over its own state (a pytree: networks, targets,
    optimizer states; nothing it does not read)."""
    init: Callable  # (key, hyper) -> state
    update: Callable  # (state, hyper, batch, key, step) -> (state, metrics, (losses, gradients))
    act: Callable  # (state, hyper, obs[B, S], key) -> the evaluation's action [B, A]
    health: Tuple[Tuple[str, ...], Tuple[str, ...]]  # names of update's losses, gradients
    explore: Optional[Callable] = None  # (state, hyper, obs, key) -> behaviour action (online)
    report: Callable = lambda state, hyper: {}  # epoch metrics read off the state
    diagnostics: Optional[Callable] = None  # (state, obs, action) -> metrics on a batch
    saved: Callable = lambda state: state  # what params.msgpack keeps of the state
    critics: Optional[Critics] = None  # online agents: what the mechanism metrics read
    extra: Dict[str, Any] = dataclasses.field(default_factory=dict)  # for tests and tools
