"""The layout's rules, checked on the code itself: what the geometry package and calq_train may
import, no import cycle through calq_train or calq_check, and the size limits of modules,
functions and parameter lists."""

from __future__ import annotations

import ast
import json
import os
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest
from conftest import REPO_ROOT

GEOMETRY = REPO_ROOT / "calq_datagen" / "geometry"
TRAIN = REPO_ROOT / "calq_train"
# Pure geometry reads no files and knows no CLI, progress bar, file format or data source.
GEOMETRY_FORBIDDEN = [
    "h5py",
    "click",
    "tqdm",
    "torch",
    "calq_common.images",
    "calq_common.cli",
    "calq_datagen.formats",
    "calq_datagen.sources",
    "calq_datagen.shards",
    "calq_datagen.run",
]
RUN_PACKAGE = "calq_datagen.run"
# calq_train trains on shards: the frame sources, the calibration formats and the run package are
# the generator's (and calq_check's, which reads live frames).
TRAIN_FORBIDDEN = [RUN_PACKAGE, "calq_datagen.sources", "calq_datagen.formats"]
# What calq_train may import of calq_check: the pure rule modules, and the CLI for the shared
# tolerance options of ``eval``.
TRAIN_MAY_USE_OF_CHECK = ["calq_check.verdict", "calq_check.aggregate", "calq_check.cli"]
CYCLE_FREE = ["calq_train", "calq_check"]
LIMITED = ["calq_common", "calq_datagen", "calq_train", "calq_check", "bench", "experiments"]
MAX_MODULE_LINES = 500
MAX_FUNCTION_LINES = 80
MAX_PARAMETERS = 7


# -- imports ----------------------------------------------------------------------------------


def _module_name(path: Path, root: Path) -> str:
    parts = path.relative_to(root).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _module_level(body: list[ast.stmt]) -> Iterator[ast.stmt]:
    """The statements run when a module is imported: those of ``body``, of its ``if`` (not
    ``if TYPE_CHECKING``) and ``try`` blocks; not those in functions or classes."""
    for node in body:
        if isinstance(node, ast.If):
            if "TYPE_CHECKING" not in ast.unparse(node.test):
                yield from _module_level(node.body)
                yield from _module_level(node.orelse)
        elif isinstance(node, ast.Try):
            yield from _module_level(node.body)
        else:
            yield node


def _imported_names(
    path: Path, root: Path = REPO_ROOT, module_level: bool = False
) -> Iterator[tuple[int, str]]:
    """(line, module) of every import statement in ``path`` (a module under ``root``), also
    those inside functions and under ``TYPE_CHECKING`` (unless ``module_level``: only those run
    on import); relative imports resolved; ``from a import b`` gives ``a`` and ``a.b`` (``b``
    may be a submodule)."""
    package = _module_name(path, root)
    if path.name != "__init__.py":
        package = package.rpartition(".")[0]
    tree = ast.parse(path.read_text(), str(path))
    for node in _module_level(tree.body) if module_level else ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield node.lineno, alias.name
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join([*anchor, *([base] if base else [])])
            yield node.lineno, base
            for alias in node.names:
                yield node.lineno, f"{base}.{alias.name}"


def _is_within(name: str, package: str) -> bool:
    return name == package or name.startswith(package + ".")


def _static_offenders(root: Path, forbidden: str) -> list[str]:
    return [
        f"{path.relative_to(REPO_ROOT)}:{line}: {name}"
        for path in sorted(root.rglob("*.py"))
        for line, name in _imported_names(path)
        if _is_within(name, forbidden)
    ]


def _modules_after_importing(package: str) -> set[str]:
    """``sys.modules`` of a fresh interpreter after importing every module of ``package``."""
    code = (
        "import importlib, json, pkgutil, sys\n"
        f"top = importlib.import_module({package!r})\n"
        f"for m in pkgutil.walk_packages(top.__path__, {package + '.'!r}):\n"
        "    importlib.import_module(m.name)\n"
    )
    return _modules_after(code)


def _modules_after(code: str) -> set[str]:
    """``sys.modules`` of a fresh interpreter after running ``code``."""
    code += "import json, sys\nprint(json.dumps(sorted(sys.modules)))\n"
    env = {
        **os.environ,
        "PYTHONPATH": os.pathsep.join([str(REPO_ROOT), os.environ.get("PYTHONPATH", "")]),
    }
    done = subprocess.run(
        [sys.executable, "-c", code],
        cwd=REPO_ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
    )
    assert done.returncode == 0, done.stderr
    return set(json.loads(done.stdout.splitlines()[-1]))


@pytest.fixture(scope="module")
def geometry_modules() -> set[str]:
    return _modules_after_importing("calq_datagen.geometry")


@pytest.fixture(scope="module")
def train_modules() -> set[str]:
    return _modules_after_importing("calq_train")


@pytest.mark.parametrize("forbidden", GEOMETRY_FORBIDDEN)
def test_geometry_loads_no(forbidden: str, geometry_modules: set[str]) -> None:
    loaded = sorted(m for m in geometry_modules if _is_within(m, forbidden))
    assert not loaded, f"importing calq_datagen.geometry.* loads {loaded}"


@pytest.mark.parametrize("forbidden", GEOMETRY_FORBIDDEN)
def test_geometry_imports_no(forbidden: str) -> None:
    offenders = _static_offenders(GEOMETRY, forbidden)
    assert not offenders, "\n".join(offenders)


def test_geometry_scan_sees_its_imports() -> None:
    # The scan must find what is there, or the two tests above could not fail.
    names = {name for path in GEOMETRY.rglob("*.py") for _, name in _imported_names(path)}
    assert "numpy" in names and "calq_datagen.geometry.calibration" in names


@pytest.mark.parametrize("forbidden", TRAIN_FORBIDDEN)
def test_train_imports_no(forbidden: str) -> None:
    offenders = _static_offenders(TRAIN, forbidden)
    assert not offenders, "\n".join(offenders)


@pytest.mark.parametrize("forbidden", TRAIN_FORBIDDEN)
def test_train_loads_no(forbidden: str, train_modules: set[str]) -> None:
    assert "calq_train.fit" in train_modules  # every module was imported
    loaded = sorted(m for m in train_modules if _is_within(m, forbidden))
    assert not loaded, f"importing calq_train.* loads {loaded}"


def test_train_uses_only_the_pure_modules_of_check() -> None:
    used = {
        f"{path.relative_to(REPO_ROOT)}:{line}: {name}"
        for path in sorted(TRAIN.rglob("*.py"))
        for line, name in _imported_names(path)
        if _is_within(name, "calq_check")
        and name != "calq_check"  # ``from calq_check import cli``: the name that follows counts
        and not any(_is_within(name, m) for m in TRAIN_MAY_USE_OF_CHECK)
    }
    assert not used, "\n".join(sorted(used))


def import_cycles(root: Path, packages: list[str]) -> list[list[str]]:
    """Every cycle of module-level imports (strongly connected components of more than one
    module) among the modules of ``root/<package>``."""
    paths = {_module_name(p, root): p for pkg in packages for p in (root / pkg).rglob("*.py")}
    graph = {
        m: {n for _, n in _imported_names(p, root, module_level=True) if n in paths} - {m}
        for m, p in paths.items()
    }
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    cycles = []

    def visit(v: str) -> None:  # Tarjan's algorithm
        index[v] = low[v] = len(index)
        stack.append(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                cycles.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return cycles


def test_no_import_cycle_through_train_or_check() -> None:
    packages = ["calq_common", "calq_datagen", *CYCLE_FREE]
    cycles = [
        c
        for c in import_cycles(REPO_ROOT, packages)
        if any(m.split(".")[0] in CYCLE_FREE for m in c)
    ]
    assert not cycles, cycles


def test_cycle_check_finds_a_cycle(tmp_path: Path) -> None:
    pkg = tmp_path / "calq_x"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "a.py").write_text("from calq_x.b import f\n")
    (pkg / "b.py").write_text("from typing import TYPE_CHECKING\nfrom calq_x import c\n")
    (pkg / "c.py").write_text("import calq_x.a\nif TYPE_CHECKING:\n    import calq_x.b\n")
    (pkg / "d.py").write_text("def f():\n    import calq_x.e\n")
    (pkg / "e.py").write_text("import calq_x.d\n")
    assert import_cycles(tmp_path, ["calq_x"]) == [["calq_x.a", "calq_x.b", "calq_x.c"]]


def test_import_scan_resolves_relative_and_nested_imports(tmp_path: Path) -> None:
    geo = tmp_path / "pkg" / "geo"
    geo.mkdir(parents=True)
    (geo / "__init__.py").write_text("from .a import f\n")
    (geo / "a.py").write_text(
        "from ..formats import load\nfrom . import b\n\ndef f():\n    import h5py\n"
    )
    init = [n for _, n in _imported_names(geo / "__init__.py", tmp_path)]
    assert init == ["pkg.geo.a", "pkg.geo.a.f"]
    names = [n for _, n in _imported_names(geo / "a.py", tmp_path)]
    assert names == ["pkg.formats", "pkg.formats.load", "pkg.geo", "pkg.geo.b", "h5py"]


# -- limits -----------------------------------------------------------------------------------


def _is_click_command(node: ast.FunctionDef | ast.AsyncFunctionDef) -> bool:
    """Decorated by ``@<group>.command``, ``@<group>.group`` or any ``@click.*``."""
    for d in node.decorator_list:
        text = ast.unparse(d)
        if "command" in text or ".group" in text or text.startswith("click."):
            return True
    return False


def _parameters(node: ast.FunctionDef | ast.AsyncFunctionDef) -> list[str]:
    a = node.args
    names = [x.arg for x in (*a.posonlyargs, *a.args, *a.kwonlyargs)]
    names += [x.arg for x in (a.vararg, a.kwarg) if x is not None]
    return [n for n in names if n not in ("self", "cls")]


def limit_violations(root: Path, packages: list[str]) -> list[str]:
    """Every module over 500 lines, function over 80 lines and non-click function with over
    7 parameters under ``root/<package>``, as ``path[:line]: what``."""
    found = []
    for package in packages:
        for path in sorted((root / package).rglob("*.py")):
            source = path.read_text()
            rel = path.relative_to(root)
            lines = len(source.splitlines())
            if lines > MAX_MODULE_LINES:
                found.append(f"{rel}: module {lines} lines")
            for node in ast.walk(ast.parse(source, str(path))):
                if not isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                    continue
                length = (node.end_lineno or node.lineno) - node.lineno + 1
                if length > MAX_FUNCTION_LINES:
                    found.append(f"{rel}:{node.lineno}: {node.name} {length} lines")
                n = len(_parameters(node))
                if n > MAX_PARAMETERS and not _is_click_command(node):
                    found.append(f"{rel}:{node.lineno}: {node.name} {n} parameters")
    return found


def test_limit_check_finds_violations(tmp_path: Path) -> None:
    pkg = tmp_path / "pkg"
    pkg.mkdir()
    body = "\n".join(f"    x{i} = {i}" for i in range(80))
    (pkg / "big.py").write_text(
        "import click\n\n"
        f"def long_one():\n{body}\n\n"
        "def many(self, a, b, c, d, e, f, g, *rest): ...\n\n"
        "def seven(a, b, c, d, e, f, g): ...\n\n"
        "@click.command()\n@click.option('--a')\n"
        "def cmd(a, b, c, d, e, f, g, h): ...\n" + "\n" * 420
    )
    found = limit_violations(tmp_path, ["pkg"])
    assert found == [
        "pkg/big.py: module 511 lines",
        "pkg/big.py:3: long_one 81 lines",
        "pkg/big.py:85: many 8 parameters",
    ]


def test_limits() -> None:
    found = limit_violations(REPO_ROOT, LIMITED)
    assert not found, "\n".join(found)


# What ``calq-datagen`` loads before it runs a verb: every verb module is imported to build the
# command list, so a heavy library imported at module level there slows every command (scipy.stats
# alone cost 0.6 s of each start-up before it was made lazy).
CLI_START_FORBIDDEN = ["scipy.stats", "torch", "matplotlib", "sklearn", "calq_train", "calq_check"]


@pytest.fixture(scope="module")
def cli_modules() -> set[str]:
    return _modules_after("import calq_datagen.cli\n")


@pytest.mark.parametrize("forbidden", CLI_START_FORBIDDEN)
def test_cli_start_up_loads_no(forbidden: str, cli_modules: set[str]) -> None:
    loaded = sorted(m for m in cli_modules if _is_within(m, forbidden))
    assert not loaded, f"calq-datagen start-up loads {loaded[:5]}"
