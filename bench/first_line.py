"""Seconds from launch to the first line, two checkouts side by side: ``train.py --help`` and
a tiny run's first line, interleaved, ``--repeats`` times each (this venv's Python for both).

    git worktree add /tmp/before HEAD~1
    python bench/first_line.py /tmp/before . --repeats 5

Issue 53 part 5 asks that hoisting imports to the top cost the user nothing: this is the check.
"""
import argparse
import statistics
import subprocess
import sys
import tempfile
import time

RUN = ["--env", "point_mass", "--num_envs", "4", "--num_timesteps", "4000", "--compile_cache", ""]


def first_line(tree: str, argv) -> tuple:
    start = time.perf_counter()
    p = subprocess.Popen([sys.executable, "train.py", *argv], cwd=tree, text=True,
                         stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    line = p.stdout.readline()
    elapsed = time.perf_counter() - start
    p.kill()
    p.wait()
    return elapsed, line.strip()


def main():
    p = argparse.ArgumentParser()
    p.add_argument("trees", nargs=2, help="two checkouts: before, after")
    p.add_argument("--repeats", type=int, default=5)
    args = p.parse_args()
    seconds = {(t, k): [] for t in args.trees for k in ("--help", "run")}
    for _ in range(args.repeats):
        for tree in args.trees:
            seconds[tree, "--help"].append(first_line(tree, ["--help"])[0])
            out = tempfile.mkdtemp(prefix="gnc_brax_first_line_")
            seconds[tree, "run"].append(first_line(tree, RUN + ["--out", out + "/run"])[0])
    for (tree, kind), values in seconds.items():
        print(f"{tree:<30} {kind:<7} median {statistics.median(values):.2f} s  "
              f"({', '.join(f'{v:.2f}' for v in values)})")


if __name__ == "__main__":
    main()
