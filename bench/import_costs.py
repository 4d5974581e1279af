"""What each function-level import of our own modules would cost its module at the top: the
libraries (jax, mujoco, brax, ...) importing its target brings that the module does not already
load, measured by importing every module alone in a fresh process.

    python bench/import_costs.py            # lists any that would cost nothing (hoist them)
    python bench/import_costs.py --annotate # writes '# lazy: LIB' on each costly one without

Issue 53 part 5: imports at the top, unless a measured cost says otherwise; each lazy one says
why in one line (tests/test_layout.py checks that the words are there).
"""
import argparse
import ast
import json
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tests"))
from test_layout import lazy_imports, modules  # noqa: E402

LIBS = ("jax", "mujoco", "brax", "mujoco_playground", "warp", "scipy", "matplotlib", "h5py",
        "rliable", "onnx", "wandb", "tensorboardX", "pydantic", "flax", "optax", "orbax", "numpy")
PROBE = ("import importlib, json, sys; importlib.import_module(sys.argv[1]); "
         f"print(json.dumps([x for x in {LIBS!r} if x in sys.modules]))")


def loaded(module: str) -> set:
    out = subprocess.run([sys.executable, "-c", PROBE, module], cwd=ROOT, capture_output=True,
                         text=True, check=True)
    return set(json.loads(out.stdout.strip().splitlines()[-1]))


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--annotate", action="store_true")
    p.add_argument("--jobs", type=int, default=2)
    args = p.parse_args()
    found = dict(modules())
    with ThreadPoolExecutor(args.jobs) as pool:
        libs = dict(zip(found, pool.map(loaded, found)))
    free, edits = [], {}
    for module, path in found.items():
        for node, targets, line in lazy_imports(path, set(found)):
            cost = set().union(*(libs[t] for t in targets)) - libs[module]
            where = f"{path.relative_to(ROOT)}:{node.lineno}"
            if not cost:
                free.append(f"{where} {line.strip()}")
            elif "lazy" not in line:
                first = next(x for x in LIBS if x in cost)
                edits.setdefault(path, []).append((node.lineno, f"  # lazy: {first}"))
    for path, marks in edits.items():
        lines = path.read_text().split("\n")
        for lineno, mark in marks:
            lines[lineno - 1] = lines[lineno - 1].rstrip() + mark
        if args.annotate:
            path.write_text("\n".join(lines))
    print(f"{sum(map(len, edits.values()))} costly imports without their reason"
          + (" (annotated)" if args.annotate else ""))
    print(f"{len(free)} would cost nothing at the top:", *free, sep="\n  ")


if __name__ == "__main__":
    main()
