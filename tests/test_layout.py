"""The shape of the code (issue 13): no import cycle among our modules, no module over about a
page-and-a-half (400 lines), and no branch on an algorithm's name outside the agents."""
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
    done, path = set(), []

    def visit(m):
        assert m not in path, "import cycle: " + " -> ".join(path[path.index(m):] + [m])
        if m in done:
            return
        path.append(m)
        for d in sorted(graph[m]):
            visit(d)
        path.pop()
        done.add(m)

    for m in sorted(graph):
        visit(m)


def test_no_module_is_over_400_lines():
    long = {str(p.relative_to(ROOT)): n for _, p in modules()
            if (n := len(p.read_text().splitlines())) > 400}
    assert not long, long


def test_no_branch_on_an_algorithm_name_outside_the_agents():
    from gnc_brax import agents
    names = "|".join(re.escape(a) for a in agents.REGISTRY)
    branch = re.compile(rf"""(==|!=|\bin)\s*\(?\s*["']({names})["']|["']({names})["']\s*(==|!=)""")
    hits = [f"{p.relative_to(ROOT)}:{i}: {line.strip()}" for name, p in modules()
            if not name.startswith("gnc_brax.agents")
            for i, line in enumerate(p.read_text().splitlines(), 1) if branch.search(line)]
    assert not hits, hits
