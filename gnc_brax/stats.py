"""Summaries over seeds: mean, std, 95% confidence intervals (Student's t), and plots."""
import math
from pathlib import Path
from typing import Dict, List, Sequence

import numpy as np

from gnc_brax.records import manifest

# Two-sided 95% quantiles of Student's t for 1..30 degrees of freedom; 1.96 beyond.
_T95 = [12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179,
        2.160, 2.145, 2.131, 2.120, 2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069, 2.064,
        2.060, 2.056, 2.052, 2.048, 2.045, 2.042]


def t95(dof: int) -> float:
    return _T95[dof - 1] if 1 <= dof <= len(_T95) else 1.96


def mean_ci(values: Sequence[float]) -> Dict[str, float]:
    """Mean, sample std and the half-width of the 95% CI of the mean over *all* values (NaN
    for one value). A missing or non-finite value is never dropped: it makes the statistics
    NaN, and ``nonfinite`` counts it (score a diverged run first, see ``run_score``)."""
    x = np.asarray([np.nan if v is None else v for v in values], np.float64)
    n, bad = len(x), int(np.sum(~np.isfinite(x)))
    if n == 0 or bad:
        return {"n": n, "nonfinite": bad, "mean": float("nan"), "std": float("nan"),
                "ci95": float("nan")}
    std = float(np.std(x, ddof=1)) if n > 1 else float("nan")
    ci = t95(n - 1) * std / math.sqrt(n) if n > 1 else float("nan")
    return {"n": n, "nonfinite": 0, "mean": float(np.mean(x)), "std": std, "ci95": ci}


def run_score(metrics: List[dict], key: str = "eval_return") -> float:
    """A run's score: its last evaluation. A diverged run's metrics stop at the epoch it
    diverged in, whose evaluation is of its last finite parameters (``loop.freeze_diverged``),
    so a diverged seed is scored as its last finite evaluation and stays in the statistics."""
    return metrics[-1][key] if metrics and metrics[-1].get(key) is not None else float("nan")


def padded_curve(metrics: List[dict], length: int, key: str = "eval_return") -> List[float]:
    """A run's curve over ``length`` evaluations; a diverged run's stays at its score. An
    evaluation that came out non-finite (metrics.jsonl's null: the env's physics blew up in an
    episode, say) is NaN: a gap in the curve and in its band, never a crash, never dropped."""
    ys = [float("nan") if m.get(key) is None else m[key] for m in metrics]
    return ys + [run_score(metrics, key)] * (length - len(ys))


def curve_band(curves: List[List[float]]):
    """Per-point mean and 95% CI half-width over seeds; curves of equal length."""
    arr = np.asarray(curves, np.float64)
    stats = [mean_ci(arr[:, i]) for i in range(arr.shape[1])]
    return np.array([s["mean"] for s in stats]), np.array([s["ci95"] for s in stats])


MIN_SEEDS_FOR_BAND = 3  # below, a 95% CI is wider than the data (t = 12.7 for 2 seeds)


def _limits(ax, values) -> None:
    """The y-axis spans the data (every seed's values), not the bands drawn around them."""
    flat = [np.nan if x is None else float(x) for run in values for x in np.atleast_1d(run)]
    v = np.asarray([x for x in flat if np.isfinite(x)], np.float64)
    if v.size:
        pad = 0.05 * (v.max() - v.min()) or 0.05 * max(abs(v.max()), 1.0)
        ax.set_ylim(v.min() - pad, v.max() + pad)


def spread_words(counts) -> str:
    """What a plot draws around its means, for its labels."""
    if min(counts) >= MIN_SEEDS_FOR_BAND:
        return "mean and 95% CI"
    if max(counts) == 1:
        return "one seed"
    return (f"mean and each seed of {max(counts)} (a 95% CI band needs "
            f"{MIN_SEEDS_FOR_BAND} seeds)")


def drawn(fig, ax, path) -> dict:
    """Saves and closes the figure; -> what it shows (for the tests): bands, lines, labels."""
    import matplotlib.pyplot as plt
    out = {"bands": len(ax.collections), "lines": len(ax.lines), "ylim": ax.get_ylim(),
           "ylabel": ax.get_ylabel(), "title": ax.get_title()}
    fig.tight_layout()
    manifest.enter(Path(path).parent, Path(path).name)
    fig.savefig(path)
    plt.close(fig)
    return out


def plot_curves(path, series: Dict[str, Dict[str, list]], title: str, xlabel="env steps",
                ylabel="eval return") -> dict:
    """``series[label] = {"x": [...], "runs": [[y per x] per seed]}``: the mean line, with a
    95% CI band from 3 seeds, else every seed's own thin line."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(7, 4.5), dpi=100)
    for label, s in series.items():
        mean, ci = curve_band(s["runs"])
        x = np.asarray(s["x"])
        line, = ax.plot(x, mean, label=label)
        if len(s["runs"]) >= MIN_SEEDS_FOR_BAND:
            ax.fill_between(x, mean - ci, mean + ci, alpha=0.2, color=line.get_color())
        elif len(s["runs"]) > 1:
            for run in s["runs"]:
                ax.plot(x, run, lw=0.7, alpha=0.5, color=line.get_color())
    _limits(ax, [run for s in series.values() for run in s["runs"]])
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(f"{title}: {spread_words([len(s['runs']) for s in series.values()])}")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    return drawn(fig, ax, path)


def plot_final_vs_param(path, name: str, groups: Dict[str, Dict[float, List[float]]],
                        title: str, quantity: str = "final eval return") -> dict:
    """Final scores (``groups[label][value]``: every seed's) against one swept value, one line
    per value of a second swept value: mean ± 95% CI from 3 seeds, else every seed's point."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(6, 4.5), dpi=100)
    counts = [len(v) for points in groups.values() for v in points.values()]
    for label, points in groups.items():
        xs = sorted(points)
        stats = [mean_ci(points[x]) for x in xs]
        means = np.array([st["mean"] for st in stats])
        if min(len(points[x]) for x in xs) >= MIN_SEEDS_FOR_BAND:
            ax.errorbar(xs, means, yerr=[st["ci95"] for st in stats], marker="o", capsize=4,
                        label=label or None)
        else:
            line, = ax.plot(xs, means, marker="o", label=label or None)
            for x in xs:
                ax.plot([x] * len(points[x]), points[x], ".", alpha=0.6,
                        color=line.get_color())
    _limits(ax, [v for points in groups.values() for vs in points.values() for v in vs])
    ax.set_xlabel(name)
    ax.set_ylabel(f"{quantity} ({spread_words(counts)})")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    if any(groups):
        ax.legend(fontsize=8)
    return drawn(fig, ax, path)
