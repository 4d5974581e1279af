"""Summaries over seeds: mean, std, 95% confidence intervals (Student's t), and plots."""
import math
from typing import Dict, List, Sequence

import numpy as np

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
    """A run's curve over ``length`` evaluations; a diverged run's stays at its score."""
    ys = [m[key] for m in metrics]
    return ys + [run_score(metrics, key)] * (length - len(ys))


def curve_band(curves: List[List[float]]):
    """Per-point mean and 95% CI half-width over seeds; curves of equal length."""
    arr = np.asarray(curves, np.float64)
    stats = [mean_ci(arr[:, i]) for i in range(arr.shape[1])]
    return np.array([s["mean"] for s in stats]), np.array([s["ci95"] for s in stats])


def plot_curves(path, series: Dict[str, Dict[str, list]], title: str, xlabel="env steps",
                ylabel="eval return") -> None:
    """``series[label] = {"x": [...], "runs": [[y per x] per seed]}``: mean line, CI band."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(7, 4.5), dpi=100)
    for label, s in series.items():
        mean, ci = curve_band(s["runs"])
        x = np.asarray(s["x"])
        ax.plot(x, mean, label=label)
        if len(s["runs"]) > 1:
            ax.fill_between(x, mean - ci, mean + ci, alpha=0.2)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def plot_final_vs_param(path, name: str, groups: Dict[str, Dict[float, Dict[str, float]]],
                        title: str, ylabel: str = "final eval return (mean ± 95% CI)") -> None:
    """Final return against one swept value; one line per value of a second swept value."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(6, 4.5), dpi=100)
    for label, points in groups.items():
        xs = sorted(points)
        means = np.array([points[x]["mean"] for x in xs])
        ci = np.nan_to_num(np.array([points[x]["ci95"] for x in xs]))
        ax.errorbar(xs, means, yerr=ci, marker="o", capsize=4, label=label or None)
    ax.set_xlabel(name)
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    if any(groups):
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
