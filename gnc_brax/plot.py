"""Learning curves of runs: ``python -m gnc_brax.plot RUN_DIR... [--out curves.png]``.

Two panels: evaluation return against env steps and against wall-clock time, one line per run,
with a band of ± the std over that evaluation's episodes. A sweep folder stands for all of its
runs. Bad input is one line on stderr and exit code 2.
"""
import argparse
import dataclasses
import math
import sys
from pathlib import Path
from typing import List, Optional

import numpy as np

from gnc_brax.records import manifest, runlog
from gnc_brax.errors import one_line

FIGSIZE = (12.0, 4.5)  # inches; at DPI the PNG is 1200 x 450 pixels
DPI = 100


class PlotError(Exception):
    pass


class _Parser(argparse.ArgumentParser):
    def error(self, message):
        raise PlotError(message)


@dataclasses.dataclass(frozen=True)
class Curve:
    label: str
    env_steps: np.ndarray
    wall_s: np.ndarray
    ret: np.ndarray
    std: np.ndarray  # over the evaluation's episodes (not over seeds)


def _number(value) -> float:
    return float(value) if isinstance(value, (int, float)) else math.nan  # null: not finite


def run_folders(path: Path) -> List[Path]:
    """A run folder itself, or every run of a sweep folder."""
    if not path.is_dir():
        raise PlotError(f"no such run folder: {path}")
    if (path / runlog.METRICS).exists():
        return [path]
    runs = sorted(p for p in (path / "runs").glob("*") if (p / runlog.METRICS).exists())
    if not runs:
        raise PlotError(f"{path} has no {runlog.METRICS}: not a run or sweep folder, or no "
                        f"evaluation yet")
    return runs


def read_curve(run_dir: Path, label: str) -> Curve:
    try:
        records = runlog.read_metrics(run_dir)
    except (OSError, ValueError) as e:
        raise PlotError(f"{run_dir / runlog.METRICS} is corrupt ({type(e).__name__}: {e})")
    if not records:
        raise PlotError(f"{run_dir / runlog.METRICS} has no evaluations yet")
    try:
        column = lambda name: np.array([_number(r.get(name)) for r in records])
        return Curve(label=label, env_steps=column("env_steps"), wall_s=column("wall_s"),
                     ret=column("eval_return"), std=column("eval_return_std"))
    except AttributeError:  # a line that is not a JSON object
        raise PlotError(f"{run_dir / runlog.METRICS} is not a metrics file")


def labels_for(folders: List[Path]) -> List[str]:
    """Folder names, with as many parent folders as it takes to tell them apart."""
    for depth in range(1, 6):
        labels = ["/".join(f.resolve().parts[-depth:]) for f in folders]
        if len(set(labels)) == len(labels):
            return labels
    return [str(f) for f in folders]


def _time_axis(seconds: np.ndarray):
    longest = np.nanmax(seconds) if np.isfinite(seconds).any() else 0.0
    for unit, size in (("h", 3600.0), ("min", 60.0)):
        if longest >= 3 * size:
            return seconds / size, unit
    return seconds, "s"


def plot(curves: List[Curve], out: Path, title: str = "") -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, (by_steps, by_time) = plt.subplots(1, 2, figsize=FIGSIZE, dpi=DPI, sharey=True)
    _, unit = _time_axis(np.concatenate([c.wall_s for c in curves]))
    scale = {"h": 3600.0, "min": 60.0, "s": 1.0}[unit]
    for curve in curves:
        for ax, x in ((by_steps, curve.env_steps), (by_time, curve.wall_s / scale)):
            line, = ax.plot(x, curve.ret, marker="o", markersize=3, label=curve.label)
            ax.fill_between(x, curve.ret - curve.std, curve.ret + curve.std,
                            color=line.get_color(), alpha=0.15, linewidth=0)
    by_steps.set_xlabel("env steps")
    by_time.set_xlabel(f"wall-clock time from the start of the run, compile included ({unit})")
    by_steps.set_ylabel("eval return (± std over episodes)")
    for ax in (by_steps, by_time):
        ax.set_xlim(left=0)
        ax.grid(alpha=0.3)
    by_steps.legend(fontsize=8)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    manifest.enter(Path(out).parent, Path(out).name)
    fig.savefig(out)  # no bbox_inches="tight": the PNG keeps FIGSIZE * DPI pixels
    plt.close(fig)


def check_replaceable(out: Path, given: bool) -> None:
    """A file at ``out`` is replaced only where it is ours: named by its folder's manifest, or
    named by the user (``given``) in a folder of no manifest (not a run's)."""
    if not out.exists() or manifest.names(out.parent, out.name):
        return
    if manifest.kept(out.parent) or not given:
        raise PlotError(f"{out} exists and gnc_brax did not write it; nothing of yours is "
                        f"replaced: move it, or name another file with --out")


def _title(folders: List[Path]) -> str:
    envs = []
    for folder in folders:
        try:
            env = runlog.read_config(folder)["config"]["env"]
        except (OSError, ValueError, KeyError):  # ConfigError included: a title only
            continue
        if env not in envs:
            envs.append(env)
    return ", ".join(envs)


def main(argv: Optional[List[str]] = None) -> int:
    parser = _Parser(prog="python -m gnc_brax.plot", description=__doc__.splitlines()[0],
                     allow_abbrev=False)
    parser.add_argument("runs", nargs="+", metavar="RUN_DIR",
                        help="run folders, or sweep folders (all their runs)")
    parser.add_argument("--out", default=None,
                        help="PNG to write [default: RUN_DIR/curves.png for one run, else "
                             "curves.png here]")
    try:
        args = parser.parse_args(argv)
        folders = [run for path in args.runs for run in run_folders(Path(path))]
        out = Path(args.out) if args.out else (
            folders[0] / "curves.png" if len(folders) == 1 else Path("curves.png"))
        if out.suffix.lower() != ".png":
            raise PlotError(f"--out writes PNG: give a path ending in .png, got {out}")
        if not out.parent.is_dir():
            raise PlotError(f"--out {out}: no such folder {out.parent}")
        check_replaceable(out, given=args.out is not None)
        curves = [read_curve(f, label) for f, label in zip(folders, labels_for(folders))]
        try:
            plot(curves, out, title=_title(folders))
        except OSError as e:  # a read-only folder, a full disk
            raise PlotError(f"--out {out}: can't write it ({e.strerror or type(e).__name__})")
    except PlotError as e:
        print(f"{parser.prog}: error: {one_line(e)}", file=sys.stderr)
        return 2
    print(f"wrote {out} ({len(curves)} run{'s' if len(curves) > 1 else ''})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
