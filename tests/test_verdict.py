"""The claim's tests at 5 seeds: p-values against the textbook formulas, and the verdict's
three outcomes on scores built to give each."""
import math

import numpy as np
import pytest
from scipy import stats as sps

from gnc_brax import compare, verdict


def welch_p(a, b):
    """Welch's t-test written from its formula (Welch-Satterthwaite degrees of freedom)."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    va, vb = a.var(ddof=1) / len(a), b.var(ddof=1) / len(b)
    t = (a.mean() - b.mean()) / math.sqrt(va + vb)
    dof = (va + vb) ** 2 / (va ** 2 / (len(a) - 1) + vb ** 2 / (len(b) - 1))
    return 2 * sps.t.sf(abs(t), dof)


def brown_forsythe_p(a, b):
    """One-way ANOVA on the absolute deviations from each group's median, written out."""
    z = [np.abs(np.asarray(x, float) - np.median(x)) for x in (a, b)]
    n, grand = sum(len(x) for x in z), np.mean(np.concatenate(z))
    between = sum(len(x) * (x.mean() - grand) ** 2 for x in z) / (2 - 1)
    within = sum(((x - x.mean()) ** 2).sum() for x in z) / (n - 2)
    return sps.f.sf(between / within, 2 - 1, n - 2)


RNG = np.random.default_rng(0)
CASES = [(RNG.normal(50, 2, 5), RNG.normal(40, 10, 5)) for _ in range(4)] + [
    ([10, 11, 10.5, 9, 12], [5, 9, 2, 30, 1]), ([1, 2, 3, 4, 5], [1.5, 2.5, 3.5, 4.5, 9])]


@pytest.mark.parametrize("gnc, base", CASES)
def test_p_values_are_welchs_and_brown_forsythes(gnc, base):
    pair = verdict.compare_pair(gnc, base)
    np.testing.assert_allclose(pair["p_return"], welch_p(gnc, base), rtol=1e-9)
    np.testing.assert_allclose(pair["p_spread"], brown_forsythe_p(gnc, base), rtol=1e-9)
    np.testing.assert_allclose(pair["diff"], np.mean(gnc) - np.mean(base))


TIGHT_HIGH = [100.0, 101.0, 99.5, 100.5, 100.2]
WIDE_LOW = [20.0, 60.0, 5.0, 80.0, 40.0]


def test_each_outcome():
    held = verdict.compare_pair(TIGHT_HIGH, WIDE_LOW)
    assert (held["return"], held["spread"]) == ("higher", "tighter")
    assert verdict.judge({"sac": held}) == verdict.HELD
    lower = verdict.compare_pair([1.0, 1.5, 1.2, 0.9, 1.1], TIGHT_HIGH)
    assert lower["return"] == "lower"
    assert verdict.judge({"sac": held, "td3": lower}) == verdict.NOT_HELD
    wider = verdict.compare_pair(WIDE_LOW, [40.0, 40.5, 39.8, 40.2, 40.1])
    assert (wider["return"], wider["spread"]) == ("n.d.", "wider")
    assert verdict.judge({"sac": wider}) == verdict.NOT_HELD
    overlap = verdict.compare_pair([50, 52, 49, 51, 50.5], [49.5, 51, 50, 52, 48])
    assert (overlap["return"], overlap["spread"]) == ("n.d.", "n.d.")
    assert verdict.judge({"sac": held, "td3": overlap}) == verdict.NOT_DISTINGUISHABLE


def test_constant_scores_and_too_few_seeds():
    same = verdict.compare_pair([50.0] * 5, [50.0] * 5)
    assert (same["return"], same["spread"]) == ("n.d.", "n.d.")
    apart = verdict.compare_pair([60.0] * 5, [50.0] * 5)
    assert apart["return"] == "higher"
    assert verdict.compare_pair([60.0], [50.0, 51.0])["return"] == "n.d."


def test_the_comparison_states_the_verdict():
    def rows(gnc, sac):
        return {"gnc": {"claimed": True, "final": gnc}, "sac": {"claimed": False, "final": sac}}
    assert "claim **held** at 5 seeds" in compare.claim(rows(TIGHT_HIGH, WIDE_LOW))
    said = compare.claim(rows([1.0, 1.5, 1.2, 0.9, 1.1], TIGHT_HIGH))
    assert "claim **not held**" in said and "return lower than sac" in said
    said = compare.claim(rows(WIDE_LOW, [40.0, 40.5, 39.8, 40.2, 40.1]))
    assert "spread wider than sac" in said and "return lower" not in said
    assert "not distinguishable at 5 seeds" in compare.claim(
        rows([50, 52, 49, 51, 50.5], [49.5, 51, 50, 52, 48]))
    assert "not checked" in compare.claim({"sac": {"claimed": False, "final": [1, 2]}})
