"""No import cycle between the modules of the product (``calq_common``, ``calq_datagen``,
``calq_train``, ``calq_check``).

The import graph is read from the source with ``ast``, nothing is imported:

- every import statement counts, at module level or inside a function (a function-level import
  that closes a circle still ties the modules into one knot; it only hides it from Python);
- relative imports are resolved against the importing module's package;
- ``import pkg`` and ``from pkg import name`` are edges to ``pkg`` (its ``__init__``), and
  ``from pkg import name`` also to ``pkg.name`` when that is a module. So a submodule that
  imports its own package's ``__init__``, which imports the submodule back, is a circle.

A second, narrower check reads only the imports that run when a module is first imported
(module level and class bodies; not functions, not ``if TYPE_CHECKING:``), with an edge to every
package that importing a submodule from outside initialises: a circle there is an
``ImportError`` ("partially initialized module") that waits only for the right import order.
"""

from __future__ import annotations

import ast
import itertools
from collections import deque
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path

import pytest
from conftest import REPO_ROOT

PRODUCT = ("calq_common", "calq_datagen", "calq_train", "calq_check")

# module -> {imported module: line of the first import of it}
Graph = dict[str, dict[str, int]]


def find_modules(root: Path, packages: Sequence[str]) -> dict[str, Path]:
    """Dotted module name -> file, for every ``.py`` under the ``packages`` folders of ``root``
    (a package's ``__init__.py`` named by the package)."""
    modules = {}
    for package in packages:
        for path in sorted((root / package).rglob("*.py")):
            parts = path.relative_to(root).with_suffix("").parts
            if parts[-1] == "__init__":
                parts = parts[:-1]
            modules[".".join(parts)] = path
    return modules


def _is_type_checking(node: ast.If) -> bool:
    test = node.test
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING"
    )


def _import_time_nodes(body: Sequence[ast.stmt]) -> Iterator[ast.Import | ast.ImportFrom]:
    """The import statements of ``body`` that run when the module is imported."""
    for node in body:
        if isinstance(node, ast.Import | ast.ImportFrom):
            yield node
        elif isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
            continue
        elif isinstance(node, ast.If) and _is_type_checking(node):
            yield from _import_time_nodes(node.orelse)
        else:  # class bodies, if / try / with / for / while / match blocks all run
            for field in ("body", "orelse", "finalbody", "handlers", "cases"):
                for inner in getattr(node, field, None) or []:
                    if isinstance(inner, ast.stmt):
                        yield from _import_time_nodes([inner])
                    elif isinstance(inner, ast.ExceptHandler | ast.match_case):
                        yield from _import_time_nodes(inner.body)


def _targets(node: ast.Import | ast.ImportFrom, package: str) -> list[str]:
    """The dotted names an import statement names, relative imports resolved."""
    if isinstance(node, ast.Import):
        return [alias.name for alias in node.names]
    if node.level:
        base = package.split(".")
        base = base[: len(base) - (node.level - 1)]
        target = ".".join(base + ([node.module] if node.module else []))
    else:
        target = node.module or ""
    return [target] + [f"{target}.{alias.name}" for alias in node.names]


def import_graph(modules: Mapping[str, Path], at_import_time: bool = False) -> Graph:
    """The imports between ``modules`` (the module docstring's rules). With
    ``at_import_time`` only the statements that run on import, each also an edge to the
    packages it initialises from outside them."""
    graph: Graph = {m: {} for m in modules}
    for module, path in modules.items():
        package = module if path.name == "__init__.py" else module.rpartition(".")[0]
        tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
        nodes = (
            _import_time_nodes(tree.body)
            if at_import_time
            else (n for n in ast.walk(tree) if isinstance(n, ast.Import | ast.ImportFrom))
        )
        for node in nodes:
            for target in _targets(node, package):
                names = [target] if target != module else []
                if at_import_time:  # the packages above it, where this module is not inside
                    parts = target.split(".")
                    above = (".".join(parts[:k]) for k in range(1, len(parts)))
                    names += [p for p in above if module != p and not module.startswith(p + ".")]
                for name in names:
                    if name in modules:
                        graph[module].setdefault(name, node.lineno)
    return graph


def cycles(graph: Mapping[str, Mapping[str, int]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan), each sorted;
    every import circle lies inside one of them."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in graph.get(v, {}):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return sorted(found)


def one_circle(graph: Mapping[str, Mapping[str, int]], component: Sequence[str]) -> list[str]:
    """A shortest circle through the component's first module, inside the component."""
    start, members = component[0], set(component)
    came_from: dict[str, str] = {}
    queue = deque([start])
    while queue:
        v = queue.popleft()
        for w in sorted(graph[v]):
            if w == start:
                path = [v]
                while path[-1] != start:
                    path.append(came_from[path[-1]])
                return [start, *reversed(path[:-1]), start]
            if w in members and w not in came_from:
                came_from[w] = v
                queue.append(w)
    raise AssertionError(f"{component} is no cycle")


def cycle_report(
    graph: Mapping[str, Mapping[str, int]], modules: Mapping[str, Path], root: Path
) -> str:
    """Every cycle: its modules, and one circle through it with the line of each import."""
    lines = []
    for component in cycles(graph):
        lines.append(f"{len(component)} modules in a cycle: {', '.join(component)}")
        circle = one_circle(graph, component)
        for a, b in itertools.pairwise(circle):
            where = modules[a].relative_to(root) if a in modules else a
            lines.append(f"    {where}:{graph[a][b]} imports {b}")
    return "\n".join(lines)


def test_no_import_cycle_in_the_product():
    modules = find_modules(REPO_ROOT, PRODUCT)
    assert len(modules) > 50, "the product's modules were not found"
    graph = import_graph(modules)
    report = cycle_report(graph, modules, REPO_ROOT)
    assert not report, "import cycles between modules of the product:\n" + report


def test_no_import_cycle_at_import_time():
    modules = find_modules(REPO_ROOT, PRODUCT)
    graph = import_graph(modules, at_import_time=True)
    report = cycle_report(graph, modules, REPO_ROOT)
    assert not report, "import cycles among the imports that run on import:\n" + report


def test_the_detector_finds_a_cycle_in_a_synthetic_graph():
    graph = {"a": {"b": 1}, "b": {"c": 2}, "c": {"a": 3}, "d": {"a": 4}, "e": {"e": 5}}
    assert cycles(graph) == [["a", "b", "c"]]
    assert one_circle(graph, ["a", "b", "c"]) == ["a", "b", "c", "a"]
    assert cycles({"a": {"b": 1}, "b": {"c": 2}, "c": {}}) == []


@pytest.fixture
def knotted(tmp_path):
    """A package whose submodule imports the package's ``__init__`` (relatively, inside a
    function), which imports the submodule back; and a clean sibling package."""
    for rel, text in {
        "pkg/__init__.py": "from pkg.worker import run\n",
        "pkg/worker.py": "def run():\n    from . import helper\n",
        "pkg/helper.py": "VALUE = 1\n",
        "clean/__init__.py": "",
        "clean/a.py": "from clean.b import VALUE\n",
        "clean/b.py": "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    import clean.a\n",
    }.items():
        (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / rel).write_text(text)
    return tmp_path


def test_the_graph_resolves_relative_and_package_imports(knotted):
    modules = find_modules(knotted, ("pkg", "clean"))
    graph = import_graph(modules)
    assert graph["pkg.worker"] == {"pkg": 2, "pkg.helper": 2}
    report = cycle_report(graph, modules, knotted)
    assert cycles(graph) == [["clean.a", "clean.b"], ["pkg", "pkg.worker"]]
    assert "pkg/worker.py:2 imports pkg" in report and "pkg/__init__.py:1 imports" in report
    # On import only the clean package's TYPE_CHECKING import and pkg's function are left out.
    assert cycles(import_graph(modules, at_import_time=True)) == []
