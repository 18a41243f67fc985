"""The project's import graph, read from the source with ``ast`` (nothing is imported): no
import cycle, no library module importing a command module, and imports flowing one way,
analysis -> models -> collector (docs/ARCHITECTURE.md).

Every import statement counts, wherever it is: at the top, inside a function (a lazy import
still makes the two files depend on each other), under ``if TYPE_CHECKING:`` or in a
``try``. ``from x import y`` is an import of the module ``x.y`` when there is one, else of
``x``. A script in benchmarks/ imports its siblings by their bare names (its folder is first
on ``sys.path``). Imports by a string at run time (the command table's ``"module:function"``)
are not statements and are not followed.
"""

from __future__ import annotations

import ast
import functools
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("collector", "models", "analysis", "invaders", "benchmarks")
#: The layers, bottom first: a module imports only from its own layer or those below it.
#: invaders/ (the command table) and benchmarks/ sit above all three.
LAYERS = {"collector": 0, "models": 1, "analysis": 2, "invaders": 3, "benchmarks": 3}
LIBRARIES = ("collector", "models", "analysis")


@dataclass(frozen=True)
class Edge:
    source: str  # importing module
    target: str  # imported module
    where: str  # file:line of the import statement


def module_name(path: Path, root: Path = ROOT) -> str:
    parts = list(path.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def project_modules() -> dict[str, Path]:
    modules = {}
    for package in PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            modules[module_name(path)] = path
    return modules


def resolve(name: str, modules: dict[str, Path]) -> str | None:
    """The project module that importing ``name`` runs last: ``name`` itself, or the longest
    prefix of it that is one (``import a.b.c`` where ``c`` is a function's name); None
    outside the project."""
    parts = name.split(".")
    for n in range(len(parts), 0, -1):
        candidate = ".".join(parts[:n])
        if candidate in modules:
            return candidate
    return None


def statements(body: list[ast.stmt]) -> Iterator[ast.stmt]:
    """Every statement, at any depth (in functions, classes, ifs, loops, withs, trys and
    matches); expressions are not entered, since an import is a statement."""
    for node in body:
        yield node
        for field in ("body", "orelse", "finalbody"):
            inner = getattr(node, field, None)
            if isinstance(inner, list):
                yield from statements(inner)
        for part in [*getattr(node, "handlers", ()), *getattr(node, "cases", ())]:
            yield from statements(part.body)


def imports_of(module: str, path: Path, modules: dict[str, Path], root: Path = ROOT) -> list[Edge]:
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    is_package = path.name == "__init__.py"
    package = module if is_package else module.rpartition(".")[0]
    script_dir = module.startswith("benchmarks.") and not is_package
    edges = []

    def absolute(name: str) -> str:
        # A benchmark script's bare import of a sibling (its folder leads sys.path).
        top = name.split(".")[0]
        if script_dir and top not in PACKAGES and f"benchmarks.{top}" in modules:
            return f"benchmarks.{name}"
        return name

    def add(name: str, node: ast.stmt) -> None:
        target = resolve(name, modules)
        if target is not None and target != module:
            where = f"{path.relative_to(root)}:{node.lineno}"
            edges.append(Edge(module, target, where))

    for node in statements(tree.body):
        if isinstance(node, ast.Import):
            for alias in node.names:
                add(absolute(alias.name), node)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base_parts = package.split(".")
                base_parts = base_parts[: len(base_parts) - (node.level - 1)]
                base = ".".join(base_parts + ([node.module] if node.module else []))
            else:
                base = absolute(node.module)
            for alias in node.names:
                submodule = f"{base}.{alias.name}"
                add(submodule if submodule in modules else base, node)
    return edges


@functools.cache
def import_graph() -> tuple[dict[str, Path], list[Edge]]:
    modules = project_modules()
    edges = {e: None for m, p in modules.items() for e in imports_of(m, p, modules)}
    return modules, list(edges)  # each statement's edge once, in order


def strongly_connected(nodes, edges: list[Edge]) -> list[list[str]]:
    """Tarjan's strongly connected components of more than one module, each sorted."""
    graph: dict[str, set[str]] = {n: set() for n in nodes}
    for e in edges:
        graph[e.source].add(e.target)
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found = []
    counter = 0
    for root in sorted(graph):
        if root in index:
            continue
        # iterative depth-first search: (node, its remaining successors)
        work = [(root, iter(sorted(graph[root])))]
        index[root] = low[root] = counter
        counter += 1
        stack.append(root)
        on_stack.add(root)
        while work:
            node, successors = work[-1]
            advanced = False
            for succ in successors:
                if succ not in index:
                    index[succ] = low[succ] = counter
                    counter += 1
                    stack.append(succ)
                    on_stack.add(succ)
                    work.append((succ, iter(sorted(graph[succ]))))
                    advanced = True
                    break
                if succ in on_stack:
                    low[node] = min(low[node], index[succ])
            if advanced:
                continue
            work.pop()
            if work:
                parent = work[-1][0]
                low[parent] = min(low[parent], low[node])
            if low[node] == index[node]:
                component = []
                while True:
                    member = stack.pop()
                    on_stack.discard(member)
                    component.append(member)
                    if member == node:
                        break
                if len(component) > 1:
                    found.append(sorted(component))
    return sorted(found)


def a_cycle(component: list[str], edges: list[Edge]) -> list[Edge]:
    """One cycle through a component's first module, edge by edge (shortest, by BFS)."""
    members = set(component)
    out: dict[str, list[Edge]] = {}
    for e in edges:
        if e.source in members and e.target in members:
            out.setdefault(e.source, []).append(e)
    start = component[0]
    paths = {start: []}
    frontier = [start]
    while frontier:
        following = []
        for node in frontier:
            for e in out.get(node, []):
                if e.target == start:
                    return paths[node] + [e]
                if e.target not in paths:
                    paths[e.target] = paths[node] + [e]
                    following.append(e.target)
        frontier = following
    raise AssertionError(f"no cycle through {start}")  # a component always has one


def describe(cycle: list[Edge]) -> str:
    steps = [cycle[0].source] + [f"-> {e.target} ({e.where})" for e in cycle]
    return " ".join(steps)


def test_no_import_cycle():
    modules, edges = import_graph()
    components = strongly_connected(modules, edges)
    report = [f"{', '.join(c)}\n    e.g. {describe(a_cycle(c, edges))}" for c in components]
    assert not components, "import cycles (modules that import each other):\n" + "\n".join(report)


def cli_imports(edges: list[Edge]) -> list[str]:
    """A module of collector/, models/ or analysis/ importing a command module (``*.cli``)."""
    return [
        f"{e.source} imports {e.target} ({e.where})"
        for e in edges
        if e.source.split(".")[0] in LIBRARIES and e.target.rsplit(".", 1)[-1] == "cli"
    ]


def upward_imports(edges: list[Edge]) -> list[str]:
    """An import of a module of a higher layer (collector importing models, ...)."""
    return [
        f"{e.source} imports {e.target} ({e.where})"
        for e in edges
        if LAYERS[e.target.split(".")[0]] > LAYERS[e.source.split(".")[0]]
    ]


def test_no_library_module_imports_a_command_module():
    bad = cli_imports(import_graph()[1])
    assert not bad, "only invaders/ may import a cli module:\n" + "\n".join(bad)


def test_imports_flow_analysis_models_collector():
    bad = upward_imports(import_graph()[1])
    assert not bad, "imports against analysis -> models -> collector:\n" + "\n".join(bad)


def test_the_graph_sees_every_kind_of_import(tmp_path):
    """The reader itself, on made-up files: imports inside a function, under TYPE_CHECKING, in
    a try, relative ones, ``from package import submodule``, a benchmark's bare import of a
    sibling; the cycle through them; a library importing a cli module or a higher layer."""
    files = {
        "collector/__init__.py": "",
        "collector/a.py": "def f():\n    from collector import b\n",
        "collector/b.py": "import typing\nif typing.TYPE_CHECKING:\n    from . import c\n",
        "collector/c.py": "try:\n    import collector.a.f\nexcept ImportError:\n    pass\n",
        "collector/d.py": "import os, numpy\nfrom collector.a import f\n",
        "models/cli.py": "import collector.d\n",
        "analysis/e.py": "class E:\n    def m(self):\n        from models import cli\n",
        "collector/f.py": "from analysis.e import E\n",
        "benchmarks/g.py": "import h\n",
        "benchmarks/h.py": "",
    }
    for name, text in files.items():
        (tmp_path / name).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / name).write_text(text)
    modules = {module_name(tmp_path / n, tmp_path): tmp_path / n for n in files}
    edges = [e for m, p in modules.items() for e in imports_of(m, p, modules, tmp_path)]
    assert {(e.source, e.target) for e in edges} == {
        ("collector.a", "collector.b"),
        ("collector.b", "collector.c"),
        ("collector.c", "collector.a"),
        ("collector.d", "collector.a"),
        ("models.cli", "collector.d"),
        ("analysis.e", "models.cli"),
        ("collector.f", "analysis.e"),
        ("benchmarks.g", "benchmarks.h"),
    }
    (component,) = strongly_connected(modules, edges)
    assert component == ["collector.a", "collector.b", "collector.c"]
    cycle = describe(a_cycle(component, edges))
    assert cycle.startswith("collector.a -> collector.b (collector/a.py:2) -> collector.c"), cycle
    assert cli_imports(edges) == ["analysis.e imports models.cli (analysis/e.py:3)"]
    assert upward_imports(edges) == ["collector.f imports analysis.e (collector/f.py:1)"]
