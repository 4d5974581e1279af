"""The paper's claim (Fig. 2) judged on a handful of seeds, with tests that suit a handful.

Fig. 2 claims two things of GNC against each baseline: a higher return and a tighter spread
over seeds. With 5 seeds a difference of means or of spreads is often within chance, so each
half gets its own test from scipy.stats, at level ``ALPHA``:

* the return: Welch's t-test (``ttest_ind(equal_var=False)``: unequal variances, small n);
* the spread: the Brown-Forsythe test (``levene(center="median")``: robust to one bad seed).

Each half reads ``higher``/``lower`` (``tighter``/``wider``) when the test rejects equality and
``n.d.`` (not distinguishable) otherwise. The claim on a task is **held** when every baseline is
``higher`` and ``tighter``, **not held** when any baseline is ``lower`` or ``wider``, and **not
distinguishable at n seeds** otherwise. A diverged seed is scored, never dropped, before this.
"""
import math
from typing import Dict, Sequence

import numpy as np

ALPHA = 0.05
HELD, NOT_HELD, NOT_DISTINGUISHABLE = "held", "not held", "not distinguishable"


def _p(result) -> float:
    p = float(result.pvalue)
    return p if math.isfinite(p) else 1.0  # both samples constant: no evidence either way


def compare_pair(gnc: Sequence[float], baseline: Sequence[float]) -> Dict[str, object]:
    """Both halves of the claim for GNC's scores against one baseline's (one score a seed)."""
    from scipy import stats as sps
    g, b = np.asarray(gnc, np.float64), np.asarray(baseline, np.float64)
    if len(g) < 2 or len(b) < 2 or not (np.all(np.isfinite(g)) and np.all(np.isfinite(b))):
        return {"diff": float(np.mean(g) - np.mean(b)), "p_return": float("nan"),
                "return": "n.d.", "p_spread": float("nan"), "spread": "n.d."}
    if np.ptp(g) == 0 and np.ptp(b) == 0:  # no spread at all: the means are the whole story
        p_return = 1.0 if g[0] == b[0] else 0.0
    else:
        p_return = _p(sps.ttest_ind(g, b, equal_var=False))
    with np.errstate(invalid="ignore", divide="ignore"):  # both constant: p is NaN, read as 1
        p_spread = _p(sps.levene(g, b, center="median"))
    diff = float(np.mean(g) - np.mean(b))
    ret = "n.d." if p_return >= ALPHA or diff == 0 else ("higher" if diff > 0 else "lower")
    sg, sb = float(np.std(g, ddof=1)), float(np.std(b, ddof=1))
    spread = "n.d." if p_spread >= ALPHA or sg == sb else ("tighter" if sg < sb else "wider")
    return {"diff": diff, "p_return": p_return, "return": ret, "p_spread": p_spread,
            "spread": spread}


def judge(pairs: Dict[str, Dict[str, object]]) -> str:
    """The claim on one task from ``compare_pair`` against each baseline."""
    if not pairs:
        raise ValueError("no baseline to judge the claim against")
    if any(p["return"] == "lower" or p["spread"] == "wider" for p in pairs.values()):
        return NOT_HELD
    if all(p["return"] == "higher" and p["spread"] == "tighter" for p in pairs.values()):
        return HELD
    return NOT_DISTINGUISHABLE
