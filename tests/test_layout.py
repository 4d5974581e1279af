"""The shape of the code (issue 13): no import cycle among our modules, layers that read top-down
(issue 53), no module over about a page-and-a-half (400 lines), and no branch on an algorithm's
name outside the agents."""
import ast
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("gnc_brax", "envs")


def modules():
    for package in PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            parts = path.relative_to(ROOT).with_suffix("").parts
            yield ".".join(parts[:-1] if parts[-1] == "__init__" else parts), path


def imports(path: Path, known, inside_functions: bool = False) -> set:
    """Our modules that ``path`` imports at module level, and with ``inside_functions`` those a
    function imports too (later, but the structure all the same)."""
    out = set()
    tree = ast.parse(path.read_text())
    for node in ast.walk(tree) if inside_functions else tree.body:
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            out.add(node.module)
            out.update(f"{node.module}.{a.name}" for a in node.names)
        elif isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
    return out & known


@pytest.mark.parametrize("inside_functions", [False, True])
def test_no_import_cycle(inside_functions):
    """Issue 41 part 3: none through a function's import either (api <-> export was one)."""
    found = dict(modules())
    graph = {name: imports(path, set(found), inside_functions) - {name}
             for name, path in found.items()}
    # A package importing its own submodules (a registry) is no cycle: drop parent -> child.
    graph = {m: {d for d in deps if not d.startswith(m + ".")} for m, deps in graph.items()}
    assert_acyclic(graph, "import cycle")


def assert_acyclic(graph: dict, what: str) -> None:
    """Depth first over ``graph`` (node -> nodes it imports); a cycle fails, named in order."""
    done, path = set(), []

    def visit(m):
        assert m not in path, f"{what}: " + " -> ".join(path[path.index(m):] + [m])
        if m in done:
            return
        path.append(m)
        for d in sorted(graph.get(m, ())):
            visit(d)
        path.pop()
        done.add(m)

    for m in sorted(graph):
        visit(m)


def box(module: str) -> str:
    """The room a module sits in, as a reader of the tree sees it: a sub-package of
    ``gnc_brax`` (``gnc_brax.records``) or one top-level module (``gnc_brax.loop``)."""
    parts = module.split(".")
    return ".".join(parts[:2])


def test_no_cycle_between_folders():
    """Issue 53: drawn folder by folder (each sub-package one box), no two boxes import each
    other, through a function's imports too: inspection/ -> export -> api -> inspection/ was one
    while no module-level cycle showed it."""
    found = dict(modules())
    graph = {}
    for name, path in found.items():
        if name.startswith("gnc_brax"):
            graph.setdefault(box(name), set()).update(
                box(d) for d in imported_modules(path, set(found))
                if d.startswith("gnc_brax") and box(d) != box(name))
    assert_acyclic(graph, "folders in a cycle")


# Issue 53 part 4, lowest first: a module imports only from its own layer and those below it,
# through a function's imports too. A new module must be placed here (the first pattern that
# matches it); ARCHITECTURE.md draws the same layers.
LAYERS = (
    ("maths", ("gnc_brax.errors", "gnc_brax.types", "gnc_brax.gnc", "gnc_brax.networks",
               "gnc_brax.updates", "gnc_brax.normalizer", "gnc_brax.verdict", "gnc_brax.launch",
               "gnc_brax.brax_names", "gnc_brax.compile_cache", "envs.quiet")),
    ("agents", ("gnc_brax.agents",)),
    ("envs and the compiled loop", ("envs", "gnc_brax.config", "gnc_brax.replay",
                                    "gnc_brax.acting", "gnc_brax.mechanism", "gnc_brax.loop",
                                    "gnc_brax.pbt", "gnc_brax.offline_config",
                                    "gnc_brax.offline_loop", "gnc_brax.distributed",
                                    "gnc_brax.epoch_progress")),
    ("records", ("gnc_brax.records", "gnc_brax.logs")),
    ("run kinds and console", ("gnc_brax.run", "gnc_brax.sweeps", "gnc_brax.axes",
                               "gnc_brax.summary", "gnc_brax.stats", "gnc_brax.pbt_report",
                               "gnc_brax.offline.collect")),
    ("entry points", ("gnc_brax",)),
)


def layer_of(module: str) -> int:
    for i, (_, patterns) in enumerate(LAYERS):
        for p in patterns:
            exact = p.endswith("$")
            p = p.rstrip("$")
            if module == p or (not exact and module.startswith(p + ".")):
                return i
    raise AssertionError(f"{module} is in no layer of tests/test_layout.py's LAYERS")


def imported_modules(path: Path, known) -> set:
    """Our modules ``path`` imports anywhere in it: ``from P import m`` is ``P.m`` where that is a
    module (not the package P: importing a submodule runs P's __init__, which imports nothing
    of ours that sits higher, checked by the same test), else ``P``."""
    return set().union(*(targets(n, known) for n in ast.walk(ast.parse(path.read_text()))))


def targets(node, known) -> set:
    """Our modules one import statement imports (none for another node)."""
    if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
        return {f"{node.module}.{a.name}" if f"{node.module}.{a.name}" in known else node.module
                for a in node.names} & known
    if isinstance(node, ast.Import):
        return {a.name for a in node.names} & known
    return set()


def test_no_import_runs_back_up_a_layer():
    found = dict(modules())
    up = [f"{m} ({LAYERS[layer_of(m)][0]}) imports {d} ({LAYERS[layer_of(d)][0]})"
          for m, path in sorted(found.items())
          for d in sorted(imported_modules(path, set(found)) - {m})
          if layer_of(d) > layer_of(m)]
    assert not up, up


def lazy_imports(path: Path, known):
    """(node, our modules it imports, its first line) of each import of ours inside a function
    (or under ``if __name__ == "__main__"``, which runs once, at the end)."""
    tree = ast.parse(path.read_text())
    lines = path.read_text().split("\n")
    at_top = set(map(id, tree.body))
    main = [n for n in tree.body if isinstance(n, ast.If) and "__main__" in ast.unparse(n.test)]
    in_main = {id(x) for n in main for x in ast.walk(n)}
    for node in ast.walk(tree):
        ours = set() if id(node) in at_top or id(node) in in_main else targets(node, known)
        if ours:
            yield node, ours, lines[node.lineno - 1]


def test_every_import_left_in_a_function_says_why():
    """Issue 53 part 5: imports sit at the top unless importing them costs (jax, mujoco, ...);
    each one kept in a function says what it would load, "# lazy: jax" (measured by
    ``bench/import_costs.py``, which also lists any that would cost nothing)."""
    found = dict(modules())
    silent = [f"{p.relative_to(ROOT)}:{node.lineno}" for _, p in found.items()
              for node, _, line in lazy_imports(p, set(found)) if "lazy" not in line]
    assert not silent, silent


def test_no_module_is_over_400_lines():
    long = {str(p.relative_to(ROOT)): n for _, p in modules()
            if (n := len(p.read_text().splitlines())) > 400}
    assert not long, long


def test_no_function_is_over_80_lines():
    """Issue 53: a function a reader can hold (its docstring counted)."""
    long = [f"{p.relative_to(ROOT)}:{n.lineno} {n.name} ({n.end_lineno - n.lineno + 1} lines)"
            for _, p in modules() for n in ast.walk(ast.parse(p.read_text()))
            if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef))
            and n.end_lineno - n.lineno + 1 > 80]
    assert not long, long


def test_no_branch_on_an_algorithm_name_outside_the_agents():
    from gnc_brax import agents
    names = "|".join(re.escape(a) for a in agents.REGISTRY)
    branch = re.compile(rf"""(==|!=|\bin)\s*\(?\s*["']({names})["']|["']({names})["']\s*(==|!=)""")
    hits = [f"{p.relative_to(ROOT)}:{i}: {line.strip()}" for name, p in modules()
            if not name.startswith("gnc_brax.agents")
            for i, line in enumerate(p.read_text().splitlines(), 1) if branch.search(line)]
    assert not hits, hits
